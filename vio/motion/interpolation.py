"""Interpolation of trajectories at arbitrary times (lecture section 2).

One interface, ``interpolate(traj, t_ns, method, extrapolate, **options)``, over the methods in
:data:`METHODS`:

* ``"linear"`` — piecewise-linear positions, slerp of orientations (C⁰).
* ``"quadratic"`` — the lecture's C¹ piecewise-quadratic spline per position axis
  (:class:`vio.motion.splines.QuadraticSpline`, option ``closing``: ``first_linear`` (the lecture's,
  default), ``last_linear``, ``not_a_knot``, ``min_curvature``) and its SO(3) counterpart for orientation
  (:class:`vio.motion.splines.SO3QuadraticSpline`: ``R = R_{k-1} Exp(b_k u + a_k u²)``, angular rate continuous).
* ``"cubic"`` — C² cubic spline per position axis (option ``bc``: ``not-a-knot`` (default) or ``natural``),
  orientation by scipy's ``RotationSpline`` (cubic in the rotation vector relative to the previous knot,
  C² on SO(3)).
* ``"bspline"`` — the smooth SE(3) cumulative cubic B-spline of :mod:`vio.motion.bspline`.

Every method hits the knots exactly except ``bspline`` (a B-spline approximates its control poses).
Spline methods return ``velocities`` = the analytic derivative of the position spline. Outside the samples
:class:`vio.errors.OutOfRangeError` is raised unless ``extrapolate=True``; then the end segment is continued
(linear: the last line and slerp; quadratic: the end parabola / SO(3) segment; cubic: the end cubic for
position, constant angular rate for orientation).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import OutOfRangeError, VioError
from vio.geometry import quat_slerp
from vio.motion.bspline import interpolate_bspline as _bspline
from vio.trajectory import Trajectory


def _check_range(t_knots: NDArray[np.int64], t_query: NDArray[np.int64], extrapolate: bool) -> None:
    if t_knots.size < 2:
        raise VioError("interpolation needs at least two samples")
    if not extrapolate:
        out = (t_query < t_knots[0]) | (t_query > t_knots[-1])
        if np.any(out):
            bad = int(t_query[np.flatnonzero(out)[0]])
            raise OutOfRangeError(f"query time {bad} ns is outside the samples "
                                  f"[{int(t_knots[0])}, {int(t_knots[-1])}] ns")


def _segments(t_knots: NDArray[np.int64], t_query: NDArray[np.int64], extrapolate: bool
              ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Segment index ``k`` (query in ``[t_k, t_{k+1}]``) and the fraction ``s`` in it."""
    _check_range(t_knots, t_query, extrapolate)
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


def _rel_seconds(traj: Trajectory, t_q: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Knot and query times in float seconds relative to the first knot (keeps double precision)."""
    t0 = traj.t_ns[0]
    return (traj.t_ns - t0).astype(np.float64) * 1e-9, (t_q - t0).astype(np.float64) * 1e-9


def _splined(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool, position, orientation) -> Trajectory:
    """Poses at ``t_ns`` from ``position(t, p)`` and ``orientation(t, q)`` splines built on the samples (times in
    seconds from the first); velocities: the position spline's derivative."""
    t_q = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    _check_range(traj.t_ns, t_q, extrapolate)
    tk, tq = _rel_seconds(traj, t_q)
    pos_spline = position(tk, traj.positions_xyz)
    rot_spline = orientation(tk, traj.quat_xyzw)
    return Trajectory(t_q, pos_spline(tq), rot_spline.quat(tq), velocities=pos_spline(tq, 1), name=traj.name)


def interpolate_quadratic(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool = False,
                          closing: str = "first_linear") -> Trajectory:
    """The lecture's C¹ quadratic spline for positions and its SO(3) form for orientations."""
    from vio.motion.splines import QuadraticSpline, SO3QuadraticSpline

    return _splined(traj, t_ns, extrapolate, lambda t, p: QuadraticSpline(t, p, closing),
                    lambda t, q: SO3QuadraticSpline(t, q, closing))


def interpolate_cubic(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool = False,
                      bc: str = "not-a-knot") -> Trajectory:
    """C² cubic spline for positions (``bc`` natural / not-a-knot), scipy ``RotationSpline`` for orientations."""
    from vio.motion.splines import CubicSpline, SO3CubicSpline

    return _splined(traj, t_ns, extrapolate, lambda t, p: CubicSpline(t, p, bc), SO3CubicSpline)


def interpolate_bspline(traj: Trajectory, t_ns: ArrayLike, extrapolate: bool = False, **options) -> Trajectory:
    """Smooth SE(3) cumulative cubic B-spline fitted to ``traj``: delegates to
    :func:`vio.motion.bspline.interpolate_bspline` (option ``knot_dt_s``, default the median sample spacing, an
    almost interpolating C² fit)."""
    t_q = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    _check_range(traj.t_ns, t_q, extrapolate)
    return _bspline(traj, t_q, extrapolate=extrapolate, **options)


METHODS = {"linear": interpolate_linear, "quadratic": interpolate_quadratic, "cubic": interpolate_cubic,
           "bspline": interpolate_bspline}


def interpolate(traj: Trajectory, t_ns: ArrayLike, method: str = "linear", extrapolate: bool = False,
                **options) -> Trajectory:
    """Poses of ``traj`` at ``t_ns`` by ``method`` (one of :data:`METHODS`).

    ``options`` go to the method: ``closing=`` for ``quadratic``, ``bc=`` for ``cubic``.
    """
    try:
        fn = METHODS[method]
    except KeyError:
        raise VioError(f"unknown interpolation method '{method}' (choose from {', '.join(METHODS)})") from None
    return fn(traj, t_ns, extrapolate=extrapolate, **options)
