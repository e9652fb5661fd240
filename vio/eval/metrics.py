"""Trajectory error metrics, vectorised over poses: ATE, RPE and NEES.

All functions take *associated* trajectories (``est[k]`` and ``ref[k]`` at the same time), the
estimate already aligned into the reference frame.

* ATE: ``e_p = p_est - p_ref`` and the angle of ``R_estᵀ R_ref`` (evo's APE "translation part" and
  "rotation angle").
* RPE over index pairs ``(i, j)``: ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`` with reference poses ``Q`` and
  estimated ``P`` (evo's ``rpe_base``; the KITTI devkit's ``P_rel⁻¹ Q_rel`` has the same translation
  norm and angle). Pairs come by frame delta (evo), time delta, or path distance on the reference
  (KITTI: the first frame whose distance exceeds the start's plus the segment length). Percentages and
  deg/m divide by the reference path length actually covered by the pair (the devkit divides by the
  nominal length, which is up to one frame spacing shorter).
* NEES: the estimate's 6x6 covariance is over ``[δp in G, δθ right/body]`` with
  ``p_true = p_est + δp`` and ``R_true = R_est Exp(δθ)``, so ``δp = p_ref - p_est`` and
  ``δθ = Log(R_estᵀ R_ref)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import ConfigError
from vio.geometry import quat_conjugate, quat_multiply, quat_to_rot, quat_to_rotvec, yaw_of
from vio.trajectory import Trajectory

STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max")


def error_stats(err: ArrayLike) -> dict[str, float]:
    """RMSE, mean, median, std (population, as evo), min, max and the count ``n``."""
    e = np.asarray(err, dtype=float).reshape(-1)
    if e.size == 0:
        return {k: float("nan") for k in STAT_KEYS} | {"n": 0}
    return {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "n": int(e.size)}


def _unit_quats(traj: Trajectory) -> NDArray[np.float64]:
    q = traj.quat_xyzw
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_angle(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation angle (rad, in ``[0, π]``) of unit quaternions; accurate for small angles."""
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def ate_errors(est: Trajectory, ref: Trajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-pose translation error (m) and rotation error (deg)."""
    trans = np.linalg.norm(est.positions_xyz - ref.positions_xyz, axis=1)
    q_err = quat_multiply(quat_conjugate(_unit_quats(est)), _unit_quats(ref))
    return trans, np.degrees(quat_angle(q_err))


def accumulated_distances(positions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Path length from the first position to each one."""
    if len(positions) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])


# -- pair selection -----------------------------------------------------------------------------
def pairs_by_frames(n: int, delta: int, all_pairs: bool = False) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``(i, i + delta)``: consecutive non-overlapping pairs (evo's default) or every start."""
    delta = int(delta)
    if delta < 1:
        raise ConfigError("frame delta must be >= 1")
    i = np.arange(0, max(n - delta, 0)) if all_pairs else np.arange(0, n, delta)[:-1]
    i = i[i + delta < n]
    return i.astype(np.int64), (i + delta).astype(np.int64)


def pairs_by_time(t_ns: NDArray[np.int64], delta_s: float, rel_tol: float = 0.1
                  ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every start ``i`` with the pose nearest to ``t_i + delta`` as ``j`` when within ``rel_tol * delta``."""
    t = np.asarray(t_ns, dtype=np.int64)
    d = int(round(delta_s * 1e9))
    if d <= 0:
        raise ConfigError("time delta must be > 0")
    if t.size < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    target = t + d
    hi = np.minimum(np.searchsorted(t, target), t.size - 1)
    lo = np.maximum(hi - 1, 0)
    j = np.where(np.abs(t[lo] - target) <= np.abs(t[hi] - target), lo, hi)
    i = np.arange(t.size)
    ok = (j > i) & (np.abs(t[j] - target) <= rel_tol * d)
    return i[ok].astype(np.int64), j[ok].astype(np.int64)


def pairs_by_distance(dist: NDArray[np.float64], length_m: float, step: int = 1
                      ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """KITTI devkit rule: from every ``step``-th start, the first pose farther along the (reference)
    path than ``length_m``."""
    if length_m <= 0:
        raise ConfigError("segment length must be > 0")
    i = np.arange(0, len(dist), max(int(step), 1))
    j = np.searchsorted(dist, dist[i] + length_m, side="right")
    ok = j < len(dist)
    return i[ok].astype(np.int64), j[ok].astype(np.int64)


# -- RPE ------------------------------------------------------------------------------------------
#: Time- and frame-delta pairs shorter than this (reference path, metres) are left out of the relative
#: figures (% and deg/m); their absolute errors (m, deg) still count.
RPE_MIN_RELATIVE_LENGTH_M = 0.05


@dataclass
class RpeSet:
    """Relative errors of one pair set (one segment length, time or frame delta)."""

    kind: str  # "distance", "time" or "frames"
    delta: float
    unit: str  # "m", "s" or "frames"
    i: NDArray[np.int64]
    j: NDArray[np.int64]
    trans_m: NDArray[np.float64]
    rot_deg: NDArray[np.float64]
    yaw_deg: NDArray[np.float64]
    length_m: NDArray[np.float64]  # path length on the reference between i and j (the % and /m divide by it)
    fraction: float | None = None  # for distance segments given as a fraction of the path
    extra: dict = field(default_factory=dict)

    @property
    def trans_pct(self) -> NDArray[np.float64]:
        """Translation error in % of the path covered, over pairs that covered at least
        :data:`RPE_MIN_RELATIVE_LENGTH_M` (relative errors of a device standing still are meaningless)."""
        ok = self.length_m >= RPE_MIN_RELATIVE_LENGTH_M
        return 100.0 * self.trans_m[ok] / self.length_m[ok]

    @property
    def rot_deg_per_m(self) -> NDArray[np.float64]:
        ok = self.length_m >= RPE_MIN_RELATIVE_LENGTH_M
        return self.rot_deg[ok] / self.length_m[ok]

    @property
    def label(self) -> str:
        if self.kind == "distance":
            return f"{self.delta:.3g} m" + (f" ({100 * self.fraction:.0f} %)" if self.fraction is not None else "")
        return f"{self.delta:g} s" if self.kind == "time" else f"{int(self.delta)} fr"

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "delta": float(self.delta), "unit": self.unit, "pairs": int(self.i.size),
             "trans_m": error_stats(self.trans_m), "trans_pct": error_stats(self.trans_pct),
             "rot_deg": error_stats(self.rot_deg), "rot_deg_per_m": error_stats(self.rot_deg_per_m),
             "yaw_deg": error_stats(self.yaw_deg)}
        if self.fraction is not None:
            d["fraction"] = float(self.fraction)
        return d | self.extra


@dataclass(frozen=True)
class _Prepared:
    """Per-pose quantities shared by all RPE pair sets of one trajectory pair."""

    qe: NDArray[np.float64]
    qr: NDArray[np.float64]
    Re: NDArray[np.float64]
    Rr: NDArray[np.float64]
    pe: NDArray[np.float64]
    pr: NDArray[np.float64]

    @classmethod
    def of(cls, est: Trajectory, ref: Trajectory) -> _Prepared:
        qe, qr = _unit_quats(est), _unit_quats(ref)
        Re, Rr = quat_to_rot(qe), quat_to_rot(qr)
        return cls(qe, qr, Re, Rr, est.positions_xyz, ref.positions_xyz)


def relative_errors(est: Trajectory, ref: Trajectory, i: NDArray[np.int64], j: NDArray[np.int64],
                    prepared: _Prepared | None = None
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Translation norm (m), rotation angle (deg) and heading drift (deg, signed) of ``E`` per pair."""
    g = prepared if prepared is not None else _Prepared.of(est, ref)
    # translations of P_i⁻¹ P_j and Q_i⁻¹ Q_j, both in their own frame i
    tP = np.einsum("nji,nj->ni", g.Re[i], g.pe[j] - g.pe[i])
    tQ = np.einsum("nji,nj->ni", g.Rr[i], g.pr[j] - g.pr[i])
    # E = Q_rel⁻¹ P_rel: translation R_Qrelᵀ (tP - tQ), whose norm is |tP - tQ|
    trans = np.linalg.norm(tP - tQ, axis=1)
    q_P = quat_multiply(quat_conjugate(g.qe[i]), g.qe[j])
    q_Q = quat_multiply(quat_conjugate(g.qr[i]), g.qr[j])
    rot = np.degrees(quat_angle(quat_multiply(quat_conjugate(q_Q), q_P)))
    # Heading drift: the twist about G's z axis of the world-frame drift D = (R_Pj R_Piᵀ)(R_Qj R_Qiᵀ)ᵀ.
    # Unlike differences of Euler yaws it stays well defined when the body x axis is near vertical.
    D = (g.Re[j] @ np.swapaxes(g.Re[i], 1, 2)) @ np.swapaxes(g.Rr[j] @ np.swapaxes(g.Rr[i], 1, 2), 1, 2)
    yaw = np.degrees(yaw_of(D))
    return trans, rot, yaw


def rpe(est: Trajectory, ref: Trajectory, *, distances_m: ArrayLike | None = None,
        distance_fractions: ArrayLike | None = (0.1, 0.2, 0.3, 0.4, 0.5), distance_step: int = 1,
        time_deltas_s: ArrayLike = (), frame_deltas: ArrayLike = (1,), all_pairs: bool = False,
        time_rel_tol: float = 0.1) -> list[RpeSet]:
    """RPE sets over distance segments (metres, or fractions of the reference path length when
    ``distances_m`` is None), time deltas and frame deltas (``all_pairs`` as evo's option)."""
    dist = accumulated_distances(ref.positions_xyz)
    total = float(dist[-1]) if dist.size else 0.0
    g = _Prepared.of(est, ref)
    out: list[RpeSet] = []
    seg: list[tuple[float, float | None]] = []
    if distances_m is not None:
        seg = [(float(d), None) for d in np.atleast_1d(distances_m)]
    elif distance_fractions is not None and total > 0:
        seg = [(float(f) * total, float(f)) for f in np.atleast_1d(distance_fractions)]
    for length, frac in seg:
        i, j = pairs_by_distance(dist, length, distance_step)
        tr, rot, yaw = relative_errors(est, ref, i, j, g)
        out.append(RpeSet("distance", length, "m", i, j, tr, rot, yaw, dist[j] - dist[i], frac))
    for dt in np.atleast_1d(np.asarray(time_deltas_s, dtype=float)):
        i, j = pairs_by_time(est.t_ns, float(dt), time_rel_tol)
        tr, rot, yaw = relative_errors(est, ref, i, j, g)
        out.append(RpeSet("time", float(dt), "s", i, j, tr, rot, yaw, dist[j] - dist[i]))
    for df in np.atleast_1d(np.asarray(frame_deltas, dtype=int)):
        i, j = pairs_by_frames(len(est), int(df), all_pairs)
        tr, rot, yaw = relative_errors(est, ref, i, j, g)
        out.append(RpeSet("frames", int(df), "frames", i, j, tr, rot, yaw, dist[j] - dist[i],
                          extra={"all_pairs": bool(all_pairs)}))
    return out


# -- NEES -----------------------------------------------------------------------------------------
def pose_errors_right(est: Trajectory, ref: Trajectory) -> NDArray[np.float64]:
    """``[δp, δθ]`` per pose with ``p_ref = p_est + δp`` and ``R_ref = R_est Exp(δθ)``."""
    dp = ref.positions_xyz - est.positions_xyz
    dth = quat_to_rotvec(quat_multiply(quat_conjugate(_unit_quats(est)), _unit_quats(ref)))
    return np.concatenate([dp, dth], axis=1)


def _quad_forms(P: NDArray[np.float64], e: NDArray[np.float64]) -> NDArray[np.float64]:
    """``eᵀ P⁻¹ e`` per row; NaN where ``P`` is not finite and positive definite."""
    out = np.full(len(e), np.nan)
    finite = np.all(np.isfinite(P.reshape(len(P), -1)), axis=1)
    if not finite.any():
        return out
    idx = np.flatnonzero(finite)
    Pf = 0.5 * (P[idx] + np.swapaxes(P[idx], 1, 2))
    try:  # the common case: all positive definite, one batched Cholesky
        L = np.linalg.cholesky(Pf)
    except np.linalg.LinAlgError:
        w = np.linalg.eigvalsh(Pf)
        pd = w[:, 0] > 1e-12 * np.maximum(w[:, -1], 1e-300)
        idx, Pf = idx[pd], Pf[pd]
        if idx.size == 0:
            return out
        L = np.linalg.cholesky(Pf)
    z = np.linalg.solve(L, e[idx][..., None])[..., 0]  # P = L Lᵀ, so eᵀ P⁻¹ e = |L⁻¹ e|²
    out[idx] = np.sum(z * z, axis=1)
    return out


@dataclass
class Nees:
    """Per-frame NEES (NaN where no usable covariance) and their averages."""

    pos: NDArray[np.float64]
    rot: NDArray[np.float64]
    pose: NDArray[np.float64]

    @staticmethod
    def _mean(a: NDArray[np.float64]) -> float | None:
        ok = np.isfinite(a)
        return float(a[ok].mean()) if ok.any() else None

    @property
    def frames(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.pose) | np.isfinite(self.pos) | np.isfinite(self.rot)))

    @staticmethod
    def bounds95(n: int, dof: int) -> list[float] | None:
        """Two-sided 95 % interval of the mean of ``n`` independent χ²(dof) NEES values."""
        if n == 0:
            return None
        from scipy.stats import chi2

        return [float(chi2.ppf(0.025, n * dof) / n), float(chi2.ppf(0.975, n * dof) / n)]

    def to_dict(self) -> dict:
        d: dict = {"frames": self.frames}
        for name, a, dof in (("pos", self.pos, 3), ("rot", self.rot, 3), ("pose", self.pose, 6)):
            n = int(np.count_nonzero(np.isfinite(a)))
            d[name] = {"mean": self._mean(a), "dof": dof, "frames": n, "bounds95": self.bounds95(n, dof),
                       "median": float(np.median(a[np.isfinite(a)])) if n else None}
        return d


def nees(est: Trajectory, ref: Trajectory) -> Nees | None:
    """NEES of position (3 dof), orientation (3) and pose (6) where ``est.covariances`` are usable."""
    if est.covariances is None:
        return None
    P = est.covariances
    e = pose_errors_right(est, ref)
    return Nees(_quad_forms(P[:, :3, :3], e[:, :3]), _quad_forms(P[:, 3:, 3:], e[:, 3:]), _quad_forms(P, e))


__all__ = ["Nees", "RpeSet", "accumulated_distances", "ate_errors", "error_stats", "nees", "pairs_by_distance",
           "pairs_by_frames", "pairs_by_time", "pose_errors_right", "relative_errors", "rpe"]
