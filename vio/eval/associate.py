"""Association of estimated and reference poses by timestamp.

* ``nearest`` (the rule of ``evo.core.sync.associate_trajectories``): walk the trajectory with fewer
  poses; each of its poses takes the nearest pose of the other within ``max_dt`` (a tie takes the
  earlier one); poses without a partner are dropped.
* ``interpolate[:METHOD]``: the same pairs within ``max_dt``, but the reference is interpolated at the
  estimate's own times with :func:`vio.motion.interpolation.interpolate` (``linear`` by default).

Times are integer nanoseconds throughout, so the tolerance test is exact.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.errors import AssociationError
from vio.trajectory import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Association:
    """Index pairs and the matched trajectories (``est`` and ``ref`` have equal length)."""

    est: Trajectory
    ref: Trajectory
    est_index: NDArray[np.int64]
    ref_index: NDArray[np.int64] | None  # None when the reference was interpolated
    method: str
    max_dt_ns: int
    dt_ns: NDArray[np.int64]  # t_ref - t_est of the matched raw samples

    def to_dict(self) -> dict:
        adt = np.abs(self.dt_ns) * 1e-9
        return {"method": self.method, "max_dt_s": self.max_dt_ns * 1e-9, "matched": int(len(self.est)),
                "mean_abs_dt_s": float(adt.mean()) if adt.size else 0.0,
                "max_abs_dt_s": float(adt.max()) if adt.size else 0.0}


def matching_indices(t_short: NDArray[np.int64], t_long: NDArray[np.int64], max_dt_ns: int
                     ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For each time in ``t_short`` the index of the nearest time in the sorted ``t_long`` within
    ``max_dt_ns`` (ties take the earlier); returns the kept indices into both arrays."""
    t_short = np.asarray(t_short, dtype=np.int64)
    t_long = np.asarray(t_long, dtype=np.int64)
    if t_long.size == 0 or t_short.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if np.any(np.diff(t_long) < 0):
        raise AssociationError("reference timestamps must not decrease")
    j = np.searchsorted(t_long, t_short, side="right")
    j_ub = np.minimum(j, t_long.size - 1)
    diff_ub = t_long[j_ub] - t_short  # may be negative when clamped at the end
    has_lb = j > 0
    j_lb = np.maximum(j - 1, 0)
    big = np.iinfo(np.int64).max
    diff_lb = np.where(has_lb, t_short - t_long[j_lb], big)
    take_ub = (diff_ub <= max_dt_ns) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_dt_ns) & (diff_lb <= diff_ub)
    # evo's range check: skip times outside [t_long[0] - max_dt, t_long[-1] + max_dt]
    inside = (t_short >= t_long[0] - max_dt_ns) & (t_short <= t_long[-1] + max_dt_ns)
    take_ub &= inside
    take_lb &= inside
    keep = take_ub | take_lb
    idx_long = np.where(take_ub, j_ub, j_lb)
    return np.flatnonzero(keep).astype(np.int64), idx_long[keep].astype(np.int64)


def associate(est: Trajectory, ref: Trajectory, max_dt_s: float = 0.01, method: str = "nearest"
              ) -> Association:
    """Pair estimate and reference poses (see the module docstring for ``method``)."""
    max_dt_ns = int(round(max_dt_s * 1e9))
    base, _, interp = method.partition(":")
    if base not in ("nearest", "interpolate"):
        raise AssociationError(f"unknown association '{method}' (nearest, interpolate[:METHOD])")
    if base == "interpolate":
        dup = np.concatenate([[False], np.diff(ref.t_ns) == 0])
        if dup.any():  # interpolation needs strictly increasing knots
            log.warning("reference: dropped %d poses with a repeated timestamp before interpolating", int(dup.sum()))
            ref = ref.select(~dup)
    est_shorter = len(est) <= len(ref)
    if est_shorter:
        i_est, i_ref = matching_indices(est.t_ns, ref.t_ns, max_dt_ns)
    else:
        i_ref, i_est = matching_indices(ref.t_ns, est.t_ns, max_dt_ns)
    if i_est.size == 0:
        raise AssociationError(
            f"no matching timestamps between '{est.name or 'estimate'}' "
            f"[{est.t_ns[0] * 1e-9:.3f}, {est.t_ns[-1] * 1e-9:.3f}] s and '{ref.name or 'reference'}' "
            f"[{ref.t_ns[0] * 1e-9:.3f}, {ref.t_ns[-1] * 1e-9:.3f}] s within {max_dt_s} s")
    dt = ref.t_ns[i_ref] - est.t_ns[i_est]
    est_m = est.select(i_est)
    if base == "nearest":
        return Association(est_m, ref.select(i_ref), i_est, i_ref, "nearest", max_dt_ns, dt)
    from vio.motion.interpolation import interpolate

    # Interpolation needs the estimate time inside the reference span.
    inside = (est_m.t_ns >= ref.t_ns[0]) & (est_m.t_ns <= ref.t_ns[-1])
    if not inside.all():
        est_m, i_est, dt = est_m.select(inside), i_est[inside], dt[inside]
    if len(est_m) == 0:
        raise AssociationError("no estimate time lies inside the reference's time span")
    ref_m = interpolate(ref, est_m.t_ns, method=interp or "linear")
    ref_m.name = ref.name
    log.debug("interpolated the reference at %d estimate times (%s)", len(est_m), interp or "linear")
    return Association(est_m, ref_m, i_est, None, f"interpolate:{interp or 'linear'}", max_dt_ns, dt)


__all__ = ["Association", "AssociationError", "associate", "matching_indices"]
