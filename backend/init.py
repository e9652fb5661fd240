"""Static initialisation, stillness detection and the IMU noise read off a still window.

Static initialisation happens as soon as a still window exists — no jolt required, so gentle starts work, and
a vibrating stand-still (rotors spinning on the ground) counts as still:

* **stillness** (:func:`still_test`), relative to the sensor's own noise floor, not to absolute thresholds:
  the window of IMU readings is cut into chunks of ``chunk_s``; at rest the chunk means scatter only as much
  as the readings inside the chunks predict (``var(chunk means) ≈ var(readings) / n_chunk`` for white noise,
  less for the high-frequency vibration of rotors), while motion moves the chunk means far more. The ratio of
  the two, summed over the six axes, per degree of freedom (an F statistic, ≈1 at rest, measured 0.3-1.0 on
  the EuRoC MAV standing with its rotors on and 6-190 in flight) must stay below ``max_motion_ratio`` — or
  the chunk means must scatter less than ``still_floor_gyro`` / ``still_floor_accel`` (motion too small to
  matter, which a very quiet sensor would otherwise see far above its own noise floor). A
  motion the IMU cannot see (constant velocity, constant rotation taken for a gyroscope bias) moves the
  image: the median feature displacement over the window must stay below ``max_disparity_px``. The mean
  specific force must have gravity's magnitude (``gravity_tolerance``);
* **gravity alignment**: at rest ``a_m = -R_GIᵀ g + b_a``; with ``b_a = 0`` the mean specific force gives the
  body's up direction, hence roll and pitch; yaw is set to 0 (unobservable);
* **biases**: the gyroscope bias is the mean gyroscope reading; the accelerometer bias along gravity is the
  difference between the measured and the nominal gravity magnitude (the horizontal part is
  indistinguishable from tilt and set to 0); velocity 0, position 0;
* **noise** (:func:`identify_noise`): the white-noise densities the readings really have, from the Allan
  deviation of the still window at ``τ = chunk_s`` (``N = σ(τ) √τ``): vibration included, at the time scale
  that matters between camera frames. The estimator uses them when they exceed the calibration's.

Stillness after start is handled by the estimator's zero-velocity update (``backend/zupt.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from backend.config import InitConfig
from vio.allan import allan_deviation
from vio.errors import EstimationError
from vio.geometry import rot_z, rotation_to_z
from vio.imu import GRAVITY, ImuNoise

Array = NDArray[np.float64]


@dataclass
class StillTest:
    """The outcome of :func:`still_test`; ``reason`` is empty when still, else what failed."""

    still: bool
    motion_ratio: float       # chunk-mean scatter / within-chunk noise, per dof (≈1 at rest)
    gravity_error: float      # | |ā| - g | [m/s²]
    disparity_px: float       # median feature motion over the window (NaN: no tracks)
    reason: str = ""


@dataclass
class StaticInit:
    R_GI: Array
    bg: Array
    ba: Array
    test: StillTest
    #: white-noise densities read off the window (gyro rad/s/√Hz, accel m/s²/√Hz), see identify_noise
    gyro_noise: float
    accel_noise: float
    #: standard deviations of the initial roll/pitch, gyro bias and accel bias implied by that noise
    sigma_tilt: float
    sigma_bg: float
    sigma_ba: float


def gravity_aligned_rotation(accel_mean: Array) -> Array:
    """``R_GI`` with zero yaw such that ``R_GI @ accel_mean`` points along +z of G: the body x axis (y when x is
    within 26° of the vertical) points along +x of G, seen from above."""
    a = np.asarray(accel_mean, dtype=float)
    R = rotation_to_z(a)
    k = 0 if abs(a[0]) < 0.9 * np.linalg.norm(a) else 1
    return rot_z(-np.arctan2(R[1, k], R[0, k])) @ R


def _chunks(x: Array, n: int) -> Array:
    """``x (N, d)`` cut into ``(J, n, d)`` chunks of ``n`` consecutive rows (the tail dropped)."""
    J = x.shape[0] // n
    return x[: J * n].reshape(J, n, x.shape[1])


def motion_ratio(gyro: Array, accel: Array, chunk: int) -> float:
    """The stillness statistic: scatter of the chunk means of every axis relative to the noise inside the
    chunks, ``Σ_axes Σ_j (m_j − m̄)² / (s_w² / n) / (6 (J − 1))`` (``s_w²`` the pooled within-chunk variance,
    ``n`` readings per chunk, ``J`` chunks). ≈1 for white noise at rest (F-distributed), below 1 for
    high-frequency vibration, far above 1 when the device moves. ``inf`` when there are fewer than 3 chunks."""
    x = np.hstack([np.asarray(gyro, dtype=float), np.asarray(accel, dtype=float)])
    c = _chunks(x, max(int(chunk), 2))
    J = c.shape[0]
    if J < 3:
        return float("inf")
    within = c.var(axis=1, ddof=1).mean(axis=0)                     # (6,) pooled within-chunk variance
    means = c.mean(axis=1)
    between = ((means - means.mean(axis=0)) ** 2).sum(axis=0)      # (6,)
    q = between / np.maximum(within / c.shape[1], 1e-300)
    return float(q.sum() / (x.shape[1] * (J - 1)))


def _below_floor(gyro: Array, accel: Array, chunk: int, config: InitConfig) -> bool:
    """Whether the chunk means scatter less than ``still_floor_gyro`` / ``still_floor_accel`` on every axis:
    motion too small to matter for an initialisation (a quiet sensor sees millimetre motions of a device at
    rest far above its noise floor)."""
    c = _chunks(np.hstack([gyro, accel]), max(chunk, 2)).mean(axis=1)
    s = c.std(axis=0, ddof=1)
    return bool(np.all(s[:3] < config.still_floor_gyro) and np.all(s[3:] < config.still_floor_accel))


def still_test(gyro: Array, accel: Array, rate_hz: float, config: InitConfig,
               disparity_px: float = float("nan"), jitter_px: float = 0.0) -> StillTest:
    """Whether the window of readings (and the image, when ``disparity_px`` is known) says "still".

    ``disparity_px``: median feature displacement over the window; ``jitter_px``: between consecutive frames.
    Tracks with independent errors are displaced by about their jitter whatever the time apart, so the image
    limit is the larger of ``max_disparity_px`` and 1.5 times the jitter (motion grows with the time apart)."""
    if gyro.shape[0] < 10:
        return StillTest(False, float("inf"), float("inf"), disparity_px, "short")
    chunk = int(round(config.chunk_s * rate_hz))
    ratio = motion_ratio(gyro, accel, chunk)
    g_err = abs(float(np.linalg.norm(accel.mean(axis=0))) - GRAVITY)
    reason = ""
    if not ratio < config.max_motion_ratio and not _below_floor(gyro, accel, chunk, config):
        reason = "imu_motion"
    elif g_err > config.gravity_tolerance:
        reason = "gravity"
    elif disparity_px == disparity_px and not disparity_px < max(config.max_disparity_px,  # NaN: no tracks
                                                                  1.5 * np.nan_to_num(jitter_px, posinf=0.0)):
        reason = "disparity"
    return StillTest(not reason, ratio, g_err, disparity_px, reason)


def identify_noise(gyro: Array, accel: Array, rate_hz: float, tau_s: float) -> tuple[float, float]:
    """White-noise densities ``(gyro [rad/s/√Hz], accel [m/s²/√Hz])`` of still readings: the Allan deviation at
    ``τ = tau_s`` times ``√τ`` (for white noise of density ``N``, ``σ(τ) = N / √τ``), the root mean square of the
    three axes (the filter assumes one density per sensor; the RMS keeps the total noise power)."""
    m = max(int(round(tau_s * rate_hz)), 1)
    if 2 * m >= gyro.shape[0]:
        raise EstimationError(f"identify_noise(): a {gyro.shape[0]}-sample window is too short for τ = {tau_s} s")
    tau, adev, _ = allan_deviation(np.hstack([gyro, accel]), rate_hz, m=[m])
    dens = adev[0] * np.sqrt(tau[0])
    return float(np.sqrt(np.mean(dens[:3] ** 2))), float(np.sqrt(np.mean(dens[3:] ** 2)))


def static_initialize(gyro: Array, accel: Array, rate_hz: float, config: InitConfig,
                      disparity_px: float = float("nan"), jitter_px: float = 0.0, bias_along_gravity: bool = True
                      ) -> tuple[StaticInit | None, StillTest]:
    """Static initialisation from a window of readings: ``(StaticInit, test)``, or ``(None, test)`` when the
    window is not still (``test.reason`` says why).

    With ``bias_along_gravity`` the difference between the measured and the nominal gravity magnitude is
    attributed to the accelerometer bias along the vertical (the horizontal bias components cannot be told
    apart from tilt and stay 0), so that the zero-motion model holds exactly at the start.
    """
    test = still_test(gyro, accel, rate_hz, config, disparity_px, jitter_px)
    if not test.still:
        return None, test
    a_mean = accel.mean(axis=0)
    n = np.linalg.norm(a_mean)
    ba = a_mean * (1.0 - GRAVITY / n) if bias_along_gravity else np.zeros(3)
    gyro_noise, accel_noise = identify_noise(gyro, accel, rate_hz, config.chunk_s)
    T = gyro.shape[0] / rate_hz                                       # the window's mean: σ = N / √T
    init = StaticInit(gravity_aligned_rotation(a_mean), gyro.mean(axis=0), ba, test, gyro_noise, accel_noise,
                      sigma_tilt=accel_noise / np.sqrt(T) / GRAVITY, sigma_bg=gyro_noise / np.sqrt(T),
                      sigma_ba=accel_noise / np.sqrt(T))
    return init, test


def imu_still_statistic(gyro: Array, accel: Array, R_GI: Array, bg: Array, ba: Array, noise: ImuNoise,
                        g: Array) -> float:
    """Normalised squared residual of the zero-motion model over a window, per degree of freedom.

    At rest ``ω_m - b_g = 0`` and ``a_m - b_a + R_GIᵀ g = 0``; the window means are compared with their
    white-noise standard deviations (``σ_d / √n``). About 1 when still, large when moving.
    """
    n = gyro.shape[0]
    if n == 0:
        return np.inf
    d = noise.discrete()
    rw = (gyro.mean(axis=0) - bg) / (d["gyro_noise"] / np.sqrt(n))
    ra = (accel.mean(axis=0) - ba + R_GI.T @ g) / (d["accel_noise"] / np.sqrt(n))
    return float((rw @ rw + ra @ ra) / 6.0)
