"""IMU preintegration between two instants, with bias Jacobians and noise covariance.

The lecture's kinematics (``Ṙ = R [ω_m - b_g]x``, ``ṗ = v``, ``v̇ = R (a_m - b_a) + g``), integrated in the
frame of the interval start ``i`` and without gravity, so that for the states at ``t_i`` and ``t_j``

    R_j = R_i ΔR,    v_j = v_i + g T + R_i Δv,    p_j = p_i + v_i T + ½ g T² + R_i Δp,    T = t_j - t_i.

The discretisation is the one of :mod:`backend.propagation` (readings linearly interpolated at the ends,
the mean reading of each sub-interval, the specific force rotated by the half-step rotation):

    b_k = Exp(ω̂ dt/2) â,   Δp += Δv dt + ½ ΔR b_k dt²,   Δv += ΔR b_k dt,   ΔR ← ΔR Exp(ω̂ dt),

with ``ω̂ = ω_m - b_g``, ``â = a_m - b_a`` at the linearisation biases. A bias change ``δb_g, δb_a`` is
applied to first order (right perturbation of ``ΔR``):

    ΔR(b_g + δb_g) ≈ ΔR Exp(J_R δb_g),   Δv ≈ Δv + J_vg δb_g + J_va δb_a,   Δp ≈ Δp + J_pg δb_g + J_pa δb_a.

``cov`` is the 9x9 covariance of ``[δθ, δv, δp]`` caused by the white measurement noise (continuous
densities of :class:`vio.imu.ImuNoise`, discrete variance ``σ_c² / dt`` per sub-interval).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.geometry import hat, so3_exp, so3_right_jacobian
from vio.imu import ImuNoise
from vio.types import ImuData

Array = NDArray[np.float64]


@dataclass
class Preintegrated:
    """Preintegrated IMU increments over ``[t0_ns, t1_ns]`` at the linearisation biases ``bg, ba``."""

    t0_ns: int
    t1_ns: int
    dR: Array
    dv: Array
    dp: Array
    J_R_bg: Array
    J_v_bg: Array
    J_v_ba: Array
    J_p_bg: Array
    J_p_ba: Array
    cov: Array            # 9x9 over [δθ, δv, δp]
    bg: Array
    ba: Array

    @property
    def dt(self) -> float:
        return (self.t1_ns - self.t0_ns) * 1e-9

    def corrected(self, bg: Array, ba: Array) -> tuple[Array, Array, Array]:
        """``ΔR, Δv, Δp`` for other biases, to first order."""
        dbg = np.asarray(bg, dtype=float) - self.bg
        dba = np.asarray(ba, dtype=float) - self.ba
        dR = self.dR @ so3_exp(self.J_R_bg @ dbg)
        dv = self.dv + self.J_v_bg @ dbg + self.J_v_ba @ dba
        dp = self.dp + self.J_p_bg @ dbg + self.J_p_ba @ dba
        return dR, dv, dp

    def then(self, other: Preintegrated) -> Preintegrated:
        """The increments over ``[self.t0, other.t1]``: ``self`` followed by ``other`` (contiguous, at the same
        linearisation biases). Exact: the same recursion as integrating both intervals' readings in one go."""
        if other.t0_ns != self.t1_ns or not (np.array_equal(self.bg, other.bg) and np.array_equal(self.ba, other.ba)):
            raise InputError("Preintegrated.then(): intervals must be contiguous with equal linearisation biases",
                             field="t0_ns")
        Ra, Tb = self.dR, other.dt
        hv, hp = hat(other.dv), hat(other.dp)
        A = np.eye(9)
        A[0:3, 0:3] = other.dR.T
        A[3:6, 0:3] = -Ra @ hv
        A[6:9, 0:3] = -Ra @ hp
        A[6:9, 3:6] = np.eye(3) * Tb
        B = np.zeros((9, 9))
        B[0:3, 0:3] = np.eye(3)
        B[3:6, 3:6] = Ra
        B[6:9, 6:9] = Ra
        cov = A @ self.cov @ A.T + B @ other.cov @ B.T
        return Preintegrated(
            self.t0_ns, other.t1_ns, Ra @ other.dR, self.dv + Ra @ other.dv, self.dp + self.dv * Tb + Ra @ other.dp,
            other.dR.T @ self.J_R_bg + other.J_R_bg,
            self.J_v_bg + Ra @ other.J_v_bg - Ra @ hv @ self.J_R_bg,
            self.J_v_ba + Ra @ other.J_v_ba,
            self.J_p_bg + self.J_v_bg * Tb + Ra @ other.J_p_bg - Ra @ hp @ self.J_R_bg,
            self.J_p_ba + self.J_v_ba * Tb + Ra @ other.J_p_ba,
            0.5 * (cov + cov.T), self.bg, self.ba)


def imu_interval(imu: ImuData, t0_ns: int, t1_ns: int) -> tuple[Array, Array, Array]:
    """Sub-interval lengths ``dt (N,)`` [s] and mean readings ``w, a (N, 3)`` over ``[t0, t1]``.

    Readings are interpolated linearly at ``t0`` and ``t1`` (as :class:`backend.propagation.ImuBuffer`);
    the interval must lie inside the IMU data (raises :class:`InputError` otherwise).
    """
    t = np.asarray(imu.t_ns, dtype=np.int64)
    if len(t) < 2 or t0_ns < t[0] or t1_ns > t[-1] or t1_ns < t0_ns:
        raise InputError(f"IMU data [{t[0] if len(t) else '-'}, {t[-1] if len(t) else '-'}] ns does not cover "
                         f"the interval [{t0_ns}, {t1_ns}] ns", field="imu.t_ns")
    i0 = int(np.searchsorted(t, t0_ns, side="right"))
    i1 = int(np.searchsorted(t, t1_ns, side="left"))

    def interp(tq: int) -> tuple[Array, Array]:
        k = int(np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1))
        s = (tq - t[k - 1]) / float(t[k] - t[k - 1])
        return ((1 - s) * imu.gyro[k - 1] + s * imu.gyro[k], (1 - s) * imu.accel[k - 1] + s * imu.accel[k])

    w0, a0 = interp(t0_ns)
    w1, a1 = interp(t1_ns)
    nodes_t = np.concatenate([[t0_ns], t[i0:i1], [t1_ns]]).astype(np.int64)
    nodes_w = np.vstack([w0, imu.gyro[i0:i1], w1])
    nodes_a = np.vstack([a0, imu.accel[i0:i1], a1])
    dt = np.diff(nodes_t) * 1e-9
    keep = dt > 0
    return dt[keep], (0.5 * (nodes_w[1:] + nodes_w[:-1]))[keep], (0.5 * (nodes_a[1:] + nodes_a[:-1]))[keep]


def preintegrate_readings(dt: Array, w: Array, a: Array, bg: Array, ba: Array, noise: ImuNoise | None = None,
                          t0_ns: int = 0, t1_ns: int | None = None) -> Preintegrated:
    """Preintegrate sub-intervals ``dt`` with mean readings ``w, a`` at biases ``bg, ba`` (see module doc)."""
    T = float(np.sum(dt))
    t1 = t0_ns + int(round(T * 1e9)) if t1_ns is None else int(t1_ns)
    return preintegrate_batch([(dt, w, a)], bg, ba, noise, [(int(t0_ns), t1)])[0]


def preintegrate_batch(intervals: list[tuple[Array, Array, Array]], bg: Array, ba: Array,
                       noise: ImuNoise | None, times: list[tuple[int, int]]) -> list[Preintegrated]:
    """Several intervals at once (``intervals``: ``(dt, w, a)`` of each, ``times``: their ``(t0_ns, t1_ns)``).

    The recursion of the module doc, evaluated in closed form over all sub-intervals: with the rotations
    ``ΔR_k`` before step ``k`` (the only sequential product, done for all intervals together), the increments
    and bias Jacobians are prefix sums, and the covariance is ``Σ_k F_k Q_k F_kᵀ`` with ``F_k`` the effect of
    step ``k``'s noise on the final ``[δθ, δv, δp]`` (suffix sums). Intervals are padded to a common length
    with empty sub-intervals (``dt = 0``), which change nothing."""
    bg = np.asarray(bg, dtype=float).copy()
    ba = np.asarray(ba, dtype=float).copy()
    M, n = len(intervals), max(1, max(len(iv[0]) for iv in intervals))
    dt = np.zeros((M, n))
    w = np.zeros((M, n, 3))
    a = np.zeros((M, n, 3))
    for m, (d, wm, am) in enumerate(intervals):
        dt[m, :len(d)], w[m, :len(d)], a[m, :len(d)] = d, wm, am
    h = dt[..., None, None]
    wh = (w - bg) * dt[..., None]
    ah = a - ba
    dRk, Jr = so3_exp(wh), so3_right_jacobian(wh)
    half, Jr_half = so3_exp(0.5 * wh), so3_right_jacobian(0.5 * wh)
    b = np.einsum("mnij,mnj->mni", half, ah)
    Rc = np.empty((M, n + 1, 3, 3))                    # ΔR before each step, and the final one
    Rc[:, 0] = np.eye(3)
    for k in range(n):
        Rc[:, k + 1] = Rc[:, k] @ dRk[:, k]
    R = Rc[:, :-1]
    Rb = np.einsum("mnij,mnj->mni", R, b)

    def before(x: Array) -> Array:
        """Exclusive prefix sums ``Σ_{m<k} x_m`` along the steps, k = 0..n (n + 1 entries)."""
        out = np.zeros((M, n + 1) + x.shape[2:])
        np.cumsum(x, axis=1, out=out[:, 1:])
        return out

    V = before(Rb * dt[..., None])                     # Δv before each step
    dp = np.sum(V[:, :-1] * dt[..., None] + 0.5 * Rb * dt[..., None] ** 2, axis=1)
    S = before(Rc[:, 1:] @ Jr * h)
    J_Rk = -np.swapaxes(Rc, -1, -2) @ S                # J_R before each step, and the final one
    Rh = R @ half
    dRb_g = -R @ hat(b) @ J_Rk[:, :-1] + Rh @ hat(ah) @ Jr_half * (0.5 * h)
    dRb_a = -Rh
    Jvg, Jva = before(dRb_g * h), before(dRb_a * h)
    J_pg = np.sum(Jvg[:, :-1] * h + 0.5 * dRb_g * h * h, axis=1)
    J_pa = np.sum(Jva[:, :-1] * h + 0.5 * dRb_a * h * h, axis=1)
    cov = _noise_covariance(dt, Rc, Rb, Jr, half, noise) if noise is not None else np.zeros((M, 9, 9))
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return [Preintegrated(t0, t1, Rc[m, n], V[m, n], dp[m], J_Rk[m, n], Jvg[m, n], Jva[m, n], J_pg[m], J_pa[m],
                          cov[m], bg, ba) for m, (t0, t1) in enumerate(times)]


def _noise_covariance(dt: Array, Rc: Array, Rb: Array, Jr: Array, half: Array, noise: ImuNoise) -> Array:
    """Covariance of the final ``[δθ, δv, δp]`` of each interval from the white noise of its steps.

    The error recursion ``δθ' = ΔR_kᵀ δθ``, ``δv' = δv - ΔR hat(b) h δθ``, ``δp' = δp + h δv - ½ ΔR hat(b) h² δθ``
    has the transition from after step ``k`` to the end ``Φ_θθ = ΔR_Nᵀ ΔR_{k+1}``,
    ``Φ_vθ = -Σ_{m>k} h_m hat(ΔR_m b_m) ΔR_{k+1}``,
    ``Φ_pθ = -Σ_{m>k} (½ h_m² + h_m (T - t_{m+1})) hat(ΔR_m b_m) ΔR_{k+1}``, ``Φ_vv = Φ_pp = I``,
    ``Φ_pv = (T - t_{k+1}) I``; step ``k``'s noise enters through
    ``B_k = [[-J_r h, 0], [0, -ΔR half h], [0, -½ ΔR half h²]]``; empty steps (``h = 0``) add nothing."""
    M, n = dt.shape
    h = dt[..., None, None]
    t_after = np.cumsum(dt, axis=1)                      # t_{k+1}
    rest = (t_after[:, -1:] - t_after)[..., None, None]  # T - t_{k+1}
    Hb = hat(Rb)

    def after(x: Array) -> Array:
        """Suffix sums ``Σ_{m>k} x_m`` along the steps, k = 0..n-1."""
        out = np.zeros_like(x)
        out[:, :-1] = np.cumsum(x[:, ::-1], axis=1)[:, ::-1][:, 1:]
        return out

    R1 = Rc[:, 1:]                                       # ΔR_{k+1}
    Phi_th = np.swapaxes(Rc[:, n], -1, -2)[:, None] @ R1
    Phi_vth = -after(Hb * h) @ R1
    Phi_pth = -after(Hb * (0.5 * h * h + h * rest)) @ R1
    G = -Jr * h                                          # gyro noise -> δθ after the step
    Av = -(Rc[:, :-1] @ half) * h                        # accel noise -> δv after the step
    F = np.zeros((M, n, 9, 6))
    F[..., 0:3, 0:3] = Phi_th @ G
    F[..., 3:6, 0:3] = Phi_vth @ G
    F[..., 6:9, 0:3] = Phi_pth @ G
    F[..., 3:6, 3:6] = Av
    F[..., 6:9, 3:6] = Av * (0.5 * h + rest)
    q = np.concatenate([np.full((M, n, 3), noise.gyro_noise ** 2), np.full((M, n, 3), noise.accel_noise ** 2)], -1)
    inv_dt = np.divide(1.0, dt, out=np.zeros_like(dt), where=dt > 0)
    Fq = F * (q * inv_dt[..., None])[:, :, None, :]
    return np.einsum("mnij,mnkj->mik", Fq, F)


def preintegrate(imu: ImuData, t0_ns: int, t1_ns: int, bg: Array, ba: Array,
                 noise: ImuNoise | None = None) -> Preintegrated:
    """Preintegrate the readings of ``imu`` over ``[t0_ns, t1_ns]`` at biases ``bg, ba``."""
    dt, w, a = imu_interval(imu, t0_ns, t1_ns)
    return preintegrate_readings(dt, w, a, bg, ba, noise, t0_ns, t1_ns)
