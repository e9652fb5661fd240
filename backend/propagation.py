"""IMU propagation: mean, error-state transition Φ and discrete noise Q over an interval.

Kinematics (lecture, "Propagáció IMU mérések alapján"): ``Ṙ = R [ω_m - b_g]x``, ``ṗ = v``,
``v̇ = R (a_m - b_a) + g``; biases are random walks. The IMU readings are linearly interpolated at
the interval ends (the image times); each sub-interval uses the mean of its two end readings and is
integrated with the midpoint rule for the rotation of the specific force:

    ΔR = Exp(ω dt),  b = Exp(ω dt / 2) a,  v' = v + (R b + g) dt,  p' = p + v dt + ½ (R b + g) dt².

The per-step transitions are built for all steps at once (vectorised) and composed over 15x15 blocks
only; the caller (:class:`backend.state.StateManager`) applies the result to ``P`` once per
interval. Error state ``[δθ, δp, δv, δbg, δba]``, right perturbation ``R = R̂ Exp(δθ)``.

First-estimate Jacobians: with ``use_fej`` the orientation columns of Φ use the closed forms

    Φ_θθ = R_1ᵀ R_0*,  Φ_vθ = -[v_1 - v_0* - g T]x R_0*,  Φ_pθ = -[p_1 - p_0* - v_0* T - ½ g T²]x R_0*,

(``*``: first estimates of the interval start), which is exactly what the composed transition gives at
the current estimate when no update happened in between, and which keeps global position and yaw in
the null space of the linearised system.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from backend.imu_intrinsics import ImuIntrinsics
from backend.state import ImuState
from vio.errors import EstimationError
from vio.geometry import hat, so3_exp, so3_right_jacobian
from vio.imu import G_VEC, ImuNoise

Array = NDArray[np.float64]


class ImuBuffer:
    """IMU readings in time order, as growing arrays; ``interval(t0, t1)`` slices with interpolation.

    ``t (n,)`` and the readings ``wa (n, 6)``, gyro then accelerometer, so that interpolation and means take
    both at once; ``w`` and ``a`` are views of its columns."""

    def __init__(self, capacity: int = 4096) -> None:
        self.t = np.zeros(capacity, dtype=np.int64)
        self.wa = np.zeros((capacity, 6))
        self.n = 0

    @property
    def w(self) -> Array:
        return self.wa[:, :3]

    @property
    def a(self) -> Array:
        return self.wa[:, 3:]

    def __len__(self) -> int:
        return self.n

    def append(self, t_ns: int, gyro: Array, accel: Array) -> None:
        if self.n and t_ns <= self.t[self.n - 1]:
            if t_ns == self.t[self.n - 1]:
                return
            raise EstimationError(f"IMU sample out of order ({t_ns} after {self.t[self.n - 1]})", t_ns=t_ns)
        if self.n == self.t.shape[0]:
            self.t = np.concatenate([self.t, np.zeros_like(self.t)])
            self.wa = np.concatenate([self.wa, np.zeros_like(self.wa)])
        self.t[self.n] = t_ns
        row = self.wa[self.n]
        row[:3] = gyro
        row[3:] = accel
        self.n += 1

    @property
    def last_t(self) -> int | None:
        return int(self.t[self.n - 1]) if self.n else None

    @property
    def first_t(self) -> int | None:
        return int(self.t[0]) if self.n else None

    def discard_before(self, t_ns: int) -> None:
        """Drop readings older than the last one at or before ``t_ns`` (kept for interpolation)."""
        k = int(np.searchsorted(self.t[:self.n], t_ns, side="right")) - 1
        if k > 256:
            m = self.n - k
            self.t[:m] = self.t[k:self.n]
            self.wa[:m] = self.wa[k:self.n]
            self.n = m

    def window(self, t0_ns: int, t1_ns: int) -> tuple[Array, Array, Array]:
        """Readings with ``t0 <= t <= t1`` (no interpolation): times [s], gyro, accel."""
        t = self.t[:self.n]
        i0 = int(np.searchsorted(t, t0_ns, side="left"))
        i1 = int(np.searchsorted(t, t1_ns, side="right"))
        return t[i0:i1], self.w[i0:i1], self.a[i0:i1]

    def interval(self, t0_ns: int, t1_ns: int) -> tuple[Array, Array, Array]:
        """Sub-interval lengths ``dt (N,)`` [s] and mean readings ``w (N,3)``, ``a (N,3)`` over [t0, t1].

        The readings are interpolated linearly at ``t0`` and ``t1``; before the first / after the last
        reading they are held constant.
        """
        if self.n == 0:
            raise EstimationError("no IMU data to propagate with", t_ns=t1_ns)
        t = self.t[:self.n]
        i0 = int(np.searchsorted(t, t0_ns, side="right"))
        i1 = int(np.searchsorted(t, t1_ns, side="left"))
        nodes_t = np.concatenate([[t0_ns], t[i0:i1], [t1_ns]]).astype(np.int64)
        ends = self._interp_many(np.array([t0_ns, t1_ns], dtype=np.int64))
        nodes = np.vstack([ends[:1], self.wa[i0:i1], ends[1:]])
        dt = np.diff(nodes_t) * 1e-9
        keep = dt > 0
        mean = 0.5 * (nodes[1:] + nodes[:-1])
        if not keep.all():
            dt, mean = dt[keep], mean[keep]
        return dt, mean[:, :3], mean[:, 3:]

    def intervals(self, t0_ns: int, t1_ns: NDArray[np.int64]) -> tuple[Array, Array, Array, NDArray[np.int64]]:
        """The intervals ``[t0, t1_j]`` of several end times (each ``> t0``) as shared steps plus one last step each.

        Returns ``dt (M + Q,)``, ``w, a (M + Q, 3)`` and ``start (Q,)``: rows ``0..M-1`` are the steps between
        ``t0`` and the readings before the latest end, row ``M + j`` the last step of interval ``j``, which
        follows the first ``start[j]`` shared steps. ``interval(t0, t1_j)`` is rows ``0..start[j]-1`` and
        ``M + j``, to the bit.
        """
        if self.n == 0:
            raise EstimationError("no IMU data to propagate with", t_ns=int(np.max(t1_ns)))
        t = self.t[:self.n]
        t1 = np.asarray(t1_ns, dtype=np.int64).reshape(-1)
        i0 = int(np.searchsorted(t, t0_ns, side="right"))
        i1 = np.maximum(np.searchsorted(t, t1, side="left"), i0)
        i_max = int(i1.max())
        ends = self._interp_many(np.concatenate([[t0_ns], t1]).astype(np.int64))
        nodes_t = np.concatenate([[t0_ns], t[i0:i_max]]).astype(np.int64)
        nodes = np.vstack([ends[:1], self.wa[i0:i_max]])
        start = i1 - i0
        dt = np.concatenate([np.diff(nodes_t), t1 - nodes_t[start]]) * 1e-9
        mean = np.vstack([0.5 * (nodes[1:] + nodes[:-1]), 0.5 * (ends[1:] + nodes[start])])
        return dt, mean[:, :3], mean[:, 3:], start

    def _interp_many(self, t_ns: NDArray[np.int64]) -> Array:
        """The readings ``(len(t_ns), 6)`` interpolated linearly at ``t_ns`` (held before the first and after the
        last reading)."""
        t = self.t[:self.n]
        k = np.searchsorted(t, t_ns, side="right")
        hi = np.minimum(k, self.n - 1)
        out = self.wa[hi]
        inner = (k > 0) & (k < self.n)
        if inner.any():
            lo, hi = k[inner] - 1, k[inner]
            s = ((t_ns[inner] - t[lo]) / (t[hi] - t[lo]).astype(float))[:, None]
            out[inner] = (1 - s) * self.wa[lo] + s * self.wa[hi]
        return out

    def _interp(self, t_ns: int) -> tuple[Array, Array]:
        """Gyro and accelerometer readings interpolated at ``t_ns`` (see :meth:`_interp_many`)."""
        r = self._interp_many(np.array([t_ns], dtype=np.int64))[0]
        return r[:3], r[3:]


@dataclass
class PropagationResult:
    R: Array
    p: Array
    v: Array
    Phi: Array
    Q: Array
    #: With IMU intrinsics: ``∂(IMU error at the end)/∂(intrinsic parameters)`` (15 x k), else None.
    Phi_x: Array | None = None


def _mean_steps(bg: Array, ba: Array, dt: Array, w: Array, a: Array) -> tuple[Array, Array]:
    """Per step: the rotation increment ``Exp(ω dt)`` and the midpoint specific force ``Exp(ω dt / 2) a``."""
    wh = (w - bg) * dt[:, None]
    dR = so3_exp(wh)
    half = so3_exp(0.5 * wh)
    return dR, np.einsum("nij,nj->ni", half, a - ba)


def _mean_states(R: Array, p: Array, v: Array, dR: Array, b: Array, dt: Array, g: Array
                 ) -> tuple[Array, Array, Array]:
    """``R, p, v`` at the start and after each step ``(N+1, ...)``: per step ``a_G = R b + g``,
    ``p' = (p + v dt) + ½ a_G dt²``, ``v' = v + a_G dt``, ``R' = R ΔR`` — the sums as running sums in that order,
    so that the states are those of the step-by-step recursion to the bit."""
    N = dt.shape[0]
    Rk = np.empty((N + 1, 3, 3))
    Rk[0] = R
    for k in range(N):
        Rk[k + 1] = Rk[k] @ dR[k]
    aG = np.matmul(Rk[:-1], b[:, :, None])[..., 0] + g
    dt1 = dt[:, None]
    vk = np.cumsum(np.vstack([v, aG * dt1]), axis=0)
    terms = np.empty((2 * N + 1, 3))
    terms[0] = p
    terms[1::2] = vk[:-1] * dt1
    terms[2::2] = 0.5 * aG * dt1 ** 2
    return Rk, np.cumsum(terms, axis=0)[0::2], vk


def integrate_mean(R: Array, p: Array, v: Array, bg: Array, ba: Array, dt: Array, w: Array, a: Array,
                   g: Array = G_VEC) -> tuple[Array, Array, Array]:
    """Mean only (for IMU-rate prediction): returns ``R, p, v`` at the end of the interval."""
    dR, b = _mean_steps(bg, ba, dt, w, a)
    Rk, pk, vk = _mean_states(R, p, v, dR, b, dt, g)
    return Rk[-1], pk[-1], vk[-1]


def integrate_mean_many(R: Array, p: Array, v: Array, bg: Array, ba: Array, dt: Array, w: Array, a: Array,
                        start: NDArray[np.int64], g: Array = G_VEC) -> tuple[Array, Array, Array]:
    """:func:`integrate_mean` over several intervals that share their first steps (:meth:`ImuBuffer.intervals`):
    ``R (Q,3,3), p, v (Q,3)`` at the end of each, equal to integrating each interval on its own (to the bit).
    The shared steps are integrated once, then each interval's last step."""
    m = dt.shape[0] - start.shape[0]
    dR, b = _mean_steps(bg, ba, dt, w, a)
    Rk, pk, vk = _mean_states(R, p, v, dR[:m], b[:m], dt[:m], g)
    Rs, ps, vs, dt1 = Rk[start], pk[start], vk[start], dt[m:, None]
    aG = np.matmul(Rs, b[m:, :, None])[..., 0] + g          # the last steps, as in _mean_states
    return np.matmul(Rs, dR[m:]), ps + vs * dt1 + 0.5 * aG * dt1 ** 2, vs + aG * dt1


def propagate(imu: ImuState, dt: Array, w: Array, a: Array, noise: ImuNoise, use_fej: bool = True,
              g: Array = G_VEC, intrinsics: ImuIntrinsics | None = None) -> PropagationResult:
    """Propagate ``imu`` over sub-intervals ``dt`` with mean readings ``w, a``; Φ and Q of the interval.

    The state itself is not modified; :meth:`backend.state.StateManager.propagate` takes ``Phi, Q``.
    With ``intrinsics`` (:class:`backend.imu_intrinsics.ImuIntrinsics`) the readings are corrected first,
    ``a = D_a (a_m - b_a)``, ``ω = D_ω (ω_m - b_g - T_s a)``; the bias columns of Φ follow, and
    ``Phi_x`` holds the columns of the intrinsic parameters (for
    :meth:`backend.state.StateManager.propagate_with`).
    """
    if dt.shape[0] == 0:
        return PropagationResult(imu.R.copy(), imu.p.copy(), imu.v.copy(), np.eye(15), np.zeros((15, 15)),
                                 None if intrinsics is None else np.zeros((15, intrinsics.size)))
    if intrinsics is None:
        ah = a - imu.ba
        wh = (w - imu.bg) * dt[:, None]
    else:
        wc, ah = intrinsics.correct(w, a, imu.bg, imu.ba)
        wh = wc * dt[:, None]
    half = so3_exp(0.5 * wh)
    dR = half @ half                                    # Exp(φ) = Exp(φ/2)²
    b = np.einsum("nij,nj->ni", half, ah)
    Rk, p_end, v_end = _mean_path(imu, dt, dR, b, g)
    Rs = Rk[:-1]
    F, G = _step_matrices(dt, dR, half, so3_right_jacobian(wh), so3_right_jacobian(0.5 * wh), Rs, b, ah)
    Ex = Phi_x = None
    if intrinsics is not None:  # bias/noise columns through D_ω, D_a, T_s; columns of the intrinsics
        Ex = intrinsics.chain_step_jacobians(F, G, w, a, imu.bg, imu.ba)
        Phi_x = np.zeros((15, intrinsics.size))
    Phi, Q = _compose(F, G, dt, noise)
    if Ex is not None:
        for Fk, En in zip(F, Ex):
            Phi_x = Fk.dot(Phi_x) + En
    if use_fej:
        T = float(dt.sum())
        R0, p0, v0 = imu.R_fej, imu.p_fej, imu.v_fej
        Phi[0:3, 0:3] = Rk[-1].T @ R0
        Phi[6:9, 0:3] = -hat(v_end - v0 - g * T) @ R0
        Phi[3:6, 0:3] = -hat(p_end - p0 - v0 * T - 0.5 * g * T * T) @ R0
    return PropagationResult(Rk[-1], p_end, v_end, Phi, 0.5 * (Q + Q.T), Phi_x)


def _mean_path(imu: ImuState, dt: Array, dR: Array, b: Array, g: Array) -> tuple[Array, Array, Array]:
    """The rotations at the start of each step and after the last ``(N+1, 3, 3)``, and the end position and
    velocity (midpoint rule, see the module docstring)."""
    N = dt.shape[0]
    Rk = np.empty((N + 1, 3, 3))
    Rk[0] = imu.R
    for k in range(N):
        Rk[k + 1] = Rk[k] @ dR[k]
    aG = np.einsum("nij,nj->ni", Rk[:-1], b) + g
    dt1 = dt[:, None]
    v_k = imu.v + np.vstack([np.zeros(3), np.cumsum(aG * dt1, axis=0)])       # v_0 + (v_k - v_0)
    p_end = imu.p + (v_k[:-1] * dt1 + 0.5 * aG * dt1 ** 2).sum(axis=0)
    return Rk, p_end, v_k[-1]


#: Indices of the identity diagonal of the per-step transition (δp, δv, δbg, δba rows).
_DIAG = np.arange(3, 15)


def _step_matrices(dt: Array, dR: Array, half: Array, Jr: Array, Jr_half: Array, Rs: Array, b: Array,
                   ah: Array) -> tuple[Array, Array]:
    """Per-step error transitions ``F (N, 15, 15)`` and noise inputs ``G (N, 15, 12)``, all steps at once."""
    N = dt.shape[0]
    dtt = dt[:, None, None]
    dtt2 = dtt ** 2
    RsB = Rs @ hat(b)                                   # R_k [b]x
    Rh = Rs @ half                                      # R_k Exp(ω dt/2)
    dv_dbg = (Rh @ hat(ah) @ Jr_half) * (0.5 * dtt2)
    Jr_dt = -Jr * dtt
    Rh_dt = -Rh * dtt
    Rh_dt2 = -0.5 * Rh * dtt2
    F = np.zeros((N, 15, 15))
    F[:, _DIAG, _DIAG] = 1.0
    F[:, 0:3, 0:3] = np.swapaxes(dR, 1, 2)
    F[:, 0:3, 9:12] = Jr_dt
    F[:, 6:9, 0:3] = -RsB * dtt
    F[:, 6:9, 9:12] = dv_dbg
    F[:, 6:9, 12:15] = Rh_dt
    F[:, 3:6, 0:3] = -0.5 * RsB * dtt2
    F[:, [3, 4, 5], [6, 7, 8]] = dt[:, None]
    F[:, 3:6, 9:12] = 0.5 * dv_dbg * dtt
    F[:, 3:6, 12:15] = Rh_dt2
    G = np.zeros((N, 15, 12))
    G[:, 0:3, 0:3] = Jr_dt
    G[:, 3:6, 3:6] = Rh_dt2
    G[:, 6:9, 3:6] = Rh_dt
    G[:, _DIAG[6:], np.arange(6, 12)] = 1.0
    return F, G


def _compose(F: Array, G: Array, dt: Array, noise: ImuNoise) -> tuple[Array, Array]:
    """``Φ = F_N ... F_1`` and ``Q`` of the interval: white noise (``σ_c² / dt`` per sample) through ``G``,
    random walks ``σ_w² dt``."""
    dt1 = dt[:, None]
    qd = np.empty((dt.shape[0], 12))
    qd[:, 0:3] = noise.gyro_noise ** 2 / dt1
    qd[:, 3:6] = noise.accel_noise ** 2 / dt1
    qd[:, 6:9] = noise.gyro_walk ** 2 * dt1
    qd[:, 9:12] = noise.accel_walk ** 2 * dt1
    Qk = (G * qd[:, None, :]) @ np.swapaxes(G, 1, 2)
    Phi = np.eye(15)
    Q = np.zeros((15, 15))
    for Fk, Qn in zip(F, Qk):       # ndarray.dot: the same BLAS products as @, with less call overhead
        Phi = Fk.dot(Phi)
        Q = Fk.dot(Q).dot(Fk.T) + Qn
    return Phi, Q
