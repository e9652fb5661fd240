"""Online IMU-intrinsics calibration: parametrisation, propagation Jacobians, covariance bookkeeping,
equivalence with the plain filter at identity, and convergence on the synthetic world."""

from __future__ import annotations

import numpy as np
import pytest

from backend.estimator import Estimator, EstimatorConfig
from backend.imu_intrinsics import (
    ImuIntrinsics,
    IntrinsicsLayout,
    correct_readings,
    intrinsics_from_lecture,
    mat_to_tri,
    prior_covariance,
    tri_to_mat,
)
from backend.propagation import propagate
from backend.state import ImuState, StateManager
from vio.bench.runs import run_synthetic
from vio.calib import euroc_calibration
from vio.errors import ConfigError
from vio.geometry import numerical_jacobian, so3_exp, so3_log
from vio.imu import G_VEC, ImuErrorModel, ImuNoise
from vio.sim.analytic import AnalyticTrajectory, generate

FULL = IntrinsicsLayout(True, True)


def _state(rng: np.random.Generator) -> ImuState:
    return ImuState(0, so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), rng.normal(0, 1, 3),
                    rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3))


def _intr(rng: np.random.Generator, layout: IntrinsicsLayout = FULL) -> ImuIntrinsics:
    Dw = np.tril(np.eye(3) + rng.normal(0, 0.02, (3, 3)))
    Da = np.tril(np.eye(3) + rng.normal(0, 0.02, (3, 3)))
    Ts = rng.normal(0, 2e-3, (3, 3))
    return ImuIntrinsics(layout, Dw, Da, Ts)


def _minus(a: ImuState, b: ImuState) -> np.ndarray:
    return np.concatenate([so3_log(b.R.T @ a.R), a.p - b.p, a.v - b.v, a.bg - b.bg, a.ba - b.ba])


def _motion(rng, n=10):
    dt = np.full(n, 0.005)
    w = rng.normal(0, 1.0, (n, 3))
    a = rng.normal(0, 3.0, (n, 3)) - G_VEC
    return dt, w, a


def _run(x: ImuState, intr: ImuIntrinsics, dt, w, a) -> ImuState:
    r = propagate(x, dt, w, a, ImuNoise(), intrinsics=intr)
    return ImuState(0, r.R, r.p, r.v, x.bg, x.ba)


# ---------------------------------------------------------------------------------------------
def test_parametrisation_round_trip_and_correction_inverts_the_model(rng):
    L = np.tril(rng.normal(0, 1, (3, 3)))
    np.testing.assert_array_equal(tri_to_mat(mat_to_tri(L)), L)
    with pytest.raises(ConfigError):
        mat_to_tri(np.eye(3) + np.triu(np.ones((3, 3)), 1) * 0.01)
    # the lecture's model, then the filter's correction with D = T⁻¹: the true rate and force come back
    T_g = np.tril(np.eye(3) + rng.normal(0, 0.01, (3, 3)))
    T_a = np.tril(np.eye(3) + rng.normal(0, 0.01, (3, 3)))
    T_s = rng.normal(0, 1e-3, (3, 3))
    model = ImuErrorModel(T_a=T_a, T_g=T_g, T_s=T_s)
    w, a = rng.normal(0, 1, (20, 3)), rng.normal(0, 5, (20, 3))
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    wm, am = model.apply(w, a, bg, ba)
    x = intrinsics_from_lecture(FULL, T_g, T_a, T_s)
    wc, ac = x.correct(wm, am, bg, ba)
    np.testing.assert_allclose(wc, w, atol=1e-12)
    np.testing.assert_allclose(ac, a, atol=1e-12)
    np.testing.assert_allclose(x.T_g, T_g, atol=1e-12)
    np.testing.assert_allclose(x.T_a, T_a, atol=1e-12)


@pytest.mark.parametrize("layout", [FULL, IntrinsicsLayout(True, False), IntrinsicsLayout(False, True)])
def test_reading_jacobians_match_numerical(rng, layout):
    x = _intr(rng, layout)
    wm, am = rng.normal(0, 1, (4, 3)), rng.normal(0, 5, (4, 3)) - G_VEC
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    Jw, Ja = x.reading_jacobians(wm, am, bg, ba)

    def f(v):
        y = ImuIntrinsics(layout, x.Dw, x.Da, x.Ts)
        y.value = v
        wc, ac = y.correct(wm, am, bg, ba)
        return np.concatenate([wc.reshape(-1), ac.reshape(-1)])

    num = numerical_jacobian(f, x.value.copy())
    np.testing.assert_allclose(np.concatenate([Jw.reshape(-1, x.size), Ja.reshape(-1, x.size)]), num, atol=1e-8)


@pytest.mark.parametrize("use_fej", [True, False])
def test_transition_and_intrinsic_columns_match_numerical(rng, use_fej):
    """Φ (incl. the bias columns through D_ω, D_a, T_s) and Φ_x against central differences of the mean."""
    x = _state(rng)
    intr = _intr(rng)
    dt, w, a = _motion(rng)
    res = propagate(x, dt, w, a, ImuNoise(), use_fej=use_fej, intrinsics=intr)
    x1 = _run(x, intr, dt, w, a)

    def plus_imu(d):
        y = x.copy()
        y.apply(d)
        y.set_fej()
        return y

    num = numerical_jacobian(lambda d: _minus(_run(plus_imu(d), intr, dt, w, a), x1), np.zeros(15))
    np.testing.assert_allclose(res.Phi, num, atol=1e-6)

    def with_intr(v):
        y = ImuIntrinsics(FULL, intr.Dw, intr.Da, intr.Ts)
        y.value = v
        return _minus(_run(x, y, dt, w, a), x1)

    num_x = numerical_jacobian(with_intr, intr.value.copy())
    assert res.Phi_x.shape == (15, intr.size)
    np.testing.assert_allclose(res.Phi_x, num_x, atol=1e-6)
    assert np.all(res.Phi_x[9:15] == 0)                        # biases do not depend on the intrinsics


def test_identity_intrinsics_give_the_plain_propagation(rng):
    x = _state(rng)
    dt, w, a = _motion(rng)
    r0 = propagate(x, dt, w, a, ImuNoise())
    r1 = propagate(x, dt, w, a, ImuNoise(), intrinsics=ImuIntrinsics(FULL))
    assert r0.Phi_x is None
    for name in ("R", "p", "v", "Phi", "Q"):
        np.testing.assert_allclose(getattr(r1, name), getattr(r0, name), atol=1e-12, err_msg=name)


def test_propagate_with_equals_the_augmented_transition(rng):
    """StateManager.propagate_with == full-state Φ_aug P Φ_augᵀ + Q with the intrinsics held constant."""
    x = _state(rng)
    intr = _intr(rng)
    sm = StateManager(x, np.eye(15))
    sm.add_block(intr, prior_covariance(intr.layout, 0.01, 0.01, 1e-3))
    A = rng.normal(0, 0.1, (sm.dim, sm.dim))
    sm.P = A @ A.T + np.eye(sm.dim) * 1e-4                       # correlated IMU / intrinsics
    sm.clone_imu(0)
    P0 = sm.P.copy()
    dt, w, a = _motion(rng)
    res = propagate(x, dt, w, a, ImuNoise(), intrinsics=intr)
    sm.propagate_with(res.Phi, res.Phi_x, [intr], res.Q)
    n = P0.shape[0]
    Phi_aug = np.eye(n)
    Phi_aug[x.slice, x.slice] = res.Phi
    Phi_aug[x.slice, intr.slice] = res.Phi_x
    Q_aug = np.zeros((n, n))
    Q_aug[x.slice, x.slice] = res.Q
    np.testing.assert_allclose(sm.P, Phi_aug @ P0 @ Phi_aug.T + Q_aug, atol=1e-12)
    assert sm.is_spd()                                          # Q > 0 separates the IMU from its clone


def test_config_validation():
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes(
            {"calib.imu_init_T_a": (1.0,) * 9}).validate()           # needs calib.imu_intrinsics
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"calib.imu_intrinsics": True, "calib.imu_init_T_a": (1.0, 0.0)}).validate()
    with pytest.raises(ConfigError):                                           # upper-triangular T_ω
        EstimatorConfig().with_changes(
            {"calib.imu_intrinsics": True, "calib.imu_init_T_g": (1, 0.01, 0, 0, 1, 0, 0, 0, 1)}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"calib.g_sensitivity": True, "calib.sigma_g_sensitivity": 0.0}).validate()
    cfg = EstimatorConfig.from_dict({"calib": {"imu_intrinsics": True,
                                               "imu_init_T_a": [1.01, 0, 0, 0, 1, 0, 0, 0, 1]}})
    cfg.validate()
    assert cfg.calib.imu_init_T_a[0] == 1.01


# ---------------------------------------------------------------------------------------------
GENTLE = AnalyticTrajectory(still_s=2.0, ramp_s=2.0)


def test_identity_truth_same_trajectory_as_off():
    """Option on, truth without intrinsic errors, filter at identity: same trajectory as the plain filter
    (the intrinsics are only corrected by the tiny noise-driven updates)."""
    calib = euroc_calibration(True)
    seq = generate(calib, 6.0, GENTLE, seed=11)
    off = run_synthetic(seq, calib)
    on = run_synthetic(seq, calib, EstimatorConfig().with_changes({"calib.imu_intrinsics": True,
                                                                   "calib.g_sensitivity": True}))
    np.testing.assert_array_equal(on.frame_idx, off.frame_idx)
    assert np.max(np.linalg.norm(on.p - off.p, axis=1)) < 8e-3   # 5.1 mm measured with the stop-aware ZUPT
    assert abs(on.ate_m - off.ate_m) < 2e-3


def test_on_with_tight_prior_is_numerically_the_plain_filter():
    """With a (nearly) zero prior the intrinsic block cannot move: the estimate equals the off case."""
    calib = euroc_calibration(True)
    seq = generate(calib, 4.0, GENTLE, seed=12)
    off = run_synthetic(seq, calib)
    cfg = EstimatorConfig().with_changes({"calib.imu_intrinsics": True,
                                          "calib.sigma_imu_scale": 1e-12,
                                          "calib.sigma_imu_misalignment": 1e-12})
    on = run_synthetic(seq, calib, cfg)
    np.testing.assert_allclose(on.p, off.p, atol=1e-9)
    np.testing.assert_allclose(on.cov_pose, off.cov_pose, rtol=1e-6, atol=1e-15)


def _run_with_errors(calib, seq, cfg):
    est = Estimator(calib, cfg)
    imu = seq.imu
    j = 0
    for fr in seq.frames:
        while j < len(imu) and imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(imu[j])
            j += 1
        est.feed_tracks(fr)
    return est


@pytest.mark.slow
def test_scale_error_converges_stereo():
    """Truth: 1 % scale error on every gyro/accel axis plus lower-triangular misalignment; the filter starts
    at identity. The gyro scale converges, the errors stay within a few sigma (NEES), ATE is not worse."""
    calib = euroc_calibration(True)
    T_g = np.array([[1.01, 0, 0], [0.003, 0.99, 0], [-0.002, 0.004, 1.01]])
    T_a = np.array([[0.99, 0, 0], [-0.003, 1.01, 0], [0.002, 0.003, 0.99]])
    seq = generate(calib, 20.0, GENTLE, seed=13, imu_error=ImuErrorModel(T_a=T_a, T_g=T_g))
    off = run_synthetic(seq, calib)
    cfg = EstimatorConfig().with_changes({"calib.imu_intrinsics": True})
    on = run_synthetic(seq, calib, cfg)
    est = _run_with_errors(calib, seq, cfg)
    e = est.imu_intrinsics_estimate()
    x_true = np.concatenate([mat_to_tri(np.linalg.inv(T_g)), mat_to_tri(np.linalg.inv(T_a))])
    err = e.value - x_true
    nees = float(err @ np.linalg.solve(e.cov, err))
    scale_err_g = np.abs(np.diag(e.T_g) - np.diag(T_g))
    assert np.all(scale_err_g < 2e-3), scale_err_g                  # from 1 % to < 0.2 %
    assert nees < 3 * 12, nees                                       # consistent (12 dof)
    assert on.ate_m <= off.ate_m * 1.05
    # the plain model with these errors and the calibrated one both keep the state finite
    assert np.all(np.isfinite(on.p))


def test_correct_readings_matches_block(rng):
    x = _intr(rng)
    wm, am = rng.normal(0, 1, (3, 3)), rng.normal(0, 5, (3, 3))
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    np.testing.assert_array_equal(np.hstack(x.correct(wm, am, bg, ba)),
                                  np.hstack(correct_readings(wm, am, bg, ba, x.Dw, x.Da, x.Ts)))
