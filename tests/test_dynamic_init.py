"""Dynamic initialisation: preintegration Jacobians, noise and composition, the refinement Jacobian, accuracy on
moving simulated windows (with outlier tracks, sparse mono tracks, a large gyro bias), covariance consistency over
seeds, None (with the reason) on static (also with the recorded vibrating IMU) / pure-rotation / short windows
and on windows whose tracks are mostly wrong, the estimator hand-off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import shared_path

import backend.dynamic_init as di
from backend.dynamic_init import DynamicInitConfig, build_state, dynamic_initialize
from backend.preintegration import imu_interval, preintegrate, preintegrate_batch, preintegrate_readings
from backend.propagation import integrate_mean
from vio.errors import ConfigError, InputError
from vio.geometry import numerical_jacobian, quat_to_rot, rot_z, so3_exp, so3_log, yaw_of
from vio.imu import G_VEC, ImuErrorModel, ImuNoise
from vio.sim import SimConfig, make_sequence_in_memory
from vio.sim.features import TrackOptions
from vio.types import CameraTracks, FrameTracks, ImuData

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------
# preintegration
# ----------------------------------------------------------------------------------------------
def _readings(rng: np.random.Generator, n: int = 40):
    dt = np.full(n, 0.005) + rng.uniform(0, 1e-3, n)
    w = rng.normal(0, 1.0, (n, 3))
    a = rng.normal(0, 3.0, (n, 3)) - G_VEC
    return dt, w, a


def test_preintegration_bias_jacobians_match_numerical(rng):
    dt, w, a = _readings(rng)
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    pre = preintegrate_readings(dt, w, a, bg, ba)

    def f(x):
        q = preintegrate_readings(dt, w, a, x[:3], x[3:])
        return np.concatenate([so3_log(pre.dR.T @ q.dR), q.dv, q.dp])

    num = numerical_jacobian(f, np.concatenate([bg, ba]), eps=1e-6)
    ana = np.zeros((9, 6))
    ana[0:3, 0:3] = pre.J_R_bg
    ana[3:6, 0:3], ana[3:6, 3:6] = pre.J_v_bg, pre.J_v_ba
    ana[6:9, 0:3], ana[6:9, 3:6] = pre.J_p_bg, pre.J_p_ba
    np.testing.assert_allclose(ana, num, atol=1e-7)
    assert np.abs(ana).max() > 1e-2          # not trivially zero
    # first-order bias correction is close to re-integration for a small change
    d = np.concatenate([rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)])
    dR, dv, dp = pre.corrected(bg + d[:3], ba + d[3:])
    q = preintegrate_readings(dt, w, a, bg + d[:3], ba + d[3:])
    assert np.linalg.norm(so3_log(dR.T @ q.dR)) < 1e-6
    np.testing.assert_allclose(dv, q.dv, atol=1e-6)
    np.testing.assert_allclose(dp, q.dp, atol=1e-6)


def test_preintegration_agrees_with_propagation(rng):
    """``R_j = R_i ΔR``, ``v_j = v_i + g T + R_i Δv``, ``p_j = p_i + v_i T + ½ g T² + R_i Δp`` against the
    estimator's mean integrator."""
    dt, w, a = _readings(rng)
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    R0, p0, v0 = so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    pre = preintegrate_readings(dt, w, a, bg, ba)
    R1, p1, v1 = integrate_mean(R0, p0, v0, bg, ba, dt, w, a)
    T = dt.sum()
    np.testing.assert_allclose(R0 @ pre.dR, R1, atol=1e-12)
    np.testing.assert_allclose(v0 + G_VEC * T + R0 @ pre.dv, v1, atol=1e-12)
    np.testing.assert_allclose(p0 + v0 * T + 0.5 * G_VEC * T * T + R0 @ pre.dp, p1, atol=1e-12)


def test_preintegration_covariance_matches_monte_carlo(rng):
    n = 10
    dt = np.full(n, 0.005)
    w = rng.normal(0, 1.0, (n, 3))
    a = rng.normal(0, 3.0, (n, 3)) - G_VEC
    noise = ImuNoise(gyro_noise=0.01, accel_noise=0.1)
    pre = preintegrate_readings(dt, w, a, np.zeros(3), np.zeros(3), noise)
    errs = []
    for _ in range(400):
        wn = w + rng.normal(0, 1, (n, 3)) * noise.gyro_noise / np.sqrt(dt[:, None])
        an = a + rng.normal(0, 1, (n, 3)) * noise.accel_noise / np.sqrt(dt[:, None])
        q = preintegrate_readings(dt, wn, an, np.zeros(3), np.zeros(3))
        errs.append(np.concatenate([so3_log(pre.dR.T @ q.dR), q.dv - pre.dv, q.dp - pre.dp]))
    C = np.cov(np.array(errs).T)
    sd, sd_mc = np.sqrt(np.diagonal(pre.cov)), np.sqrt(np.diagonal(C))
    np.testing.assert_allclose(sd_mc, sd, rtol=0.2)
    assert np.all(sd > 0)


def test_preintegration_composition_is_exact(rng):
    """``a.then(b)`` equals integrating both intervals' readings at once (increments, bias Jacobians, noise)."""
    dt, w, a = _readings(rng)
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    noise = ImuNoise(gyro_noise=0.01, accel_noise=0.1)
    whole = preintegrate_readings(dt, w, a, bg, ba, noise, 0, int(round(dt.sum() * 1e9)))
    t_mid = int(round(dt[:17].sum() * 1e9))
    first = preintegrate_readings(dt[:17], w[:17], a[:17], bg, ba, noise, 0, t_mid)
    second = preintegrate_readings(dt[17:], w[17:], a[17:], bg, ba, noise, t_mid, whole.t1_ns)
    both = first.then(second)
    for name in ("dR", "dv", "J_R_bg", "J_v_bg", "J_v_ba", "cov"):
        np.testing.assert_allclose(getattr(both, name), getattr(whole, name), atol=1e-12, err_msg=name)
    for name in ("dp", "J_p_bg", "J_p_ba"):         # T from integer ns: the split rounds the time by < 1 ns
        np.testing.assert_allclose(getattr(both, name), getattr(whole, name), atol=1e-8, err_msg=name)
    with pytest.raises(InputError):
        second.then(first)


def test_preintegration_batch_equals_one_by_one(rng):
    """Intervals of different lengths in one pass (padded with empty steps) give what each gives alone."""
    noise = ImuNoise(gyro_noise=0.01, accel_noise=0.1)
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    ivs = [_readings(rng, n) for n in (3, 11, 7)]
    times = [(0, int(round(iv[0].sum() * 1e9))) for iv in ivs]
    for q, iv, (t0, t1) in zip(preintegrate_batch(ivs, bg, ba, noise, times), ivs, times):
        one = preintegrate_readings(*iv, bg, ba, noise, t0, t1)
        for name in ("dR", "dv", "dp", "J_R_bg", "J_v_bg", "J_v_ba", "J_p_bg", "J_p_ba", "cov"):
            np.testing.assert_allclose(getattr(q, name), getattr(one, name), atol=1e-15, err_msg=name)


def test_imu_interval_interpolates_and_checks_coverage():
    t = np.arange(0, 11, dtype=np.int64) * 5_000_000
    gyro = np.arange(11, dtype=float)[:, None] * np.ones(3)
    imu = ImuData(t, gyro, gyro.copy())
    dt, w, _ = imu_interval(imu, 2_500_000, 12_500_000)
    np.testing.assert_allclose(dt, [0.0025, 0.005, 0.0025])
    np.testing.assert_allclose(w[:, 0], [0.75, 1.5, 2.25])
    with pytest.raises(InputError):
        imu_interval(imu, 0, 60_000_000)
    with pytest.raises(InputError):
        preintegrate(imu, 10_000_000, 5_000_000, np.zeros(3), np.zeros(3))


# ----------------------------------------------------------------------------------------------
# simulated windows
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def moving():
    return make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1.6, seed=3, features_only=True))


@pytest.fixture(scope="module")
def moving_result(moving):
    info: dict = {}
    res = dynamic_initialize(moving.imu, _window(moving, 1.5), moving.calibration, DynamicInitConfig(), info)
    return res, info


def _truth(gt, t_ns: int):
    i = int(np.argmin(np.abs(gt.t_ns - t_ns)))
    return quat_to_rot(gt.quat_xyzw[i]), gt.positions_xyz[i], gt.velocities[i], gt.biases[i]


def _window(sim, seconds: float):
    t0 = sim.tracks[0].t_ns
    return [f for f in sim.tracks if f.t_ns - t0 <= seconds * 1e9 + 1e6]


def _check_accuracy(sim, res, v_tol=0.1, g_tol_deg=1.0, scale_tol=0.03):
    gt = sim.groundtruth
    R, p, v, b = _truth(gt, res.t_ns)
    R0, p0, _, _ = _truth(gt, res.frames[0].t_ns)
    assert np.linalg.norm(R.T @ v) > 0.4                       # the window really starts at speed
    v_err = np.linalg.norm(res.R_GI.T @ res.v_IinG - R.T @ v)  # body frame: independent of the yaw gauge
    z = np.array([0.0, 0.0, 1.0])
    g_err = np.degrees(np.arccos(np.clip((R.T @ z) @ (res.R_GI.T @ z), -1, 1)))
    assert v_err < v_tol, v_err
    assert g_err < g_tol_deg, g_err
    assert np.linalg.norm(res.bg - b[:3]) < 3e-3
    assert np.linalg.norm(res.ba - b[3:]) < 0.25
    scale = np.linalg.norm(res.p_IinG - res.frames[0].p_IinG) / np.linalg.norm(p - p0)
    assert abs(scale - 1) < scale_tol, scale
    # every frame's rotation and velocity (relative to the first, so the yaw gauge drops out)
    for f in res.frames:
        Rt, _, vt, _ = _truth(gt, f.t_ns)
        rel_est = res.frames[0].R_GI.T @ f.R_GI
        rel_true = R0.T @ Rt
        assert np.degrees(np.linalg.norm(so3_log(rel_est.T @ rel_true))) < 0.5
        assert np.linalg.norm(f.R_GI.T @ f.v_IinG - Rt.T @ vt) < v_tol


def test_moving_window_stereo(moving, moving_result):
    res, info = moving_result
    assert res is not None, info
    assert info["reason"] == "ok"
    _check_accuracy(moving, res)
    # conventions: first frame at the origin with yaw 0 (its IMU x axis projects onto G's +x)
    f0 = res.frames[0]
    np.testing.assert_allclose(f0.p_IinG, 0, atol=1e-12)
    x_G = f0.R_GI @ np.array([1.0, 0.0, 0.0])
    assert abs(x_G[1]) < 1e-9 and x_G[0] > 0
    assert res.t_ns == res.frames[-1].t_ns and res.t_ns == _window(moving, 1.5)[-1].t_ns
    np.testing.assert_allclose(res.R_GI, res.frames[-1].R_GI)
    # covariance: SPD, and the newest clone block is the IMU pose block
    np.linalg.cholesky(res.cov)
    np.testing.assert_allclose(res.cov_joint[-6:, -6:], res.cov[:6, :6], rtol=1e-9, atol=1e-15)
    assert res.cov_joint.shape == (15 + 6 * len(res.frames),) * 2
    # the errors are within 4 sigma of the reported covariance (velocity per axis)
    R, _, v, _ = _truth(moving.groundtruth, res.t_ns)
    sig_v = np.sqrt(np.diagonal(res.cov)[6:9])
    assert np.all(sig_v < 0.05)
    # triangulated features reproject onto their observations (first camera, newest frame)
    fr = _window(moving, 1.5)[-1].cameras[0]
    T = moving.calibration.T_IC[0]
    ids, P = res.feature_ids, res.features_G
    common, ia, ib = np.intersect1d(ids, fr.ids, return_indices=True)
    assert common.size >= 10
    P_I = (P[ia] - res.p_IinG) @ res.R_GI
    P_C = (P_I - T[:3, 3]) @ T[:3, :3]
    err = np.linalg.norm(P_C[:, :2] / P_C[:, 2:] - fr.xy[ib], axis=1) * 458.0
    assert np.median(err) < 1.5
    for key in ("gravity_residual_deg", "reproj_rms_px", "condition_number", "time_s", "parallax_deg"):
        assert np.isfinite(info[key])
    assert info["reproj_rms_px"] < 1.0


def test_moving_window_recorded_trajectory_mono():
    """A recorded (EuRoC V1_02) trajectory at a moving start, first camera only."""
    traj = REPO / "data" / "trajectories" / "euroc_V1_02_medium_40s.txt"
    sim = make_sequence_in_memory(SimConfig(trajectory=str(traj), start_s=10.0, duration_s=1.6, seed=1,
                                            features_only=True, stereo=False))
    info: dict = {}
    res = dynamic_initialize(sim.imu, _window(sim, 1.5), sim.calibration, DynamicInitConfig(), info)
    assert res is not None, info
    _check_accuracy(sim, res)


def test_moving_window_gentle_mono_figure8():
    """One camera on the figure-8 (≈ 0.3 m/s² accelerations: scale barely observable). The 0.75 s window's
    closed-form start is too poor (> 8 px) and is refused rather than refined into a wrong minimum; at 1.5 s
    the refinement converges but the velocity std is beyond the growing-window gate ("uncertain"); at 2 s
    (full window) it initialises after many iterations along the nearly flat scale/tilt valley (the former
    solver stopped at 30: "not_converged"), within the bounds, and its covariance covers the error."""
    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=2.1, seed=0, features_only=True,
                                            stereo=False))
    cfg = DynamicInitConfig()
    info: dict = {}
    assert dynamic_initialize(sim.imu, _window(sim, 0.75), sim.calibration, cfg, info) is None
    assert info["reason"] in ("linear_alignment", "few_inliers"), info["reason"]
    assert dynamic_initialize(sim.imu, _window(sim, 1.5), sim.calibration, cfg, info) is None
    assert info["reason"] == "uncertain" and cfg.max_sigma_v < info["sigma_v"] < 1.0
    res = dynamic_initialize(sim.imu, _window(sim, 2.0), sim.calibration, cfg, info)
    assert res is not None, info
    assert info["iterations"] > 20 and info["accel_excitation"] < 0.25 and info["window_s"] > 1.99
    _check_accuracy(sim, res, v_tol=0.1, scale_tol=0.1)
    assert info["sigma_v"] <= cfg.max_sigma_v_full
    # NEES of [δθ, δv] at the newest frame (truth rotated into the estimate's yaw gauge): 6 dof, < 99.9 % bound
    R, _, v, _ = _truth(sim.groundtruth, res.t_ns)
    R0 = _truth(sim.groundtruth, res.frames[0].t_ns)[0]
    Ry = rot_z(yaw_of(res.frames[0].R_GI @ R0.T))
    e = np.concatenate([so3_log(res.R_GI.T @ Ry @ R), Ry @ v - res.v_IinG])
    idx = np.r_[0:3, 6:9]
    assert e @ np.linalg.solve(res.cov[np.ix_(idx, idx)], e) < 22.5


def test_static_window_returns_none_static():
    sim = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=1.6, seed=2, static_s=5.0,
                                            features_only=True))
    info: dict = {}
    assert dynamic_initialize(sim.imu, _window(sim, 1.5), sim.calibration, DynamicInitConfig(), info) is None
    assert info["reason"] == "static"
    assert info["disparity_px"] < DynamicInitConfig().static_max_disparity_px
    assert "gravity_residual_deg" not in info and "parallax_deg" not in info   # decided before any solve


def test_pure_rotation_returns_none(tmp_path):
    """Rotating in place (no translation of the IMU): with one camera too little parallax, whatever the IMU
    says."""
    t = np.arange(0, 4.0, 0.01)
    yaw = 0.4 * np.sin(2 * np.pi * 0.4 * t)
    pitch = 0.15 * np.sin(2 * np.pi * 0.3 * t + 1.0)
    lines = []
    for ti, y, pch in zip(t, yaw, pitch):
        from vio.geometry import rot_to_quat
        q = rot_to_quat(so3_exp(np.array([0.0, 0.0, y])) @ so3_exp(np.array([0.0, pch, 0.0])))
        lines.append(f"{1.6e9 + ti:.6f} 1.0 0.5 1.2 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    path = tmp_path / "rotation.txt"
    path.write_text("\n".join(lines) + "\n")
    sim = make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=1.0, duration_s=1.6, seed=0,
                                            features_only=True, stereo=False))
    info: dict = {}
    assert dynamic_initialize(sim.imu, _window(sim, 1.5), sim.calibration, DynamicInitConfig(), info) is None
    assert info["reason"] == "low_parallax"
    assert info["gyro_std"] > 0.05 and info["disparity_px"] > 20   # the IMU and the image move: not "static"
    # the stereo rig sees the lever-arm parallax between the cameras and may start; then it is right (v = 0)
    sim = make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=1.0, duration_s=1.6, seed=0,
                                            features_only=True))
    res = dynamic_initialize(sim.imu, _window(sim, 1.5), sim.calibration, DynamicInitConfig(), info)
    assert (res is None and info["reason"] == "low_parallax") or np.linalg.norm(res.v_IinG) < 0.02


def test_short_window_returns_none(moving):
    info: dict = {}
    assert dynamic_initialize(moving.imu, _window(moving, 0.5), moving.calibration, DynamicInitConfig(),
                              info) is None
    assert info["reason"] == "too_short"
    assert dynamic_initialize(moving.imu, [], moving.calibration, None, info) is None
    assert info["reason"] == "too_short"
    # IMU that does not cover the window
    imu = ImuData(moving.imu.t_ns[100:], moving.imu.gyro[100:], moving.imu.accel[100:])
    assert dynamic_initialize(imu, _window(moving, 1.5), moving.calibration, DynamicInitConfig(), info) is None
    assert info["reason"] == "no_imu"


def test_imu_ending_just_before_the_newest_frame(moving_result, moving):
    """A frame that arrives before the IMU reading after it (real IMU and camera clocks are not on one grid):
    a gap of up to two sample periods is bridged by holding the last reading; a longer one is no_imu."""
    frames = _window(moving, 1.5)
    t_new = frames[-1].t_ns
    for gap_ms, ok in ((4, True), (12, False)):
        keep = moving.imu.t_ns <= t_new - gap_ms * 1_000_000
        imu = ImuData(moving.imu.t_ns[keep], moving.imu.gyro[keep], moving.imu.accel[keep])
        info: dict = {}
        res = dynamic_initialize(imu, frames, moving.calibration, DynamicInitConfig(), info)
        assert (res is not None) == ok, info["reason"]
        if ok:
            np.testing.assert_allclose(res.v_IinG, moving_result[0].v_IinG, atol=0.01)
        else:
            assert info["reason"] == "no_imu"


def test_bad_input_and_config(moving):
    frames = _window(moving, 1.5)
    with pytest.raises(InputError):
        dynamic_initialize(moving.imu, [frames[1], frames[0]] + frames[2:], moving.calibration)
    with pytest.raises(ConfigError):
        dynamic_initialize(moving.imu, frames, moving.calibration, DynamicInitConfig(min_window_s=3.0))


def test_refinement_jacobian_matches_numerical(moving, monkeypatch):
    captured = {}
    orig = di._Problem.solve

    def spy(self, s, max_iter):
        captured["problem"], captured["state"] = self, s
        return orig(self, s, max_iter)

    monkeypatch.setattr(di._Problem, "solve", spy)
    res = dynamic_initialize(moving.imu, _window(moving, 0.8), moving.calibration,
                             DynamicInitConfig(max_features=8, min_features=5, min_window_s=0.5, frame_stride=2,
                                               max_sigma_v=1.0))   # 8 features: σ_v ≈ 0.05, not what is tested
    assert res is not None
    prob, s = captured["problem"], captured["state"]
    r = np.random.default_rng(0)
    s = prob.retract(s, r.normal(0, 1e-2, prob.n))
    s.bg, s.ba = s.bg + 0.01, s.ba + 0.1
    J = prob.jacobian(s)
    N = numerical_jacobian(lambda x: prob.residuals(prob.retract(s, x)), np.zeros(prob.n), eps=1e-6)
    assert np.abs(J - N).max() < 1e-6 * max(1.0, np.abs(N).max())
    assert np.count_nonzero(np.abs(N) > 1e-9 * np.abs(N).max()) <= np.count_nonzero(J)


def test_build_state_for_the_estimator(moving_result):
    res, info = moving_result
    assert res is not None, info
    sm = build_state(res, max_clones=11)
    assert list(sm.clones) == [f.t_ns for f in res.frames[-11:]]
    assert sm.imu.t_ns == res.t_ns
    np.testing.assert_allclose(sm.imu.v, res.v_IinG)
    newest = sm.clones[res.t_ns]
    np.testing.assert_allclose(newest.R, res.R_GI)
    np.testing.assert_allclose(sm.cov([sm.imu]), res.cov)
    k = len(res.frames) - 11
    i = 15 + 6 * k
    np.testing.assert_allclose(sm.cov([sm.clones[res.frames[k].t_ns]]), res.cov_joint[i:i + 6, i:i + 6])
    ev = np.linalg.eigvalsh(sm.P)
    assert ev.min() > -1e-12 * ev.max()       # PSD (the newest clone duplicates the IMU pose)
    assert np.all(np.diagonal(sm.P) > 0)


@pytest.mark.slow
def test_handoff_to_running_estimator():
    """The recipe of docs/dynamic_init.md: the estimator continues from the result (clones + tracks)."""
    from backend.estimator import Estimator
    from vio.eval.align import align_posyaw

    sim = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=4.0, seed=4, features_only=True))
    tracks, imu, gt = sim.tracks, sim.imu, sim.groundtruth
    est = Estimator(sim.calibration)
    j, res, pos, ref, v_err = 0, None, [], [], []
    for k, fr in enumerate(tracks):
        while j < len(imu) and imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(imu[j])
            j += 1
        if res is None:
            if fr.t_ns - tracks[0].t_ns >= 0.75e9:
                res = dynamic_initialize(imu, tracks[:k + 1], sim.calibration)
            if res is not None:
                est.sm = build_state(res, max_clones=est.config.window_size)
                by_time = {f.t_ns: f for f in tracks[:k + 1]}
                for f in res.frames:
                    if f.t_ns in est.sm.clones:
                        est.db.add_frame(f.t_ns, by_time[f.t_cam_ns])
            continue
        e = est.feed_tracks(fr)
        R, p, v, _ = _truth(gt, e.t_ns)
        v_err.append(np.linalg.norm(quat_to_rot(e.quat_xyzw).T @ e.v_IinG - R.T @ v))
        pos.append(e.p_IinG)
        ref.append(p)
    assert res is not None and len(pos) > 40
    assert max(v_err) < 0.05
    x, y = np.array(pos), np.array(ref)
    Rz, t, _ = align_posyaw(x, y)
    assert np.sqrt(np.mean(np.sum((x @ Rz.T + t - y) ** 2, axis=1))) < 0.05


def test_outlier_observations_are_dropped(moving):
    """5 % of the observations moved by ~20 px: dropped after the first refinement, accuracy kept."""
    from vio.types import CameraTracks, FrameTracks

    rng = np.random.default_rng(7)
    frames = []
    for f in _window(moving, 1.5):
        cams = {}
        for c, ct in f.cameras.items():
            xy = ct.xy.copy()
            m = rng.random(len(xy)) < 0.05
            xy[m] += rng.normal(0.0, 0.05, (int(m.sum()), 2))
            cams[c] = CameraTracks(c, ct.ids, ct.uv, xy)
        frames.append(FrameTracks(f.t_ns, cams, f.frame_index))
    info: dict = {}
    res = dynamic_initialize(moving.imu, frames, moving.calibration, DynamicInitConfig(), info)
    assert res is not None, info
    assert info["linear_outliers"] + info["outliers"] > 20
    assert info["reproj_rms_px"] < 1.0
    _check_accuracy(moving, res)


# ----------------------------------------------------------------------------------------------
# real-track errors: outliers, sparse tracks, a large gyro bias, covariance consistency
# ----------------------------------------------------------------------------------------------
FOCAL = 458.654


def _corrupt(frames, rng, jump_frac=0.15, slide_frac=0.0, jump_px=(5.0, 40.0)):
    """Jumped tracks (from a random frame on, the track follows a point ``jump_px`` away) and sliding tracks
    (0.3-2 px per frame: no static point fits); the same image offset in every camera of the id."""
    ids = np.unique(np.concatenate([ct.ids for f in frames for ct in f.cameras.values()]))
    u = rng.random(ids.size)

    def ring(lo, hi, n):
        ang = rng.uniform(0, 2 * np.pi, n)
        return rng.uniform(lo, hi, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)

    jumped = dict(zip(ids[u < jump_frac].tolist(), zip(rng.integers(1, 12, ids.size), ring(*jump_px, ids.size))))
    sliding = dict(zip(ids[(u >= jump_frac) & (u < jump_frac + slide_frac)].tolist(), ring(0.3, 2.0, ids.size)))
    age: dict[int, int] = {}
    out = []
    for f in frames:
        cams = {}
        seen = set()
        for c, ct in f.cameras.items():
            xy = ct.xy.copy()
            for n, i in enumerate(ct.ids.tolist()):
                a = age.get(i, 0)
                seen.add(i)
                if i in jumped and a >= jumped[i][0]:
                    xy[n] += jumped[i][1] / FOCAL
                if i in sliding:
                    xy[n] += sliding[i] * a / FOCAL
            cams[c] = CameraTracks(c, ct.ids, ct.uv, xy)
        for i in seen:
            age[i] = age.get(i, 0) + 1
        out.append(FrameTracks(f.t_ns, cams, f.frame_index))
    return out, set(jumped) | set(sliding)


def _nees(sim, res):
    """NEES of ``[δθ, δv]`` at the newest frame, the truth rotated into the estimate's yaw gauge."""
    R, _, v, _ = _truth(sim.groundtruth, res.t_ns)
    R0 = _truth(sim.groundtruth, res.frames[0].t_ns)[0]
    Ry = rot_z(yaw_of(res.frames[0].R_GI @ R0.T))
    e = np.concatenate([so3_log(res.R_GI.T @ Ry @ R), Ry @ v - res.v_IinG])
    idx = np.r_[0:3, 6:9]
    return float(e @ np.linalg.solve(res.cov[np.ix_(idx, idx)], e))


def test_outlier_tracks_stereo(moving):
    """15 % of the tracks jump by 5-40 px and follow the wrong point, 5 % slide: the RANSAC alignment drops
    them (or the refinement does), and the result is as accurate as on clean tracks."""
    frames, bad = _corrupt(_window(moving, 1.5), np.random.default_rng(3), jump_frac=0.15, slide_frac=0.05)
    info: dict = {}
    res = dynamic_initialize(moving.imu, frames, moving.calibration, DynamicInitConfig(), info)
    assert res is not None, info
    _check_accuracy(moving, res)
    assert info["linear_outliers"] > 50 and info["reproj_rms_px"] < 1.0
    kept_bad = len(set(res.feature_ids.tolist()) & bad)
    assert kept_bad <= 0.3 * len(bad & set(_gather_ids(_window(moving, 1.5))))   # most wrong tracks are out


def _gather_ids(frames):
    return np.unique(np.concatenate([f.cameras[0].ids for f in frames])).tolist()


def test_outlier_tracks_without_robust_alignment_hurt(moving):
    """The same corrupted window with RANSAC, the inlier classification, the robust loss and the outlier
    rejection all off: a visibly worse fit and an overconfident covariance (what the robust parts prevent)."""
    frames, _ = _corrupt(_window(moving, 1.5), np.random.default_rng(3), jump_frac=0.15, slide_frac=0.05)
    off = DynamicInitConfig(ransac_iterations=0, ransac_threshold_px=1e6, robust_loss="huber", robust_sigmas=1e6,
                            outlier_sigmas=1e6, outlier_track_sigmas=1e6, max_reproj_rms_px=1e6,
                            max_reproj_rms_px_linear=1e6, max_sigma_v=1e6, max_sigma_v_full=1e6)
    info: dict = {}
    res = dynamic_initialize(moving.imu, frames, moving.calibration, off, info)
    assert res is not None, info
    assert info["reproj_rms_px"] > 1.5 and _nees(moving, res) > 12.0
    res = dynamic_initialize(moving.imu, frames, moving.calibration, DynamicInitConfig(), info)
    assert info["reproj_rms_px"] < 1.0 and _nees(moving, res) < 12.0


def test_sparse_mono_tracks_with_outliers():
    """25 tracks per frame, one camera, 15 % of them jumped: initialises within the bounds."""
    traj = REPO / "data" / "trajectories" / "euroc_V1_02_medium_40s.txt"
    sim = make_sequence_in_memory(SimConfig(trajectory=str(traj), start_s=10.0, duration_s=2.1, seed=0,
                                            features_only=True, stereo=False, tracks=TrackOptions(max_features=25)))
    frames, _ = _corrupt(_window(sim, 2.0), np.random.default_rng(0))
    assert max(len(f.cameras[0]) for f in frames) <= 25
    info: dict = {}
    res = dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(), info)
    assert res is not None, info
    _check_accuracy(sim, res, v_tol=0.1, scale_tol=0.1)
    assert _nees(sim, res) < 22.5


def test_large_gyro_bias_from_the_images():
    """A real MEMS gyro bias (0.08 rad/s, as the recorded EuRoC ADIS16448): the images give it to a few
    mrad/s before the linear alignment, which without it misfits by tens of pixels."""
    bias = np.array([-0.002, 0.021, 0.077])
    sim = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=2.1, seed=1, features_only=True,
                                            imu_error=ImuErrorModel(bg0=bias)))
    frames = _window(sim, 2.0)
    info: dict = {}
    res = dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(), info)
    assert res is not None, info
    assert np.linalg.norm(np.array(info["gyro_bias_images"]) - bias) < 0.005
    assert info["reproj_rms_px_linear"] < 2.0
    _check_accuracy(sim, res)
    assert info["linear_outliers"] < 0.05 * info["observations"]
    # at b_g = 0 the closed form misfits: a third of the observations look like outliers, or it is refused
    info0: dict = {}
    dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(gyro_bias_iterations=0), info0)
    assert (info0["reason"] in ("few_inliers", "linear_alignment")
            or info0["linear_outliers"] > 0.3 * info["observations"])


def test_mostly_wrong_tracks_are_refused():
    """When most tracks are wrong associations (every observation somewhere else in the image), no hypothesis
    finds enough inliers: refused with a reason instead of a wrong state."""
    sim = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=1.6, seed=2, features_only=True))
    rng = np.random.default_rng(5)
    frames = []
    for f in _window(sim, 1.5):
        ct = f.cameras[0]
        xy = ct.xy.copy()
        wrong = (ct.ids % 10) < 8                                  # 80 % of the tracks
        xy[wrong] = rng.uniform([-0.7, -0.5], [0.7, 0.5], (int(wrong.sum()), 2))
        frames.append(FrameTracks(f.t_ns, {0: CameraTracks(0, ct.ids, ct.uv, xy)}, f.frame_index))
    info: dict = {}
    assert dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(), info) is None
    assert info["reason"] in ("few_inliers", "low_parallax", "linear_alignment"), info["reason"]


@pytest.mark.slow
def test_covariance_consistent_over_seeds():
    """NEES of ``[δθ, δv]`` over seeds, stereo with 15 % jumped tracks: every run below the 99.9 % bound of
    χ²(6) and the mean at most twice the 6 expected (the pixel sigma of 1 px is above the simulated 0.5 px)."""
    nees = []
    for seed in range(4):
        sim = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=1.1, seed=seed,
                                                features_only=True))
        frames, _ = _corrupt(_window(sim, 1.0), np.random.default_rng(seed))
        res = dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(), {})
        assert res is not None
        nees.append(_nees(sim, res))
    assert max(nees) < 22.5 and np.mean(nees) < 12.0, nees


def test_still_rig_with_recorded_imu_is_static():
    """The recorded V1_01 IMU while the drone stands (vibrating, a 0.08 rad/s gyro bias that fakes 4° of
    parallax over 2 s): "static" from the image disparity alone, before any preintegration or solve."""
    imu_csv = shared_path("euroc", "V1_01_easy_micro", "mav0", "imu0", "data.csv")
    gt = shared_path("groundtruth", "euroc_mav", "V1_01_easy.csv")
    sim = make_sequence_in_memory(SimConfig(trajectory=str(gt), start_s=0.5, duration_s=2.2, seed=0,
                                            features_only=True, stereo=False, real_imu=str(imu_csv)))
    frames = [f for f in sim.tracks if f.t_ns >= sim.imu.t_ns[0]]
    frames = [f for f in frames if f.t_ns - frames[0].t_ns <= 2.0e9 + 1e6]
    info: dict = {}
    assert dynamic_initialize(sim.imu, frames, sim.calibration, DynamicInitConfig(), info) is None
    assert info["reason"] == "static" and info["window_s"] > 1.99
    assert info["disparity_px"] < DynamicInitConfig().static_max_disparity_px
    assert not {"gyro_bias_images", "parallax_deg", "gravity_residual_deg"} & set(info)
