"""Noise read off a still window and adapted online: they converge to the true noise on simulated data."""

from __future__ import annotations

import numpy as np
import pytest

from backend.config import NoiseConfig
from backend.noise import NoiseAdapter, match_covariance


def _innovations(rng, n, alpha, beta, outliers=0):
    """Per feature: whitened residuals r ~ N(0, alpha H P Hᵀ + beta I) of d = 2k-3 rows; returns the terms."""
    rtr, hph, dof = [], [], []
    for i in range(n):
        d = int(rng.integers(3, 20))
        H = rng.normal(size=(d, 12)) * rng.uniform(0.05, 3.0)        # feature-dependent magnitude
        P = np.diag(rng.uniform(0.2, 1.0, 12))
        S_true = alpha * H @ P @ H.T + beta * np.eye(d)
        r = np.linalg.cholesky(S_true) @ rng.normal(size=d)
        if i < outliers:
            r = r + rng.normal(size=d) * 30.0
        rtr.append(r @ r)
        hph.append(np.trace(H @ P @ H.T))
        dof.append(d)
    return np.array(rtr), np.array(hph), np.array(dof)


@pytest.mark.parametrize(("alpha", "beta", "tol_beta"), [(1.0, 1.0, 0.1), (25.0, 1.0, 0.3), (4.0, 0.3, 0.2),
                                                     (1.0, 4.0, 0.1)])
def test_covariance_matching_recovers_the_scales(rng, alpha, beta, tol_beta):
    m = match_covariance(*_innovations(rng, 2000, alpha, beta))
    a, b, n = m.alpha, m.beta, m.n
    assert n > 1990                        # no valid feature is cut
    assert a == pytest.approx(alpha, rel=0.1) and b == pytest.approx(beta, rel=tol_beta)


def test_covariance_matching_ignores_outlier_tracks(rng):
    m = match_covariance(*_innovations(rng, 2000, 9.0, 1.0, outliers=100))
    a, b, n = m.alpha, m.beta, m.n
    assert a == pytest.approx(9.0, rel=0.15) and b == pytest.approx(1.0, rel=0.25)
    assert n < 1970                        # the gross outliers carry no weight
    plain = _innovations(np.random.default_rng(3), 2000, 9.0, 1.0, outliers=100)
    b_ls = np.linalg.lstsq(np.stack(plain[1:], axis=1), plain[0], rcond=None)[0][1]
    assert b_ls > 10.0                     # a plain least-squares fit takes the outliers for pixel noise
    assert not match_covariance(np.ones(3), np.ones(3), np.ones(3)).ok


def test_adapter_converges_to_the_true_scale(rng):
    """A closed loop: the IMU noise really is 6x the assumed one and the pixel noise 1.5x; in the filter's
    whitened units the state covariance is (6 / imu_scale)² too small and the measurement noise
    (1.5² / pixel_var_scale) too small. The adapter's steps bring both to the truth, within the bounds."""
    true_density, true_pixel = 6.0, 1.5
    ad = NoiseAdapter(NoiseConfig(adapt_frames=10, adapt_gain=0.5, max_scale=30.0))
    for step in range(60):
        alpha = (true_density / ad.imu_scale) ** 2
        beta = true_pixel ** 2 / ad.pixel_var_scale
        for _ in range(10):
            ad.add(*_innovations(rng, 30, alpha, beta))
            ad.end_frame(step)
    assert ad.imu_scale == pytest.approx(true_density, rel=0.1)
    assert ad.pixel_var_scale == pytest.approx(true_pixel ** 2, rel=0.15)
    off = NoiseAdapter(NoiseConfig(adapt="none", adapt_frames=5))
    off.add(*_innovations(rng, 30, 50.0, 1.0))
    assert not any(off.end_frame(k) for k in range(10)) and off.imu_scale == 1.0
