"""The lecture's IMU error model (section 4) and its noise parameters.

accelerometer: ``a_m = T_a R_IG (a_G - g_G) + a_b + a_n``,  ``ȧ_b = a_w``
gyroscope:     ``ω_m = T_ω ω_I + T_s a_I + ω_b + ω_n``,   ``ω̇_b = ω_w``

Noise parameters are continuous-time densities (Kalibr/EuRoC ``sensor.yaml``). Sampling at rate ``f``:
white noise ``σ_d = σ_c √f``, random-walk increment per step ``σ_d = σ_c / √f``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Gravity in the world frame G (z up), m/s².
GRAVITY = 9.81
G_VEC = np.array([0.0, 0.0, -GRAVITY])


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities and the sampling rate.

    ``gyro_noise`` [rad/s/√Hz], ``gyro_walk`` [rad/s²/√Hz], ``accel_noise`` [m/s²/√Hz],
    ``accel_walk`` [m/s³/√Hz], ``rate_hz`` [Hz]. Defaults: EuRoC's ADIS16448 (``imu0/sensor.yaml``).
    """

    gyro_noise: float = 1.6968e-04
    gyro_walk: float = 1.9393e-05
    accel_noise: float = 2.0e-3
    accel_walk: float = 3.0e-3
    rate_hz: float = 200.0

    def discrete(self, rate_hz: float | None = None) -> dict[str, float]:
        """Per-sample standard deviations at ``rate_hz`` (default: own rate)."""
        f = self.rate_hz if rate_hz is None else rate_hz
        return {
            "gyro_noise": self.gyro_noise * np.sqrt(f),
            "accel_noise": self.accel_noise * np.sqrt(f),
            "gyro_walk": self.gyro_walk / np.sqrt(f),
            "accel_walk": self.accel_walk / np.sqrt(f),
        }

    def scaled(self, factor: float) -> ImuNoise:
        """All densities multiplied by ``factor`` (filters often inflate the datasheet values)."""
        return ImuNoise(self.gyro_noise * factor, self.gyro_walk * factor, self.accel_noise * factor,
                        self.accel_walk * factor, self.rate_hz)


EUROC_ADIS16448 = ImuNoise()
