"""Measurement Jacobians, null-space projection, triangulation, the MSCKF update and the state manager."""

from __future__ import annotations

import numpy as np
import pytest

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


# ---- track noise model, robust reweighting --------------------------------------------------------------
def test_track_noise_factor_is_the_track_covariance(rng):
    """``L Lᵀ = σ² δ_ij + q min(a_i, a_j)`` on the observations of each feature, unit and uncorrelated in the padding;
    no factor without drift (isotropic)."""
    from backend.msckf import track_noise_factor

    ages = np.array([[0, 1, 1, 4, 0], [0, 2, 5, 0, 0]])
    mask = np.array([[1, 1, 1, 1, 0], [1, 1, 1, 0, 0]], dtype=bool)
    sigma, q = 0.7, 0.3
    L = track_noise_factor(ages, mask, sigma, q)
    for f in range(2):
        n = int(mask[f].sum())
        a = ages[f, :n]
        expect = np.eye(5)
        expect[:n, :n] = sigma ** 2 * np.eye(n) + q ** 2 * np.minimum.outer(a, a)
        np.testing.assert_allclose(L[f] @ L[f].T, expect, atol=1e-14)
    assert track_noise_factor(ages, mask, sigma, 0.0) is None


def _track_world(rng, n_clones=6, n_feat=12, drift_px=0.3, pixel_px=0.5, gap=True):
    """A stereo rig (EuRoC extrinsics) over ``n_clones`` frames; feature ``i`` is tracked from frame ``i % 3`` on
    with white noise and a drift shared by both cameras. With ``gap`` the database counts one frame (added and
    removed, as a dropped clone) between the second and third clone, so that ages are frame numbers, not clone
    indices."""
    calib = euroc_calibration()
    ext = Extrinsics.from_T_IC([calib.T_IC[0], calib.T_IC[1]])
    R_base = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    pts = np.column_stack([rng.uniform(4, 6, n_feat), rng.uniform(-2, 2, n_feat), rng.uniform(0, 3, n_feat)])
    sm = StateManager(ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-6)
    db = FeatureDatabase()
    walk = np.zeros((n_feat, 2))
    f = 458.0
    for k in range(n_clones):
        if gap and k == 2:
            db.add_frame(1, FrameTracks(1, {}))
            db.remove_frame(1)
            walk += rng.normal(0, drift_px / f, walk.shape)
        sm.imu.R = R_base @ so3_exp(rng.normal(0, 0.02, 3))
        sm.imu.p = np.array([0.0, 0.15 * k, 1.5 + 0.03 * k])
        sm.imu.set_fej()
        c = sm.clone_imu(100 * (k + 1))
        walk += rng.normal(0, drift_px / f, walk.shape)
        seen = np.flatnonzero(np.arange(n_feat) % 3 <= k)
        cams = {}
        for cam in (0, 1):
            P_C = np.einsum("ij,nj->ni", ext.R_CI[cam], (pts[seen] - c.p) @ c.R) + ext.p_IinC[cam]
            xy = P_C[:, :2] / P_C[:, 2:3] + walk[seen] + rng.normal(0, pixel_px / f, (seen.size, 2))
            cams[cam] = CameraTracks(cam, seen, xy * f, xy)
        db.add_frame(100 * (k + 1), FrameTracks(100 * (k + 1), cams))
    A = rng.normal(size=(sm.dim, sm.dim)) * 3e-3
    sm.P = sm.P + A @ A.T
    return ext, sm, db


def test_correlated_noise_update_equals_full_covariance_ekf(rng):
    """The whitened update (Cholesky of each feature's track covariance, then null-space projection, gate and one
    stacked update) equals the textbook EKF update of the projected measurements ``Nᵀ r = Nᵀ H_x δx + Nᵀ n`` with
    the full noise ``Nᵀ R N`` (``N`` any basis of the left null space of ``H_f``, ``R`` built from the definition
    with ages in frame numbers), and so does each feature's Mahalanobis distance."""
    from msckf_testutil import check_against_textbook_ekf

    from backend.msckf import triangulate_features

    ext, sm, db = _track_world(rng)
    f, sigma_px, drift_px = 458.0, 0.8, 0.3
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    params = MsckfParams(sigma_norm=sigma_px / f, drift_norm=drift_px / f, chi2_multiplier=1e6, use_fej=False)
    tri = triangulate_features(clones, obs, ext, params)
    assert tri.ok.all()
    # brute force, one observation at a time
    frame_of = {c.t_ns: db.frame_no[c.t_ns] for c in clones}
    assert frame_of[clones[2].t_ns] - frame_of[clones[1].t_ns] == 2     # the dropped frame counts

    def feature_R(j, ms, ages):
        return np.kron((sigma_px / f) ** 2 * np.eye(len(ages)) + (drift_px / f) ** 2 * np.minimum.outer(ages, ages),
                       np.eye(2))

    check_against_textbook_ekf(sm, clones, obs, ext, params, tri.p_G, frame_of, feature_R)


def test_feature_system_jacobians_match_numerical(rng):
    """The rows of the assembled system are ``-∂r/∂[clones, p_f]`` of the whitened residual (no FEJ)."""
    from backend.msckf import feature_systems, track_noise_factor, triangulate_features

    ext, sm, db = _track_world(rng, n_feat=4)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    params = MsckfParams(sigma_norm=0.8 / 458.0, drift_norm=0.3 / 458.0, use_fej=False)
    p_f = triangulate_features(clones, obs, ext, params).p_G
    A, cols = feature_systems(clones, obs, p_f, ext, params)
    L = track_noise_factor(obs.ages(), obs.mask, params.sigma_norm, params.drift_norm)
    state0 = [(c.R.copy(), c.p.copy()) for c in clones]

    def residual(x):
        for c, (R0, p0), d in zip(clones, state0, x[3:].reshape(-1, 6)):
            c.R, c.p = R0 @ so3_exp(d[:3]), p0 + d[3:]
        z = np.stack([[measurement_jacobians(clones[k].R, clones[k].p, ext.R_CI[cam], ext.p_IinC[cam],
                                             p_f[j] + x[:3])[0] for k, cam in zip(obs.clone_idx[j], obs.cam_idx[j])]
                      for j in range(len(obs))])
        r = (obs.xy - z) * obs.mask[..., None]
        return np.linalg.solve(L, r).reshape(len(obs), -1)            # whitened per image axis

    for j in range(len(obs)):
        J = numerical_jacobian(lambda x, j=j: residual(x)[j], np.zeros(cols.size))
        np.testing.assert_allclose(A[j].reshape(-1, cols.size + 1)[:, :-1], -J, atol=1e-6 * np.abs(J).max())
    residual(np.zeros(cols.size))


def test_leave_one_out_distance_equals_refit(rng):
    """``leave_one_out``: for every measurement, the Mahalanobis distance of its residual against the weighted
    estimate from all the others (computed by refitting without it) — with padding rows and arbitrary weights."""
    from backend.msckf import leave_one_out

    F, n, c = 7, 6, 5
    H = rng.normal(size=(F, n, c))
    r = rng.normal(size=(F, n))
    n_rows = rng.integers(2, n + 1, F)
    for j in range(F):
        H[j, n_rows[j]:] = 0.0
        r[j, n_rows[j]:] = 0.0
    w = rng.uniform(0.05, 1.0, F)
    gamma = leave_one_out(H, r, n_rows, w)
    for j in range(F):
        o = np.arange(F) != j
        Lam = np.eye(c) + np.einsum("f,fni,fnk->ik", w[o], H[o], H[o])
        y = np.linalg.solve(Lam, np.einsum("f,fni,fn->i", w[o], H[o], r[o]))
        e = r[j] - H[j] @ y
        S = np.eye(n) + H[j] @ np.linalg.solve(Lam, H[j].T)
        assert gamma[j] == pytest.approx(e @ np.linalg.solve(S, e), rel=1e-9)


def _outlier_world(seed: int, bad: list[int], kind: str = "jump", n_clones: int = 8, n_feat: int = 60,
                   pixel_px: float = 1.0, prior: tuple[float, float] = (0.017, 0.05),
                   error: tuple[float, float] = (0.0017, 0.005)):
    """Mono EuRoC camera, ``n_feat`` points seen in every frame with ``pixel_px`` noise; the features ``bad`` jump
    (``kind="jump"``: follow another point from a random frame after their third on, every later observation
    shifted by 5-30 px) or slide (``"slide"``: 0.3-2 px per frame from the first). Each clone but the first has the
    prior std ``prior`` (rad, m) and the true error std ``error``; by default the prior is conservative (10x the
    error): outliers pass the χ² gate."""
    rng = np.random.default_rng(seed)
    rj = np.random.default_rng(seed + 100)
    calib = euroc_calibration()
    ext = Extrinsics.from_T_IC([calib.T_IC[0]])
    R_base = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    pts = np.column_stack([rng.uniform(3, 8, n_feat), rng.uniform(-3, 3, n_feat), rng.uniform(-1, 3, n_feat)])
    poses = [(R_base @ so3_exp(rng.normal(0, 0.03, 3)), np.array([0.0, 0.12 * k, 1.0 + 0.04 * k]))
             for k in range(n_clones)]
    move = {}
    for i in bad:
        a = rj.uniform(0, 2 * np.pi)
        d = np.array([np.cos(a), np.sin(a)]) / 458.0
        move[i] = (rj.uniform(5, 30) * d, int(rj.integers(3, n_clones))) if kind == "jump" else \
            (rj.uniform(0.3, 2.0) * d, 0)
    db = FeatureDatabase()
    sm = StateManager(ImuState(0, poses[0][0], poses[0][1], np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-8)
    for k, (R, p) in enumerate(poses):
        P_C = np.einsum("ij,nj->ni", ext.R_CI[0], (pts - p) @ R) + ext.p_IinC[0]
        xy = P_C[:, :2] / P_C[:, 2:3] + rng.normal(0, pixel_px / 458.0, (n_feat, 2))
        for i, (d, k0) in move.items():
            xy[i] += d * (k >= k0) if kind == "jump" else d * k
        db.add_frame(100 * (k + 1), FrameTracks(100 * (k + 1), {0: CameraTracks(0, np.arange(n_feat), xy, xy)}))
        sm.imu.R, sm.imu.p = R, p
        sm.imu.set_fej()
        c = sm.clone_imu(100 * (k + 1))
        if k:
            sm.P[c.slice, c.slice] += np.diag([prior[0] ** 2] * 3 + [prior[1] ** 2] * 3)
    for k, c in enumerate(sm.clones.values()):
        if k:
            c.apply(np.concatenate([rng.normal(0, error[0], 3), rng.normal(0, error[1], 3)]))
    return ext, sm, db


def _robust_runs(world: dict, bad: list[int], sigma_px: float, **robust):
    """The update with the good features only, without reweighting, and with ``robust``: clone positions, outcomes,
    stats and the ids, for each."""
    def run(ids_out=(), **kw):
        ext, sm, db = _outlier_world(bad=bad, **world)
        clones = list(sm.clones.values())
        obs = db.gather(np.setdiff1d(db.all_ids(), ids_out), list(sm.clones), [0])
        outcome, stats = msckf_update(sm, clones, obs, ext, MsckfParams(sigma_norm=sigma_px / 458.0, **kw))
        return np.array([c.p for c in clones]), outcome, stats, obs.ids

    return run(bad), run(), run(**robust)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robust_update_rejects_injected_outliers(seed, monkeypatch):
    """5 of 60 tracks jump by 5-30 px: without reweighting the ones that pass triangulation and the χ² gate pull
    the clones by centimetres; with the Cauchy reweighting every one of them is flagged (rejected), no good feature
    is lost, the result is within 2 mm of the update with the good features only, and the leave-one-out NIS of
    the accepted features is in its χ² band. Skipping the test of quiet features changes nothing."""
    from scipy.stats import chi2

    import backend.msckf as msckf

    jump = [3, 17, 29, 41, 55]
    (clean, out_c, _, _), (plain, _, _, _), (robust, out_r, st, ids) = _robust_runs(
        {"seed": seed}, jump, 1.0, robust="cauchy", robust_min_weight=0.5)
    assert np.all(out_c == USED)
    bad = np.isin(ids, jump)
    assert np.all(out_r[bad] != USED) and np.all(out_r[~bad] == out_c)      # the same good features as without
    assert np.abs(robust - clean).max() < 2e-3
    assert np.abs(plain - clean).max() > 2.5 * np.abs(robust - clean).max()    # the test can fail
    monkeypatch.setattr(msckf, "QUIET_FRACTION", 0.0)                        # every feature tested
    _, _, (every, out_e, st, _) = _robust_runs({"seed": seed}, jump, 1.0, robust="cauchy", robust_min_weight=0.5)
    assert np.all(out_e == out_r) and np.abs(every - robust).max() < 2e-4
    acc = out_e == USED
    dof = int(st["dof"][acc].sum())
    nis = np.sum(st["gamma_loo"][acc]) / dof
    assert chi2.ppf(0.005, dof) / dof < nis < chi2.ppf(0.995, dof) / dof


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_robust_scale_finds_outliers_under_a_cautious_noise_model(seed):
    """The noise model 3x the tracks' real noise (1 px for 0.3 px), a consistent prior, 5 of 60 tracks sliding 0.3-2
    px per frame: in units of the model the slower ones look good and stay; in units of the frame's median residual
    (``robust_scale="median"``) at least 4 of 5 are rejected (a very slow one may stay), never fewer than with the
    model's units, no good feature is lost, and the result moves much less far from the good features'."""
    slide = [3, 17, 29, 41, 55]
    world = {"seed": seed, "kind": "slide", "n_clones": 11, "pixel_px": 0.3, "prior": (0.003, 0.01),
             "error": (0.003, 0.01)}
    (clean, out_c, _, _), (plain, _, _, ids), (robust, out_r, _, _) = _robust_runs(
        world, slide, 1.0, robust="cauchy", robust_min_weight=0.5, robust_scale="median")
    _, _, (_, out_m, _, _) = _robust_runs(world, slide, 1.0, robust="cauchy", robust_min_weight=0.5,
                                          robust_scale="model")
    bad = np.isin(ids, slide)
    assert np.sum(out_r[bad] != USED) >= max(4, np.sum(out_m[bad] != USED))
    assert np.all(out_r[~bad] == out_c)                                      # the same good features as without
    assert np.abs(robust - clean).max() < 0.6 * np.abs(plain - clean).max()


def test_robust_weights_are_one_for_consistent_data(rng):
    """Without outliers (data drawn from the model) almost every measurement keeps weight 1 and none is rejected."""
    from backend.msckf import chi2_95, robust_weights

    F, n, c = 60, 13, 40
    H = rng.normal(size=(F, n, c)) * 0.3
    A = rng.normal(size=(c, c))
    P = A @ A.T / c
    x = np.linalg.cholesky(P) @ rng.normal(size=c)
    r = H @ x + rng.normal(size=(F, n))
    gate = chi2_95(np.full(F, n))
    for mode in ("huber", "cauchy"):
        w, gamma = robust_weights(H, r, np.full(F, n), P, gate, mode, min_weight=0.5)
        assert np.all(w > 0) and np.mean(w == 1.0) > 0.85


@pytest.mark.slow
def test_drifting_tracks_consistent_with_the_track_model():
    """(~9 s) Tracks that drift 0.2 px/sqrt(frame) (one walk per feature, both cameras) with 0.2 px white noise,
    modelled with a realistic 0.3 px: treated as independent the position NEES is far above its band and the
    error doubles; with ``msckf.track_drift_px = 0.2`` the NEES is in [1, 6] and the error lower."""
    from test_backend_slam import _run
    from track_testutil import drifted

    from backend.estimator import EstimatorConfig
    from vio.sim import SimConfig, make_sequence_in_memory
    from vio.sim.features import TrackOptions

    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=10, seed=1, features_only=True,
                                            static_s=1.0, tracks=TrackOptions(pixel_sigma=0.2, mean_track_length=60)))
    sim.tracks = drifted(sim.tracks, sim.calibration, 0.2, seed=1)
    base = EstimatorConfig().with_changes({"msckf.pixel_noise": 0.3})
    iid = _run(sim, base.with_changes({"msckf.track_drift_px": 0.0}))
    walk = _run(sim, base.with_changes({"msckf.track_drift_px": 0.2}))
    assert iid["nees_p"] > 10.0
    assert 1.0 < walk["nees_p"] < 6.0 and walk["nees_t"] < 6.0
    assert walk["ate"] < 0.75 * iid["ate"]
    assert all(walk["spd"])
