"""Stillness detection and static initialisation on real and vibrating IMU data (backend/init.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import shared_path

from backend.config import InitConfig
from backend.init import identify_noise, motion_ratio, static_initialize, still_test
from vio.imu import GRAVITY, load_vibration_spectrum, synthesize_vibration

RATE = 200.0
CFG = InitConfig()


def _recorded_v101() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = np.loadtxt(shared_path("euroc", "V1_01_easy_micro", "mav0", "imu0", "data.csv"), delimiter=",",
                   comments="#")
    return (d[:, 0] - d[0, 0]) * 1e-9, d[:, 1:4], d[:, 4:7]


def _window(t, w, a, t0, length=1.0):
    m = (t >= t0) & (t < t0 + length)
    return w[m], a[m]


@pytest.mark.parametrize("t0", [0.0, 1.0, 2.0, 3.0, 3.7])
def test_recorded_mav_standing_with_rotors_on_is_still(t0):
    """EuRoC V1_01 stands on the ground for ~4.5 s with its rotors on: 0.2-1.1 m/s² of vibration (far above
    the 0.028 m/s² per sample of the datasheet), yet still."""
    t, w, a = _recorded_v101()
    gw, ga = _window(t, w, a, t0)
    assert ga.std(axis=0).max() > 0.15          # the old absolute threshold refused these windows
    test = still_test(gw, ga, RATE, CFG)
    assert test.still, test
    assert test.motion_ratio < 1.5


@pytest.mark.parametrize("t0", [5.0, 6.0, 10.0, 20.0, 40.0, 80.0, 120.0])
def test_recorded_mav_in_flight_is_moving(t0):
    t, w, a = _recorded_v101()
    test = still_test(*_window(t, w, a, t0), RATE, CFG)
    assert not test.still and test.reason == "imu_motion" and test.motion_ratio > 2 * CFG.max_motion_ratio


def _rest(rng, n, vibration: bool, tilt_deg: float = 10.0):
    """Readings at rest (gravity tilted), datasheet white noise, optionally the recorded MAV's vibration."""
    tilt = np.radians(tilt_deg)
    f = np.array([GRAVITY * np.sin(tilt), 0.0, GRAVITY * np.cos(tilt)])
    w = np.array([0.01, -0.02, 0.005]) + rng.normal(0, 1.6968e-04 * np.sqrt(RATE), (n, 3))
    a = f + rng.normal(0, 2.0e-3 * np.sqrt(RATE), (n, 3))
    if vibration:
        v = synthesize_vibration(load_vibration_spectrum(), n, RATE, rng, regime="ground")
        w, a = w + v[:, :3], a + v[:, 3:]
    return w, a


def test_vibrating_synthetic_stand_still_is_still_and_gentle_motion_is_not(rng):
    n = int(RATE)
    w, a = _rest(rng, n, vibration=True)
    assert a.std(axis=0).max() > 0.15
    assert still_test(w, a, RATE, CFG).still
    # the same vibration on a gentle motion: 0.3 m/s² at 1 Hz along x, a slow 3 deg/s turn
    t = np.arange(n) / RATE
    moving_a = a + np.outer(0.3 * np.sin(2 * np.pi * t), [1.0, 0.0, 0.0])
    moving_w = w + np.outer(np.radians(3.0) * np.sin(np.pi * t), [0.0, 0.0, 1.0])
    test = still_test(moving_w, moving_a, RATE, CFG)
    assert not test.still and test.reason == "imu_motion"


def test_quiet_sensor_sees_millimetre_motion_but_it_is_still_enough(rng):
    """Datasheet noise only: a device at rest that moves by a millimetre scatters the chunk means far above the
    sensor's own noise (ratio >> 1) but below the floors, so it counts as still."""
    n = int(RATE)
    w, a = _rest(rng, n, vibration=False)
    t = np.arange(n) / RATE
    a = a + np.outer(0.04 * np.sin(2 * np.pi * 1.5 * t), [1.0, 1.0, 0.0])   # 0.5 mm amplitude
    assert motion_ratio(w, a, int(CFG.chunk_s * RATE)) > CFG.max_motion_ratio
    assert still_test(w, a, RATE, CFG).still


def test_image_motion_overrides_a_still_imu(rng):
    w, a = _rest(rng, int(RATE), vibration=True)
    assert still_test(w, a, RATE, CFG, disparity_px=0.6).still
    test = still_test(w, a, RATE, CFG, disparity_px=8.0)   # e.g. a constant rotation taken for a gyro bias
    assert not test.still and test.reason == "disparity"
    assert still_test(w, a, RATE, CFG, disparity_px=math.inf).reason == "disparity"
    assert still_test(w[:5], a[:5], RATE, CFG).reason == "short"


def test_identify_noise_recovers_white_noise_densities(rng):
    n = int(20 * RATE)
    Ng, Na = 3e-3, 4e-2
    w = rng.normal(0, Ng * np.sqrt(RATE), (n, 3))
    a = rng.normal(0, Na * np.sqrt(RATE), (n, 3)) + [0.0, 0.0, GRAVITY]
    g, ac = identify_noise(w, a, RATE, 0.1)
    assert g == pytest.approx(Ng, rel=0.08) and ac == pytest.approx(Na, rel=0.08)


def test_static_initialisation_on_the_recorded_mav():
    t, w, a = _recorded_v101()
    gw, ga = _window(t, w, a, 1.0)
    init, test = static_initialize(gw, ga, RATE, CFG, disparity_px=0.7)
    assert init is not None and test.still
    # gravity along +z of G; the gyro bias is the mean reading (ground truth: -0.0022, 0.0215, 0.0770 rad/s)
    np.testing.assert_allclose(init.R_GI @ ga.mean(axis=0) / np.linalg.norm(ga.mean(axis=0)), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(init.bg, [-0.0022, 0.0215, 0.0770], atol=0.003)
    # the noise read off the window: the vibration is several times the datasheet (0.00017 / 0.002)
    assert 3 < init.gyro_noise / 1.6968e-04 < 30 and 3 < init.accel_noise / 2.0e-3 < 30
    moving, test = static_initialize(*_window(t, w, a, 10.0), RATE, CFG)
    assert moving is None and test.reason == "imu_motion"
