"""Measurement Jacobians, null-space projection, triangulation, the MSCKF update and the state manager."""

from __future__ import annotations

import numpy as np

from backend.features import FeatureDatabase
from backend.msckf import USED, Extrinsics, MsckfParams, chi2_95, measurement_jacobians, msckf_update
from backend.state import ImuState, StateManager
from backend.triangulation import OK, PARALLAX, triangulate
from vio.calib import euroc_calibration
from vio.geometry import hat, numerical_jacobian, so3_exp
from vio.types import CameraTracks, FrameTracks


def _pose(rng):
    return so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3)


def test_measurement_jacobians_match_numerical(rng):
    R, p = _pose(rng)
    ext = Extrinsics.from_T_IC([euroc_calibration().T_IC[1]])
    R_CI, p_IinC = ext.R_CI[0], ext.p_IinC[0]
    P_C = np.array([0.3, -0.2, 4.0])
    p_f = R @ (R_CI.T @ (P_C - p_IinC)) + p
    z, H_th, H_p, H_f = measurement_jacobians(R, p, R_CI, p_IinC, p_f)
    np.testing.assert_allclose(z, P_C[:2] / P_C[2])
    f_th = lambda d: measurement_jacobians(R @ so3_exp(d), p, R_CI, p_IinC, p_f)[0]  # noqa: E731
    f_p = lambda d: measurement_jacobians(R, p + d, R_CI, p_IinC, p_f)[0]  # noqa: E731
    f_f = lambda d: measurement_jacobians(R, p, R_CI, p_IinC, p_f + d)[0]  # noqa: E731
    np.testing.assert_allclose(H_th, numerical_jacobian(f_th, np.zeros(3)), atol=1e-7)
    np.testing.assert_allclose(H_p, numerical_jacobian(f_p, np.zeros(3)), atol=1e-7)
    np.testing.assert_allclose(H_f, numerical_jacobian(f_f, np.zeros(3)), atol=1e-7)


def test_fej_jacobians_keep_position_and_yaw_unobservable(rng):
    """H [N_pos, N_yaw] = 0 when evaluated at (possibly wrong) linearisation points, for any feature."""
    ext = Extrinsics.from_T_IC([euroc_calibration().T_IC[0]])
    g = np.array([0, 0, 1.0])
    p_f = rng.normal(0, 3, 3)
    for _ in range(5):
        R, p = _pose(rng)
        R_lin, p_lin = R @ so3_exp(rng.normal(0, 0.1, 3)), p + rng.normal(0, 0.2, 3)
        _, H_th, H_p, H_f = measurement_jacobians(R, p, ext.R_CI[0], ext.p_IinC[0], p_f, R_lin, p_lin)
        np.testing.assert_allclose(H_p + H_f, 0, atol=1e-12)   # global translation
        yaw = H_th @ (R_lin.T @ g) - H_p @ (hat(p_lin) @ g) - H_f @ (hat(p_f) @ g)
        np.testing.assert_allclose(yaw, 0, atol=1e-10)


def _rig_views(rng, n_views=5, baseline=0.3, depth=5.0, F=20):
    R_GC = np.stack([so3_exp(rng.normal(0, 0.05, 3)) for _ in range(n_views)])
    p_CinG = np.stack([np.array([baseline * k, 0.1 * np.sin(k), 0.0]) for k in range(n_views)])
    pts = np.column_stack([rng.uniform(-2, 2, F), rng.uniform(-1, 1, F), rng.uniform(0.5, 1.5, F) * depth])
    P_C = np.einsum("mji,fmj->fmi", R_GC, pts[:, None, :] - p_CinG[None])
    xy = P_C[..., :2] / P_C[..., 2:3]
    return np.broadcast_to(R_GC, (F,) + R_GC.shape).copy(), np.broadcast_to(p_CinG, (F,) + p_CinG.shape).copy(), \
        xy, pts


def test_triangulation_recovers_points_and_rejects_low_parallax(rng):
    R_GC, p_CinG, xy, pts = _rig_views(rng)
    mask = np.ones(xy.shape[:2], dtype=bool)
    mask[::3, 3:] = False  # fewer observations for some features (padding)
    res = triangulate(R_GC, p_CinG, xy + rng.normal(0, 1e-4, xy.shape), mask)
    assert np.all(res.reason == OK)
    np.testing.assert_allclose(res.p_G, pts, atol=0.05 * pts[:, 2:3].max())
    exact = triangulate(R_GC, p_CinG, xy, mask)
    np.testing.assert_allclose(exact.p_G, pts, atol=1e-6)
    # tiny baseline: rejected for parallax
    R2, p2, xy2, _ = _rig_views(rng, baseline=0.001, depth=20.0)
    res2 = triangulate(R2, p2, xy2, np.ones(xy2.shape[:2], dtype=bool))
    assert np.all(res2.reason == PARALLAX)


def test_null_space_projection_removes_feature(rng):
    """Nᵀ H_f = 0 and the projected residual does not change when the feature moves (to first order)."""
    H_f = rng.normal(0, 1, (4, 10, 3))
    Q, _ = np.linalg.qr(H_f, mode="complete")
    N = Q[:, :, 3:]
    np.testing.assert_allclose(np.swapaxes(N, 1, 2) @ H_f, 0, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(N, 1, 2) @ N, np.broadcast_to(np.eye(7), (4, 7, 7)), atol=1e-12)


def test_chi2_table():
    from scipy.stats import chi2

    dof = np.array([1, 5, 17, 200, 2000])
    np.testing.assert_allclose(chi2_95(dof), chi2.ppf(0.95, dof))


# ----------------------------------------------------------------------------------------------
def test_state_manager_clone_update_marginalize(rng):
    A = rng.normal(0, 1, (15, 15))
    P0 = A @ A.T * 1e-2 + np.eye(15) * 1e-3
    imu = ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    sm = StateManager(imu, P0)
    c1 = sm.clone_imu(10)
    c2 = sm.clone_imu(20)
    assert (c1.offset, c2.offset) == (15, 21)
    np.testing.assert_allclose(sm.cov([c1]), P0[:6, :6])
    np.testing.assert_allclose(sm.cov([imu, c2])[:15, 15:], P0[:, :6])
    # update on c2 only: compare with the textbook KF on the full state
    H_small = rng.normal(0, 1, (4, 6))
    r = rng.normal(0, 0.1, 4)
    Rn = 0.05
    P = sm.P.copy()
    H = np.zeros((4, P.shape[0]))
    H[:, c2.slice] = H_small
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rn * np.eye(4))
    P_ref = (np.eye(P.shape[0]) - K @ H) @ P
    dx = K @ r
    sm.update([c2], H_small, r, Rn)
    np.testing.assert_allclose(sm.P, P_ref, atol=1e-12)
    np.testing.assert_allclose(sm.imu.p, dx[3:6], atol=1e-12)
    np.testing.assert_allclose(c1.p, dx[18:21], atol=1e-12)
    sm.marginalize(c1)
    assert c1.offset is None and c2.offset == 15 and list(sm.clones) == [20]
    np.testing.assert_allclose(sm.P, P_ref[np.ix_(np.r_[0:15, 21:27], np.r_[0:15, 21:27])], atol=1e-12)
    # chi2 gate rejects an absurd residual and leaves the state alone
    before = sm.P.copy()
    assert not sm.update([c2], H_small, r * 1e3, Rn, chi2_threshold=9.5)
    np.testing.assert_array_equal(sm.P, before)


def _stereo_world(rng, n_clones=6, n_feat=30, pixel_sigma=0.0):
    calib = euroc_calibration()
    ext = Extrinsics.from_T_IC([calib.T_IC[0], calib.T_IC[1]])
    R_base = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    pts = np.column_stack([rng.uniform(4, 6, n_feat), rng.uniform(-2, 2, n_feat), rng.uniform(0, 3, n_feat)])
    poses = [(R_base @ so3_exp(rng.normal(0, 0.02, 3)), np.array([0.0, 0.15 * k, 1.5 + 0.03 * k]))
             for k in range(n_clones)]
    db = FeatureDatabase()
    for k, (R, p) in enumerate(poses):
        cams = {}
        for c in (0, 1):
            P_C = np.einsum("ij,nj->ni", ext.R_CI[c], (pts - p) @ R) + ext.p_IinC[c]
            xy = P_C[:, :2] / P_C[:, 2:3] + rng.normal(0, pixel_sigma / 458.0, (n_feat, 2))
            cams[c] = CameraTracks(c, np.arange(n_feat), xy * 0, xy)
        db.add_frame(100 * (k + 1), FrameTracks(100 * (k + 1), cams))
    return ext, poses, db, pts


def test_msckf_update_reduces_clone_error(rng):
    """Clones perturbed from the truth: one update with exact measurements pulls them back."""
    ext, poses, db, _ = _stereo_world(rng, pixel_sigma=0.5)
    P0 = np.eye(15) * 1e-6
    sm = StateManager(ImuState(0, poses[0][0], poses[0][1], np.zeros(3), np.zeros(3), np.zeros(3)), P0)
    sig = [0.003, 0.02]
    for k, (R, p) in enumerate(poses):
        sm.imu.R, sm.imu.p = R, p
        sm.imu.set_fej()
        c = sm.clone_imu(100 * (k + 1))
        i = c.slice
        sm.P[i, i] += np.diag([sig[0] ** 2] * 3 + [sig[1] ** 2] * 3) * (k > 0)
    truth = [(c.R.copy(), c.p.copy()) for c in sm.clones.values()]
    for k, c in enumerate(sm.clones.values()):
        if k:
            c.apply(np.concatenate([rng.normal(0, sig[0], 3), rng.normal(0, sig[1], 3)]))
    err0 = sum(np.linalg.norm(c.p - t[1]) for c, t in zip(sm.clones.values(), truth))
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    assert obs.mask.shape[1] == 2 * len(clones)
    params = MsckfParams(sigma_norm=0.5 / 458.0, chi2_multiplier=1e6, use_fej=True)
    outcome, stats = msckf_update(sm, clones, obs, ext, params)
    assert np.mean(outcome == USED) > 0.9
    err1 = sum(np.linalg.norm(c.p - t[1]) for c, t in zip(sm.clones.values(), truth))
    assert err1 < 0.5 * err0
    for c, t in zip(sm.clones.values(), truth):  # errors consistent with the posterior covariance
        assert np.all(np.abs(c.p - t[1]) < 4 * np.sqrt(np.diag(sm.cov([c]))[3:]))
    assert sm.is_spd() or np.all(np.linalg.eigvalsh(sm.P) > -1e-12)
