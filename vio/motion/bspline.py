"""Smooth SE(3) trajectories: uniform cumulative cubic B-splines on SO(3) x R³.

The pose ``T_GI(t)`` is represented as a rotation spline and a position spline sharing the same
uniform knots (the "split" representation used by Kalibr/basalt for IMU simulation: the world-frame
acceleration is then simply the second derivative of the position spline). With control points
``(R_k, p_k)``, knot spacing ``Δt`` and ``t`` in segment ``i`` at fraction ``u = (t - t_i)/Δt``::

    R(t) = R_i · Π_{j=1..3} Exp(λ_j(u) d_j),   d_j = Log(R_{i+j-1}ᵀ R_{i+j})
    p(t) = p_i + Σ_{j=1..3} λ_j(u) (p_{i+j} - p_{i+j-1})

with the cumulative cubic basis ``λ_1 = (5 + 3u - 3u² + u³)/6``, ``λ_2 = (1 + 3u + 3u² - 2u³)/6``,
``λ_3 = u³/6``. The curve is C² in position and rotation, so angular velocity and specific force are
continuous. Derivatives are analytic (Sommer et al., "Efficient derivative computation for cumulative
B-splines on Lie groups", CVPR 2020): with ``A_j = Exp(λ_j d_j)``::

    ω_j = A_jᵀ ω_{j-1} + λ̇_j d_j                                   (body angular velocity, ω_0 = 0)
    ω̇_j = A_jᵀ ω̇_{j-1} + (A_jᵀ ω_{j-1}) × (λ̇_j d_j) + λ̈_j d_j

Time is int64 nanoseconds at the API; the knots are ``t0_ns + k·dt_ns`` (integers), so the fraction
``u`` is computed without loss of precision even for epoch timestamps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import InputError, OutOfRangeError, VioError
from vio.geometry import quat_slerp, quat_to_rot, rot_to_quat, so3_exp, so3_log
from vio.trajectory import Trajectory

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# Basis matrix of the uniform cubic B-spline: B(u) = M @ [1, u, u², u³] for the 4 control points.
_M = np.array([[1.0, -3.0, 3.0, -1.0],
               [4.0, 0.0, -6.0, 3.0],
               [1.0, 3.0, 3.0, -3.0],
               [0.0, 0.0, 0.0, 1.0]]) / 6.0
# Cumulative basis: λ_j = Σ_{k >= j} B_k.
_MC = np.array([_M[j:].sum(axis=0) for j in range(4)])


def _powers(u: Array, order: int) -> Array:
    """Rows of ``d^order/du^order [1, u, u², u³]`` for each ``u`` -> (N, 4)."""
    one, zero = np.ones_like(u), np.zeros_like(u)
    if order == 0:
        return np.stack([one, u, u * u, u * u * u], axis=-1)
    if order == 1:
        return np.stack([zero, one, 2.0 * u, 3.0 * u * u], axis=-1)
    if order == 2:
        return np.stack([zero, zero, 2.0 * one, 6.0 * u], axis=-1)
    return np.stack([zero, zero, zero, 6.0 * one], axis=-1)


def basis(u: ArrayLike, order: int = 0, cumulative: bool = False) -> Array:
    """B-spline weights of the 4 control points of a segment (N, 4) (``d^order/du^order``)."""
    u = np.asarray(u, dtype=float).reshape(-1)
    M = _MC if cumulative else _M
    return _powers(u, order) @ M.T


@dataclass
class SE3BSpline:
    """Uniform cumulative cubic B-spline on SO(3) x R³ (see the module docstring).

    ``R_cp (n, 3, 3)`` and ``p_cp (n, 3)`` are the control points, ``t0_ns`` the start of segment 0 and
    ``dt_ns`` the knot spacing. Valid times are ``[t_min_ns, t_max_ns]`` (inside
    ``[t0_ns, t0_ns + (n-3)·dt_ns]``).
    """

    R_cp: Array
    p_cp: Array
    t0_ns: int
    dt_ns: int
    t_min_ns: int
    t_max_ns: int

    def __post_init__(self) -> None:
        self.R_cp = np.asarray(self.R_cp, dtype=float).reshape(-1, 3, 3)
        self.p_cp = np.asarray(self.p_cp, dtype=float).reshape(-1, 3)
        if self.R_cp.shape[0] != self.p_cp.shape[0] or self.R_cp.shape[0] < 4:
            raise VioError("a cubic B-spline needs at least 4 control points (rotations and positions alike)")
        if self.dt_ns <= 0:
            raise VioError("knot spacing must be positive")
        self.t0_ns, self.dt_ns = int(self.t0_ns), int(self.dt_ns)
        self.t_min_ns, self.t_max_ns = int(self.t_min_ns), int(self.t_max_ns)
        self._update_deltas()

    def _update_deltas(self) -> None:
        self._D = so3_log(np.swapaxes(self.R_cp[:-1], -1, -2) @ self.R_cp[1:])  # (n-1, 3)

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_control_points(cls, R_cp: ArrayLike, p_cp: ArrayLike, t0_ns: int, dt_ns: int) -> SE3BSpline:
        """Spline with the given control points; valid on ``[t0_ns, t0_ns + (n-3)·dt_ns]``.

        The curve passes close to control point ``k`` near time ``t0_ns + (k-1)·dt_ns``.
        """
        n = np.asarray(p_cp).reshape(-1, 3).shape[0]
        return cls(np.asarray(R_cp, dtype=float), np.asarray(p_cp, dtype=float), int(t0_ns), int(dt_ns),
                   int(t0_ns), int(t0_ns) + (n - 3) * int(dt_ns))

    @classmethod
    def from_poses(cls, t0_ns: int, dt_ns: int, R_GI: ArrayLike, p: ArrayLike) -> SE3BSpline:
        """Spline whose control points are poses sampled at ``t0_ns + (k-1)·dt_ns`` (k = 0..n-1).

        A smoothing approximation of the sampled motion (the curve does not pass exactly through the
        samples); valid on ``[t0_ns, t0_ns + (n-3)·dt_ns]``, i.e. from the second to the second-last sample.
        """
        return cls.from_control_points(R_GI, p, int(t0_ns) + int(dt_ns), dt_ns)

    @classmethod
    def fit(cls, traj: Trajectory, knot_dt_s: float | None = 0.1, pos_sigma_m: float = 1e-3,
            rot_sigma_rad: float = 1e-3, accel_sigma: float = 30.0, ang_accel_sigma: float = 60.0,
            max_iterations: int = 30) -> SE3BSpline:
        """Least-squares fit of a sampled trajectory (e.g. 200 Hz motion-capture ground truth).

        Minimises ``Σ |p(t_j) - p_j|²/σ_p² + |Log(R(t_j)ᵀ R_j)|²/σ_R²`` plus a weak prior on the
        control points' second differences (acceleration ``accel_sigma`` m/s², angular acceleration
        ``ang_accel_sigma`` rad/s², which keeps knots without data determined). A knot spacing of
        0.05-0.1 s low-passes motion-capture noise so that accelerations are realistic; ``knot_dt_s=None``
        uses the median sample spacing (an almost interpolating fit). Positions are solved exactly
        (linear least squares); rotations by Gauss-Newton with the local-linear Jacobian
        (``δR(t) ≈ Σ_k B_k(u) δ_k``), iterated until the update is below 1e-10 rad.
        """
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        if len(traj) < 2:
            raise InputError("a spline fit needs at least two poses", file=traj.name or None)
        traj.check(traj.name or "trajectory")
        t = traj.t_ns
        t_first, t_last = int(t[0]), int(t[-1])
        if knot_dt_s is None:
            dt_ns = int(max(np.median(np.diff(t)), 1))
        else:
            if knot_dt_s <= 0:
                raise VioError("knot spacing must be positive")
            dt_ns = int(round(knot_dt_s * 1e9))
        span = t_last - t_first
        n_seg = max(1, int(np.ceil(span / dt_ns)))
        n = n_seg + 3
        # centre the knot grid on the data
        t0 = t_first - (n_seg * dt_ns - span) // 2
        dt_s = dt_ns * 1e-9

        seg, u = _segment(t, t0, dt_ns, n, clamp=True)
        W = basis(u)                                                      # (N, 4)
        rows = np.repeat(np.arange(t.size), 4)
        cols = (seg[:, None] + np.arange(4)).reshape(-1)
        B = sp.csr_matrix((W.reshape(-1), (rows, cols)), shape=(t.size, n))
        D2 = sp.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n))

        # positions: linear least squares
        wp = 1.0 / pos_sigma_m**2
        wa = 1.0 / (accel_sigma * dt_s * dt_s) ** 2
        Ap = (wp * (B.T @ B) + wa * (D2.T @ D2)).tocsc()
        p_cp = spla.splu(Ap).solve(wp * (B.T @ traj.positions_xyz))

        # rotations: start from the samples at the control points' "centre" times, then Gauss-Newton
        t_c = np.clip(t0 + (np.arange(n) - 1) * dt_ns, t_first, t_last)
        k = np.clip(np.searchsorted(t, t_c, side="right") - 1, 0, t.size - 2)
        s = (t_c - t[k]) / (t[k + 1] - t[k]).astype(float)
        q = quat_slerp(traj.quat_xyzw[k], traj.quat_xyzw[k + 1], s)
        R_cp = quat_to_rot(q)
        R_meas = traj.rotations
        wr = 1.0 / rot_sigma_rad**2
        ww = 1.0 / (ang_accel_sigma * dt_s * dt_s) ** 2
        lu = spla.splu((wr * (B.T @ B) + ww * (D2.T @ D2)).tocsc())
        spline = cls(R_cp, p_cp, t0, dt_ns, t_first, t_last)
        iterations, step = 0, 0.0
        for _ in range(max_iterations):
            iterations += 1
            R_t, _ = spline.pose(t, _check=False)
            e = so3_log(np.swapaxes(R_t, -1, -2) @ R_meas)               # body-frame residual
            c = spline._D[1:] - spline._D[:-1]                            # current second differences
            delta = lu.solve(wr * (B.T @ e) - ww * (D2.T @ c))
            spline.R_cp = spline.R_cp @ so3_exp(delta)
            spline._update_deltas()
            step = float(np.max(np.abs(delta)))
            if step < 1e-10:
                break
        log.debug("spline fit: %d control points, %d rotation iterations, last step %.2e rad", n, iterations, step)
        return spline

    # -- evaluation -----------------------------------------------------------------------------
    def _locate(self, t_ns: ArrayLike, check: bool = True, extrapolate: bool = False
                ) -> tuple[NDArray[np.int64], Array]:
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if check and not extrapolate and t.size:
            out = (t < self.t_min_ns) | (t > self.t_max_ns)
            if np.any(out):
                bad = int(t[np.flatnonzero(out)[0]])
                raise OutOfRangeError(f"query time {bad} ns is outside the spline's range "
                                      f"[{self.t_min_ns}, {self.t_max_ns}] ns")
        return _segment(t, self.t0_ns, self.dt_ns, self.R_cp.shape[0], clamp=True)

    @property
    def num_control_points(self) -> int:
        return int(self.R_cp.shape[0])

    def pose(self, t_ns: ArrayLike, extrapolate: bool = False, _check: bool = True) -> tuple[Array, Array]:
        """``(R_GI (N, 3, 3), p_IinG (N, 3))`` at ``t_ns``."""
        seg, u = self._locate(t_ns, _check, extrapolate)
        R = self.R_cp[seg].copy()
        lam = basis(u, 0, cumulative=True)
        for j in range(1, 4):
            R = R @ so3_exp(lam[:, j, None] * self._D[seg + j - 1])
        return R, self._position(seg, u, 0)

    def position(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._position(seg, u, 0)

    def velocity(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        """``v_IinG`` (N, 3) [m/s]."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._position(seg, u, 1)

    def acceleration(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        """``a_G`` (N, 3) [m/s²] (kinematic acceleration in G, gravity not included)."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._position(seg, u, 2)

    def jerk(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._position(seg, u, 3)

    def _position(self, seg: NDArray[np.int64], u: Array, order: int) -> Array:
        W = basis(u, order) / (self.dt_ns * 1e-9) ** order                 # (N, 4)
        idx = seg[:, None] + np.arange(4)
        return np.einsum("nj,njk->nk", W, self.p_cp[idx])

    def _rotation_terms(self, seg: NDArray[np.int64], u: Array, need_acc: bool) -> tuple[Array, Array, Array]:
        dt = self.dt_ns * 1e-9
        lam = basis(u, 0, cumulative=True)
        dlam = basis(u, 1, cumulative=True) / dt
        ddlam = basis(u, 2, cumulative=True) / (dt * dt)
        R = self.R_cp[seg].copy()
        w = np.zeros((seg.size, 3))
        wd = np.zeros((seg.size, 3))
        for j in range(1, 4):
            d = self._D[seg + j - 1]
            A = so3_exp(lam[:, j, None] * d)
            At = np.swapaxes(A, -1, -2)
            R = R @ A
            Atw = np.einsum("nij,nj->ni", At, w)
            if need_acc:
                wd = np.einsum("nij,nj->ni", At, wd) + np.cross(Atw, dlam[:, j, None] * d) + ddlam[:, j, None] * d
            w = Atw + dlam[:, j, None] * d
        return R, w, wd

    def angular_velocity_body(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        """``ω_I`` (N, 3) [rad/s]: ``R_GIᵀ Ṙ_GI = [ω_I]x``."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._rotation_terms(seg, u, False)[1]

    def angular_acceleration_body(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        """``ω̇_I`` (N, 3) [rad/s²] (the derivative of the body-frame angular velocity)."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        return self._rotation_terms(seg, u, True)[2]

    def angular_velocity_world(self, t_ns: ArrayLike, extrapolate: bool = False) -> Array:
        """``ω_G = R_GI ω_I`` (N, 3)."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        R, w, _ = self._rotation_terms(seg, u, False)
        return np.einsum("nij,nj->ni", R, w)

    def specific_force(self, t_ns: ArrayLike, g_G: ArrayLike | None = None, extrapolate: bool = False) -> Array:
        """``a_I = R_GIᵀ (a_G - g_G)`` (N, 3): what an ideal accelerometer measures."""
        from vio.imu import G_VEC

        g = G_VEC if g_G is None else np.asarray(g_G, dtype=float)
        R, _ = self.pose(t_ns, extrapolate=extrapolate)
        a = self.acceleration(t_ns, extrapolate=extrapolate)
        return np.einsum("nji,nj->ni", R, a - g)

    def kinematics(self, t_ns: ArrayLike, extrapolate: bool = False) -> dict[str, Array]:
        """Everything at once: ``R_GI, p, v, a_G, omega_I, omega_dot_I``."""
        seg, u = self._locate(t_ns, extrapolate=extrapolate)
        R, w, wd = self._rotation_terms(seg, u, True)
        return {"R_GI": R, "p": self._position(seg, u, 0), "v": self._position(seg, u, 1),
                "a_G": self._position(seg, u, 2), "omega_I": w, "omega_dot_I": wd}

    def to_trajectory(self, t_ns: ArrayLike, extrapolate: bool = False, name: str = "") -> Trajectory:
        """Poses and velocities at ``t_ns`` as a :class:`Trajectory`."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        R, p = self.pose(t, extrapolate=extrapolate)
        v = self.velocity(t, extrapolate=extrapolate)
        return Trajectory(t, p, rot_to_quat(R), velocities=v, name=name)

    def sample_times(self, rate_hz: float, t_start_ns: int | None = None, t_end_ns: int | None = None
                     ) -> NDArray[np.int64]:
        """Regular integer-ns times at ``rate_hz`` inside the valid range."""
        t0 = self.t_min_ns if t_start_ns is None else int(t_start_ns)
        t1 = self.t_max_ns if t_end_ns is None else int(t_end_ns)
        step = int(round(1e9 / rate_hz))
        return t0 + step * np.arange((t1 - t0) // step + 1, dtype=np.int64)


def _segment(t: NDArray[np.int64], t0_ns: int, dt_ns: int, n_cp: int, clamp: bool
             ) -> tuple[NDArray[np.int64], Array]:
    rel = t - np.int64(t0_ns)
    seg = np.floor_divide(rel, dt_ns)
    n_seg = n_cp - 3
    seg = np.clip(seg, 0, n_seg - 1) if clamp else seg
    u = (rel - seg * dt_ns).astype(np.float64) / float(dt_ns)
    return seg.astype(np.int64), u


def interpolate_bspline(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool = False,
                        knot_dt_s: float | None = None) -> Trajectory:
    """Poses (and velocities) of ``traj`` at ``t_ns`` from a fitted :class:`SE3BSpline`.

    The default knot spacing is the median sample spacing (an almost interpolating, C² fit). Outside
    the samples it raises ``OutOfRangeError`` unless ``extrapolate`` (cubic continuation of the end
    segments).
    """
    spline = SE3BSpline.fit(traj, knot_dt_s=knot_dt_s)
    return spline.to_trajectory(t_ns, extrapolate=extrapolate, name=traj.name)


__all__ = ["SE3BSpline", "basis", "interpolate_bspline"]
