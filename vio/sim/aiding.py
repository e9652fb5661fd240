"""Simulated aiding measurements from a ground-truth trajectory: GNSS-like fixes and UWB/WiFi ranges.

Built on the simulator's public output (``SimResult.groundtruth``, IMU rate, IMU clock) — any
:class:`vio.trajectory.Trajectory` works. Each stream has white noise, outliers, dropouts (random and in
windows) and latency (constant + jitter): a measurement of the state at ``t`` arrives at
``t + latency``. The records are :class:`vio.io.aiding.PositionFix` / :class:`RangeMeasurement`;
:func:`vio.io.aiding.write_aiding` stores them beside ``imu0``.

* GNSS: ``z = p_IinG(t) + R_GI(t) p_AinI + n``, ``n ~ N(0, diag(σ_xy², σ_xy², σ_z²))``; an outlier adds
  ``N(0, outlier_sigma²)`` per axis (multipath jump).
* UWB: ranges to the anchors in turn (round robin, ``rate_hz`` ranges per second in total), only to
  anchors within ``max_range_m``; ``z = ||p_tag - a|| + n``, ``n ~ N(0, σ²)``; an outlier (non-line-of-
  sight) adds a positive bias uniform in ``outlier_bias_m``.

Random streams are seeded (``seed``), separately per stream, so a sequence is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError
from vio.geometry import quat_to_rot, rot_to_quat, so3_exp
from vio.io.aiding import AidingData, PositionFix, RangeMeasurement
from vio.motion.interpolation import interpolate
from vio.trajectory import Trajectory

Array = NDArray[np.float64]


@dataclass
class GnssSimOptions:
    rate_hz: float = 1.0
    sigma_xy: float = 0.5                 # m, per horizontal axis
    sigma_z: float = 1.0                  # m
    latency_s: float = 0.0                # constant part of the delay
    latency_jitter_s: float = 0.0         # + |N(0, jitter²)|
    outlier_prob: float = 0.0
    outlier_sigma: float = 20.0           # m, per axis
    dropout_prob: float = 0.0             # each fix independently lost
    dropouts: list[tuple[float, float]] = field(default_factory=list)   # (start, duration) s after the start
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)            # p_AinI [m]
    start_s: float = 0.0                  # first fix this long after the trajectory starts

    def validate(self) -> None:
        if self.rate_hz <= 0 or self.sigma_xy <= 0 or self.sigma_z <= 0:
            raise ConfigError("GNSS rate and sigmas must be positive")
        _check_common(self.latency_s, self.latency_jitter_s, self.outlier_prob, self.dropout_prob)


@dataclass
class UwbSimOptions:
    rate_hz: float = 10.0                 # ranges per second, all anchors together (round robin)
    sigma: float = 0.1                    # m
    latency_s: float = 0.0
    latency_jitter_s: float = 0.0
    outlier_prob: float = 0.0
    outlier_bias_m: tuple[float, float] = (1.0, 5.0)   # NLOS: positive bias, uniform
    dropout_prob: float = 0.0
    dropouts: list[tuple[float, float]] = field(default_factory=list)
    max_range_m: float = 60.0
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_s: float = 0.0

    def validate(self) -> None:
        if self.rate_hz <= 0 or self.sigma <= 0 or self.max_range_m <= 0:
            raise ConfigError("UWB rate, sigma and max range must be positive")
        _check_common(self.latency_s, self.latency_jitter_s, self.outlier_prob, self.dropout_prob)


def _check_common(lat: float, jit: float, p_out: float, p_drop: float) -> None:
    if lat < 0 or jit < 0:
        raise ConfigError("latency and jitter must not be negative")
    if not (0 <= p_out <= 1 and 0 <= p_drop <= 1):
        raise ConfigError("probabilities must be in [0, 1]")


def _times(truth: Trajectory, rate_hz: float, start_s: float) -> NDArray[np.int64]:
    t0 = int(truth.t_ns[0]) + int(round(start_s * 1e9))
    step = int(round(1e9 / rate_hz))
    n = (int(truth.t_ns[-1]) - t0) // step + 1
    return t0 + step * np.arange(max(n, 0), dtype=np.int64)


def _keep(t: NDArray[np.int64], t_first: int, prob: float, windows: list[tuple[float, float]],
          rng: np.random.Generator) -> NDArray[np.bool_]:
    keep = rng.random(t.shape[0]) >= prob
    rel = (t - t_first) * 1e-9
    for s, d in windows:
        keep &= ~((rel >= s) & (rel < s + d))
    return keep


def _arrivals(t: NDArray[np.int64], lat: float, jit: float, rng: np.random.Generator) -> NDArray[np.int64]:
    delay = lat + np.abs(rng.normal(0.0, jit, t.shape[0])) if jit > 0 else np.full(t.shape[0], lat)
    return t + np.round(delay * 1e9).astype(np.int64)


def _tag_positions(truth: Trajectory, t: NDArray[np.int64], lever: Array) -> Array:
    tr = interpolate(truth, t, "linear")
    R = quat_to_rot(tr.quat_xyzw)
    return tr.positions_xyz + np.einsum("nij,j->ni", R.reshape(-1, 3, 3), lever)


def simulate_gnss(truth: Trajectory, options: GnssSimOptions | None = None, seed: int = 0
                  ) -> tuple[list[PositionFix], NDArray[np.bool_]]:
    """Fixes along ``truth`` and a mask of the injected outliers (same order, sorted by time)."""
    o = options or GnssSimOptions()
    o.validate()
    rng = np.random.default_rng([seed, 101])
    t = _times(truth, o.rate_hz, o.start_s)
    t = t[_keep(t, int(truth.t_ns[0]), o.dropout_prob, o.dropouts, rng)]
    if t.size == 0:
        return [], np.zeros(0, dtype=bool)
    p = _tag_positions(truth, t, np.asarray(o.lever_arm, dtype=float))
    sig = np.array([o.sigma_xy, o.sigma_xy, o.sigma_z])
    z = p + rng.normal(size=p.shape) * sig
    out = rng.random(t.shape[0]) < o.outlier_prob
    z[out] += rng.normal(0.0, o.outlier_sigma, (int(out.sum()), 3))
    arr = _arrivals(t, o.latency_s, o.latency_jitter_s, rng)
    cov = np.diag(sig ** 2)
    fixes = [PositionFix(int(t[k]), z[k], cov.copy(), int(arr[k])) for k in range(t.shape[0])]
    return fixes, out


def default_anchors(positions: Array, n: int = 6, margin_m: float = 3.0, heights: tuple[float, float] = (0.3, 3.0)
                    ) -> dict[int, Array]:
    """``n`` anchors around the bounding box of ``positions`` (expanded by ``margin_m``), on a circle
    through the box corners, alternating between two heights (so that height is observable)."""
    if n < 3:
        raise ConfigError("lateration needs at least 3 anchors")
    P = np.asarray(positions, dtype=float).reshape(-1, 3)
    lo, hi = P.min(axis=0) - margin_m, P.max(axis=0) + margin_m
    c = 0.5 * (lo + hi)
    rad = 0.5 * np.linalg.norm((hi - lo)[:2])
    ang = 2 * np.pi * np.arange(n) / n + np.pi / n
    z = np.where(np.arange(n) % 2 == 0, heights[0], heights[1])
    return {k: np.array([c[0] + rad * np.cos(ang[k]), c[1] + rad * np.sin(ang[k]), z[k]]) for k in range(n)}


def simulate_ranges(truth: Trajectory, anchors: dict[int, Array], options: UwbSimOptions | None = None,
                    seed: int = 0) -> tuple[list[RangeMeasurement], NDArray[np.bool_]]:
    """Ranges to ``anchors`` along ``truth`` and a mask of the injected outliers."""
    o = options or UwbSimOptions()
    o.validate()
    if not anchors:
        raise ConfigError("no anchors")
    rng = np.random.default_rng([seed, 102])
    ids = np.array(sorted(anchors), dtype=np.int64)
    A = np.stack([np.asarray(anchors[int(i)], dtype=float) for i in ids])
    t = _times(truth, o.rate_hz, o.start_s)
    which = np.arange(t.shape[0]) % ids.shape[0]
    keep = _keep(t, int(truth.t_ns[0]), o.dropout_prob, o.dropouts, rng)
    t, which = t[keep], which[keep]
    if t.size == 0:
        return [], np.zeros(0, dtype=bool)
    p = _tag_positions(truth, t, np.asarray(o.lever_arm, dtype=float))
    d = np.linalg.norm(p - A[which], axis=1)
    vis = d <= o.max_range_m
    t, which, d = t[vis], which[vis], d[vis]
    z = d + rng.normal(0.0, o.sigma, d.shape[0])
    out = rng.random(d.shape[0]) < o.outlier_prob
    z[out] += rng.uniform(o.outlier_bias_m[0], o.outlier_bias_m[1], int(out.sum()))
    z = np.maximum(z, 0.0)
    arr = _arrivals(t, o.latency_s, o.latency_jitter_s, rng)
    ranges = [RangeMeasurement(int(t[k]), int(ids[which[k]]), float(z[k]), float(o.sigma), int(arr[k]))
              for k in range(t.shape[0])]
    return ranges, out


def simulate_aiding(truth: Trajectory, gnss: GnssSimOptions | None = None, uwb: UwbSimOptions | None = None,
                    anchors: dict[int, Array] | None = None, seed: int = 0) -> AidingData:
    """Both streams (each only when its options are given) as :class:`vio.io.aiding.AidingData`.

    Without ``anchors`` (and with ``uwb``), :func:`default_anchors` places six around the trajectory.
    """
    data = AidingData()
    if gnss is not None:
        data.fixes, _ = simulate_gnss(truth, gnss, seed)
        data.gnss_lever_arm = np.asarray(gnss.lever_arm, dtype=float)
    if uwb is not None:
        data.anchors = anchors if anchors is not None else default_anchors(truth.positions_xyz)
        data.ranges, _ = simulate_ranges(truth, data.anchors, uwb, seed)
        data.uwb_lever_arm = np.asarray(uwb.lever_arm, dtype=float)
    return data


def ground_vehicle_trajectory(duration_s: float = 24.0, still_s: float = 2.5, height_m: float = 0.4,
                              top_speed: float = 4.0, t0_ns: int = 1_600_000_000_000_000_000,
                              rate_hz: float = 100.0) -> Trajectory:
    """A car on flat ground (for the motion constraints): still for ``still_s`` (static initialisation),
    then a smooth speed ramp to about ``top_speed`` m/s with slowly varying curvature, at constant
    height, no roll or pitch. The body frame is the vehicle frame (x forward, y left, z up), so its
    lateral and vertical velocity are zero. Write it with :func:`vio.trajectory.write_tum` and pass the
    file as ``SimConfig(trajectory=...)`` (the IMU frame is then the vehicle frame)."""
    dt = 1.0 / rate_hz
    t = np.arange(0.0, duration_s + 1e-9, dt)
    x = np.clip((t - still_s) / 4.0, 0.0, 1.0)
    speed = top_speed * (6 * x**5 - 15 * x**4 + 10 * x**3) * (1.0 + 0.2 * np.sin(0.3 * t))
    yaw_rate = np.where(t > still_s, 0.25 * np.sin(0.25 * (t - still_s)) + 0.1, 0.0) * np.clip(x * 2, 0, 1)
    yaw = np.cumsum(yaw_rate) * dt
    pos = np.zeros((t.size, 3))
    pos[:, 0] = np.cumsum(speed * np.cos(yaw)) * dt
    pos[:, 1] = np.cumsum(speed * np.sin(yaw)) * dt
    pos[:, 2] = height_m
    z = np.zeros_like(yaw)
    q = rot_to_quat(so3_exp(np.stack([z, z, yaw], -1)))
    return Trajectory(t0_ns + np.round(t * 1e9).astype(np.int64), pos, q, name="ground_vehicle")
