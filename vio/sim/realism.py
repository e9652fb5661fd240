"""What ``--realism ideal`` and ``--realism real`` mean, the vibration schedule and the sensor rigs.

``ideal`` is the datasheet world: IMU with white noise, bias random walk and random initial biases, tracks
with white pixel noise. ``real`` adds what recorded sensors show (see docs/simulator.md):

* IMU: the lecture's full error model (``imu_model="full"``: + scale, misalignment, g-sensitivity) plus
  vibration with the spectrum measured on EuRoC V1_01 (:func:`vio.imu.load_vibration_spectrum`), in the
  ``ground`` regime (rotors on, standing) before the trajectory first moves and after it last moves, and
  ``flying`` in between (:func:`regime_weights`);
* features-only tracks: :meth:`vio.sim.features.TrackOptions.realistic` (20-30 tracks per frame, drift,
  jumps, bad tracks, gross outliers).

Rigs: ``euroc`` (pinhole radial-tangential 752x480 stereo, ADIS16448) and ``tumvi`` (Kannala-Brandt
equidistant fisheye 512x512 stereo, BMI160), or any calibration :func:`vio.io.calib.read_calibration` reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import ConfigError

REALISMS = ("ideal", "real")
RIGS = ("euroc", "tumvi")
VIBRATION_REGIMES = ("auto", "ground", "flying")


@dataclass
class VibrationOptions:
    """IMU vibration: ``model`` a bundled spectrum name (``euroc-v101``) or a table file
    (:func:`vio.imu.load_vibration_spectrum`); ``regime`` ``auto`` (ground while standing before the first
    and after the last motion, flying in between), ``ground`` or ``flying``; ``scale`` multiplies the
    amplitude; ``moving_speed_mps``: speed above which the trajectory counts as moving; ``ramp_s``: the
    change between regimes takes this long (before take-off, after landing)."""

    model: str = "euroc-v101"
    regime: str = "auto"
    scale: float = 1.0
    moving_speed_mps: float = 0.05
    ramp_s: float = 0.5

    def check(self) -> None:
        if self.regime not in VIBRATION_REGIMES:
            raise ConfigError(f"unknown vibration regime '{self.regime}' (choose from {', '.join(VIBRATION_REGIMES)})")
        if self.scale < 0 or self.ramp_s < 0 or self.moving_speed_mps <= 0:
            raise ConfigError("vibration: scale and ramp_s must be >= 0, moving_speed_mps > 0")


def check_realism(realism: str) -> None:
    if realism not in REALISMS:
        raise ConfigError(f"unknown realism '{realism}' (choose from {', '.join(REALISMS)})")


def regime_weights(t_ns: NDArray[np.int64], speed: NDArray[np.float64], options: VibrationOptions
                   ) -> dict[str, NDArray[np.float64]]:
    """Weights ``{"ground": w_g, "flying": w_f}`` (``w_g + w_f = 1``) per IMU sample.

    ``auto``: flying from the first to the last sample faster than ``moving_speed_mps``, with linear ramps of
    ``ramp_s`` before take-off and after landing; ground elsewhere (all ground if it never moves)."""
    n = len(t_ns)
    if options.regime != "auto":
        w = np.ones(n) if options.regime == "flying" else np.zeros(n)
        return {"ground": 1.0 - w, "flying": w}
    moving = np.flatnonzero(np.asarray(speed) > options.moving_speed_mps)
    if moving.size == 0:
        return {"ground": np.ones(n), "flying": np.zeros(n)}
    t = (np.asarray(t_ns) - t_ns[0]) * 1e-9
    t_on, t_off = t[moving[0]], t[moving[-1]]
    r = max(options.ramp_s, 1e-9)
    w = np.clip(np.minimum((t - (t_on - r)) / r, ((t_off + r) - t) / r), 0.0, 1.0)
    return {"ground": 1.0 - w, "flying": w}


def rig_calibration(rig: str) -> Calibration:
    """The stereo calibration (cameras, extrinsics, IMU noise) of a rig name or calibration file/folder."""
    from importlib import resources

    if rig == "euroc":
        from vio.calib import euroc_calibration

        return euroc_calibration(stereo=True)
    from vio.io.calib import read_calibration

    if rig == "tumvi":
        base = resources.files("vio.data") / "rigs"
        with resources.as_file(base.joinpath("tumvi-512-camchain.yaml")) as chain, \
                resources.as_file(base.joinpath("tumvi-512-imu.yaml")) as imu:
            return read_calibration(chain, imu)
    if not Path(rig).exists():
        raise ConfigError(f"unknown rig '{rig}' (choose from {', '.join(RIGS)} or give a calibration file: "
                          "a Kalibr camchain.yaml or an ASL folder)")
    return read_calibration(rig)
