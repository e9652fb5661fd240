"""Simulator IMU self-checks: RK4 dead reckoning of the noise-free IMU reproduces the trajectory, the noise
statistics match the configured densities (std, random-walk growth, Allan deviation), the error model."""

from __future__ import annotations

import numpy as np
import pytest

from vio.errors import ConfigError
from vio.geometry import quat_multiply, quat_normalize, quat_to_rot, rot_to_quat, so3_log
from vio.imu import EUROC_ADIS16448, G_VEC, ImuErrorModel, ImuNoise, synthesize_imu
from vio.motion.bspline import SE3BSpline
from vio.sim.trajectories import SHAPES, builtin_trajectory


def _qdot(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    return 0.5 * quat_multiply(q, np.array([w[0], w[1], w[2], 0.0]))


def rk4_integrate(t_ns, gyro, accel, q0, p0, v0):
    """Classic RK4 of q̇ = ½ q ⊗ ω, ṗ = v, v̇ = R a + g with the readings linearly interpolated between samples."""
    q, p, v = q0.copy(), p0.copy(), v0.copy()
    P = [p.copy()]
    Q = [q.copy()]
    for k in range(len(t_ns) - 1):
        dt = (t_ns[k + 1] - t_ns[k]) * 1e-9
        w0, w1 = gyro[k], gyro[k + 1]
        a0, a1 = accel[k], accel[k + 1]
        wm, am = 0.5 * (w0 + w1), 0.5 * (a0 + a1)

        def f(q, v, w, a):
            return _qdot(q, w), v, quat_to_rot(quat_normalize(q)) @ a + G_VEC

        k1q, k1p, k1v = f(q, v, w0, a0)
        k2q, k2p, k2v = f(q + 0.5 * dt * k1q, v + 0.5 * dt * k1v, wm, am)
        k3q, k3p, k3v = f(q + 0.5 * dt * k2q, v + 0.5 * dt * k2v, wm, am)
        k4q, k4p, k4v = f(q + dt * k3q, v + dt * k3v, w1, a1)
        q = quat_normalize(q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q))
        p = p + dt / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        P.append(p.copy())
        Q.append(q.copy())
    return np.array(Q), np.array(P)


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_noise_free_imu_dead_reckoning_reproduces_trajectory(shape: str) -> None:
    s = builtin_trajectory(shape, 10.0, seed=3)
    t = s.sample_times(200.0)
    k = s.kinematics(t)
    imu, biases = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, EUROC_ADIS16448.scaled(0.0),
                                 ImuErrorModel.ideal(), np.random.default_rng(0))
    assert np.all(biases == 0)
    Q, P = rk4_integrate(imu.t_ns, imu.gyro, imu.accel, rot_to_quat(k["R_GI"][0]), k["p"][0], k["v"][0])
    drift = np.linalg.norm(P - k["p"], axis=1)
    assert drift.max() < 0.01, f"{shape}: position drift {drift.max():.4f} m over 10 s"
    rot_err = np.linalg.norm(so3_log(np.swapaxes(quat_to_rot(Q), -1, -2) @ k["R_GI"]), axis=1)
    assert rot_err.max() < 1e-3
    # the motion is not trivial
    assert np.ptp(k["p"], axis=0).max() > 0.5


def _static(duration_s: float, rate: float) -> tuple[np.ndarray, dict]:
    R = np.repeat(np.eye(3)[None], 6, 0)
    s = SE3BSpline.from_control_points(R, np.zeros((6, 3)), 0, int(duration_s * 1e9 / 2))
    t = s.sample_times(rate)
    return t, s.kinematics(t)


def test_white_noise_and_random_walk_statistics() -> None:
    rate = 200.0
    noise = ImuNoise(rate_hz=rate)
    t, k = _static(600.0, rate)
    imu, b = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, noise, ImuErrorModel.ideal(),
                            np.random.default_rng(1))
    d = noise.discrete(rate)
    # white noise: readings minus the true bias and the true signal
    g_res = imu.gyro - b[:, :3]
    a_res = imu.accel - b[:, 3:] - np.array([0, 0, 9.81])
    assert np.std(g_res) == pytest.approx(d["gyro_noise"], rel=0.02)
    assert np.std(a_res) == pytest.approx(d["accel_noise"], rel=0.02)
    # random walk: increments over τ have std σ_w √τ
    for col, sig in ((slice(0, 3), noise.gyro_walk), (slice(3, 6), noise.accel_walk)):
        lag = int(rate * 1.0)
        inc = b[lag:, col] - b[:-lag, col]
        assert np.std(inc[::lag]) == pytest.approx(sig * 1.0, rel=0.08)


def test_allan_deviation_of_static_output_matches_densities() -> None:
    allan = pytest.importorskip("vio.allan")
    rate = 100.0
    noise = ImuNoise(rate_hz=rate)
    t, k = _static(3000.0, rate)
    imu, _ = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, noise, ImuErrorModel.ideal(),
                            np.random.default_rng(2))
    est = allan.analyse_imu(imu.t_ns, imu.gyro, imu.accel).summary()
    assert est["gyro_noise"] == pytest.approx(noise.gyro_noise, rel=0.05)
    assert est["accel_noise"] == pytest.approx(noise.accel_noise, rel=0.05)
    assert est["gyro_walk"] == pytest.approx(noise.gyro_walk, rel=0.3)
    assert est["accel_walk"] == pytest.approx(noise.accel_walk, rel=0.3)


def test_error_model_terms_are_applied(rng) -> None:
    s = builtin_trajectory("handheld", 3.0, seed=1)
    t = s.sample_times(200.0)
    k = s.kinematics(t)
    model = ImuErrorModel.preset("full", rng)
    assert not np.allclose(model.T_a, np.eye(3)) and not np.allclose(model.T_s, 0)
    imu, b = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, EUROC_ADIS16448.scaled(0.0), model, rng)
    a_I = np.einsum("nji,nj->ni", k["R_GI"], k["a_G"] - G_VEC)
    assert np.allclose(b[0], np.concatenate([model.bg0, model.ba0]))
    assert np.allclose(imu.accel, a_I @ model.T_a.T + model.ba0, atol=1e-12)
    assert np.allclose(imu.gyro, k["omega_I"] @ model.T_g.T + a_I @ model.T_s.T + model.bg0, atol=1e-12)
    # undoing the model recovers the true specific force
    rec = np.linalg.solve(model.T_a, (imu.accel - b[:, 3:]).T).T
    assert np.allclose(rec, a_I, atol=1e-9)


def test_determinism_and_bad_model() -> None:
    s = builtin_trajectory("figure8", 2.0, seed=0)
    t = s.sample_times(200.0)
    k = s.kinematics(t)
    a = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, EUROC_ADIS16448, None, np.random.default_rng(5))
    b = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, EUROC_ADIS16448, None, np.random.default_rng(5))
    assert np.array_equal(a[0].gyro, b[0].gyro) and np.array_equal(a[1], b[1])
    with pytest.raises(ConfigError):
        ImuErrorModel.preset("nonsense", np.random.default_rng(0))
    with pytest.raises(ConfigError):
        ImuErrorModel(T_a=np.eye(2))


def test_recorded_trajectory_dead_reckoning() -> None:
    """The same self-check on a spline fitted to real motion-capture ground truth (EuRoC V1_02)."""
    from conftest import shared_path

    from vio.sim.trajectories import recorded_trajectory

    s = recorded_trajectory(shared_path("groundtruth", "euroc_mav", "V1_02_medium.txt"), 10.0, 10.0)
    t = s.sample_times(200.0)
    k = s.kinematics(t)
    imu, _ = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t, EUROC_ADIS16448.scaled(0.0),
                            ImuErrorModel.ideal(), np.random.default_rng(0))
    _, P = rk4_integrate(imu.t_ns, imu.gyro, imu.accel, rot_to_quat(k["R_GI"][0]), k["p"][0], k["v"][0])
    assert np.linalg.norm(P - k["p"], axis=1).max() < 0.01
