"""The pixel noise model of the MSCKF and SLAM updates: each observation's normalised-plane rows moved to the pixel
domain with its camera's ``J = ∂uv/∂xy`` before the whitening (``backend.msckf.noise_jacobians``)."""

from __future__ import annotations

import numpy as np
import pytest
from msckf_testutil import check_against_textbook_ekf
from scipy.linalg import block_diag

from backend.features import FeatureDatabase
from backend.msckf import (
    Extrinsics,
    MsckfParams,
    feature_systems,
    noise_jacobians,
    triangulate_features,
)
from backend.state import ImuState, StateManager
from backend.triangulation import OK, REPROJECTION, triangulate
from vio.camera import Pinhole
from vio.geometry import numerical_jacobian, so3_exp
from vio.sim.realism import rig_calibration
from vio.types import CameraTracks, FrameTracks

F_TUMVI = 190.7   # the focal length that converts the pixel settings (mean of the TUM-VI pair)


def _fisheye_world(rng, n_clones=5, n_feat=10, cameras=None, sigma_px=0.7, drift_px=0.2, max_angle=75.0,
                   points=False):
    """The TUM-VI stereo rig (equidistant fisheye, 512x512) over ``n_clones`` frames looking at points spread up to
    ``max_angle`` off the optical axis (where ``J`` is several times smaller than ``f``); measurements in pixels with
    white noise and a shared drift, undistorted to normalised coordinates like a track file. Feature ``i`` is tracked
    from frame ``i % 2`` on. With ``points`` also the true points."""
    calib = rig_calibration("tumvi")
    cams = [calib.cameras[0], calib.cameras[1]] if cameras is None else cameras
    ext = Extrinsics.from_T_IC([calib.T_IC[0], calib.T_IC[1]], cams)
    sm = StateManager(ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-6)
    R0, p0 = np.eye(3), np.zeros(3)
    # points in the first camera of the first clone: directions up to 75° off axis, 2-5 m
    ang = np.deg2rad(rng.uniform(10, max_angle, n_feat))
    az = rng.uniform(0, 2 * np.pi, n_feat)
    d = np.column_stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), np.cos(ang)])
    d *= rng.uniform(2, 5, n_feat)[:, None]
    R_IC0 = ext.R_CI[0].T
    pts = (R_IC0 @ (d - ext.p_IinC[0]).T).T                       # in the IMU frame of the first clone = G
    db = FeatureDatabase()
    walk = np.zeros((n_feat, 2))
    for k in range(n_clones):
        sm.imu.R = R0 @ so3_exp(rng.normal(0, 0.02, 3))
        sm.imu.p = p0 + np.array([0.08 * k, 0.03 * k, -0.02 * k])
        sm.imu.set_fej()
        c = sm.clone_imu(100 * (k + 1))
        walk += rng.normal(0, drift_px, walk.shape)
        seen = np.flatnonzero(np.arange(n_feat) % 2 <= k)
        tracks = {}
        for j, cam in enumerate(cams):
            P_C = np.einsum("ij,nj->ni", ext.R_CI[j], (pts[seen] - c.p) @ c.R) + ext.p_IinC[j]
            front = P_C[:, 2] > 0.2
            uv = cam.project(P_C[front]) + walk[seen[front]] + rng.normal(0, sigma_px, (int(front.sum()), 2))
            tracks[j] = CameraTracks(j, seen[front], uv, cam.pixel_to_normalized(uv))
        db.add_frame(100 * (k + 1), FrameTracks(100 * (k + 1), tracks))
    A = rng.normal(size=(sm.dim, sm.dim)) * 3e-3
    sm.P = sm.P + A @ A.T
    return (ext, sm, db, pts) if points else (ext, sm, db)


def test_noise_jacobians_pinhole_is_identity_and_fisheye_shrinks_at_the_edge():
    """``J / f`` is the identity for an undistorted pinhole with ``fx = fy = f``, ``diag(fx, fy) / f`` otherwise, the
    identity in the padding; on the TUM-VI fisheye its scale falls well below 1 towards the edge."""
    pin = Pinhole(np.array([400.0, 400.0, 320.0, 240.0]), 640, 480)
    xy = np.random.default_rng(0).normal(0, 0.5, (3, 4, 2))
    cam_idx = np.zeros((3, 4), dtype=np.int64)
    mask = np.ones((3, 4), dtype=bool)
    mask[2, 3] = False
    np.testing.assert_array_equal(noise_jacobians([pin], xy, cam_idx, mask, 400.0),
                                  np.broadcast_to(np.eye(2), (3, 4, 2, 2)))
    J = noise_jacobians([Pinhole(np.array([410.0, 390.0, 320.0, 240.0]), 640, 480)], xy, cam_idx, mask, 400.0)
    np.testing.assert_allclose(J[mask], np.broadcast_to(np.diag([410.0, 390.0]) / 400.0, (11, 2, 2)))
    np.testing.assert_array_equal(J[2, 3], np.eye(2))
    fish = rig_calibration("tumvi").cameras[0]
    r = np.tan(np.deg2rad([0.0, 45.0, 80.0]))
    Jf = noise_jacobians([fish], np.column_stack([r, 0 * r]), np.zeros(3, dtype=np.int64), None, F_TUMVI)
    sv = np.linalg.svd(Jf, compute_uv=False)
    assert np.allclose(sv[0], 1.0, atol=2e-3)                    # the centre: f
    assert sv[1].min() < 0.6 and sv[2].min() < 0.1               # 45°: radial scale cos²θ ≈ 0.5; 80°: ≈ 0.03


@pytest.mark.parametrize("drift_px", [0.0, 0.25])
def test_fisheye_update_equals_textbook_ekf_with_pixel_noise(rng, drift_px):
    """The whitened update (rows times ``J_i / f``, Cholesky of the pixel track covariance, null-space projection,
    gate, one stacked update) equals the textbook EKF of the projected normalised-plane measurements with the noise
    ``R = J⁻¹ C_px J⁻ᵀ`` (``J = blockdiag(J_i)`` at the measured points, ``C_px = (σ² δ_ij + q min(a_i, a_j)) ⊗ I₂``),
    which without drift is ``blockdiag(σ² (J_iᵀ J_i)⁻¹)``; each feature's Mahalanobis distance too."""
    sigma_px = 0.7
    ext, sm, db = _fisheye_world(rng, drift_px=drift_px)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    params = MsckfParams(sigma_norm=sigma_px / F_TUMVI, drift_norm=drift_px / F_TUMVI, focal_px=F_TUMVI,
                         chi2_multiplier=1e6, max_reproj=1.0, use_fej=False)
    tri = triangulate_features(clones, obs, ext, params)
    assert tri.ok.all()
    frame_of = {c.t_ns: db.frame_no[c.t_ns] for c in clones}
    def feature_R(j, ms, ages):
        Js = [ext.cameras[obs.cam_idx[j, m]].normalized_to_pixel_jacobian(obs.xy[j, m]) for m in ms]
        C_px = np.kron(sigma_px ** 2 * np.eye(len(ages)) + drift_px ** 2 * np.minimum.outer(ages, ages), np.eye(2))
        J_inv = np.linalg.inv(block_diag(*Js))
        R = J_inv @ C_px @ J_inv.T
        if drift_px == 0.0:
            np.testing.assert_allclose(R, block_diag(*[sigma_px ** 2 * np.linalg.inv(Ji.T @ Ji) for Ji in Js]),
                                       rtol=1e-10, atol=1e-18)
        return R

    check_against_textbook_ekf(sm, clones, obs, ext, params, tri.p_G, frame_of, feature_R)
    # the old model (one σ/f for every observation) is a different, overconfident system at the edge
    ext_old = Extrinsics(ext.R_CI, ext.p_IinC)
    A_new, _ = feature_systems(clones, obs, tri.p_G, ext, params)
    A_old, _ = feature_systems(clones, obs, tri.p_G, ext_old, params)
    assert np.linalg.norm(A_old[..., -1]) > 1.5 * np.linalg.norm(A_new[..., -1])


def test_pinhole_systems_identical_to_the_normalised_noise(rng):
    """With undistorted pinholes (``J = f I``) the systems are bit-identical to the ones without camera models."""
    pins = [Pinhole(np.array([F_TUMVI, F_TUMVI, 256.0, 256.0]), 512, 512) for _ in range(2)]
    ext, sm, db = _fisheye_world(rng, cameras=pins)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    params = MsckfParams(sigma_norm=0.7 / F_TUMVI, drift_norm=0.2 / F_TUMVI, focal_px=F_TUMVI, max_reproj=1.0)
    p_f = triangulate_features(clones, obs, ext, params).p_G
    A_new, _ = feature_systems(clones, obs, p_f, ext, params)
    A_old, _ = feature_systems(clones, obs, p_f, Extrinsics(ext.R_CI, ext.p_IinC), params)
    np.testing.assert_array_equal(A_new, A_old)


def test_slam_systems_use_the_pixel_noise(rng):
    """SLAM (global landmarks): the initialisation system of a candidate is the MSCKF's feature system (same pixel
    domain and whitening), and a landmark's update rows are ``J_i / (f σ)`` times its normalised-plane rows."""
    from backend.slam import Landmark, SlamManager, SlamParams
    from backend.state import VectorBlock

    ext, sm, db = _fisheye_world(rng, drift_px=0.0)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    sigma = 0.7 / F_TUMVI
    mp = MsckfParams(sigma_norm=sigma, focal_px=F_TUMVI, max_reproj=1.0)
    sp = SlamParams(max_features=10, min_track=2, sigma_norm=sigma, focal_px=F_TUMVI, max_reproj=1.0)
    slam = SlamManager(sp, ext, [0, 1])
    p_f = triangulate_features(clones, obs, ext, mp).p_G
    A_msckf, _ = feature_systems(clones, obs, p_f, ext, mp)
    A_slam, _, _, _ = slam._init_systems(clones, obs, p_f)
    np.testing.assert_allclose(A_slam, A_msckf.reshape(A_slam.shape), rtol=1e-12, atol=1e-12)
    # landmark update rows at the newest clone
    clone = clones[-1]
    lms = [Landmark(int(i), VectorBlock(p_f[j], name=f"slam_{i}", world_point=True)) for j, i in enumerate(obs.ids)]
    here = (obs.clone_idx == len(clones) - 1) & obs.mask
    li, mi = np.nonzero(here)
    ca, xy = obs.cam_idx[li, mi], obs.xy[li, mi]
    Hl, rl, n_obs, _ = slam._landmark_systems(clone, lms, li, ca, xy)
    z, Hobs, _ = slam._observation_jacobians(clone, lms, li, ca)
    Jn = noise_jacobians(ext.cameras, xy, ca, None, F_TUMVI)
    expect_r = np.einsum("nij,nj->ni", Jn, xy - z) / sigma
    expect_H = Jn @ Hobs / sigma
    for n in range(li.size):   # the rows of observation n: its landmark, its rank within it
        slot = int(np.sum((li == li[n]) & (ca < ca[n])))
        np.testing.assert_allclose(rl[li[n], 2 * slot:2 * slot + 2], expect_r[n], rtol=1e-12)
        np.testing.assert_allclose(Hl[li[n], 2 * slot:2 * slot + 2], expect_H[n], rtol=1e-12, atol=1e-9)
    assert np.all(n_obs == np.bincount(li, minlength=len(lms)))


def test_fisheye_triangulation_weighted_by_the_pixel_noise(rng):
    """With the camera models the triangulation minimises the pixel-domain cost ``Σ |J_i/f (xy_i − π_i)|²`` (its
    gradient vanishes at the result) and gates the reprojection error in pixels: with 0.7 px noise every feature up
    to 85° off axis passes a 5 px gate, with errors like the others'; the unweighted fit in the normalised plane
    rejects at least 10 of the 60 (their normalised-plane error is many pixels' worth)."""
    from backend.msckf import camera_poses

    ext, sm, db, pts = _fisheye_world(rng, n_feat=60, drift_px=0.0, max_angle=85.0, points=True)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    params = MsckfParams(sigma_norm=0.7 / F_TUMVI, focal_px=F_TUMVI, max_reproj=5.0 / F_TUMVI)
    tri = triangulate_features(clones, obs, ext, params)
    old = triangulate_features(clones, obs, Extrinsics(ext.R_CI, ext.p_IinC), params)
    assert tri.ok.all()
    rescued = old.reason == REPROJECTION
    assert rescued.sum() >= 10
    err = np.linalg.norm(tri.p_G - pts[obs.ids], axis=1)
    assert np.median(err[rescued]) < 2.0 * np.median(err[old.reason == OK])
    # the weighted cost is stationary at the weighted result (more iterations: converged)
    R_GC, p_CinG = camera_poses(clones, ext, obs)
    W = noise_jacobians(ext.cameras, obs.xy, obs.cam_idx, obs.mask, F_TUMVI)
    conv = triangulate(R_GC, p_CinG, obs.xy, obs.mask, max_reproj=1.0, iterations=8, noise_jac=W)
    for j in range(5):
        def cost(p, j=j):
            P_C = np.einsum("mji,mj->mi", R_GC[j], p - p_CinG[j])
            r = np.einsum("mij,mj->mi", W[j], obs.xy[j] - P_C[:, :2] / P_C[:, 2:3]) * obs.mask[j][:, None]
            return np.array([np.sum(r ** 2)])
        g = numerical_jacobian(cost, conv.p_G[j], eps=1e-6)[0]
        g_old = numerical_jacobian(cost, old.p_G[j], eps=1e-6)[0]
        assert np.linalg.norm(g) < 1e-3 * max(np.linalg.norm(g_old), 1e-12)


def test_normalized_noise_model_is_the_single_sigma(rng):
    """``msckf.noise_model: normalized`` gives the systems and triangulation of one ``σ/f`` for every observation
    (camera models ignored), for the MSCKF and the SLAM parameters; a misspelt model is a configuration error."""
    from dataclasses import replace

    from backend.config import MsckfConfig, SlamConfig
    from backend.estimator import EstimatorConfig
    from backend.slam import SlamParams
    from vio.errors import ConfigError

    ext, sm, db = _fisheye_world(rng)
    clones = list(sm.clones.values())
    obs = db.gather(db.all_ids(), list(sm.clones), [0, 1])
    c = replace(MsckfConfig(), noise_model="normalized", track_drift_px=0.2, max_reproj_px=200.0)
    params = MsckfParams.from_config(c, F_TUMVI)
    assert params.noise_model == "normalized"
    assert SlamParams.from_config(SlamConfig(), c, F_TUMVI, 10).noise_model == "normalized"
    bare = Extrinsics(ext.R_CI, ext.p_IinC)
    tri, tri_bare = triangulate_features(clones, obs, ext, params), triangulate_features(clones, obs, bare, params)
    np.testing.assert_array_equal(tri.p_G, tri_bare.p_G)
    A, _ = feature_systems(clones, obs, tri.p_G, ext, params)
    A_bare, _ = feature_systems(clones, obs, tri.p_G, bare, params)
    np.testing.assert_array_equal(A, A_bare)
    A_pix, _ = feature_systems(clones, obs, tri.p_G, ext, replace(params, noise_model="pixel"))
    assert not np.allclose(A_pix, A)
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"msckf.noise_model": "pixels"}).validate()


@pytest.mark.slow
def test_fisheye_render_pixel_model_is_accurate_and_consistent():
    """(~15 s) A 10 s figure-8 features-only render on the TUM-VI fisheye rig, 0.5 px tracks modelled at 0.5 px: the
    pixel noise model's ATE is less than half the single-σ model's and its position NEES is in [0.3, 3]; the
    orientation NEES stays below 10 (it remains somewhat overconfident here)."""
    from test_backend_slam import _run

    from backend.estimator import EstimatorConfig
    from vio.sim import SimConfig, make_sequence_in_memory
    from vio.sim.features import TrackOptions

    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=10, seed=1, features_only=True,
                                            static_s=1.0, rig="tumvi", tracks=TrackOptions(pixel_sigma=0.5)))
    base = EstimatorConfig().with_changes({"msckf.pixel_noise": 0.5})
    pix = _run(sim, base)
    one = _run(sim, base.with_changes({"msckf.noise_model": "normalized"}))
    assert pix["ate"] < 0.5 * one["ate"]
    assert 0.3 < pix["nees_p"] < 3.0 and pix["nees_t"] < 10.0
    assert all(pix["spd"])
