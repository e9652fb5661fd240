"""The MSCKF update as the textbook EKF, for tests of the whitened, batched one in ``backend/msckf.py``."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.linalg import block_diag, null_space

from backend.msckf import USED, measurement_jacobians, msckf_update
from vio.geometry import so3_exp


def check_against_textbook_ekf(sm, clones, obs, ext, params, p_G: np.ndarray, frame_of: dict[int, int],
                               feature_R: Callable[[int, list[int], np.ndarray], np.ndarray]) -> None:
    """Build every feature's measurements one observation at a time (``measurement_jacobians``), project them on
    the left null space ``N`` of ``H_f`` and update with the full noise ``Nᵀ R N`` (``R = feature_R(j, ms, ages)``
    for feature ``j``'s observations ``ms``, ages in frame numbers from its first), then run ``msckf_update`` and
    check that the Mahalanobis distances, the covariance and the clones' corrections agree."""
    Hs, rs, Rs, gammas, P0 = [], [], [], [], sm.P.copy()
    for j in range(len(obs)):
        rows_H, rows_f, res, ages, ms = [], [], [], [], []
        for m in np.flatnonzero(obs.mask[j]):
            c, cam = clones[obs.clone_idx[j, m]], obs.cam_idx[j, m]
            z, H_th, H_p, H_f = measurement_jacobians(c.R, c.p, ext.R_CI[cam], ext.p_IinC[cam], p_G[j])
            H = np.zeros((2, sm.dim))
            H[:, c.slice] = np.hstack([H_th, H_p])
            rows_H.append(H)
            rows_f.append(H_f)
            res.append(obs.xy[j, m] - z)
            ages.append(frame_of[c.t_ns])
            ms.append(int(m))
        R = feature_R(j, ms, np.array(ages) - ages[0])
        N = null_space(np.vstack(rows_f).T)
        Ho, ro, Ro = N.T @ np.vstack(rows_H), N.T @ np.concatenate(res), N.T @ R @ N
        gammas.append(ro @ np.linalg.solve(Ho @ P0 @ Ho.T + Ro, ro))
        Hs.append(Ho)
        rs.append(ro)
        Rs.append(Ro)
    H, r, R = np.vstack(Hs), np.concatenate(rs), block_diag(*Rs)
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    dx, P_ref = K @ r, P0 - K @ H @ P0
    before = [(c.R.copy(), c.p.copy()) for c in clones]
    outcome, stats = msckf_update(sm, clones, obs, ext, params)
    assert np.all(outcome == USED)
    np.testing.assert_allclose(stats["gamma"], gammas, rtol=1e-9)
    np.testing.assert_allclose(sm.P, P_ref, atol=1e-9 * np.abs(P0).max())
    for c, (R0, p0) in zip(clones, before):
        np.testing.assert_allclose(c.p - p0, dx[c.slice][3:], atol=1e-12)
        np.testing.assert_allclose(so3_exp(dx[c.slice][:3]), R0.T @ c.R, atol=1e-11)
