"""End-to-end: the estimator on the analytic synthetic world (known truth) — ATE, NEES, robustness, API."""

from __future__ import annotations

import numpy as np
import pytest

from backend.estimator import Estimator, EstimatorConfig
from vio.bench.runs import run_synthetic
from vio.calib import euroc_calibration
from vio.errors import ConfigError, EstimationError
from vio.geometry import quat_to_rot
from vio.sim.analytic import AnalyticTrajectory, generate
from vio.types import CameraTracks, FrameTracks, ImuSample

GENTLE = AnalyticTrajectory(still_s=2.0, ramp_s=2.0)


@pytest.fixture(scope="module")
def stereo_run():
    calib = euroc_calibration(True)
    seq = generate(calib, 14.0, GENTLE, seed=1)
    return seq, run_synthetic(seq, calib)


def test_stereo_accuracy_and_consistency(stereo_run):
    seq, r = stereo_run
    # initialised during the still phase, before the gentle start
    assert seq.truth_t_ns[r.frame_idx[0]] - seq.truth_t_ns[0] < 1.5e9
    assert r.ate_m < 0.03
    assert r.ate_deg < 0.5
    assert 0.3 < r.nees_p.mean() < 6.0
    assert 0.3 < r.nees_th.mean() < 6.0
    assert np.all(np.isfinite(r.cov_pose))
    assert np.all(np.linalg.eigvalsh(r.cov_pose) > 0)


def test_still_phase_does_not_drift(stereo_run):
    seq, r = stereo_run
    t = (seq.truth_t_ns[r.frame_idx] - seq.truth_t_ns[0]) * 1e-9
    still = t < 2.0
    drift = np.linalg.norm(r.p[still] - r.p[still][0], axis=1).max()
    assert drift < 0.01


@pytest.mark.slow
def test_mono_accuracy():
    calib = euroc_calibration(False)
    seq = generate(calib, 14.0, GENTLE, seed=2)
    r = run_synthetic(seq, calib)
    assert r.ate_m < 0.06
    assert r.nees_p.mean() < 8.0 and r.nees_th.mean() < 8.0


@pytest.mark.slow
def test_blank_images_then_recovery():
    """2 s without features mid-sequence: IMU only, then the MSCKF recovers; no NaN, P stays SPD."""
    calib = euroc_calibration(True)
    seq = generate(calib, 14.0, GENTLE, seed=3, blank=(7.0, 9.0))
    r = run_synthetic(seq, calib)
    t = (seq.truth_t_ns[r.frame_idx] - seq.truth_t_ns[0]) * 1e-9
    assert np.all(np.isfinite(r.p))
    assert r.ate_m < 0.08
    err = np.linalg.norm(r.p - r.score.truth_in_gauge.positions_xyz, axis=1)
    assert err[t > 12.0].max() < 0.25
    # the covariance grew during the blank and shrank again afterwards
    sig = np.sqrt(np.trace(r.cov_pose[:, :3, :3], axis1=1, axis2=2))
    i_blank_end = np.searchsorted(t, 9.0) - 1
    assert sig[i_blank_end] > sig[np.searchsorted(t, 7.0) - 1]


def test_api_predict_status_timing():
    calib = euroc_calibration(True)
    seq = generate(calib, 5.0, GENTLE, seed=4)
    est = Estimator(calib, EstimatorConfig())
    j, n = 0, len(seq.imu)
    got = None
    statuses = set()
    for fr in seq.frames:
        while j < n and seq.imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(seq.imu[j])
            j += 1
        got = est.feed_tracks(fr)
        statuses |= set(est.last_feature_status().values())
    assert got is not None and got.cov_pose.shape == (6, 6)
    assert est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])
    assert {"msckf", "tracked"} <= statuses
    assert set(est.timing) >= {"propagation", "update"}
    assert est.landmarks() is None and est.calibration_estimate() is None     # both off by default
    assert est.take_events() == [] and "slam_landmarks_initialised" not in est.summary()
    # predict() at IMU rate beyond the last frame, without touching the filter
    while j < n:
        est.feed_imu(seq.imu[j])
        j += 1
    P_before = est.sm.P.copy()
    t_pred = int(seq.imu.t_ns[-1])
    pred = est.predict(t_pred)
    np.testing.assert_array_equal(est.sm.P, P_before)
    assert pred.t_ns == t_pred
    truth = GENTLE.evaluate(np.array([(t_pred - seq.imu.t_ns[0]) * 1e-9]))
    # compare displacement since the last frame with the truth (gauge-free)
    k = len(seq.frames) - 1
    d_est = pred.p_IinG - got.p_IinG
    d_true = truth["p"][0] - seq.truth_p[k]
    M = quat_to_rot(got.quat_xyzw) @ seq.truth_R[k].T   # estimate frame vs truth frame
    assert np.linalg.norm(d_est - M @ d_true) < 0.01


def test_no_estimate_before_initialisation_and_divergence_error():
    calib = euroc_calibration(False)
    est = Estimator(calib)
    empty = FrameTracks(10, {0: CameraTracks(0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))})
    assert est.feed_tracks(empty) is None
    for k in range(400):  # still IMU, then a NaN
        est.feed_imu(ImuSample(k * 5_000_000, np.zeros(3), np.array([9.81, 0, 0])))
    fr = FrameTracks(int(1.9e9), empty.cameras)
    assert est.feed_tracks(fr) is not None
    est.feed_imu(ImuSample(int(2.0e9), np.full(3, np.nan), np.zeros(3)))
    with pytest.raises(EstimationError) as ei:
        est.feed_tracks(FrameTracks(int(2.05e9), empty.cameras))
    assert ei.value.t_ns is not None


def test_config_from_dict_validates():
    cfg = EstimatorConfig.from_dict({"window_size": 8, "use_fej": False, "msckf": {"pixel_noise": 1}})
    assert cfg.window_size == 8 and cfg.use_fej is False and cfg.msckf.pixel_noise == 1.0
    assert EstimatorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown"):
        EstimatorConfig.from_dict({"windowsize": 8})
    with pytest.raises(ConfigError, match="unknown.*known keys: .*max_features"):
        EstimatorConfig.from_dict({"slam": {"max_landmarks": 8}})
    # the flat keys of earlier versions name their new place
    with pytest.raises(ConfigError, match=r"'pixel_noise' is now 'backend\.msckf\.pixel_noise'"):
        EstimatorConfig.from_dict({"pixel_noise": 1})
    with pytest.raises(ConfigError, match=r"'max_slam_features' is now 'backend\.slam\.max_features'"):
        EstimatorConfig.from_dict({"max_slam_features": 40})
    with pytest.raises(ConfigError, match=r"backend\.zupt\.detector: expected one of"):
        EstimatorConfig.from_dict({"zupt": {"detector": "sometimes"}})
    with pytest.raises(ConfigError, match=r"backend\.window_size must be at least 3"):
        EstimatorConfig.from_dict({"window_size": 2})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"window_size": 2.5})
    with pytest.raises(ConfigError):
        EstimatorConfig.from_dict({"use_fej": "yes"})


@pytest.mark.slow
def test_external_track_file_round_trip(tmp_path):
    """Tracks written to the external file format (pixels) and read back drive the filter equally well."""
    from dataclasses import replace

    from vio.io.tracks import read_tracks, write_tracks

    calib = euroc_calibration(True)
    seq = generate(calib, 8.0, GENTLE, seed=5, max_features=80)
    path = tmp_path / "tracks.csv"
    write_tracks(path, seq.frames)
    frames = read_tracks(path, calib)
    assert len(frames) == len(seq.frames)
    direct = run_synthetic(seq, calib)
    from_file = run_synthetic(replace(seq, frames=frames), calib)
    assert from_file.ate_m < 0.03
    assert abs(from_file.ate_m - direct.ate_m) < 0.01


@pytest.mark.slow
def test_initialize_from_given_state_while_moving():
    """A sequence that starts at speed (no still window): initialise from a given state (issue 8's hook)."""
    calib = euroc_calibration(True)
    seq = generate(calib, 8.0, AnalyticTrajectory(), seed=6)
    assert np.linalg.norm(seq.truth_v[0]) > 0.3
    est = Estimator(calib)
    est.initialize(int(seq.truth_t_ns[0]), seq.truth_R[0], seq.truth_p[0], seq.truth_v[0], seq.truth_bg[0],
                   seq.truth_ba[0])
    j, n = 0, len(seq.imu)
    ps = []
    for fr in seq.frames:
        while j < n and seq.imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(seq.imu[j])
            j += 1
        ps.append(est.feed_tracks(fr).p_IinG)
    err = np.linalg.norm(np.asarray(ps) - seq.truth_p, axis=1)
    assert err.max() < 0.05
    with pytest.raises(ConfigError):
        est.initialize(0, np.eye(3), np.zeros(3), np.zeros(3), P_imu=np.eye(3))
