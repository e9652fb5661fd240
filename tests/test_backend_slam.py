"""SLAM features (issue 8.1): landmark Jacobians, initialisation covariance, the hybrid estimator on a
simulated sequence (landmarks live and die, P SPD, ATE no worse than MSCKF only, NEES sane)."""

import numpy as np
import pytest

from backend.estimator import Estimator, EstimatorConfig
from backend.slam import anchor_change, anchored_landmark_jacobians, anchored_point, landmark_jacobians
from vio.bench.score import score
from vio.errors import ConfigError
from vio.geometry import hat, numerical_jacobian, so3_exp
from vio.motion.interpolation import interpolate
from vio.sim import SimConfig, make_sequence_in_memory
from vio.trajectory import Trajectory


def _rig(rng):
    R_GI = so3_exp(rng.normal(size=3))
    p_IinG = rng.normal(size=3)
    R_CI = so3_exp(0.1 * rng.normal(size=3))
    p_IinC = 0.05 * rng.normal(size=3)
    # a point ~4 m in front of the camera
    R_GC = R_GI @ R_CI.T
    p_CinG = p_IinG - R_GC @ p_IinC
    p_f = p_CinG + R_GC @ np.array([0.3, -0.2, 4.0])
    return R_GI, p_IinG, R_CI, p_IinC, p_f


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_landmark_jacobians_numerical(seed):
    rng = np.random.default_rng(seed)
    R_GI, p_IinG, R_CI, p_IinC, p_f = _rig(rng)
    z, Hx, Hf = landmark_jacobians(R_GI, p_IinG, R_CI[None], p_IinC[None], p_f)
    z, Hx, Hf = z[0], Hx[0], Hf[0]

    def h_pose(x):
        return landmark_jacobians(R_GI @ so3_exp(x[:3]), p_IinG + x[3:], R_CI[None], p_IinC[None], p_f)[0][0]

    def h_f(x):
        return landmark_jacobians(R_GI, p_IinG, R_CI[None], p_IinC[None], p_f + x)[0][0]

    np.testing.assert_allclose(Hx, numerical_jacobian(h_pose, np.zeros(6)), atol=1e-7)
    np.testing.assert_allclose(Hf, numerical_jacobian(h_f, np.zeros(3)), atol=1e-7)
    # FEJ: Jacobians at the first estimates, measurement at the current estimate
    R0, p0, f0 = R_GI @ so3_exp([0.01, 0, 0]), p_IinG + 0.01, p_f + 0.02
    z2, Hx2, Hf2 = landmark_jacobians(R_GI, p_IinG, R_CI[None], p_IinC[None], p_f, R0, p0, f0)
    _, Hx0, Hf0 = landmark_jacobians(R0, p0, R_CI[None], p_IinC[None], f0)
    np.testing.assert_allclose(z2[0], z)
    np.testing.assert_allclose(Hx2, Hx0)
    np.testing.assert_allclose(Hf2, Hf0)
    # global translation is unobservable: H_p = -H_f
    np.testing.assert_allclose(Hx[:, 3:], -Hf, atol=1e-12)


def _anchored_setup(rng):
    """An observing clone, an anchor clone 0.3 m away, the landmark (α, β, ρ) in the anchor camera."""
    R_GI, p_IinG, R_CI, p_IinC, p_f = _rig(rng)
    R_A = R_GI @ so3_exp(0.05 * rng.normal(size=3))
    p_A = p_IinG + 0.3 * rng.normal(size=3)
    P_C = R_CI @ R_A.T @ (p_f - p_A) + p_IinC
    theta = np.array([P_C[0] / P_C[2], P_C[1] / P_C[2], 1.0 / P_C[2]])
    return R_GI, p_IinG, R_CI, p_IinC, p_f, R_A, p_A, theta


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_anchored_jacobians_numerical(seed):
    rng = np.random.default_rng(seed)
    R_GI, p_IinG, R_CI, p_IinC, p_f, R_A, p_A, theta = _anchored_setup(rng)
    np.testing.assert_allclose(anchored_point(theta, R_A, p_A, R_CI, p_IinC)[0], p_f, atol=1e-12)

    def h(R, p, Ra, pa, th):
        return anchored_landmark_jacobians(R, p, R_CI, p_IinC, th, Ra, pa, R_CI, p_IinC)[0]

    z, Hx, HA, Ht = anchored_landmark_jacobians(R_GI, p_IinG, R_CI, p_IinC, theta, R_A, p_A, R_CI, p_IinC)
    np.testing.assert_allclose(z, landmark_jacobians(R_GI, p_IinG, R_CI[None], p_IinC[None], p_f)[0][0],
                               atol=1e-12)
    num_x = numerical_jacobian(lambda x: h(R_GI @ so3_exp(x[:3]), p_IinG + x[3:], R_A, p_A, theta), np.zeros(6))
    num_a = numerical_jacobian(lambda x: h(R_GI, p_IinG, R_A @ so3_exp(x[:3]), p_A + x[3:], theta), np.zeros(6))
    num_t = numerical_jacobian(lambda x: h(R_GI, p_IinG, R_A, p_A, theta + x), np.zeros(3))
    np.testing.assert_allclose(Hx, num_x, atol=1e-6)
    np.testing.assert_allclose(HA, num_a, atol=1e-6)
    np.testing.assert_allclose(Ht, num_t, atol=1e-5)
    # FEJ: measurement at the estimate, Jacobians at the first estimates (with the current θ)
    lin = (R_GI @ so3_exp([0.01, 0, 0]), p_IinG + 0.01, R_A @ so3_exp([0, 0.01, 0]), p_A - 0.02)
    z2, Hx2, HA2, Ht2 = anchored_landmark_jacobians(R_GI, p_IinG, R_CI, p_IinC, theta, R_A, p_A, R_CI, p_IinC, lin)
    _, Hx0, HA0, Ht0 = anchored_landmark_jacobians(*lin[:2], R_CI, p_IinC, theta, *lin[2:], R_CI, p_IinC)
    np.testing.assert_allclose(z2, z)
    for a, b in ((Hx2, Hx0), (HA2, HA0), (Ht2, Ht0)):
        np.testing.assert_allclose(a, b)
    # unobservable directions at the (perturbed) first estimates: global translation and yaw, applied to
    # the observing clone and the anchor (θ is relative to the anchor, so it does not move)
    R0, p0, Ra0, pa0 = lin
    e_z = np.array([0.0, 0.0, 1.0])
    N_pos = np.vstack([np.zeros((3, 3)), np.eye(3)])
    np.testing.assert_allclose(Hx2 @ N_pos + HA2 @ N_pos, 0.0, atol=1e-10)
    N_yaw_x = np.concatenate([R0.T @ e_z, hat(e_z) @ p0])
    N_yaw_a = np.concatenate([Ra0.T @ e_z, hat(e_z) @ pa0])
    np.testing.assert_allclose(Hx2 @ N_yaw_x + HA2 @ N_yaw_a, 0.0, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
def test_anchor_change_jacobian_and_position(seed):
    rng = np.random.default_rng(seed)
    R_GI, p_IinG, R_CI, p_IinC, p_f, R_A, p_A, theta = _anchored_setup(rng)
    R_B, p_B = R_GI, p_IinG
    th_B, J = anchor_change(theta, R_A, p_A, R_B, p_B, R_CI, p_IinC)
    # same point in G, in the new anchor's camera
    np.testing.assert_allclose(anchored_point(th_B, R_B, p_B, R_CI, p_IinC)[0], p_f, atol=1e-10)

    def f(x):
        return anchor_change(theta + x[0:3], R_A @ so3_exp(x[3:6]), p_A + x[6:9], R_B @ so3_exp(x[9:12]),
                             p_B + x[12:15], R_CI, p_IinC)[0]

    np.testing.assert_allclose(J, numerical_jacobian(f, np.zeros(15)), atol=1e-5)


def test_anchor_change_in_the_state_keeps_position_and_covariance():
    """SlamManager.change_anchors: p_FinG unchanged, and the covariance of [p_FinG, clones] computed through
    the old parametrisation equals the one through the new (the transformation is exact at first order)."""
    from backend.msckf import Extrinsics
    from backend.slam import Landmark, SlamManager, SlamParams
    from backend.state import ImuState, StateManager, VectorBlock

    rng = np.random.default_rng(3)
    R_GI, p_IinG, R_CI, p_IinC, p_f, R_A, p_A, theta = _anchored_setup(rng)
    ext = Extrinsics(R_CI[None], p_IinC[None])
    sm = StateManager(ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-3)
    for k, (R, p) in enumerate(((R_A, p_A), (R_GI, p_IinG))):
        sm.imu.R, sm.imu.p = R, p
        sm.imu.set_fej()
        sm.clone_imu(k)
    old, new = sm.clones[0], sm.clones[1]
    block = VectorBlock(theta, name="slam_1")
    sm.add_block(block, np.diag([1e-4, 1e-4, 1e-3]), 1e-4 * rng.normal(size=(sm.dim, 3)) * 0.05)
    A = rng.normal(size=(sm.dim, sm.dim)) * 1e-2
    sm.P = sm.P + A @ A.T
    slam = SlamManager(SlamParams(max_features=3, min_track=3, sigma_norm=1e-3,
                                  parametrization="anchored_inverse_depth"), ext, [0])
    slam.landmarks[1] = Landmark(1, block, anchor=old)

    def cov_pG_and_rest(anchor):
        # Jacobian of p_FinG w.r.t. [θ, anchor clone] mapped into the whole state, plus the IMU rows
        _, J_A, J_t = anchored_point(block.value, anchor.R, anchor.p, R_CI, p_IinC)
        G = np.zeros((3 + 15, sm.dim))
        G[:3, block.slice] = J_t
        G[:3, anchor.slice] = J_A
        G[3:, sm.imu.slice] = np.eye(15)
        return G @ sm.P @ G.T

    before = cov_pG_and_rest(old)
    p_before = slam.positions()[0]
    assert slam.change_anchors(sm, old, new) == 1
    assert slam.landmarks[1].anchor is new
    np.testing.assert_allclose(slam.positions()[0], p_before, atol=1e-10)
    np.testing.assert_allclose(cov_pG_and_rest(new), before, rtol=1e-8, atol=1e-14)
    assert sm.is_spd()
    # the old anchor can go now: the landmark no longer depends on it
    sm.marginalize(old)
    assert sm.is_spd() and block.offset is not None


def test_config_validation():
    for bad in ({"msckf.robust": "tukey"}, {"msckf.robust_scale": "mad"}, {"msckf.robust_threshold": 0.0},
                {"msckf.robust_min_weight": 1.0}, {"msckf.robust_iterations": 0}, {"msckf.track_drift_px": -0.5},
                {"slam.robust": "l1"}):
        with pytest.raises(ConfigError):
            EstimatorConfig().with_changes(bad).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": -2}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": 5, "slam.pixel_noise": 0.0}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": 5, "slam.parametrization": "xyz"}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": 5, "slam.selection": "random"}).validate()


@pytest.fixture(scope="module")
def sim():
    return make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=15, seed=1, features_only=True,
                                             static_s=2.0))


def _run(sim, config):
    est = Estimator(sim.calibration, config)
    j, out, n_lm, spd = 0, [], [], []
    statuses: set[str] = set()
    for k, fr in enumerate(sim.tracks):
        while j < len(sim.imu) and sim.imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(sim.imu[j])
            j += 1
        e = est.feed_tracks(fr)
        if e is None:
            continue
        out.append(e)
        statuses |= set(est.last_feature_status().values())
        if est.slam is not None:
            n_lm.append(len(est.slam.landmarks))
            assert len(est.slam.landmarks) <= config.slam.max_features
        if k % 25 == 0:
            spd.append(est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))]))
    t = np.array([e.t_ns for e in out])
    traj = Trajectory(t, [e.p_IinG for e in out], [e.quat_xyzw for e in out], covariances=[e.cov_pose for e in out])
    sc = score(traj, interpolate(sim.groundtruth, t))
    return {"est": est, "ate": sc.ate_m, "nees_p": sc.nees_pos, "nees_t": sc.nees_rot, "n_lm": n_lm,
            "spd": spd, "statuses": statuses}


@pytest.fixture(scope="module")
def base_run(sim):
    return _run(sim, EstimatorConfig())


@pytest.mark.parametrize("param", ["global", pytest.param("anchored_inverse_depth", marks=pytest.mark.slow)])
def test_hybrid_estimator(sim, base_run, param):
    base = base_run
    hyb = _run(sim, EstimatorConfig().with_changes({"slam.max_features": 40,
                                                    "slam.parametrization": param}))  # measured choice
    est = hyb["est"]
    assert all(hyb["spd"]) and len(hyb["spd"]) > 5
    assert est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])
    # landmarks exist, come and go
    assert max(hyb["n_lm"]) >= 10
    assert est.slam.total_initialized > 50
    assert est.slam.total_marginalized > 20
    assert est.slam.total_initialized - est.slam.total_marginalized == len(est.slam.landmarks)
    # every landmark block is in the state, with the right size, and has no MSCKF observations left
    for fid, lm in est.slam.landmarks.items():
        assert lm.block in est.sm.blocks and lm.block.size == 3
        assert fid not in est.db.all_ids()
    if param == "anchored_inverse_depth":
        assert est.slam.total_anchor_changes > 10
    assert "slam" in hyb["statuses"]
    assert "slam" not in base["statuses"]
    # accuracy and consistency
    assert hyb["ate"] < 0.03
    assert hyb["ate"] <= 1.05 * base["ate"]
    assert 0.3 < hyb["nees_p"] < 6.0 and 0.3 < hyb["nees_t"] < 6.0
    # landmarks close to the truth? the simulated world points are not exposed: check reprojection instead
    sm = est.sm
    clone = next(reversed(sm.clones.values()))
    for lm, pf in zip(list(est.slam.landmarks.values())[:5], est.slam.positions()[:5]):
        d = np.linalg.norm(pf - clone.p)
        assert 0.2 < d < 60.0
        if param == "anchored_inverse_depth":   # anchors are clones of the window, θ has a positive depth
            assert lm.anchor in est.sm.clones.values() and lm.block.value[2] > 0
        assert np.all(np.linalg.eigvalsh(sm.cov([lm.block])) > 0)


def _landmark_world(seed: int):
    """One mono camera with random extrinsics, an IMU state with a small prior, and ``observe(k)``: move the
    IMU (random small rotation, a straight path), clone it at time ``k`` and record the exact projection of
    the point ``p_f`` as feature 7. Returns ``(rng, ext, sm, db, p_f, observe)``."""
    from backend.features import FeatureDatabase
    from backend.msckf import Extrinsics
    from backend.state import ImuState, StateManager

    rng = np.random.default_rng(seed)
    ext = Extrinsics(so3_exp(0.05 * rng.normal(size=3))[None], 0.03 * rng.normal(size=(1, 3)))
    sm = StateManager(ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-4)
    db = FeatureDatabase()
    p_f = np.array([0.4, -0.3, 4.0])

    def observe(k):
        sm.imu.R = so3_exp(0.05 * rng.normal(size=3))
        sm.imu.p = np.array([0.1 * k, 0.05 * k, 0.0])
        sm.imu.set_fej()
        c = sm.clone_imu(k)
        P_C = ext.R_CI[0] @ c.R.T @ (p_f - c.p) + ext.p_IinC[0]
        db.frames[k] = {0: (np.array([7]), (P_C[:2] / P_C[2])[None])}
        return c

    return rng, ext, sm, db, p_f, observe


@pytest.mark.parametrize("drift", [0.0, 1e-3])
def test_initialization_equals_batch_posterior(drift):
    """The QR split (null-space rows update the clones, three rows initialise the landmark) gives exactly
    the joint Gaussian posterior of a flat landmark prior and the linearised observations — also with the track
    drift, whose observations share a random walk (noise ``σ² δ_ij + drift² min(a_i, a_j)`` per axis)."""
    from backend.slam import SlamManager, SlamParams

    rng, ext, sm, db, p_f, observe = _landmark_world(5)
    K = 6
    for k in range(K):
        observe(k)
    A = rng.normal(size=(sm.dim, sm.dim)) * 3e-3
    sm.P = sm.P + A @ A.T  # a generic SPD prior
    P0 = sm.P.copy()
    clones = list(sm.clones.values())
    sigma = 1.5e-3
    slam = SlamManager(SlamParams(max_features=5, min_track=K, sigma_norm=sigma, max_reproj=0.1, drift_norm=drift),
                       ext, [0])
    status: dict[int, str] = {}
    new = slam.initialize(sm, clones, db, np.array([7]), status)
    assert list(new) == [7] and status[7] == "slam"
    lm = slam.landmarks[7]
    np.testing.assert_allclose(lm.block.value, p_f, atol=1e-6)
    # batch: information of the prior (landmark flat) plus all observations
    Hs = []
    for c in clones:
        _, Hx, Hf = landmark_jacobians(c.R, c.p, ext.R_CI, ext.p_IinC, p_f)
        H = np.zeros((2, sm.dim))
        H[:, c.slice] = Hx[0]
        H[:, lm.block.slice] = Hf[0]
        Hs.append(H)
    H = np.concatenate(Hs)
    age = np.arange(K)
    R = np.kron(sigma ** 2 * np.eye(K) + drift ** 2 * np.minimum.outer(age, age), np.eye(2))
    n0 = P0.shape[0]
    info = H.T @ np.linalg.solve(R, H)
    info[:n0, :n0] += np.linalg.inv(P0)
    P_batch = np.linalg.inv(info)
    np.testing.assert_allclose(sm.P, P_batch, rtol=1e-5, atol=1e-12)
    assert slam.ids.tolist() == [7] and 7 not in db.all_ids()


def _landmarks_world(seed: int, n: int = 12, K: int = 6):
    """``n`` landmarks initialised from ``K`` clones of exact observations (mono, random extrinsics), and ``observe(k,
    shift)``: a new clone at time ``k`` (newest clone pose uncertain: 1 deg, 5 cm) whose exact observations (plus
    ``shift`` per landmark, normalised units) are returned as a feature database."""
    from backend.features import FeatureDatabase
    from backend.msckf import Extrinsics
    from backend.slam import SlamManager, SlamParams
    from backend.state import ImuState, StateManager

    rng = np.random.default_rng(seed)
    ext = Extrinsics(so3_exp(0.05 * rng.normal(size=3))[None], 0.03 * rng.normal(size=(1, 3)))
    sm = StateManager(ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), np.eye(15) * 1e-6)
    pts = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 6, n)])
    ids = np.arange(10, 10 + n)

    def frame(k, shift=None):
        c = sm.clones[k]
        P_C = (pts - c.p) @ c.R @ ext.R_CI[0].T + ext.p_IinC[0]
        xy = P_C[:, :2] / P_C[:, 2:3] + (0.0 if shift is None else shift)
        return (ids, xy)

    db = FeatureDatabase()
    for k in range(K):
        sm.imu.R = so3_exp(0.02 * rng.normal(size=3))
        sm.imu.p = np.array([0.1 * k, 0.05 * k, 0.0])
        sm.imu.set_fej()
        sm.clone_imu(k)
        db.frames[k] = {0: frame(k)}
    slam = SlamManager(SlamParams(max_features=n, min_track=K, sigma_norm=1e-3, max_reproj=0.1, robust="cauchy",
                                  robust_min_weight=0.5), ext, [0])
    assert slam.initialize(sm, list(sm.clones.values()), db, ids, {}).size == n

    def observe(k, shift=None):
        sm.imu.p = np.array([0.1 * k, 0.05 * k, 0.0])
        sm.imu.set_fej()
        c = sm.clone_imu(k)
        sm.add_noise([c], np.array([0.017 ** 2] * 3 + [0.05 ** 2] * 3))
        one = FeatureDatabase()
        one.frames[k] = {0: frame(k, shift)}
        return c, one

    return sm, slam, ids, observe


@pytest.mark.parametrize("mode", ["none", "cauchy"])
def test_landmark_update_rejects_an_outlier(mode):
    """One of 12 landmarks' observations is off by 8 px while the clone's pose is uncertain (so it passes its own χ²
    gate): with the robust reweighting it is rejected and the clone ends where the good observations put it;
    without it the clone is pulled."""
    results = {}
    for bad in (False, True):
        sm, slam, ids, observe = _landmarks_world(4)
        slam.params.robust = mode
        shift = np.zeros((ids.size, 2))
        if bad:
            shift[3] = [8e-3 * 0.6, 8e-3 * 0.8]     # 8 px at f = 1000
        clone, db = observe(6, shift)
        status: dict[int, str] = {}
        st = slam.update(sm, 6, db, status)
        results[bad] = (clone.p.copy(), st, status)
    (p_good, st_good, _), (p_bad, st_bad, status) = results[False], results[True]
    assert st_good.updated == 12
    if mode == "cauchy":
        assert status[int(ids[3])] == "slam_rejected_chi2" and st_bad.updated == 11
        assert np.linalg.norm(p_bad - p_good) < 1e-3
    else:
        assert st_bad.updated == 12 and np.linalg.norm(p_bad - p_good) > 3e-3


@pytest.mark.parametrize("param,selection", [
    ("global", "track_length"), pytest.param("anchored_inverse_depth", "spread", marks=pytest.mark.slow)])
def test_hybrid_mono(param, selection):
    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=10, seed=2, features_only=True,
                                            static_s=2.0, stereo=False))
    assert len(sim.calibration.cam_ids) == 1
    hyb = _run(sim, EstimatorConfig().with_changes({"slam.max_features": 15,
                                                    "slam.parametrization": param,
                                                    "slam.selection": selection}))
    est = hyb["est"]
    assert all(hyb["spd"])
    assert max(hyb["n_lm"]) >= 5 and est.slam.total_marginalized > 5
    assert hyb["ate"] < 0.05
    assert 0.3 < hyb["nees_p"] < 8.0 and 0.3 < hyb["nees_t"] < 8.0


@pytest.mark.slow
def test_vio_run_slam_option_logs_landmarks(tmp_path, capsys):
    """`vio run --slam N`: landmarks are initialised (summary.json counts them) and, with `--rerun`, logged to
    `world/landmarks` near the simulated scene; a negative N is a configuration error (exit code 2)."""
    import json

    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from vio.cli import main
    from vio.sim import simulate

    seq = tmp_path / "feat"
    simulate(SimConfig(trajectory="handheld", duration_s=6.0, seed=2, features_only=True, static_s=1.5), seq)
    run_dir, rrd = tmp_path / "run", tmp_path / "run.rrd"
    assert main(["run", str(seq), "--out", str(run_dir), "--tracks", str(seq / "tracks.csv"), "--no-progress",
                 "--slam", "20", "--rerun", str(rrd)]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert summary["slam_landmarks_initialised"] > 0
    assert 0 < summary["slam_landmarks_at_end"] <= 20
    store = RrdReader(rrd).stream().collect()
    pts = []
    for ch in store.stream().to_chunks():
        if ch.entity_path == "/world/landmarks" and not ch.is_static:
            d = ch.to_record_batch().to_pydict()
            key = next(k for k in d if k.endswith("Points3D:positions"))
            pts.extend(p for batch in d[key] if batch is not None for p in batch)
    assert len(pts) > 0
    pts = np.asarray(pts, dtype=float)
    assert np.all(np.isfinite(pts)) and np.max(np.linalg.norm(pts, axis=1)) < 100.0
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:     # argparse refuses it before anything runs
        main(["run", str(seq), "--out", str(tmp_path / "run2"), "--tracks", str(seq / "tracks.csv"), "--slam", "-1"])
    assert e.value.code == 2 and "--slam" in capsys.readouterr().err


# ---- the track model of the KLT front end: landmark random walk (track drift) and a life cap -------------
def _one_landmark(drift_norm: float, parametrization: str = "global", max_updates: int = 0):
    """A state with one clone and one landmark initialised from six clones (as in the test above)."""
    from backend.slam import SlamManager, SlamParams

    _, ext, sm, db, p_f, observe = _landmark_world(3)
    for k in range(6):
        observe(k)
    slam = SlamManager(SlamParams(max_features=5, min_track=6, sigma_norm=1.5e-3, max_reproj=0.1,
                                  drift_norm=drift_norm, parametrization=parametrization,
                                  max_updates=max_updates), ext, [0])
    slam.initialize(sm, list(sm.clones.values()), db, np.array([7]), {})
    return sm, slam, db, observe, p_f


@pytest.mark.parametrize("param", ["global", "anchored_inverse_depth"])
def test_track_drift_is_landmark_process_noise(param):
    """``slam_track_drift_px``: each frame the landmark's covariance grows by the drift (``drift · range`` m
    per axis for ``p_FinG``; ``drift, drift, drift · ρ`` for ``(α, β, ρ)``); nothing else in ``P`` changes."""
    drift = 2e-3
    sm, slam, _, observe, p_f = _one_landmark(drift, param)
    lm = slam.landmarks[7]
    clone = observe(6)
    P0 = sm.P.copy()
    slam.add_drift(sm, clone)
    dP = sm.P - P0
    s = lm.block.slice
    if param == "global":
        p_C = clone.p - clone.R @ slam.ext.R_CI[0].T @ slam.ext.p_IinC[0]
        expect = np.full(3, (drift * np.linalg.norm(p_f - p_C)) ** 2)
    else:
        rho = lm.block.value[2]
        expect = drift ** 2 * np.array([1.0, 1.0, rho ** 2])
    np.testing.assert_allclose(np.diagonal(dP)[s], expect, rtol=1e-9)
    dP[s, s] -= np.diag(expect)
    assert np.abs(dP).max() < 1e-15
    # and the update applies it: with drift the landmark keeps more uncertainty than without
    sm0, slam0, db0, observe0, _ = _one_landmark(0.0, param)
    for k in range(7, 12):
        observe(k)
        slam.update(sm, k, _db_with(slam, k, sm, p_f), {})
        observe0(k)
        slam0.update(sm0, k, _db_with(slam0, k, sm0, p_f), {})
    assert np.trace(sm.cov([slam.landmarks[7].block])) > 1.5 * np.trace(sm0.cov([slam0.landmarks[7].block]))


def _db_with(slam, k, sm, p_f):
    """A feature database holding landmark 7's exact observation in clone ``k``."""
    from backend.features import FeatureDatabase

    db = FeatureDatabase()
    c = sm.clones[k]
    P_C = slam.ext.R_CI[0] @ c.R.T @ (p_f - c.p) + slam.ext.p_IinC[0]
    db.frames[k] = {0: (np.array([7]), (P_C[:2] / P_C[2])[None])}
    return db


def test_max_updates_retires_landmark():
    """``slam_max_updates``: a landmark is marginalised after that many accepted updates (its block leaves the
    state, ``P`` stays positive semi-definite: the toy clones share one IMU state); without the cap it stays."""
    for cap, alive in ((3, False), (0, True)):
        sm, slam, _, observe, p_f = _one_landmark(0.0, max_updates=cap)
        for k in range(6, 9):
            observe(k)
            status: dict[int, str] = {}
            st = slam.update(sm, k, _db_with(slam, k, sm, p_f), status)
            assert status[7] == "slam"
        assert (7 in slam.landmarks) == alive
        if not alive:
            assert st.lost_ids == [7] and slam.total_marginalized == 1
            assert all(getattr(b, "name", "") != "slam_7" for b in sm.blocks)
        assert np.all(np.linalg.eigvalsh(sm.P) > -1e-12)


def test_track_model_auto_options():
    """-1 = auto: the Estimator (external or simulated i.i.d. tracks) uses neither the drift nor the cap; the
    pipeline with its own KLT front end resolves them to the measured KLT values; explicit values stay."""
    from backend.config import KLT_MSCKF_TRACK_DRIFT_PX, KLT_SLAM_MAX_UPDATES, KLT_TRACK_DRIFT_PX
    from vio.config import load_config
    from vio.pipeline import Pipeline

    c = EstimatorConfig().with_changes({"slam.max_features": 10})
    assert c.slam.track_drift_px == -1 and c.slam.max_updates == -1 and c.msckf.track_drift_px == -1
    k = c.for_klt_front_end()
    assert (k.slam.track_drift_px, k.slam.max_updates) == (KLT_TRACK_DRIFT_PX, KLT_SLAM_MAX_UPDATES) == (0.2, 20)
    assert k.msckf.track_drift_px == KLT_MSCKF_TRACK_DRIFT_PX == 0.1
    kept = EstimatorConfig().with_changes({"slam.max_features": 10,
                                           "slam.track_drift_px": 0.0,
                                           "slam.max_updates": 7,
                                           "msckf.track_drift_px": 0.05}).for_klt_front_end()
    assert (kept.slam.track_drift_px, kept.slam.max_updates, kept.msckf.track_drift_px) == (0.0, 7, 0.05)
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": 5, "slam.max_updates": -2}).validate()
    with pytest.raises(ConfigError):
        EstimatorConfig().with_changes({"slam.max_features": 5, "slam.track_drift_px": -0.5}).validate()
    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1, seed=1, features_only=True))
    est = Estimator(sim.calibration, c)
    assert est.slam.params.drift_norm == 0.0 and est.slam.params.max_updates == 0 and est.params.drift_norm == 0.0
    cfg = load_config(None).replace(backend={"slam": {"max_features": 10}})
    klt = Pipeline(sim.calibration, cfg).estimator
    assert klt.slam.params.max_updates == 20 and klt.slam.params.drift_norm == pytest.approx(0.2 / est.focal)
    assert klt.params.drift_norm == pytest.approx(0.1 / est.focal) and klt.params.drift_pixel == 0.1
    ext = Pipeline(sim.calibration, cfg, tracks_source=iter(sim.tracks)).estimator
    assert ext.slam.params.drift_norm == 0.0 and ext.slam.params.max_updates == 0 and ext.params.drift_norm == 0.0


def test_landmarks_auto_by_track_source():
    """slam.max_features -1 (auto, the default): an Estimator made directly keeps none; the pipeline keeps none
    with its own KLT front end (dense tracks) and EXTERNAL_SLAM_FEATURES with another front end's tracks, unless
    the online calibration excludes landmarks; an explicit value stays."""
    from backend.config import EXTERNAL_SLAM_FEATURES
    from vio.config import load_config
    from vio.pipeline import Pipeline

    c = EstimatorConfig()
    assert c.slam.max_features == -1
    assert c.for_klt_front_end().slam.max_features == 0
    assert c.for_external_tracks().slam.max_features == EXTERNAL_SLAM_FEATURES == 40
    assert c.with_changes({"calib.intrinsics": True}).for_external_tracks().slam.max_features == 0
    assert c.with_changes({"slam.max_features": 7}).for_external_tracks().slam.max_features == 7
    with pytest.raises(ConfigError, match="max_features"):
        c.with_changes({"slam.max_features": -2})
    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1, seed=1, features_only=True))
    assert Estimator(sim.calibration, c).slam is None
    cfg = load_config(None)
    assert Pipeline(sim.calibration, cfg).estimator.slam is None
    ext = Pipeline(sim.calibration, cfg, tracks_source=iter(sim.tracks)).estimator
    assert ext.slam is not None and ext.slam.params.max_features == 40


@pytest.mark.slow
def test_drifting_tracks_need_the_track_model():
    """The cause of the real front end's problem, reproduced with features-only tracks: long tracks (mean 60
    frames) with a 0.2 px/sqrt(frame) drift. Treating every observation as independent is overconfident, for the
    MSCKF and more so with landmarks; with the track model (MSCKF: observations of a track share the drift, given
    at its true value; landmarks: the KLT model, drift as process noise and a life cap) both are consistent and at
    least as accurate. (~17 s)"""
    from track_testutil import drifted

    from vio.sim.features import TrackOptions

    sim = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=15, seed=1, features_only=True,
                                            static_s=2.0, tracks=TrackOptions(pixel_sigma=0.2, mean_track_length=60)))
    sim.tracks = drifted(sim.tracks, sim.calibration, 0.2, shared=False)
    msckf = _run(sim, EstimatorConfig())
    msckf_klt = _run(sim, EstimatorConfig().with_changes({"msckf.track_drift_px": 0.2}))   # the injected drift
    iid = _run(sim, EstimatorConfig().with_changes({"slam.max_features": 40,
                                                    "slam.track_drift_px": 0.0,
                                                    "slam.max_updates": 0}))
    klt = _run(sim, EstimatorConfig().with_changes({"slam.max_features": 40}).for_klt_front_end())
    assert msckf["nees_p"] > 6.0 and iid["nees_p"] > 1.1 * msckf["nees_p"]          # the problem
    assert msckf_klt["nees_p"] < 0.6 * msckf["nees_p"] and msckf_klt["ate"] <= msckf["ate"]   # the fix
    assert klt["nees_p"] < 0.6 * iid["nees_p"] and 1.0 < klt["nees_p"] < 6.0
    assert klt["ate"] <= iid["ate"] and klt["ate"] <= msckf["ate"]
    assert all(klt["spd"])
    assert max(lm.updates for lm in klt["est"].slam.landmarks.values()) <= 20
