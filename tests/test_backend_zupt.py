"""Zero-velocity update (backend/zupt.py): Jacobians, null space, the stop-and-go world, drift over a 10 s stop."""

from __future__ import annotations

import numpy as np
import pytest

from backend.estimator import EstimatorConfig
from backend.state import ImuState, PoseClone
from backend.zupt import imu_zero_motion_residual, zero_motion_pose_residual
from vio.bench.zupt import run_stop_and_go
from vio.calib import euroc_calibration
from vio.errors import ConfigError
from vio.geometry import numerical_jacobian, so3_exp
from vio.imu import G_VEC, ImuNoise
from vio.sim.analytic import AnalyticTrajectory, StopAndGoTrajectory, generate

# short run: 2 s still, 2 s start, stop ending at 7 s, 10 s standstill, restart, moving until 19.5 s
TRAJ = StopAndGoTrajectory(still_s=2.0, ramp_s=2.0, stop_at_s=7.0, stop_s=10.0, stop_ramp_s=1.5)
DURATION = 19.5


def _imu_state(rng: np.random.Generator) -> ImuState:
    s = ImuState(0, so3_exp(rng.normal(0, 0.5, 3)), rng.normal(0, 1, 3), rng.normal(0, 0.1, 3),
                 rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3))
    return s


def _perturbed(s: ImuState, dx: np.ndarray) -> ImuState:
    out = s.copy()
    out.apply(dx)
    out.R_fej = s.R_fej
    return out


def test_imu_residual_jacobian_matches_numerical():
    rng = np.random.default_rng(3)
    s = _imu_state(rng)
    gyro = s.bg + rng.normal(0, 1e-3, (10, 3))
    accel = -s.R.T @ G_VEC + s.ba + rng.normal(0, 0.02, (10, 3))
    noise = ImuNoise()
    H, r, R = imu_zero_motion_residual(gyro, accel, s, noise, G_VEC, use_fej=False)

    def h(dx):
        return imu_zero_motion_residual(gyro, accel, _perturbed(s, dx), noise, G_VEC, use_fej=False)[1]

    np.testing.assert_allclose(H, numerical_jacobian(h, np.zeros(15)), atol=1e-6)
    d = noise.discrete()
    np.testing.assert_allclose(R[:3], d["gyro_noise"] ** 2 / 10)
    np.testing.assert_allclose(R[3:], d["accel_noise"] ** 2 / 10)
    # still device, true state: the residual is noise-sized
    assert np.all(np.abs(r[3:]) < 5 * np.sqrt(R[3:]))


def test_pose_hold_jacobian_and_null_space():
    rng = np.random.default_rng(4)
    Ra = so3_exp(rng.normal(0, 0.5, 3))
    a = PoseClone(0, Ra, rng.normal(0, 1, 3), Ra, rng.normal(0, 1, 3))
    Rb = Ra @ so3_exp(rng.normal(0, 0.2, 3))
    b = PoseClone(1, Rb, a.p + rng.normal(0, 0.1, 3), Rb, a.p + 0.05)

    def h(dx):
        a2 = PoseClone(0, a.R @ so3_exp(dx[0:3]), a.p + dx[3:6], a.R_fej, a.p_fej)
        b2 = PoseClone(1, b.R @ so3_exp(dx[6:9]), b.p + dx[9:12], b.R_fej, b.p_fej)
        return -zero_motion_pose_residual(a2, b2, use_fej=False)[1]

    H, _ = zero_motion_pose_residual(a, b, use_fej=False)
    np.testing.assert_allclose(H, numerical_jacobian(h, np.zeros(12)), atol=1e-6)
    # unobservable directions: a global translation, and a global yaw (δθ_i = R_iᵀ e_z) on the rotation rows
    Hf, _ = zero_motion_pose_residual(a, b, use_fej=True)
    N_pos = np.vstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 3)), np.eye(3)])
    np.testing.assert_allclose(Hf @ N_pos, 0.0, atol=1e-12)
    ez = np.array([0.0, 0.0, 1.0])
    n_yaw = np.r_[a.R_fej.T @ ez, np.zeros(3), b.R_fej.T @ ez, np.zeros(3)]
    np.testing.assert_allclose((Hf @ n_yaw)[:3], 0.0, atol=1e-12)


def test_imu_residual_keeps_yaw_unobservable():
    rng = np.random.default_rng(5)
    s = _imu_state(rng)
    H, _, _ = imu_zero_motion_residual(np.zeros((5, 3)), np.zeros((5, 3)), s, ImuNoise(), G_VEC, use_fej=True)
    n_yaw = np.zeros(15)
    n_yaw[0:3] = s.R_fej.T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(H @ n_yaw, 0.0, atol=1e-12)


def test_stop_and_go_trajectory_is_exactly_still_and_smooth():
    t = np.linspace(0.0, DURATION, 39001)
    e = TRAJ.evaluate(t)
    t1, t2 = TRAJ.stop_interval_s
    still = (t >= t1) & (t <= t2)
    assert np.all(e["v"][still] == 0.0) and np.all(e["a"][still] == 0.0) and np.all(e["w"][still] == 0.0)
    assert np.ptp(e["p"][still], axis=0).max() == 0.0
    moving = (t > 4.0) & (t < t1 - 1.5)
    assert np.linalg.norm(e["v"][moving], axis=1).min() > 0.3
    dt = t[1] - t[0]
    inner = slice(1, -1)
    np.testing.assert_allclose(np.gradient(e["p"], dt, axis=0)[inner], e["v"][inner], atol=1e-6)
    np.testing.assert_allclose(np.gradient(e["v"], dt, axis=0)[inner], e["a"][inner], atol=1e-5)
    # identical to the parent class before the stop begins
    before = t < t1 - 1.5
    base = AnalyticTrajectory(still_s=2.0, ramp_s=2.0).evaluate(t[before])
    np.testing.assert_array_equal(base["p"], e["p"][before])
    with pytest.raises(ConfigError):
        StopAndGoTrajectory(still_s=2.0, ramp_s=2.0, stop_at_s=4.5, stop_ramp_s=1.5)


@pytest.fixture(scope="module")
def mono_runs():
    calib = euroc_calibration(False)
    seq = generate(calib, DURATION, TRAJ, seed=0)
    on = run_stop_and_go(seq, TRAJ, calib, EstimatorConfig())
    off = run_stop_and_go(seq, TRAJ, calib, EstimatorConfig().with_changes({"zupt.enabled": False}))
    return on, off


def test_mono_stop_drift_below_1cm_with_zupt_and_large_without(mono_runs):
    on, off = mono_runs
    assert on.drift_max_m < 0.01, on.drift_max_m
    assert on.err_end_m < on.err_start_m + 0.01
    assert off.drift_m > 0.05, off.drift_m            # without ZUPT a mono filter drifts away while still
    assert on.missed <= 2 and on.n_still == 201
    assert on.latency_on_s <= 0.05 and on.latency_off_s <= 0.3
    assert on.false_pos_fast == 0                     # never flagged while moving faster than 1 cm/s
    assert on.spd and off.spd
    assert 0.2 < on.nees_p_stop < 8.0 and 0.2 < on.nees_th_stop < 8.0
    assert on.ate_m < 0.03


def test_stereo_stop_drift_below_1cm():
    calib = euroc_calibration(True)
    seq = generate(calib, DURATION, TRAJ, seed=0)
    r = run_stop_and_go(seq, TRAJ, calib, EstimatorConfig())
    assert r.drift_max_m < 0.01, r.drift_max_m
    assert r.false_pos_fast == 0 and r.missed <= 2
    assert r.spd
    assert r.ate_m < 0.02


def test_no_zupt_while_moving_slowly():
    """A slow wander (≈ 3–5 cm/s, accelerations ≤ 0.05 m/s²) after a still start: never flagged as still."""
    calib = euroc_calibration(False)
    slow = AnalyticTrajectory(amp=np.array([0.05, 0.06, 0.02]), rot_amp=np.array([0.02, 0.01, 0.01]),
                              still_s=2.0, ramp_s=1.0)
    seq = generate(calib, 8.0, slow, seed=1)
    r = run_stop_and_go(seq, slow, calib, EstimatorConfig())
    t_move = r.t_s > 3.0
    speed = r.truth_speed[t_move]
    assert speed.min() > 0.01 and speed.max() < 0.08
    assert not np.any(r.flagged[t_move])


def test_clones_do_not_pile_up_and_window_keeps_pre_stop_clones():
    from backend.estimator import Estimator

    calib = euroc_calibration(False)
    seq = generate(calib, 10.0, TRAJ, seed=2)
    est = Estimator(calib, EstimatorConfig().with_changes({"window_size": 8}))
    j = 0
    t1 = TRAJ.stop_interval_s[0]
    for fr in seq.frames:
        while j < len(seq.imu) and seq.imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(seq.imu[j])
            j += 1
        est.feed_tracks(fr)
    assert est.zupt_active
    times = (np.array(list(est.sm.clones)) - seq.imu.t_ns[0]) * 1e-9
    assert len(times) <= 8
    assert np.sum(times > t1 + 0.2) == 1           # one clone from the standstill (the newest)
    assert est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])


def test_config_validation():
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"zupt.detector": "sometimes"}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"zupt.sigma_hold_p": 0.0}).validate()
    EstimatorConfig().with_changes({"zupt.detector": "either", "zupt.imu_test": "statistic"}).validate()
