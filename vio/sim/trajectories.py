"""Built-in trajectories for the simulator and loading of recorded ones, all as :class:`SE3BSpline`.

Shapes (``figure8``, ``handheld``, ``drone``) are defined in a body frame ``B`` (x forward, y left,
z up) and converted to the IMU frame with the calibration: camera 0 looks along ``B``'s x axis with its
image "up" along ``B``'s z axis, so ``R_GI = R_GB R_BI`` with ``R_BI = R_BC0 R_IC0ᵀ``. The spline's
control points are the analytic poses sampled at the knots (the spline is then the exact truth).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError, InputError
from vio.geometry import so3_exp
from vio.imu import GRAVITY
from vio.motion.bspline import SE3BSpline

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Time origin of the built-in shapes (an epoch-like value, as in real datasets): 2020-09-13T12:26:40Z.
BUILTIN_T0_NS = 1_600_000_000_000_000_000
#: Knot spacing of the built-in shapes.
BUILTIN_KNOT_DT_NS = 50_000_000

#: Camera axes expressed in B: camera z = B x (forward), camera x = -B y (right), camera y = -B z (down).
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def R_BI_from_calibration(T_IC0: Array | None) -> Array:
    """``R_BI`` such that camera 0 looks forward (B x) with image-up along B z."""
    if T_IC0 is None:
        from vio.calib import EUROC_T_IC0

        T_IC0 = EUROC_T_IC0
    R_IC = np.asarray(T_IC0, dtype=float)[:3, :3]
    return R_BC @ R_IC.T


def _ypr_to_R(yaw: Array, pitch: Array, roll: Array) -> Array:
    """``R_GB = Rz(yaw) Ry(-pitch) Rx(roll)`` for B = (forward, left, up); positive pitch looks up."""
    z = np.zeros_like(yaw)
    Rz = so3_exp(np.stack([z, z, yaw], -1))
    Ry = so3_exp(np.stack([z, -pitch, z], -1))
    Rx = so3_exp(np.stack([roll, z, z], -1))
    return Rz @ Ry @ Rx


def _heading(v: Array) -> Array:
    return np.unwrap(np.arctan2(v[:, 1], v[:, 0]))


def _num_diff(f: Callable[[Array], Array], t: Array, h: float = 1e-3) -> tuple[Array, Array]:
    p0, pp, pm = f(t), f(t + h), f(t - h)
    return (pp - pm) / (2 * h), (pp - 2 * p0 + pm) / (h * h)


def _figure8(t: Array, rng: np.random.Generator) -> tuple[Array, Array]:
    a, period = 2.0, 16.0
    w = 2 * np.pi / period

    def pos(tt: Array) -> Array:
        return np.stack([a * np.sin(w * tt), 0.5 * a * np.sin(2 * w * tt), 1.2 + 0.2 * np.sin(1.5 * w * tt)], -1)

    v, _ = _num_diff(pos, t)
    yaw = _heading(v) + 0.25 * np.sin(0.7 * w * t)
    pitch = np.radians(5.0) * np.sin(1.3 * w * t)
    roll = np.radians(4.0) * np.sin(2.1 * w * t)
    return pos(t), _ypr_to_R(yaw, pitch, roll)


def _random_sines(rng: np.random.Generator, n_comp: int, amp: float, f_lo: float, f_hi: float
                  ) -> Callable[[Array], Array]:
    f = rng.uniform(f_lo, f_hi, n_comp)
    ph = rng.uniform(0, 2 * np.pi, n_comp)
    a = rng.uniform(0.3, 1.0, n_comp)
    a = amp * a / a.sum()

    def fn(t: Array) -> Array:
        return np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)

    return fn


def _handheld(t: Array, rng: np.random.Generator) -> tuple[Array, Array]:
    px = _random_sines(rng, 4, 1.0, 0.03, 0.25)
    py = _random_sines(rng, 4, 1.0, 0.03, 0.25)
    pz = _random_sines(rng, 4, 0.3, 0.05, 0.4)
    tx, ty, tz = (_random_sines(rng, 3, 0.004, 1.5, 4.0) for _ in range(3))  # hand tremor
    yaw_f = _random_sines(rng, 3, 1.2, 0.02, 0.15)
    pitch_f = _random_sines(rng, 3, np.radians(15.0), 0.05, 0.4)
    roll_f = _random_sines(rng, 3, np.radians(10.0), 0.05, 0.4)
    walk_dir = rng.uniform(0, 2 * np.pi)
    pos = np.stack([px(t) + tx(t), py(t) + ty(t), 1.4 + pz(t) + tz(t)], -1)
    yaw = walk_dir + yaw_f(t)
    return pos, _ypr_to_R(yaw, pitch_f(t), roll_f(t))


def _drone(t: Array, rng: np.random.Generator) -> tuple[Array, Array]:
    period = 14.0
    w = 2 * np.pi / period
    rx, ry = 2.5, 1.8
    phase = rng.uniform(0, 2 * np.pi)

    def pos(tt: Array) -> Array:
        return np.stack([rx * np.cos(w * tt + phase), ry * np.sin(w * tt + phase),
                         1.5 + 0.4 * np.sin(2 * w * tt) + 0.1 * np.sin(5.3 * w * tt)], -1)

    v, acc = _num_diff(pos, t)
    yaw = _heading(v) + 0.3 * np.sin(0.5 * w * t)
    # thrust along B z: z_B ∥ a - g; keep the yaw's forward axis
    thrust = acc + np.array([0.0, 0.0, GRAVITY])
    zb = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
    yb = np.cross(zb, fwd)
    yb /= np.linalg.norm(yb, axis=1, keepdims=True)
    xb = np.cross(yb, zb)
    return pos(t), np.stack([xb, yb, zb], axis=-1)


SHAPES: dict[str, Callable[[Array, np.random.Generator], tuple[Array, Array]]] = {
    "figure8": _figure8, "handheld": _handheld, "drone": _drone,
}


def _time_warp(t: Array, static_s: float, ramp_s: float = 2.0) -> Array:
    """Time map that stands still for ``static_s`` then ramps smoothly (C²) to unit speed."""
    if static_s <= 0:
        return t
    x = np.clip((t - static_s) / ramp_s, 0.0, 1.0)
    # ∫ smootherstep: speed s(x) = 6x⁵ - 15x⁴ + 10x³, integral x⁶ - 3x⁵ + 2.5x⁴ (times ramp_s)
    ramp = ramp_s * (x**6 - 3 * x**5 + 2.5 * x**4)
    return np.where(t <= static_s, 0.0, np.where(t < static_s + ramp_s, ramp, 0.5 * ramp_s + (t - static_s - ramp_s)))


def builtin_trajectory(name: str, duration_s: float, seed: int = 0, static_s: float = 0.0,
                       T_IC0: Array | None = None, t0_ns: int = BUILTIN_T0_NS) -> SE3BSpline:
    """A built-in shape as an IMU-frame spline valid on ``[t0_ns, t0_ns + duration_s]``."""
    if name not in SHAPES:
        raise ConfigError(f"unknown trajectory shape '{name}' (built-in: {', '.join(SHAPES)})")
    if duration_s <= 0:
        raise ConfigError("duration must be positive")
    rng = np.random.default_rng([seed, 1])
    dt = BUILTIN_KNOT_DT_NS
    n = int(np.ceil(duration_s * 1e9 / dt)) + 3
    tk = ((np.arange(n) - 1) * dt) * 1e-9          # control point k sits at t0 + (k-1) dt
    # a control point influences the curve from two knots before its time: delay the warp by one knot so
    # that the spline itself stands exactly still on [0, static_s]
    warp_start = static_s + dt * 1e-9 if static_s > 0 else 0.0
    pos, R_GB = SHAPES[name](_time_warp(tk, warp_start), rng)
    R_GI = R_GB @ R_BI_from_calibration(T_IC0)
    spline = SE3BSpline.from_control_points(R_GI, pos, t0_ns, dt)
    spline.t_max_ns = min(spline.t_max_ns, t0_ns + int(round(duration_s * 1e9)))
    return spline


def recorded_trajectory(path: str | Path, start_s: float = 0.0, duration_s: float | None = None,
                        knot_dt_s: float = 0.1) -> SE3BSpline:
    """Fit an :class:`SE3BSpline` to ``[start, start + duration]`` (seconds after the first pose) of a
    TUM/ASL trajectory file; the spline keeps the file's timestamps."""
    from vio.trajectory import read_trajectory

    traj = read_trajectory(path)
    if len(traj) < 4:
        raise InputError("a trajectory for simulation needs at least 4 poses", file=path)
    t_first = int(traj.t_ns[0])
    t0 = t_first + int(round(start_s * 1e9))
    t1 = int(traj.t_ns[-1]) if duration_s is None else t0 + int(round(duration_s * 1e9))
    if t0 >= traj.t_ns[-1] or t1 > traj.t_ns[-1] + 1_000_000 or start_s < 0:
        raise InputError(f"requested [{start_s:g}, {start_s + (t1 - t0) * 1e-9:g}] s but the trajectory covers "
                         f"[0, {traj.duration_s:g}] s", file=path)
    t1 = min(t1, int(traj.t_ns[-1]))
    margin = int(1e9)
    part = traj.time_slice(t0 - margin, t1 + margin)
    gaps = np.diff(part.t_ns)
    if gaps.size and gaps.max() > 0.5e9:
        log.warning("%s: gap of %.2f s in the poses; the spline bridges it", path, gaps.max() * 1e-9)
    spline = SE3BSpline.fit(part, knot_dt_s=knot_dt_s)
    spline.t_min_ns, spline.t_max_ns = max(spline.t_min_ns, t0), min(spline.t_max_ns, t1)
    return spline


def make_trajectory(spec: str, duration_s: float | None, start_s: float = 0.0, seed: int = 0, static_s: float = 0.0,
                    T_IC0: Array | None = None, knot_dt_s: float = 0.1) -> SE3BSpline:
    """A built-in shape name or a trajectory file."""
    if spec in SHAPES:
        if duration_s is None:
            raise ConfigError("a built-in shape needs a duration")
        return builtin_trajectory(spec, duration_s, seed, static_s=static_s, T_IC0=T_IC0)
    p = Path(spec)
    if not p.exists():
        raise InputError(f"neither a built-in shape ({', '.join(SHAPES)}) nor an existing file", file=spec)
    return recorded_trajectory(p, start_s, duration_s, knot_dt_s=knot_dt_s)
