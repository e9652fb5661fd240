"""Aiding updates: Jacobians, position fixes and ranges on simulated data (error shrinks, NEES sane, outliers
rejected), late measurements applied at their own time, configuration."""

from __future__ import annotations

import numpy as np
import pytest

from backend.aiding import (
    AidedEstimator,
    AidingConfig,
    PathPolyline,
    antenna_model,
    body_velocity_model,
    range_model,
    trilaterate,
)
from backend.estimator import EstimatorConfig
from vio.errors import ConfigError, EstimationError
from vio.geometry import numerical_jacobian, quat_to_rot, so3_exp, so3_log, yaw_of
from vio.io.aiding import PositionFix, RangeMeasurement, by_arrival
from vio.motion.interpolation import interpolate
from vio.sim import SimConfig, make_sequence_in_memory
from vio.sim.aiding import GnssSimOptions, UwbSimOptions, default_anchors, simulate_gnss, simulate_ranges
from vio.types import CameraTracks, FrameTracks

RNG = np.random.default_rng(7)
EMPTY = {0: CameraTracks(0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))}


def _rplus(R, d):
    return R @ so3_exp(d)


def _rminus(a, b):
    return so3_log(b.T @ a)


# ------------------------------------------------------------------------------------------------
# Jacobians against numerical differentiation
def test_antenna_and_range_jacobians():
    R = so3_exp(RNG.normal(size=3))
    p = RNG.normal(size=3) * 3
    lever = np.array([0.3, -0.2, 0.5])
    anchor = np.array([5.0, -2.0, 3.0])
    h, H_th, H_p = antenna_model(R, p, lever)
    np.testing.assert_allclose(h, p + R @ lever)
    np.testing.assert_allclose(H_th, numerical_jacobian(lambda X: antenna_model(X, p, lever)[0], R,
                                                        plus=_rplus), atol=1e-7)
    np.testing.assert_allclose(H_p, numerical_jacobian(lambda x: antenna_model(R, x, lever)[0], p), atol=1e-7)
    r, J_th, J_p = range_model(R, p, lever, anchor)
    assert r == pytest.approx(np.linalg.norm(p + R @ lever - anchor))
    np.testing.assert_allclose(J_th, numerical_jacobian(lambda X: np.array([range_model(X, p, lever, anchor)[0]]),
                                                        R, plus=_rplus), atol=1e-7)
    np.testing.assert_allclose(J_p, numerical_jacobian(lambda x: np.array([range_model(R, x, lever, anchor)[0]]), p),
                               atol=1e-7)


def test_body_velocity_jacobian():
    R = so3_exp(RNG.normal(size=3))
    v = RNG.normal(size=3)
    R_IV = so3_exp([0.1, -0.2, 0.3])
    h, H_th, H_v = body_velocity_model(R, v, R_IV)
    np.testing.assert_allclose(h, R_IV.T @ R.T @ v)
    np.testing.assert_allclose(H_th, numerical_jacobian(lambda X: body_velocity_model(X, v, R_IV)[0], R,
                                                        plus=_rplus), atol=1e-7)
    np.testing.assert_allclose(H_v, numerical_jacobian(lambda x: body_velocity_model(R, x, R_IV)[0], v), atol=1e-7)


def test_path_residual_jacobian_and_branch_window():
    # an L-shaped path, the point near the corner's first leg
    path = PathPolyline(np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]]))
    p = np.array([4.0, 0.7, 0.3])
    h, N, s = path.residual(p)
    np.testing.assert_allclose(h, [0.7, 0.3], atol=1e-12)
    assert s == pytest.approx(4.0)
    np.testing.assert_allclose(N, numerical_jacobian(lambda x: path.residual(x)[0], p), atol=1e-7)
    # a figure eight crosses itself: the arc-length window keeps the match on the current branch
    th = np.linspace(0, 2 * np.pi, 400)
    eight = PathPolyline(np.stack([4 * np.sin(th), 2 * np.sin(2 * th), np.zeros_like(th)], -1))
    q = np.array([0.05, 0.0, 0.0])                      # at the crossing
    _, _, t_first, s_first = eight.closest(q, hint_s=0.3, window_m=1.0)
    _, _, t_second, s_second = eight.closest(q, hint_s=eight.length / 2, window_m=1.0)
    assert s_first < 1.0 < eight.length / 2 - 1.0 < s_second
    assert abs(t_first @ t_second) < 0.9                # different tangents: different branches


def test_trilaterate():
    anchors = np.array([[0.0, 0, 0.3], [10, 0, 3], [10, 10, 0.3], [0, 10, 3], [5, -3, 2]])
    x = np.array([3.0, 4.0, 1.2])
    r = np.linalg.norm(anchors - x, axis=1)
    np.testing.assert_allclose(trilaterate(anchors, r, x0=[5, 5, 1]), x, atol=1e-6)
    with pytest.raises(EstimationError):
        trilaterate(anchors[:2], r[:2])


def test_config_from_dict_and_validation():
    cfg = AidingConfig.from_dict({"gnss_lever_arm": [0.1, 0, 0.2], "gate_prob": 0.99, "nonholonomic": True,
                                  "planar_height": 0.5, "timing": "arrival", "constraint_every": 2})
    assert cfg.gnss_lever_arm == (0.1, 0.0, 0.2) and cfg.planar_height == 0.5 and cfg.timing == "arrival"
    assert AidingConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown"):
        AidingConfig.from_dict({"gnss_leverarm": [0, 0, 0]})
    with pytest.raises(ConfigError):
        AidingConfig.from_dict({"gate_prob": 1.5})
    with pytest.raises(ConfigError):
        AidingConfig.from_dict({"timing": "later"})
    with pytest.raises(ConfigError):
        AidingConfig.from_dict({"nonholonomic": 1})
    with pytest.raises(ConfigError):
        AidingConfig.from_dict({"uwb_lever_arm": [0, 0]})


# ------------------------------------------------------------------------------------------------
# on simulated data: IMU-only propagation (no tracks) drifts; aiding pulls it back
@pytest.fixture(scope="module")
def seq():
    return make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=20.0, static_s=2.0, stereo=False,
                                             seed=3))


def run(res, meas, aiding: AidingConfig | None = None, anchors=None, frame_dt_ns: int = 100_000_000,
        sigma_yaw_deg: float = 2.0, sigma_p: float = 0.5):
    """IMU + empty frames (no visual updates) + measurements fed in arrival order; per-frame error, NEES."""
    gt = res.groundtruth
    est = AidedEstimator(res.calibration, EstimatorConfig().with_changes(
        {"zupt.enabled": False}), aiding or AidingConfig(), anchors=anchors)
    est.set_initial_pose(quat_to_rot(gt.quat_xyzw[0]), gt.positions_xyz[0], np.radians(sigma_yaw_deg), sigma_p)
    meas = by_arrival(meas)
    imu = res.imu
    j = mi = 0
    t_out, err, nees = [], [], []
    for t in range(int(gt.t_ns[0]), int(gt.t_ns[-1]), frame_dt_ns):
        while j < len(imu) and imu.t_ns[j] <= t:
            est.feed_imu(imu[j])
            j += 1
        while mi < len(meas) and meas[mi].arrival <= t:
            m = meas[mi]
            est.feed_aiding(m)
            mi += 1
        e = est.feed_tracks(FrameTracks(t, EMPTY))
        if e is not None:
            d = e.p_IinG - interpolate(gt, [e.t_ns]).positions_xyz[0]
            t_out.append((t - gt.t_ns[0]) * 1e-9)
            err.append(np.linalg.norm(d))
            nees.append(d @ np.linalg.solve(e.cov_pose[:3, :3], d))
    return np.array(t_out), np.array(err), np.array(nees), est


@pytest.fixture(scope="module")
def imu_only(seq):
    return run(seq, [])


def test_imu_only_drifts(imu_only):
    t, err, nees, _ = imu_only
    assert err[-1] > 2.0                       # the drifting baseline of the tests below
    assert np.mean(nees[t > 5]) < 10           # and its covariance grows with it


def test_position_fixes_bound_the_error_and_reject_outliers(seq, imu_only):
    opts = GnssSimOptions(rate_hz=2.0, sigma_xy=0.3, sigma_z=0.5, outlier_prob=0.1, outlier_sigma=20.0, start_s=2.5)
    fixes, out = simulate_gnss(seq.groundtruth, opts, seed=1)
    assert out.sum() >= 2
    t, err, nees, est = run(seq, fixes)
    late = t > 8
    assert err[late].max() < 1.0 < imu_only[1][late].max()
    assert err[-1] < 0.1 * imu_only[1][-1]
    assert 0.5 < nees[late].mean() < 8.0       # 3 dof: consistent
    status = {t_ns: s for kind, t_ns, s in est.decisions}
    big = [f.t_ns for f, o in zip(fixes, out) if o and np.linalg.norm(
        f.p_G - interpolate(seq.groundtruth, [f.t_ns]).positions_xyz[0]) > 3.0]
    assert big and all(status[t_ns] == "rejected" for t_ns in big)
    n_inl = len(fixes) - int(out.sum())
    false_rej = est.aiding_stats["fix"]["rejected"] - int(out.sum())
    assert false_rej <= max(3, 0.15 * n_inl)
    # without the gate the outliers get in and the error is larger
    _, err_nogate, _, est2 = run(seq, fixes, AidingConfig(gating=False))
    assert est2.aiding_stats["fix"]["rejected"] == 0
    assert np.sqrt(np.mean(err_nogate[late] ** 2)) > 1.5 * np.sqrt(np.mean(err[late] ** 2))


def test_lever_arm_is_modelled(seq):
    lever = (0.0, 0.0, 0.8)
    opts = GnssSimOptions(rate_hz=2.0, sigma_xy=0.05, sigma_z=0.05, lever_arm=lever, start_s=2.5)
    fixes, _ = simulate_gnss(seq.groundtruth, opts, seed=2)
    t, err_ok, _, _ = run(seq, fixes, AidingConfig(gnss_lever_arm=lever))
    _, err_no, _, _ = run(seq, fixes, AidingConfig(gating=False))
    assert err_ok[t > 8].mean() < 0.5 * err_no[t > 8].mean()


def test_ranges_bound_the_error_and_reject_nlos(seq, imu_only):
    anchors = default_anchors(seq.groundtruth.positions_xyz)
    opts = UwbSimOptions(rate_hz=10.0, sigma=0.1, outlier_prob=0.1, outlier_bias_m=(2.0, 6.0), start_s=2.5)
    ranges, out = simulate_ranges(seq.groundtruth, anchors, opts, seed=1)
    t, err, nees, est = run(seq, ranges, anchors=anchors)
    late = t > 8
    assert err[late].max() < 0.5
    assert err[-1] < 0.05 * imu_only[1][-1]
    assert 0.3 < nees[late].mean() < 8.0
    status = {(t_ns): s for kind, t_ns, s in est.decisions}
    nlos = [m.t_ns for m, o in zip(ranges, out) if o and m.t_ns > seq.groundtruth.t_ns[0] + 5e9]
    rejected = np.mean([status[t_ns] == "rejected" for t_ns in nlos])
    assert rejected > 0.9
    with pytest.raises(EstimationError, match="unknown anchor"):
        est.feed_range(RangeMeasurement(int(seq.groundtruth.t_ns[-1]), 99, 1.0, 0.1))


def test_late_fixes_at_their_own_time_beat_applying_at_arrival(seq):
    opts = GnssSimOptions(rate_hz=5.0, sigma_xy=0.03, sigma_z=0.03, latency_s=0.45, latency_jitter_s=0.05, start_s=2.5)
    fixes, _ = simulate_gnss(seq.groundtruth, opts, seed=4)
    t, err_own, nees_own, est = run(seq, fixes)
    _, err_arr, _, est_arr = run(seq, fixes, AidingConfig(timing="arrival", gating=False))
    late = t > 8
    assert est.aiding_stats["fix"]["used"] >= 0.85 * len(fixes)
    rms_own = np.sqrt(np.mean(err_own[late] ** 2))
    rms_arr = np.sqrt(np.mean(err_arr[late] ** 2))
    assert rms_own < 0.15 < rms_arr
    assert rms_own < 0.3 * rms_arr
    assert nees_own[late].mean() < 8.0


def test_too_old_and_pending(seq):
    # latency beyond the clone window (11 clones at 10 Hz ≈ 1 s): dropped and counted
    opts = GnssSimOptions(rate_hz=1.0, latency_s=1.5, start_s=2.5)
    fixes, _ = simulate_gnss(seq.groundtruth, opts, seed=5)
    _, _, _, est = run(seq, fixes)
    assert est.aiding_stats["fix"]["too_old"] >= len(fixes) - 3
    assert est.aiding_stats["fix"]["used"] == 0
    # a fix newer than the newest clone waits for the next frame
    t_new = est.sm.imu.t_ns + 30_000_000
    f = PositionFix(t_new, est.sm.imu.p.copy(), np.eye(3) * 0.01)
    assert est.feed_position_fix(f) == "pending" and est.pending == 1
    # one inside the window is applied at once
    t_in = next(iter(est.sm.clones)) + 20_000_000
    g = interpolate(seq.groundtruth, [t_in]).positions_xyz[0]
    assert est.feed_position_fix(PositionFix(t_in, g, np.eye(3) * 0.25)) in ("used", "rejected")
    assert est.pending == 1


def test_set_initial_pose_aligns_state_and_prior(seq):
    gt = seq.groundtruth
    est = AidedEstimator(seq.calibration, EstimatorConfig().with_changes({"zupt.enabled": False}))
    R_true = quat_to_rot(gt.quat_xyzw[0])
    est.set_initial_pose(R_true, gt.positions_xyz[0] + [1.0, -2.0, 0.5], np.radians(3.0), 0.7)
    imu = seq.imu
    j = 0
    e = None
    for t in range(int(gt.t_ns[0]), int(gt.t_ns[0] + 1.6e9), 100_000_000):
        while j < len(imu) and imu.t_ns[j] <= t:
            est.feed_imu(imu[j])
            j += 1
        e = est.feed_tracks(FrameTracks(t, EMPTY)) or e
    assert e is not None
    np.testing.assert_allclose(e.p_IinG, gt.positions_xyz[0] + [1.0, -2.0, 0.5], atol=0.01)  # + IMU drift
    R_est = quat_to_rot(e.quat_xyzw)
    dyaw = np.degrees(yaw_of(R_est @ R_true.T))
    assert abs(dyaw) < 0.5                                     # heading taken from the given pose
    assert np.degrees(np.arccos(np.clip((R_est @ R_true.T)[2, 2], -1, 1))) < 1.0   # tilt from gravity
    np.testing.assert_allclose(np.sqrt(np.diag(e.cov_pose[:3, :3])), 0.7, rtol=0.05)
    # yaw prior: the body-frame orientation covariance projected on G's z axis
    P_th = est.state_covariance()[0:3, 0:3]
    ez_I = R_est.T @ np.array([0.0, 0, 1])
    assert np.degrees(np.sqrt(ez_I @ P_th @ ez_I)) == pytest.approx(3.0, rel=0.1)
    # the clones moved with the state (the MSCKF would otherwise see a jump)
    newest = next(reversed(est.sm.clones.values()))
    np.testing.assert_allclose(newest.p, est.sm.imu.p)
    np.testing.assert_allclose(newest.p_fej, est.sm.imu.p_fej)
    with pytest.raises(EstimationError):
        est.set_initial_pose(R_true, gt.positions_xyz[0], 0.1, 0.1)


def test_works_after_estimator_initialize(seq):
    """Started from a given state (Estimator.initialize, e.g. a dynamic initialiser): no alignment needed."""
    gt = seq.groundtruth
    k0 = int(np.searchsorted(gt.t_ns, gt.t_ns[0] + int(5e9)))       # start in motion, 5 s in
    t0 = int(gt.t_ns[k0])
    est = AidedEstimator(seq.calibration, EstimatorConfig().with_changes({"zupt.enabled": False}))
    est.initialize(t0, quat_to_rot(gt.quat_xyzw[k0]), gt.positions_xyz[k0], gt.velocities[k0])
    fixes, _ = simulate_gnss(gt, GnssSimOptions(rate_hz=2.0, sigma_xy=0.1, sigma_z=0.1, start_s=5.0), seed=6)
    assert est.feed_position_fix(fixes[0]) == "pending"               # no clone yet
    imu = seq.imu
    j = int(np.searchsorted(imu.t_ns, t0))
    fi = 1
    for t in range(t0 + 100_000_000, int(gt.t_ns[-1]), 100_000_000):
        while j < len(imu) and imu.t_ns[j] <= t:
            est.feed_imu(imu[j])
            j += 1
        while fi < len(fixes) and fixes[fi].arrival <= t:
            est.feed_position_fix(fixes[fi])
            fi += 1
        e = est.feed_tracks(FrameTracks(t, EMPTY))
    assert est.aiding_stats["fix"]["used"] >= 0.8 * fi
    assert np.linalg.norm(e.p_IinG - interpolate(gt, [e.t_ns]).positions_xyz[0]) < 0.3
