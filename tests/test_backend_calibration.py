"""Online calibration (backend/calibration.py): Jacobians against numerical ones, the time-offset clone,
and convergence of the extrinsics, time offset and intrinsics from perturbed values on the synthetic world."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from backend.calibration import OnlineCalibration, intrinsic_jacobian
from backend.config import CalibConfig
from backend.estimator import Estimator, EstimatorConfig
from backend.msckf import measurement_jacobians
from backend.state import ImuState, StateManager
from vio.bench.runs import record, truth_trajectory
from vio.bench.score import score
from vio.calib import euroc_calibration
from vio.camera import PinholeEquidistant, PinholeRadtan
from vio.errors import ConfigError
from vio.geometry import numerical_jacobian, so3_exp, so3_log
from vio.sim.analytic import AnalyticTrajectory, generate

RNG = np.random.default_rng(7)


def _pose():
    return so3_exp(RNG.normal(size=3)), RNG.normal(size=3)


def test_extrinsic_jacobian_matches_numerical():
    R_GI, p_I = _pose()
    R_CI, p_IinC = so3_exp(RNG.normal(size=3) * 0.3), RNG.normal(size=3) * 0.1
    # a point in front of the camera
    P_C = np.array([0.3, -0.2, 3.0])
    p_f = R_GI @ (R_CI.T @ (P_C - p_IinC)) + p_I
    z, _, _, _, H_e = measurement_jacobians(R_GI, p_I, R_CI, p_IinC, p_f, with_extrinsic=True)

    def f(d):
        z2, *_ = measurement_jacobians(R_GI, p_I, R_CI @ so3_exp(d[:3]), p_IinC + d[3:], p_f)
        return z2

    np.testing.assert_allclose(H_e, numerical_jacobian(f, np.zeros(6)), atol=1e-7)


@pytest.mark.parametrize("cam", [
    PinholeRadtan([458.0, 457.0, 367.0, 248.0], 752, 480, [-0.28, 0.07, 2e-4, 2e-5]),
    PinholeEquidistant([190.0, 191.0, 254.0, 256.0], 512, 512, [0.003, 0.007, -0.009, 0.002]),
])
def test_intrinsic_jacobian_matches_numerical(cam):
    xy = RNG.uniform(-0.6, 0.6, (5, 2))
    J = intrinsic_jacobian(cam, xy)
    x0 = np.concatenate([cam.intrinsics, cam.distortion])

    for i in range(xy.shape[0]):
        def f(theta, i=i):
            c = copy.deepcopy(cam)
            c.intrinsics, c.distortion = theta[:4], theta[4:]
            return c.normalized_to_pixel(xy[i])

        np.testing.assert_allclose(J[i], numerical_jacobian(f, x0, eps=1e-7), rtol=1e-6, atol=1e-6)


def test_intrinsics_need_a_supported_model():
    calib = euroc_calibration(False)
    cam = calib.cameras[0]
    from vio.camera import DoubleSphere
    ds = DoubleSphere([150.0, 150.0, 250.0, 250.0], 512, 512, [-0.2, 0.6])
    with pytest.raises(ConfigError, match="pinhole"):
        OnlineCalibration(CalibConfig(intrinsics=True), np.eye(3)[None], np.zeros((1, 3)), [ds], 0.0)
    OnlineCalibration(CalibConfig(intrinsics=True), np.eye(3)[None], np.zeros((1, 3)), [cam], 0.0)


def test_time_offset_clone_covariance():
    """The clone's covariance and cross terms follow ``δx_c = δx_IMU[0:6] + [ω; v] δt_d``."""
    imu = ImuState(0, np.eye(3), np.zeros(3), np.ones(3), np.zeros(3), np.zeros(3))
    A = RNG.normal(size=(15, 15))
    sm = StateManager(imu, A @ A.T + np.eye(15))
    oc = OnlineCalibration(CalibConfig(time_offset=True), np.eye(3)[None], np.zeros((1, 3)),
                           [euroc_calibration(False).cameras[0]], 0.0)
    oc.add_to(sm)
    w, v = np.array([0.1, -0.3, 0.2]), np.array([0.5, 0.2, -0.1])
    P0 = sm.P.copy()
    sm.clone_imu(1, oc.clone_jacobian(w, v))
    J = np.zeros((6, 16))
    J[:, :6] = np.eye(6)
    J[:, 15] = np.concatenate([w, v])
    np.testing.assert_allclose(sm.P[16:, 16:], J @ P0 @ J.T, atol=1e-12)
    np.testing.assert_allclose(sm.P[:16, 16:], P0 @ J.T, atol=1e-12)


# --------------------------------------------------------------------------------------------------
TRAJ = AnalyticTrajectory(still_s=1.5, ramp_s=2.0)
#: Extrinsic translation is observable only through rotation: a trajectory that rotates more (±0.5 rad at
#: 0.25-0.37 Hz) than the default (±0.35 rad at 0.13 Hz, on which the translation barely moves in 12 s).
EXCITING = AnalyticTrajectory(still_s=1.5, ramp_s=2.0, rot_amp=np.array([0.5, 0.3, 0.3]),
                              rot_freq=np.array([0.3, 0.37, 0.25]))


def _perturbed(calib, rot_deg=2.0, pos_m=0.02, seed=0):
    pert = copy.deepcopy(calib)
    rng = np.random.default_rng(seed)
    for c in pert.cam_ids:
        T = pert.T_IC[c].copy()
        ax = rng.normal(size=3)
        T[:3, :3] = T[:3, :3] @ so3_exp(np.deg2rad(rot_deg) * ax / np.linalg.norm(ax))
        d = rng.normal(size=3)
        T[:3, 3] = T[:3, 3] + pos_m * d / np.linalg.norm(d)
        pert.T_IC[c] = T
    return pert


def run(seq, calib, cfg, lead_ns=30_000_000):
    """Feed the sequence; the IMU is given ``lead_ns`` past each frame stamp (the image instant on the IMU
    clock is ``t_cam + t_d``), as the pipeline does (``vio.pipeline.imu_lead_ns``)."""
    est = Estimator(calib, cfg)
    rec = record(est, seq.imu, seq.frames, imu_offset_ns=lead_ns)
    k = rec.frames
    return est, score(rec.estimate, truth_trajectory(rec.estimate.t_ns, seq.truth_R[k], seq.truth_p[k])).ate_m


def _ext_errors(est, truth):
    out = []
    for rec, c in zip(est.calibration_estimate()["cameras"], truth.cam_ids):
        T = np.array(rec["T_IC"])
        out.append((np.rad2deg(np.linalg.norm(so3_log(truth.T_IC[c][:3, :3].T @ T[:3, :3]))),
                    np.linalg.norm(T[:3, 3] - truth.T_IC[c][:3, 3])))
    return np.array(out)


@pytest.fixture(scope="module")
def stereo_world():
    calib = euroc_calibration(True)
    return calib, generate(calib, 12.0, EXCITING, seed=11, time_offset_s=0.010)


@pytest.mark.slow
def test_extrinsics_and_time_offset_converge(stereo_world):
    """Stereo, 12 s: 2° / 2 cm extrinsic errors and a 10 ms time offset are pulled in; without online
    calibration the same start fails badly (so the test can fail)."""
    truth, seq = stereo_world
    pert = _perturbed(truth)
    pert.time_offset_s = 0.0
    est, a_on = run(seq, pert, EstimatorConfig().with_changes({"calib.extrinsics": True, "calib.time_offset": True}))
    err = _ext_errors(est, truth)
    ce = est.calibration_estimate()
    assert np.all(err[:, 0] < 0.1), err            # from 2°
    assert np.all(err[:, 1] < 0.008), err          # from 2 cm
    assert abs(ce["time_offset_s"] - 0.010) < 2e-3  # from 10 ms
    assert 0 < ce["sigma_time_offset_s"] < 0.01
    assert a_on < 0.05
    assert est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])
    _, a_off = run(seq, pert, EstimatorConfig())
    assert a_off > 5 * a_on


@pytest.mark.slow
def test_calibration_on_with_true_values_stays_put(stereo_world):
    truth, seq = stereo_world
    est, a = run(seq, truth, EstimatorConfig().with_changes({"calib.extrinsics": True, "calib.time_offset": True}))
    err = _ext_errors(est, truth)
    assert np.all(err[:, 0] < 0.1) and np.all(err[:, 1] < 0.008), err
    assert abs(est.calibration_estimate()["time_offset_s"] - 0.010) < 1e-3
    assert a < 0.03


def test_intrinsics_converge_mono():
    calib = euroc_calibration(False)
    seq = generate(calib, 10.0, TRAJ, seed=12)
    pert = copy.deepcopy(calib)
    cam = pert.cameras[0]
    cam.intrinsics = cam.intrinsics * np.array([1.01, 0.99, 1.0, 1.0]) + np.array([0.0, 0.0, 3.0, -3.0])
    est, a = run(seq, pert, EstimatorConfig().with_changes({"calib.intrinsics": True}))
    got = np.array(est.calibration_estimate()["cameras"][0]["intrinsics"])
    err0 = np.abs(cam.intrinsics - calib.cameras[0].intrinsics)
    err = np.abs(got - calib.cameras[0].intrinsics)
    assert np.all(err < 0.35 * err0), (err0, err)
    assert a < 0.05
    # the user's calibration object is not modified
    assert np.allclose(pert.cameras[0].intrinsics, cam.intrinsics)


@pytest.mark.slow
def test_pipeline_writes_the_estimated_calibration(tmp_path, capsys):
    """`vio run --calibrate`: calibration.csv grows per frame, summary.json and a Kalibr camchain
    (calibration_estimated.yaml) hold the final values; `--calib` reads that file back for the next run."""
    import json

    from vio.cli import main
    from vio.io.calib import read_calibration
    from vio.sim import SimConfig, simulate

    seq = tmp_path / "feat"
    simulate(SimConfig(trajectory="handheld", duration_s=8.0, seed=1, features_only=True, static_s=1.5,
                       time_offset_s=0.005), seq)
    run_dir = tmp_path / "run"
    assert main(["run", str(seq), "--out", str(run_dir), "--tracks", str(seq / "tracks.csv"), "--no-progress",
                 "--calibrate", "extrinsics,time-offset"]) == 0
    assert "estimated calibration" in capsys.readouterr().out
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = (run_dir / "calibration.csv").read_text().splitlines()
    assert rows[0].startswith("t_ns,time_offset_s,sigma_time_offset_s,cam0_px")
    assert len(rows) - 1 == summary["frames_with_estimate"]
    est = summary["calibration_estimate"]
    assert abs(est["time_offset_s"] - 0.005) < 2e-3
    cal = read_calibration(run_dir / "calibration_estimated.yaml")
    assert abs(cal.time_offset_s - est["time_offset_s"]) < 1e-9
    assert cal.imu == read_calibration(seq).imu        # the IMU noise file beside it is found
    np.testing.assert_allclose(cal.T_IC[0], np.array(est["cameras"][0]["T_IC"]), atol=1e-9)
    # the estimate seeds a second run (no online calibration: no calibration outputs)
    run2 = tmp_path / "run2"
    assert main(["run", str(seq), "--out", str(run2), "--tracks", str(seq / "tracks.csv"), "--no-progress",
                 "--calib", str(run_dir / "calibration_estimated.yaml")]) == 0
    assert not (run2 / "calibration.csv").exists()
    assert main(["run", str(seq), "--out", str(tmp_path / "run3"), "--calibrate", "extrinsics,wings"]) == 2


@pytest.mark.slow
def test_extrinsics_with_slam_landmarks(stereo_world):
    """SLAM landmarks (global parametrisation) carry the extrinsic columns: from the perturbed start the
    hybrid filter converges like the MSCKF-only one, and the state stays SPD."""
    truth, seq = stereo_world
    pert = _perturbed(truth)
    pert.time_offset_s = 0.0
    cfg = EstimatorConfig().with_changes({"calib.extrinsics": True, "calib.time_offset": True, "slam.max_features": 20})
    est, a = run(seq, pert, cfg)
    assert est.slam.total_initialized > 0
    err = _ext_errors(est, truth)
    assert np.all(err[:, 0] < 0.1) and np.all(err[:, 1] < 0.008), err
    assert abs(est.calibration_estimate()["time_offset_s"] - 0.010) < 2e-3
    assert a < 0.05
    assert est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])


def test_unsupported_slam_calibration_combinations_are_refused():
    with pytest.raises(ConfigError, match="calib.intrinsics"):
        EstimatorConfig().with_changes({"slam.max_features": 10, "calib.intrinsics": True}).validate()
    with pytest.raises(ConfigError, match="global"):
        EstimatorConfig().with_changes({"slam.max_features": 10,
                                        "calib.extrinsics": True,
                                        "slam.parametrization": "anchored_inverse_depth"}).validate()
    EstimatorConfig().with_changes({"slam.max_features": 10,
                                    "calib.extrinsics": True,
                                    "calib.time_offset": True}).validate()
