"""Static initialisation and stillness detection.

Static initialisation (as soon as a still window exists — no jolt required, so gentle starts work):

* stillness: over the last ``window_s`` of IMU, the standard deviation of each accelerometer axis and of
  each gyroscope axis is below a threshold;
* gravity alignment: at rest ``a_m = -R_GIᵀ g + b_a``; with ``b_a = 0`` the mean specific force gives the
  body's up direction, hence roll and pitch; yaw is set to 0 (unobservable);
* gyroscope bias: the mean gyroscope reading; accelerometer bias along gravity from the magnitude of the
  mean specific force (the horizontal part is indistinguishable from tilt and set to 0); velocity 0; position 0.

Stillness after start is handled by the estimator's zero-velocity update, gated by
:func:`imu_still_statistic` and the image disparity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.geometry import rot_z, rotation_to_z
from vio.imu import GRAVITY, ImuNoise

Array = NDArray[np.float64]


@dataclass
class StaticInit:
    R_GI: Array
    bg: Array
    ba: Array
    accel_std: float
    gyro_std: float


def gravity_aligned_rotation(accel_mean: Array) -> Array:
    """``R_GI`` with zero yaw such that ``R_GI @ accel_mean`` points along +z of G: the body x axis (y when x is
    within 26° of the vertical) points along +x of G, seen from above."""
    a = np.asarray(accel_mean, dtype=float)
    R = rotation_to_z(a)
    k = 0 if abs(a[0]) < 0.9 * np.linalg.norm(a) else 1
    return rot_z(-np.arctan2(R[1, k], R[0, k])) @ R


def static_initialize(gyro: Array, accel: Array, max_accel_std: float, max_gyro_std: float,
                      gravity_tolerance: float = 0.5, bias_along_gravity: bool = True) -> StaticInit | None:
    """Static initialisation from a window of readings, or None when the window is not still.

    With ``bias_along_gravity`` the difference between the measured and the nominal gravity magnitude is
    attributed to the accelerometer bias along the vertical (the horizontal bias components cannot be told
    apart from tilt and stay 0), so that the zero-motion model holds exactly at the start.
    """
    if gyro.shape[0] < 10:
        return None
    a_std = float(np.max(np.std(accel, axis=0)))
    w_std = float(np.max(np.std(gyro, axis=0)))
    a_mean = accel.mean(axis=0)
    if a_std > max_accel_std or w_std > max_gyro_std or abs(np.linalg.norm(a_mean) - GRAVITY) > gravity_tolerance:
        return None
    n = np.linalg.norm(a_mean)
    ba = a_mean * (1.0 - GRAVITY / n) if bias_along_gravity else np.zeros(3)
    return StaticInit(gravity_aligned_rotation(a_mean), gyro.mean(axis=0), ba, a_std, w_std)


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
