"""The lecture's IMU error model (section 4) and its noise parameters.

accelerometer: ``a_m = T_a R_IG (a_G - g_G) + a_b + a_n``,  ``ȧ_b = a_w``
gyroscope:     ``ω_m = T_ω ω_I + T_s a_I + ω_b + ω_n``,   ``ω̇_b = ω_w``

Noise parameters are continuous-time densities (Kalibr/EuRoC ``sensor.yaml``). Sampling at rate ``f``:
white noise ``σ_d = σ_c √f``, random-walk increment per step ``σ_d = σ_c / √f``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError
from vio.types import ImuData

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


# ----------------------------------------------------------------------------------------------
# The full error model and IMU synthesis (used by the simulator)
# ----------------------------------------------------------------------------------------------
def _mat3(a, name: str) -> NDArray[np.float64]:
    m = np.asarray(a, dtype=float)
    if m.shape != (3, 3):
        raise ConfigError(f"{name} must be a 3x3 matrix, got shape {m.shape}")
    return m


@dataclass(frozen=True)
class ImuErrorModel:
    """Deterministic error terms of the lecture's IMU model (the random terms are in :class:`ImuNoise`).

    ``T_a = I + ε_a`` and ``T_g = I + ε_g`` (``T_ω``): scale factors on the diagonal, misalignment off it;
    ``T_s`` [rad/s per m/s²]: gyroscope g-sensitivity; ``bg0``/``ba0``: biases at the first sample
    (they then random-walk with ``ImuNoise.gyro_walk``/``accel_walk``).
    """

    T_a: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    T_g: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    T_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((3, 3)))
    bg0: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    ba0: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name in ("T_a", "T_g", "T_s"):
            object.__setattr__(self, name, _mat3(getattr(self, name), name))
        for name in ("bg0", "ba0"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (3,):
                raise ConfigError(f"{name} must have 3 elements, got {v.size}")
            object.__setattr__(self, name, v)

    @classmethod
    def ideal(cls) -> ImuErrorModel:
        """No deterministic errors: ``T_a = T_ω = I``, ``T_s = 0``, zero initial biases."""
        return cls()

    @classmethod
    def random(cls, rng: np.random.Generator, bias_gyro_std: float = 5e-3, bias_accel_std: float = 5e-2,
               scale_std: float = 0.0, misalignment_std: float = 0.0, g_sensitivity_std: float = 0.0
               ) -> ImuErrorModel:
        """Draw the terms: initial biases ``N(0, std²)`` per axis; scale factors ``N(0, scale_std²)`` on the
        diagonal of ``ε``; misalignment ``N(0, misalignment_std²)`` [rad] off the diagonal;
        g-sensitivity entries ``N(0, g_sensitivity_std²)`` [rad/s / (m/s²)]."""
        def eps() -> NDArray[np.float64]:
            e = rng.normal(0.0, misalignment_std, (3, 3)) if misalignment_std > 0 else np.zeros((3, 3))
            np.fill_diagonal(e, rng.normal(0.0, scale_std, 3) if scale_std > 0 else 0.0)
            return e

        bg = rng.normal(0.0, bias_gyro_std, 3) if bias_gyro_std > 0 else np.zeros(3)
        ba = rng.normal(0.0, bias_accel_std, 3) if bias_accel_std > 0 else np.zeros(3)
        T_a, T_g = np.eye(3) + eps(), np.eye(3) + eps()
        T_s = rng.normal(0.0, g_sensitivity_std, (3, 3)) if g_sensitivity_std > 0 else np.zeros((3, 3))
        return cls(T_a, T_g, T_s, bg, ba)

    @classmethod
    def preset(cls, name: str, rng: np.random.Generator) -> ImuErrorModel:
        """``ideal`` (nothing), ``biased`` (random initial biases only, the simulator's default) or ``full``
        (biases + 0.1 % scale, 1 mrad misalignment, 1e-4 rad/s/(m/s²) g-sensitivity, ADIS16448-like)."""
        if name == "ideal":
            return cls.ideal()
        if name == "biased":
            return cls.random(rng)
        if name == "full":
            return cls.random(rng, scale_std=1e-3, misalignment_std=1e-3, g_sensitivity_std=1e-4)
        raise ConfigError(f"unknown IMU error model '{name}' (choose from ideal, biased, full)")

    def apply(self, omega_I: NDArray[np.float64], accel_I: NDArray[np.float64], bg: NDArray[np.float64],
              ba: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Noise-free readings ``ω_m = T_ω ω + T_s a_I + ω_b``, ``a_m = T_a a_I + a_b`` (rows are samples)."""
        gyro = omega_I @ self.T_g.T + accel_I @ self.T_s.T + bg
        accel = accel_I @ self.T_a.T + ba
        return gyro, accel


def random_walk(rng: np.random.Generator, n: int, start: NDArray[np.float64], sigma_step: float
                ) -> NDArray[np.float64]:
    """``n`` samples of a 3-D random walk starting at ``start`` with per-step std ``sigma_step``."""
    steps = rng.normal(0.0, sigma_step, (n, 3)) if sigma_step > 0 else np.zeros((n, 3))
    steps[0] = 0.0
    return np.asarray(start, dtype=float) + np.cumsum(steps, axis=0)


def synthesize_imu(omega_I: NDArray[np.float64], accel_G: NDArray[np.float64], R_GI: NDArray[np.float64],
                   t_ns: NDArray[np.int64], noise: ImuNoise, model: ImuErrorModel | None = None,
                   rng: np.random.Generator | None = None, g_G: NDArray[np.float64] | None = None,
                   ) -> tuple[ImuData, NDArray[np.float64]]:
    """IMU readings from the true motion with the lecture's error model.

    ``omega_I (N,3)`` body angular velocity, ``accel_G (N,3)`` kinematic acceleration in G, ``R_GI (N,3,3)``,
    ``t_ns (N,)`` (regular at ``noise.rate_hz``; the discrete noise uses the actual mean spacing).
    ``a_m = T_a R_IG (a_G - g_G) + a_b + a_n``, ``ω_m = T_ω ω_I + T_s a_I + ω_b + ω_n``; white noise
    ``σ_c √f``; biases random-walk with per-step std ``σ_w / √f``. Returns ``(ImuData, biases (N, 6) = [bg, ba])``.
    """
    model = ImuErrorModel.ideal() if model is None else model
    rng = np.random.default_rng() if rng is None else rng
    g = G_VEC if g_G is None else np.asarray(g_G, dtype=float)
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    n = t.size
    if n < 2:
        raise ConfigError("IMU synthesis needs at least two sample times")
    f = 1e9 * (n - 1) / float(t[-1] - t[0])
    d = noise.discrete(f)
    a_I = np.einsum("nji,nj->ni", np.asarray(R_GI, dtype=float), np.asarray(accel_G, dtype=float) - g)
    bg = random_walk(rng, n, model.bg0, d["gyro_walk"])
    ba = random_walk(rng, n, model.ba0, d["accel_walk"])
    gyro, accel = model.apply(np.asarray(omega_I, dtype=float), a_I, bg, ba)
    if d["gyro_noise"] > 0:
        gyro = gyro + rng.normal(0.0, d["gyro_noise"], (n, 3))
    if d["accel_noise"] > 0:
        accel = accel + rng.normal(0.0, d["accel_noise"], (n, 3))
    return ImuData(t, gyro, accel), np.hstack([bg, ba])
