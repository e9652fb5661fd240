"""A small analytic visual-inertial world for testing the back end (no images, exact derivatives).

* Trajectory with exact derivatives: ``p(t) = c + A sin(ω τ(t) + φ)`` per axis and
  ``R_GI(t) = R_0 Exp(B sin(ω_r τ(t) + ψ))``; the time warp ``τ(t)`` holds the device still for
  ``still_s`` seconds and then accelerates smoothly (quintic smooth-step of the speed, so the
  acceleration is continuous — a gentle start without a jolt).
* IMU: ``ω_m = J_r(φ) φ̇ + b_g + n``, ``a_m = R_GIᵀ (p̈ - g) + b_a + n``, biases as random walks, all from
  the continuous-time densities of an :class:`~vio.imu.ImuNoise`.
* Landmarks on the walls, floor and ceiling of a room; every frame they are projected into the rig's
  cameras, the visible ones (up to ``max_features``) become :class:`~vio.types.FrameTracks` with
  noisy undistorted normalised coordinates; tracks end at random (a new id is drawn) to mimic a front end.

:func:`vio.bench.runs.run_synthetic` feeds a :class:`SyntheticSequence` through the estimator and scores it
(:mod:`vio.bench.score`, through :mod:`vio.eval`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.calib import Calibration
from vio.errors import ConfigError
from vio.geometry import so3_exp, so3_right_jacobian
from vio.imu import G_VEC, ImuErrorModel, ImuNoise
from vio.types import CameraTracks, FrameTracks, ImuData

Array = NDArray[np.float64]

#: IMU axes in G at rest: IMU x up, IMU z (≈ the EuRoC cameras' optical axis) along +x of G.
R_BASE = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _warp(t: Array, still_s: float, ramp_s: float) -> tuple[Array, Array, Array]:
    """Time warp τ(t), τ'(t), τ''(t): 0 before ``still_s``, smooth-step speed over ``ramp_s``, then 1."""
    u = np.clip((t - still_s) / ramp_s, 0.0, 1.0) if ramp_s > 0 else (t >= still_s).astype(float)
    s = 6 * u ** 5 - 15 * u ** 4 + 10 * u ** 3
    ds = (30 * u ** 4 - 60 * u ** 3 + 30 * u ** 2) / max(ramp_s, 1e-9)
    tau = np.where(t < still_s + ramp_s, ramp_s * (u ** 6 - 3 * u ** 5 + 2.5 * u ** 4),
                   0.5 * ramp_s + (t - still_s - ramp_s))
    inramp = (t >= still_s) & (t <= still_s + ramp_s)
    return tau, s, np.where(inramp, ds, 0.0)


@dataclass
class AnalyticTrajectory:
    center: Array = field(default_factory=lambda: np.array([0.0, 0.0, 1.5]))
    amp: Array = field(default_factory=lambda: np.array([0.8, 1.0, 0.3]))
    freq: Array = field(default_factory=lambda: np.array([0.11, 0.15, 0.19]))       # Hz
    phase: Array = field(default_factory=lambda: np.array([0.0, 0.5, 1.0]))
    rot_amp: Array = field(default_factory=lambda: np.array([0.35, 0.12, 0.12]))     # rad (body x = yaw)
    rot_freq: Array = field(default_factory=lambda: np.array([0.13, 0.21, 0.17]))
    rot_phase: Array = field(default_factory=lambda: np.array([0.2, 0.0, 0.7]))
    still_s: float = 0.0
    ramp_s: float = 0.0

    def evaluate(self, t: Array) -> dict[str, Array]:
        """Truth at times ``t`` [s]: ``R (N,3,3)``, ``p, v, a (N,3)`` (a = p̈), ``w`` body rate."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tau, d1, d2 = self.time_warp(t)
        om = 2 * np.pi * self.freq
        arg = om * tau[:, None] + self.phase
        p = self.center + self.amp * np.sin(arg)
        dp_dtau = self.amp * om * np.cos(arg)
        d2p_dtau = -self.amp * om ** 2 * np.sin(arg)
        v = dp_dtau * d1[:, None]
        a = d2p_dtau * d1[:, None] ** 2 + dp_dtau * d2[:, None]
        omr = 2 * np.pi * self.rot_freq
        argr = omr * tau[:, None] + self.rot_phase
        phi = self.rot_amp * np.sin(argr)
        dphi = self.rot_amp * omr * np.cos(argr) * d1[:, None]
        R = R_BASE @ so3_exp(phi)
        w = np.einsum("nij,nj->ni", so3_right_jacobian(phi), dphi)
        return {"R": R, "p": p, "v": v, "a": a, "w": w}

    def time_warp(self, t: Array) -> tuple[Array, Array, Array]:
        """``τ(t), τ'(t), τ''(t)`` (subclasses change the speed profile)."""
        return _warp(t, self.still_s, self.ramp_s)


def _smooth_step(u: Array) -> tuple[Array, Array, Array]:
    """Quintic smooth-step ``S(u)`` on [0, 1], its derivative and its integral ``∫₀ᵘ S``."""
    u = np.clip(u, 0.0, 1.0)
    return (6 * u ** 5 - 15 * u ** 4 + 10 * u ** 3, 30 * u ** 4 - 60 * u ** 3 + 30 * u ** 2,
            u ** 6 - 3 * u ** 5 + 2.5 * u ** 4)


@dataclass
class StopAndGoTrajectory(AnalyticTrajectory):
    """:class:`AnalyticTrajectory` that stops in the middle of the run (for zero-velocity updates).

    The speed factor ``τ'(t)`` of the time warp goes smoothly (quintic smooth-step, continuous
    acceleration) from 1 to 0 over ``stop_ramp_s`` ending at ``stop_at_s``, stays exactly 0 for
    ``stop_s`` seconds — zero linear and angular velocity, the IMU measures only gravity and biases —
    and returns to 1 over ``stop_ramp_s``. The start (``still_s``, ``ramp_s``) is as in the parent;
    the stop must begin after the start ramp ends.
    """

    stop_at_s: float = 12.0
    stop_s: float = 10.0
    stop_ramp_s: float = 1.5

    def __post_init__(self) -> None:
        if self.stop_ramp_s <= 0 or self.stop_s < 0:
            raise ConfigError("stop_ramp_s must be positive and stop_s non-negative")
        if self.stop_at_s - self.stop_ramp_s < self.still_s + self.ramp_s:
            raise ConfigError("the stop must begin after the start ramp (stop_at_s - stop_ramp_s >= still_s + ramp_s)")

    @property
    def stop_interval_s(self) -> tuple[float, float]:
        """``(t_start, t_end)`` [s] of the exact standstill."""
        return self.stop_at_s, self.stop_at_s + self.stop_s

    def time_warp(self, t: Array) -> tuple[Array, Array, Array]:
        tau, d1, d2 = _warp(t, self.still_s, self.ramp_s)
        r, t1, t2 = self.stop_ramp_s, self.stop_at_s, self.stop_at_s + self.stop_s
        # deceleration: factor 1 - S(u); standstill: 0; restart: S(u); the lost warp time is subtracted
        S_dn, dS_dn, I_dn = _smooth_step((t - (t1 - r)) / r)
        S_up, dS_up, I_up = _smooth_step((t - t2) / r)
        factor = np.where(t < t1, 1.0 - S_dn, np.where(t < t2, 0.0, S_up))
        dfactor = np.where(t < t1, -dS_dn, np.where(t < t2, 0.0, dS_up)) / r
        lost = np.where(t < t1, r * I_dn, np.where(t < t2, 0.5 * r + (t - t1),
                                                       0.5 * r + (t2 - t1) + r * (np.clip((t - t2) / r, 0, 1) - I_up)))
        return tau - lost, d1 * factor, d2 * factor + d1 * dfactor


@dataclass
class SyntheticSequence:
    imu: ImuData
    frames: list[FrameTracks]
    truth_t_ns: NDArray[np.int64]     # at the frame times
    truth_R: Array
    truth_p: Array
    truth_v: Array
    truth_bg: Array
    truth_ba: Array
    points: Array


def room_points(n: int, rng: np.random.Generator, half: float = 5.0, height: float = 3.5) -> Array:
    """Random points on the walls, floor and ceiling of a box room, with some relief."""
    face = rng.integers(0, 6, n)
    u = rng.uniform(-1, 1, (n, 2))
    relief = rng.uniform(-0.5, 0.0, n)
    P = np.zeros((n, 3))
    for f in range(6):
        k = face == f
        if f < 4:
            s = 1.0 if f % 2 == 0 else -1.0
            ax = 0 if f < 2 else 1
            P[k, ax] = s * (half + relief[k])
            P[k, 1 - ax] = u[k, 0] * half
            P[k, 2] = (u[k, 1] + 1) * 0.5 * height
        else:
            P[k, 0] = u[k, 0] * half
            P[k, 1] = u[k, 1] * half
            P[k, 2] = (0.0 - relief[k]) if f == 4 else (height + relief[k])
    return P


def generate(calib: Calibration, duration_s: float = 20.0, traj: AnalyticTrajectory | None = None,
             noise: ImuNoise | None = None, pixel_noise: float = 1.0, max_features: int = 150,
             n_points: int = 4000, track_end_prob: float = 0.04, bg0: ArrayLike | None = None,
             ba0: ArrayLike | None = None, seed: int = 0, camera_rate_hz: float = 20.0,
             t0_ns: int = 1_000_000_000, blank: tuple[float, float] | None = None,
             imu_error: ImuErrorModel | None = None, time_offset_s: float = 0.0) -> SyntheticSequence:
    """Simulate IMU readings and feature tracks (see the module docstring).

    ``blank=(t_start, t_end)`` [s] produces frames without any feature in that span.
    ``imu_error``: deterministic IMU errors of the lecture's model (``T_a``, ``T_ω``, ``T_s``) applied to
    the readings, ``ω_m = T_ω ω + T_s a + b_g + n``, ``a_m = T_a a + b_a + n`` (its ``bg0``/``ba0`` are
    ignored; ``bg0``/``ba0`` here set the biases). ``time_offset_s`` (``t_d``): the camera clock runs
    behind the IMU clock, an image taken at IMU time ``t`` is stamped ``t - t_d`` — the convention of
    :attr:`vio.calib.Calibration.time_offset_s` (``t_imu = t_cam + t_d``). The truth arrays are at the
    instants the images were taken; ``truth_t_ns`` holds the camera stamps.
    """
    rng = np.random.default_rng(seed)
    traj = traj or AnalyticTrajectory()
    noise = noise or calib.imu
    f_imu = noise.rate_hz
    n_imu = int(round(duration_s * f_imu)) + 1
    t_imu = np.arange(n_imu) / f_imu
    tr = traj.evaluate(t_imu)
    d = noise.discrete()
    bg = np.zeros((n_imu, 3)) + (np.array([0.003, -0.002, 0.004]) if bg0 is None else np.asarray(bg0))
    ba = np.zeros((n_imu, 3)) + (np.array([0.05, -0.04, 0.03]) if ba0 is None else np.asarray(ba0))
    bg += np.vstack([np.zeros(3), np.cumsum(rng.normal(0, d["gyro_walk"], (n_imu - 1, 3)), axis=0)])
    ba += np.vstack([np.zeros(3), np.cumsum(rng.normal(0, d["accel_walk"], (n_imu - 1, 3)), axis=0)])
    f_I = np.einsum("nji,nj->ni", tr["R"], tr["a"] - G_VEC)
    w_I = tr["w"]
    if imu_error is not None:
        w_I, f_I = imu_error.apply(w_I, f_I, np.zeros(3), np.zeros(3))
    gyro = w_I + bg + rng.normal(0, d["gyro_noise"], (n_imu, 3))
    accel = f_I + ba + rng.normal(0, d["accel_noise"], (n_imu, 3))
    imu_t_ns = (t0_ns + np.round(t_imu * 1e9)).astype(np.int64)
    imu = ImuData(imu_t_ns, gyro, accel)

    pts = room_points(n_points, rng)
    n_frames = int(np.floor(duration_s * camera_rate_hz)) + 1
    t_cam = np.arange(n_frames) / camera_rate_hz
    trc = traj.evaluate(t_cam)
    track_id = np.full(n_points, -1, dtype=np.int64)
    next_id = 0
    frames: list[FrameTracks] = []
    cam_ids = calib.cam_ids
    sig = {c: pixel_noise / np.mean(calib.cameras[c].intrinsics[:2]) for c in cam_ids}
    for k in range(n_frames):
        R, p = trc["R"][k], trc["p"][k]
        t_ns = int(t0_ns + round((t_cam[k] - time_offset_s) * 1e9))
        if blank is not None and blank[0] <= t_cam[k] < blank[1]:
            track_id[:] = -1
            frames.append(FrameTracks(t_ns, {c: CameraTracks(c, np.zeros(0, np.int64), np.zeros((0, 2)),
                                                             np.zeros((0, 2))) for c in cam_ids}, k))
            continue
        vis_all = {}
        for c in cam_ids:
            T = calib.T_IC[c]
            R_GC = R @ T[:3, :3]
            p_C = p + R @ T[:3, 3]
            P_C = (pts - p_C) @ R_GC
            ok = P_C[:, 2] > 0.3
            uv = np.full((n_points, 2), -1.0)
            uv[ok] = calib.cameras[c].project(P_C[ok])
            ok &= calib.cameras[c].in_image(uv, border=5.0)
            xy = np.where(ok[:, None], P_C[:, :2] / np.where(ok, P_C[:, 2], 1.0)[:, None], 0.0)
            vis_all[c] = (ok, xy, uv)
        vis0 = vis_all[cam_ids[0]][0]
        # tracks end at random or when out of view of the first camera
        ended = (track_id >= 0) & (~vis0 | (rng.random(n_points) < track_end_prob))
        track_id[ended] = -1
        tracked = np.flatnonzero(track_id >= 0)
        room = max_features - tracked.size
        if room > 0:
            cand = np.flatnonzero(vis0 & (track_id < 0))
            new = rng.permutation(cand)[:room]
            track_id[new] = next_id + np.arange(new.size)
            next_id += new.size
        cams = {}
        for c in cam_ids:
            ok, xy, uv = vis_all[c]
            sel = np.flatnonzero(ok & (track_id >= 0))
            xy_n = xy[sel] + rng.normal(0, sig[c], (sel.size, 2))
            uv_n = calib.cameras[c].normalized_to_pixel(xy_n)
            cams[c] = CameraTracks(c, track_id[sel].copy(), uv_n, xy_n)
        frames.append(FrameTracks(t_ns, cams, k))
    idx = np.round(t_cam * f_imu).astype(int)
    stamps = np.array([f.t_ns for f in frames], dtype=np.int64)
    return SyntheticSequence(imu, frames, stamps, trc["R"], trc["p"],
                             trc["v"], bg[idx], ba[idx], pts)
