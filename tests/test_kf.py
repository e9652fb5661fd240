"""Kalman filter and EKF: lecture formulas, Monte Carlo NEES/NIS consistency, range-bearing EKF, gating."""

from __future__ import annotations

import numpy as np
import pytest

from backend.kf import (
    ExtendedKalmanFilter,
    KalmanFilter,
    chi2_band,
    chi2_threshold,
    gaussian_condition,
    gaussian_marginal,
    mahalanobis2,
    nees,
)
from vio.errors import VioError
from vio.geometry import numerical_jacobian
from vio.motion.extrapolation import cv_process_noise, cv_transition


def _spd(rng, n):
    M = rng.normal(size=(n, n))
    return M @ M.T + n * np.eye(n)


def test_predict_is_the_marginal_and_update_the_conditional_of_the_joint_gaussian(rng):
    n, m = 4, 2
    kf = KalmanFilter(rng.normal(size=n), _spd(rng, n))
    A, Q = rng.normal(size=(n, n)), _spd(rng, n)
    mean, cov = kf.joint_prediction(A, Q)
    mu, S = gaussian_marginal(mean, cov, np.arange(n, 2 * n))
    kf.predict(A, Q)
    np.testing.assert_allclose(kf.x, mu)
    np.testing.assert_allclose(kf.P, S, atol=1e-10)
    # update = conditioning the joint of (x, z) on the measured z
    H, R = rng.normal(size=(m, n)), _spd(rng, m)
    z = rng.normal(size=m)
    joint_mean = np.concatenate([kf.x, H @ kf.x])
    PH = kf.P @ H.T
    joint_cov = np.block([[kf.P, PH], [PH.T, H @ PH + R]])
    mu_c, P_c = gaussian_condition(joint_mean, joint_cov, np.arange(n, n + m), z)
    res = kf.update(z, H, R)
    np.testing.assert_allclose(kf.x, mu_c, atol=1e-10)
    np.testing.assert_allclose(kf.P, P_c, atol=1e-10)
    assert res.accepted and res.innovation.shape == (m,)
    np.testing.assert_allclose(res.nis, mahalanobis2(res.innovation, res.S))


def test_joseph_form_equals_standard_for_optimal_gain_and_control_input(rng):
    n = 3
    P0, x0 = _spd(rng, n), rng.normal(size=n)
    a = KalmanFilter(x0, P0)
    b = KalmanFilter(x0, P0, joseph=True)
    A, Q, B, u = rng.normal(size=(n, n)), _spd(rng, n), rng.normal(size=(n, 1)), np.array([0.7])
    for f in (a, b):
        f.predict(A, Q, B, u)
        f.update(rng.normal(size=2) * 0 + 1.0, np.eye(n)[:2], np.eye(2) * 0.5)
    np.testing.assert_allclose(a.x, b.x)
    np.testing.assert_allclose(a.P, b.P, atol=1e-10)
    np.testing.assert_allclose(a.x[:], b.x)  # same mean
    assert np.all(np.linalg.eigvalsh(b.P) > 0)


def _cv_run(rng, steps=60, dt=0.1, q=0.5, sigma=0.3, joseph=False):
    A, Q = cv_transition(dt, 2), cv_process_noise(dt, q, 2)
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R = sigma**2 * np.eye(2)
    P0 = np.diag([1.0, 1.0, 0.5, 0.5])
    x_true = rng.multivariate_normal(np.array([0.0, 0.0, 1.0, -0.5]), P0)
    kf = KalmanFilter([0.0, 0.0, 1.0, -0.5], P0, joseph=joseph)
    L = np.linalg.cholesky(Q)
    nees_k, nis_k, err = [], [], []
    for _ in range(steps):
        x_true = A @ x_true + L @ rng.normal(size=4)
        kf.predict(A, Q)
        z = H @ x_true + sigma * rng.normal(size=2)
        nis_k.append(kf.update(z, H, R).nis)
        nees_k.append(kf.nees(x_true))
        err.append(np.linalg.norm(kf.x[:2] - x_true[:2]))
    return np.array(nees_k), np.array(nis_k), np.array(err)


@pytest.mark.parametrize("joseph", [False, True])
def test_constant_velocity_tracking_is_consistent_over_monte_carlo(joseph):
    rng = np.random.default_rng(2024)
    runs = 150
    res = [_cv_run(rng, joseph=joseph) for _ in range(runs)]
    nees_mc = np.stack([r[0] for r in res])            # (runs, steps)
    nis_mc = np.stack([r[1] for r in res])
    lo, hi = chi2_band(4, runs)                        # chi2.ppf([0.025, 0.975], N n) / N
    mean_nees = nees_mc.mean(axis=0)
    inside = (mean_nees > lo) & (mean_nees < hi)
    assert inside.mean() > 0.9, (lo, hi, mean_nees)    # ~95 % of the time steps inside the band
    assert lo < mean_nees.mean() < hi * 1.01
    lo2, hi2 = chi2_band(2, runs)
    mean_nis = nis_mc.mean(axis=0)
    assert ((mean_nis > lo2) & (mean_nis < hi2)).mean() > 0.9
    # and the filter actually tracks: position RMSE below the measurement noise
    err = np.stack([r[2] for r in res])
    assert np.sqrt(np.mean(err[:, 10:] ** 2)) < 0.3 * np.sqrt(2)


def test_an_overconfident_filter_fails_the_nees_band():
    # The test must be able to fail: with Q ten times too small the mean NEES leaves the band.
    rng = np.random.default_rng(7)
    dt, q, sigma, runs = 0.1, 0.5, 0.3, 100
    A, Q = cv_transition(dt, 2), cv_process_noise(dt, q, 2)
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    vals = []
    for _ in range(runs):
        x_true = np.array([0.0, 0.0, 1.0, -0.5])
        kf = KalmanFilter(x_true, np.eye(4) * 1e-6)
        for _ in range(40):
            x_true = A @ x_true + np.linalg.cholesky(Q) @ rng.normal(size=4)
            kf.predict(A, Q / 10)
            kf.update(H @ x_true + sigma * rng.normal(size=2), H, sigma**2 * np.eye(2))
        vals.append(kf.nees(x_true))
    assert np.mean(vals) > chi2_band(4, runs)[1]


# ----------------------------------------------------------------------------------------------
# EKF: range-bearing tracking of a constant-velocity target from a fixed sensor at the origin
# ----------------------------------------------------------------------------------------------
def _h(x):
    return np.array([np.hypot(x[0], x[1]), np.arctan2(x[1], x[0])])


def _H(x):
    r2 = x[0] ** 2 + x[1] ** 2
    r = np.sqrt(r2)
    return np.array([[x[0] / r, x[1] / r, 0, 0], [-x[1] / r2, x[0] / r2, 0, 0]])


def _wrap(z, zhat):
    d = z - zhat
    d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi
    return d


def test_range_bearing_jacobian_is_right(rng):
    x = np.array([3.0, -4.0, 1.0, 2.0])
    np.testing.assert_allclose(_H(x), numerical_jacobian(_h, x), atol=1e-8)


def test_ekf_range_bearing_error_and_nees():
    rng = np.random.default_rng(99)
    dt, q, runs, steps = 0.1, 0.05, 100, 80
    A, Q = cv_transition(dt, 2), cv_process_noise(dt, q, 2)
    R = np.diag([0.1**2, np.radians(1.0) ** 2])
    P0 = np.diag([0.5, 0.5, 0.2, 0.2])
    nees_mc = np.zeros((runs, steps))
    err_end = []
    for r in range(runs):
        x_true = rng.multivariate_normal([10.0, 5.0, -1.0, 0.5], P0)
        ekf = ExtendedKalmanFilter([10.0, 5.0, -1.0, 0.5], P0, joseph=True)
        Lq = np.linalg.cholesky(Q)
        for k in range(steps):
            x_true = A @ x_true + Lq @ rng.normal(size=4)
            ekf.predict_nonlinear(lambda x, u: A @ x, lambda x, u: A, Q)
            z = _h(x_true) + np.sqrt(np.diag(R)) * rng.normal(size=2)
            ekf.update_nonlinear(z, _h, _H, R, residual=_wrap)
            nees_mc[r, k] = ekf.nees(x_true)
        err_end.append(np.linalg.norm(ekf.x[:2] - x_true[:2]))
    # position error bound: below the single-shot cross-range error (range · σ_bearing ≈ 0.19 m)
    assert np.sqrt(np.mean(np.square(err_end))) < 0.15
    lo, hi = chi2_band(4, runs, 0.99)
    mean_nees = nees_mc.mean(axis=0)
    assert ((mean_nees > lo) & (mean_nees < hi)).mean() > 0.85
    assert mean_nees.mean() < hi


def test_gating_rejects_an_injected_outlier():
    rng = np.random.default_rng(5)
    dt, q, sigma = 0.1, 0.5, 0.3
    A, Q = cv_transition(dt, 2), cv_process_noise(dt, q, 2)
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R = sigma**2 * np.eye(2)
    x_true = np.array([0.0, 0.0, 1.0, -0.5])
    kf = KalmanFilter(x_true, np.eye(4) * 0.1, gate=0.999)
    accepted = []
    for k in range(50):
        x_true = A @ x_true + np.linalg.cholesky(Q) @ rng.normal(size=4)
        kf.predict(A, Q)
        z = H @ x_true + sigma * rng.normal(size=2)
        if k == 30:
            z = z + np.array([5.0, -4.0])              # outlier
            x_before, P_before = kf.x.copy(), kf.P.copy()
        res = kf.update(z, H, R)
        accepted.append(res.accepted)
        if k == 30:
            assert not res.accepted and res.nis > chi2_threshold(2, 0.999)
            np.testing.assert_array_equal(kf.x, x_before)
            np.testing.assert_array_equal(kf.P, P_before)
    assert sum(accepted) >= 47                          # inliers pass a 99.9 % gate
    # without the gate the same outlier pulls the estimate
    kf2 = KalmanFilter(kf.x, kf.P)
    kf2.update(H @ kf.x + np.array([5.0, -4.0]), H, R, gate=None)
    assert np.linalg.norm(kf2.x[:2] - kf.x[:2]) > 1.0


def test_helpers_and_errors(rng):
    P = _spd(rng, 3)
    e = rng.normal(size=3)
    assert nees(e, np.zeros(3), P) == pytest.approx(e @ np.linalg.inv(P) @ e)
    lo, hi = chi2_band(3, 1)
    assert lo < 3 < hi
    with pytest.raises(VioError, match="positive"):
        KalmanFilter(np.zeros(2), -np.eye(2))
