"""Interpolation of trajectories at arbitrary times (lecture section 2).

Piecewise-linear positions with slerp for rotations live here; the other methods (quadratic and
cubic splines, SE(3) B-splines) build on the same interface: ``interpolate(traj, t_ns, method)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import VioError
from vio.geometry import quat_slerp
from vio.trajectory import Trajectory


class OutOfRangeError(VioError):
    """A query time lies outside the samples and extrapolation was not asked for."""


def _segments(t_knots: NDArray[np.int64], t_query: NDArray[np.int64], extrapolate: bool
              ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Segment index ``k`` (query in ``[t_k, t_{k+1}]``) and the fraction ``s`` in it."""
    if t_knots.size < 2:
        raise VioError("interpolation needs at least two samples")
    if not extrapolate:
        out = (t_query < t_knots[0]) | (t_query > t_knots[-1])
        if np.any(out):
            bad = int(t_query[np.flatnonzero(out)[0]])
            raise OutOfRangeError(f"query time {bad} ns is outside the samples "
                                  f"[{int(t_knots[0])}, {int(t_knots[-1])}] ns")
    k = np.clip(np.searchsorted(t_knots, t_query, side="right") - 1, 0, t_knots.size - 2)
    dt = (t_knots[k + 1] - t_knots[k]).astype(np.float64)
    s = (t_query - t_knots[k]).astype(np.float64) / dt
    return k, s


def interpolate_linear(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool = False) -> Trajectory:
    """Piecewise-linear positions (and velocities) and slerp of orientations at ``t_ns``."""
    t_q = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    k, s = _segments(traj.t_ns, t_q, extrapolate)
    p0, p1 = traj.positions_xyz[k], traj.positions_xyz[k + 1]
    pos = p0 + (p1 - p0) * s[:, None]
    quat = quat_slerp(traj.quat_xyzw[k], traj.quat_xyzw[k + 1], s)
    vel = None
    if traj.velocities is not None:
        v0, v1 = traj.velocities[k], traj.velocities[k + 1]
        vel = v0 + (v1 - v0) * s[:, None]
    return Trajectory(t_q, pos, quat, velocities=vel, name=traj.name)


METHODS = {"linear": interpolate_linear}


def interpolate(traj: Trajectory, t_ns: ArrayLike, method: str = "linear", extrapolate: bool = False
                ) -> Trajectory:
    """Poses of ``traj`` at ``t_ns`` by ``method`` (one of :data:`METHODS`)."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise VioError(f"unknown interpolation method '{method}' (choose from {', '.join(METHODS)})") from None
    return fn(traj, t_ns, extrapolate=extrapolate)
