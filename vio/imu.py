"""The lecture's IMU error model (section 4) and its noise parameters.

accelerometer: ``a_m = T_a R_IG (a_G - g_G) + a_b + a_n``,  ``ȧ_b = a_w``
gyroscope:     ``ω_m = T_ω ω_I + T_s a_I + ω_b + ω_n``,   ``ω̇_b = ω_w``

Noise parameters are continuous-time densities (Kalibr/EuRoC ``sensor.yaml``). Sampling at rate ``f``:
white noise ``σ_d = σ_c √f``, random-walk increment per step ``σ_d = σ_c / √f``.

On top of that model, real sensors on a vehicle vibrate: :class:`VibrationSpectrum` tabulates the noise
density of that vibration over frequency (the bundled table is the EuRoC MAV's, measured on V1_01 by
``benchmarks/imu_spectrum.py``), and :func:`synthesize_vibration` makes coloured noise with it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError, InputError
from vio.types import ImuData

log = logging.getLogger(__name__)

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


# ----------------------------------------------------------------------------------------------
# Vibration: coloured noise with a measured spectrum, on top of the lecture's error model
# ----------------------------------------------------------------------------------------------
#: Columns of a vibration density table: gyroscope x, y, z [rad/s/√Hz], accelerometer x, y, z [m/s²/√Hz].
VIBRATION_AXES = ("gx", "gy", "gz", "ax", "ay", "az")
#: Name of the bundled spectrum (EuRoC MAV, ADIS16448, measured on V1_01_easy; ``data/imu/``).
EUROC_V101_VIBRATION = "euroc-v101"
_BUNDLED_VIBRATION = {EUROC_V101_VIBRATION: "euroc_v101_vibration.csv"}


@dataclass(frozen=True)
class VibrationSpectrum:
    """Noise density of IMU vibration per regime, tabulated over frequency.

    ``density[regime]`` (F, 6) holds ``[gyro x, y, z [rad/s/√Hz], accel x, y, z [m/s²/√Hz]]`` at
    ``freq_hz`` (F,), in the datasheet (Kalibr) convention: white noise of density ``σ`` (per-sample std
    ``σ √f``) has the value ``σ`` at every frequency, and the variance in a band ``[f1, f2]`` is
    ``∫ 2 σ(f)² df`` (``σ²`` is half the one-sided power spectral density). Between the tabulated
    frequencies the power ``σ²`` is interpolated linearly; beyond the last one it stays constant.
    ``rate_hz`` is the sampling rate the table was measured at. Regimes of the bundled EuRoC table:
    ``ground`` (rotors on, standing) and ``flying``.
    """

    freq_hz: NDArray[np.float64]
    density: dict[str, NDArray[np.float64]]
    rate_hz: float
    source: str = ""

    def __post_init__(self) -> None:
        f = np.asarray(self.freq_hz, dtype=float).reshape(-1)
        if f.size < 2 or not np.all(np.diff(f) > 0) or f[0] < 0:
            raise ConfigError("vibration spectrum: frequencies must be >= 0 and increasing (at least two)")
        if not self.density:
            raise ConfigError("vibration spectrum: no regime")
        dens = {}
        for name, d in self.density.items():
            a = np.asarray(d, dtype=float)
            if a.shape != (f.size, len(VIBRATION_AXES)):
                raise ConfigError(f"vibration spectrum '{name}': expected shape ({f.size}, 6), got {a.shape}")
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ConfigError(f"vibration spectrum '{name}': densities must be finite and >= 0")
            dens[str(name)] = a
        if self.rate_hz <= 0:
            raise ConfigError("vibration spectrum: the sampling rate must be positive")
        object.__setattr__(self, "freq_hz", f)
        object.__setattr__(self, "density", dens)

    @property
    def regimes(self) -> list[str]:
        return list(self.density)

    def _regime(self, regime: str) -> NDArray[np.float64]:
        if regime not in self.density:
            raise ConfigError(f"unknown vibration regime '{regime}' (this spectrum has {', '.join(self.density)})")
        return self.density[regime]

    def density_at(self, regime: str, freq_hz: NDArray[np.float64]) -> NDArray[np.float64]:
        """Densities (len(freq_hz), 6) at arbitrary frequencies (power interpolated linearly)."""
        p = self._regime(regime) ** 2
        f = np.asarray(freq_hz, dtype=float)
        return np.sqrt(np.column_stack([np.interp(f, self.freq_hz, p[:, j]) for j in range(p.shape[1])]))

    def band_rms(self, regime: str, f_lo: float, f_hi: float) -> NDArray[np.float64]:
        """RMS (6,) of the vibration in ``[f_lo, f_hi]`` Hz: ``sqrt(∫ 2 σ² df)``."""
        if f_hi <= f_lo:
            raise ConfigError("band_rms: f_hi must exceed f_lo")
        f = np.linspace(f_lo, f_hi, 2001)
        return np.sqrt(np.trapezoid(2.0 * self.density_at(regime, f) ** 2, f, axis=0))

    def above_floor(self, noise: ImuNoise) -> VibrationSpectrum:
        """The part above white noise of ``noise``'s densities: ``σ_v² = max(σ² - σ_white², 0)``, so that
        white noise + this vibration has the tabulated total spectrum (where it is above the floor)."""
        floor2 = np.array([noise.gyro_noise] * 3 + [noise.accel_noise] * 3) ** 2
        dens = {k: np.sqrt(np.maximum(d ** 2 - floor2, 0.0)) for k, d in self.density.items()}
        return VibrationSpectrum(self.freq_hz, dens, self.rate_hz, self.source)

    def scaled(self, factor: float) -> VibrationSpectrum:
        """All densities multiplied by ``factor`` (amplitude)."""
        if factor < 0:
            raise ConfigError("vibration scale must be >= 0")
        return VibrationSpectrum(self.freq_hz, {k: d * factor for k, d in self.density.items()}, self.rate_hz,
                                 self.source)


def measure_noise_density(x: NDArray[np.float64], rate_hz: float, nperseg: int = 200
                          ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Welch estimate of the noise density of ``x`` (N,) or (N, k) sampled at ``rate_hz``, in the convention
    of :class:`VibrationSpectrum` (``sqrt`` of half the one-sided PSD; each segment linearly detrended).
    Returns ``(freq_hz (F,), density (F,) or (F, k))``; the DC bin copies its neighbour."""
    from scipy.signal import welch

    a = np.asarray(x, dtype=float)
    if a.shape[0] < nperseg:
        raise ConfigError(f"noise density: {a.shape[0]} samples, need at least nperseg = {nperseg}")
    f, p = welch(a, fs=rate_hz, nperseg=nperseg, axis=0, detrend="linear")
    p = np.array(p)
    p[0] = p[1]
    if nperseg % 2 == 0:
        p[-1] = 2.0 * p[-1]        # the Nyquist bin is not doubled in scipy's one-sided estimate
    return f, np.sqrt(p / 2.0)


def coloured_noise(freq_hz: NDArray[np.float64], density: NDArray[np.float64], n: int, rate_hz: float,
                   rng: np.random.Generator) -> NDArray[np.float64]:
    """``n`` samples at ``rate_hz`` of Gaussian noise with the noise density ``density`` (F,) or (F, k) given
    at ``freq_hz`` (:class:`VibrationSpectrum` convention; power interpolated linearly, constant beyond
    the table): unit white noise filtered in the frequency domain by ``|H(f)| = σ(f) √rate`` (circular)."""
    d = np.asarray(density, dtype=float)
    one = d.ndim == 1
    d = d.reshape(d.shape[0], -1)
    if n < 2:
        raise ConfigError("coloured noise needs at least two samples")
    fk = np.fft.rfftfreq(n, 1.0 / rate_hz)
    gain = np.sqrt(np.column_stack([np.interp(fk, freq_hz, d[:, j] ** 2) for j in range(d.shape[1])]) * rate_hz)
    w = rng.standard_normal((n, d.shape[1]))
    out = np.fft.irfft(np.fft.rfft(w, axis=0) * gain, n=n, axis=0)
    return out[:, 0] if one else out


def synthesize_vibration(spectrum: VibrationSpectrum, n: int, rate_hz: float, rng: np.random.Generator,
                         regime: str | dict[str, NDArray[np.float64]] = "flying") -> NDArray[np.float64]:
    """Vibration (n, 6) ``[gyro xyz, accel xyz]`` to add to IMU readings sampled at ``rate_hz``.

    ``regime``: one regime of ``spectrum``, or ``{regime: weight (n,)}`` with weights in [0, 1] summing to 1
    per sample: each regime's noise is generated independently and mixed with ``sqrt(weight)``, so the power
    is the weighted mean of the regimes' (smooth changes, e.g. take-off)."""
    if rate_hz / 2.0 > spectrum.freq_hz[-1] * 1.01:
        log.warning("vibration spectrum tabulated up to %.1f Hz (measured at %g Hz); at %g Hz the density above "
                    "it is held constant", spectrum.freq_hz[-1], spectrum.rate_hz, rate_hz)
    weights = {regime: np.ones(n)} if isinstance(regime, str) else regime
    out = np.zeros((n, len(VIBRATION_AXES)))
    for name, w in weights.items():
        w = np.asarray(w, dtype=float).reshape(-1)
        if w.shape != (n,):
            raise ConfigError(f"vibration weights of '{name}' must have {n} samples, got {w.size}")
        if not np.any(w > 0):
            continue
        x = coloured_noise(spectrum.freq_hz, spectrum._regime(name), n, rate_hz, rng)
        out += np.sqrt(np.clip(w, 0.0, 1.0))[:, None] * x
    return out


def load_vibration_spectrum(path: str | Path | None = None) -> VibrationSpectrum:
    """Read a vibration table (``None`` or ``"euroc-v101"``: the bundled EuRoC V1_01 spectrum).

    Format (CSV, ``#`` comment lines): a ``# rate_hz: R`` line, a header ``#f [Hz],<regime>_gx,...,<regime>_az``
    (six columns per regime, in :data:`VIBRATION_AXES` order), then one row per frequency."""
    if path is None or str(path) in _BUNDLED_VIBRATION:
        from importlib import resources

        name = _BUNDLED_VIBRATION[str(path or EUROC_V101_VIBRATION)]
        ref = resources.files("vio.data") / "imu" / name
        return _parse_vibration(ref.read_text(), f"data/imu/{name}")
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise InputError(f"cannot read the vibration spectrum ({e.strerror})", file=p) from None
    return _parse_vibration(text, str(p))


def _parse_vibration(text: str, source: str) -> VibrationSpectrum:
    rate, header, rows, row_lines = None, None, [], []
    for k, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if body.startswith("rate_hz:"):
                try:
                    rate = float(body.split(":", 1)[1])
                except ValueError:
                    raise InputError("expected '# rate_hz: <number>'", file=source, line=k, field="rate_hz") from None
            elif body.lower().startswith("f [hz]") or body.lower().startswith("f,"):
                header = [c.strip() for c in body.split(",")]
            continue
        try:
            vals = [float(v) for v in line.split(",")]
        except ValueError:
            raise InputError("expected numbers separated by commas", file=source, line=k) from None
        rows.append(vals)
        row_lines.append(k)
    if rate is None:
        raise InputError("missing the '# rate_hz: R' line", file=source, field="rate_hz")
    if header is None or (len(header) - 1) % 6 or len(header) < 7:
        raise InputError("missing the header '#f [Hz],<regime>_gx,...,<regime>_az' (six columns per regime)",
                         file=source)
    regimes = []
    for j in range(1, len(header), 6):
        names = header[j:j + 6]
        reg = names[0].rsplit("_", 1)[0]
        if names != [f"{reg}_{a}" for a in VIBRATION_AXES]:
            raise InputError(f"columns {names} are not <regime>_gx ... <regime>_az", file=source, field=names[0])
        regimes.append(reg)
    for vals, k in zip(rows, row_lines):
        if len(vals) != len(header):
            raise InputError(f"expected {len(header)} values, got {len(vals)}", file=source, line=k)
    if len(rows) < 2:
        raise InputError("a vibration spectrum needs at least two frequency rows", file=source)
    a = np.array(rows)
    try:
        return VibrationSpectrum(a[:, 0], {r: a[:, 1 + 6 * i:7 + 6 * i] for i, r in enumerate(regimes)}, rate, source)
    except ConfigError as e:
        raise InputError(str(e), file=source) from None


def write_vibration_spectrum(path: str | Path, spectrum: VibrationSpectrum, comments: list[str] = ()) -> None:
    """Write ``spectrum`` in the format :func:`load_vibration_spectrum` reads (``comments``: ``#`` lines first)."""
    lines = [f"# {c}" for c in comments] + [f"# rate_hz: {spectrum.rate_hz:g}"]
    lines.append("#f [Hz]," + ",".join(f"{r}_{a}" for r in spectrum.regimes for a in VIBRATION_AXES))
    for i, f in enumerate(spectrum.freq_hz):
        vals = np.concatenate([spectrum.density[r][i] for r in spectrum.regimes])
        lines.append(f"{f:g}," + ",".join(f"{v:.4e}" for v in vals))
    Path(path).write_text("\n".join(lines) + "\n")
