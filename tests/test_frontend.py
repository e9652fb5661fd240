"""Front end: detection, KLT with forward-backward check, gyro prediction, RANSAC, stereo, tracker."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from frontend import Tracker, TrackerConfig
from frontend.detection import detect_features, suppress_non_max
from frontend.epipolar import (
    camera_rotation,
    essential_from_pose,
    integrate_gyro,
    inverse_depth,
    ransac_2pt,
    ransac_essential,
    ransac_fundamental,
    sampson_distance,
    stereo_check,
)
from frontend.klt import LKParams, track_fb
from frontend.undistort import undistort_points
from vio.calib import Calibration, euroc_calibration
from vio.camera import Pinhole, euroc_camera
from vio.errors import ConfigError, InputError
from vio.geometry import make_transform, so3_exp, so3_log, transform_inverse
from vio.types import CameraFrame, ImuData

W, H = 752, 480
K = np.array([[458.0, 0, 376.0], [0, 458.0, 240.0], [0, 0, 1]])


def texture(seed: int = 0, w: int = W, h: int = H) -> np.ndarray:
    """Random multi-scale texture (many corners, no repetition)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma, amp in ((1.0, 0.5), (3.0, 1.0), (8.0, 1.0)):
        n = rng.normal(size=(h, w)).astype(np.float32)
        b = cv2.GaussianBlur(n, (0, 0), sigma)
        img += amp * b / b.std()
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def pinhole_rig(stereo: bool = False, R_IC: np.ndarray | None = None) -> Calibration:
    cam = Pinhole(np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]), W, H)
    R_IC = np.eye(3) if R_IC is None else R_IC
    cams = {0: cam}
    T = {0: make_transform(R_IC, [0.01, 0.02, 0.0])}
    if stereo:
        cams[1] = Pinhole(cam.intrinsics.copy(), W, H)
        T[1] = make_transform(R_IC, R_IC @ np.array([0.11, 0.0, 0.0]) + [0.01, 0.02, 0.0])
    return Calibration(cams, T)


def frame(t_ns: int, index: int, *images: np.ndarray) -> CameraFrame:
    return CameraFrame(t_ns, index, {k: im for k, im in enumerate(images)})


def shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.array([[1.0, 0, dx], [0, 1.0, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


# ------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------
def test_config_yaml_keys_and_validation():
    cfg = TrackerConfig.from_dict({"num_features": 150, "detector": "shi-tomasi", "clahe": True})
    assert cfg.num_features == 150 and cfg.detector == "shi-tomasi" and cfg.clahe
    assert TrackerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown key"):
        TrackerConfig.from_dict({"num_feature": 10})
    with pytest.raises(ConfigError, match="num_features"):
        TrackerConfig.from_dict({"num_features": "many"})
    with pytest.raises(ConfigError, match="window"):
        TrackerConfig(window=12)
    with pytest.raises(ConfigError, match="detector"):
        TrackerConfig(detector="orb")


def test_config_goes_through_the_vio_config_loader():
    from vio.config import from_dict

    cfg = from_dict({"frontend": {"num_features": 120, "ransac": "fundamental"}})
    assert cfg.frontend == TrackerConfig(num_features=120, ransac="fundamental")
    with pytest.raises(ConfigError):
        from_dict({"frontend": {"ransac": "lmeds"}})


# ------------------------------------------------------------------------------------------------
# detection
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("detector", ["fast", "shi-tomasi"])
def test_detection_grid_min_distance_and_count(detector):
    img = texture(1)
    cfg = TrackerConfig(detector=detector, min_distance=15.0)
    pts = detect_features(img, np.zeros((0, 2)), 200, cfg)
    assert len(pts) == 200
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
    assert d.min() >= 15.0
    b = cfg.border_px
    assert np.all((pts >= b) & (pts <= [W - 1 - b, H - 1 - b]))
    cells = (np.minimum(pts[:, 1] * cfg.grid_rows // H, cfg.grid_rows - 1) * cfg.grid_cols
             + np.minimum(pts[:, 0] * cfg.grid_cols // W, cfg.grid_cols - 1)).astype(int)
    counts = np.bincount(cells, minlength=cfg.grid_rows * cfg.grid_cols)
    share = int(np.ceil(200 / counts.size))
    assert counts.min() >= share - 1 and counts.max() <= share  # evenly spread on a uniform texture


def test_detection_respects_existing_features_and_mask():
    img = texture(2)
    cfg = TrackerConfig(min_distance=12.0)
    existing = detect_features(img, np.zeros((0, 2)), 100, cfg)
    mask = np.full((H, W), 255, np.uint8)
    mask[:, : W // 2] = 0
    new = detect_features(img, existing, 80, cfg, mask)
    assert 0 < len(new) <= 80
    assert np.all(new[:, 0] >= W // 2)
    d = np.linalg.norm(new[:, None] - existing[None], axis=-1)
    assert d.min() >= 12.0 - 2.0  # occupancy image at 2 px resolution


def test_detection_fills_up_when_texture_is_only_in_a_few_cells():
    img = np.full((H, W), 128, np.uint8)
    img[:200, :250] = texture(3)[:200, :250]
    pts = detect_features(img, np.zeros((0, 2)), 200, TrackerConfig(min_distance=8.0))
    assert len(pts) >= 150  # cells without texture do not cap the total
    assert np.all((pts[:, 0] < 250) & (pts[:, 1] < 200))


def _whole_image_reference(img, existing, need, cfg):
    """The selection over every FAST candidate of the image (what the cell-restricted search must match)."""
    from frontend.detection import _filter, occupancy_mask, select_on_grid

    kps = cv2.FastFeatureDetector_create(cfg.fast_threshold, True).detect(img)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    ok = _filter(pts, img.shape, cfg, None, occupancy_mask(img.shape, existing, cfg.min_distance))
    pts, resp = pts[ok], resp[ok]
    keep = suppress_non_max(pts, resp, cfg.min_distance)
    return pts[keep][select_on_grid(pts[keep], resp[keep], existing, need, img.shape, cfg.grid_rows, cfg.grid_cols)]


def test_detection_searches_the_emptiest_cells_and_matches_a_whole_image_search():
    import frontend.detection as det

    img = texture(5)
    cfg = TrackerConfig(min_distance=8.0, num_features=400)
    full = detect_features(img, np.zeros((0, 2)), 400, cfg)  # 8-9 per cell
    existing = full[(full[:, 0] < 564) | (full[:, 1] < 400)]  # the two bottom-right cells lost theirs
    need = 400 - len(existing)
    assert need >= 12
    searched = []
    orig = det._fast_in_cells

    def spy(image, cells, *a):
        searched.append(cells.copy())
        return orig(image, cells, *a)

    det._fast_in_cells = spy
    try:
        new = detect_features(img, existing, need, cfg)
    finally:
        det._fast_in_cells = orig
    assert len(searched) == 1 and searched[0].sum() == 2  # one round, the two empty cells
    assert len(new) == need and np.all((new[:, 0] >= 564) & (new[:, 1] >= 400))
    ref = _whole_image_reference(img, existing, need, cfg)
    common = {tuple(p) for p in new.tolist()} & {tuple(p) for p in ref.tolist()}
    assert len(common) >= need - 2  # differences only where the suppression meets an unsearched cell


def test_detection_in_textureless_empty_cells_falls_back_to_the_whole_image():
    img = texture(6)
    img[240:, 376:] = 128  # the bottom-right quarter has no corners
    cfg = TrackerConfig(min_distance=12.0)
    full = detect_features(img, np.zeros((0, 2)), 150, cfg)
    existing = full[12:]
    new = detect_features(img, existing, 12, cfg)
    ref = _whole_image_reference(img, existing, 12, cfg)
    assert len(new) == 12 and {tuple(p) for p in new.tolist()} == {tuple(p) for p in ref.tolist()}


def test_non_max_suppression_keeps_strongest():
    pts = np.array([[10.0, 10.0], [12.0, 10.0], [40.0, 40.0]])
    keep = suppress_non_max(pts, np.array([1.0, 5.0, 2.0]), 10.0)
    assert sorted(keep.tolist()) == [1, 2]


# ------------------------------------------------------------------------------------------------
# KLT and the forward-backward check
# ------------------------------------------------------------------------------------------------
def occluded_pair():
    a = texture(4)
    b = shift_image(a, 3.3, -2.2)
    occ = (slice(150, 290), slice(300, 480))
    b[occ] = texture(99)[occ]  # another object covers the patch
    return a, b, occ


def test_forward_backward_check_drops_occluded_tracks():
    a, b, (rows, cols) = occluded_pair()
    pts = detect_features(a, np.zeros((0, 2)), 300, TrackerConfig(min_distance=8.0))
    params = LKParams(window=13, levels=3)
    inside = ((pts[:, 0] > cols.start + 3) & (pts[:, 0] < cols.stop - 3)
              & (pts[:, 1] > rows.start + 3) & (pts[:, 1] < rows.stop - 3))
    far = ((pts[:, 0] < cols.start - 20) | (pts[:, 0] > cols.stop + 20)
           | (pts[:, 1] < rows.start - 20) | (pts[:, 1] > rows.stop + 20))
    assert inside.sum() >= 15
    p1, keep, counts = track_fb(a, b, pts, None, params, fb_threshold=0.5, max_error=0.0)
    # the backward pass alone drops (nearly) all occluded tracks; a wrong forward match that the
    # backward pass confirms (a mutual local minimum in two unrelated textures) is rare
    assert keep[inside].mean() <= 0.15, f"{keep[inside].sum()} of {inside.sum()} occluded tracks kept"
    assert keep[far].mean() > 0.97
    err = np.linalg.norm(p1[keep & far] - (pts[keep & far] + [3.3, -2.2]), axis=1)
    assert np.percentile(err, 95) < 0.1
    assert counts["forward_backward"] >= 0.85 * inside.sum()
    # without the backward pass most occluded tracks get through: the check is what drops them
    _, keep_nofb, _ = track_fb(a, b, pts, None, params, fb_threshold=0.0, max_error=0.0)
    assert keep_nofb[inside].mean() > 0.8
    # together with the patch-error test every occluded track goes
    _, keep_both, _ = track_fb(a, b, pts, None, params, fb_threshold=0.5, max_error=10.0)
    assert not np.any(keep_both[inside]) and keep_both[far].mean() > 0.97


def test_tracker_drops_occluded_tracks_and_keeps_the_rest():
    a, b, (rows, cols) = occluded_pair()
    calib = pinhole_rig()
    tr = Tracker(calib, TrackerConfig(ransac="none", max_patch_error=10.0))
    f0 = tr.track(frame(0, 0, a))
    f1 = tr.track(frame(50_000_000, 1, b))
    c0, c1 = f0.cameras[0], f1.cameras[0]
    uv0 = dict(zip(c0.ids.tolist(), c0.uv))
    start = np.array([uv0[i] for i in c1.ids if i in uv0])
    moved = np.array([u for i, u in zip(c1.ids, c1.uv) if i in uv0])
    in_occ = ((start[:, 0] > cols.start + 3) & (start[:, 0] < cols.stop - 3)
              & (start[:, 1] > rows.start + 3) & (start[:, 1] < rows.stop - 3))
    assert not np.any(in_occ)
    assert np.percentile(np.linalg.norm(moved - start - [3.3, -2.2], axis=1), 95) < 0.1
    assert len(f1.cameras[0]) == 200  # refilled to the target
    assert np.all(c1.ages[np.isin(c1.ids, c0.ids)] == 2) and np.all(c1.ages[~np.isin(c1.ids, c0.ids)] == 1)


# ------------------------------------------------------------------------------------------------
# gyro prediction
# ------------------------------------------------------------------------------------------------
def rotation_case(angle_deg: float = 11.0):
    """Two images of a distant scene related by a pure rotation, and the gyro samples of it."""
    R_IC = so3_exp([0.0, 0.0, np.pi / 2]) @ so3_exp([np.pi / 2, 0.0, 0.0])  # a camera mounted sideways
    axis_C = np.array([0.3, 1.0, 0.15])
    phi_C = np.deg2rad(angle_deg) * axis_C / np.linalg.norm(axis_C)  # rotation C_prev -> C_cur (in C)
    R_pc = so3_exp(phi_C)  # R_{C_prev C_cur}
    Hm = K @ R_pc.T @ np.linalg.inv(K)  # x_cur ∝ K R_cp K^-1 x_prev
    # render both views from a wider virtual image of the same centre (no black borders)
    big = texture(5, 2 * W, 2 * H)
    K_big = K + np.array([[0, 0, W / 2], [0, 0, H / 2], [0, 0, 0]])
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    a = cv2.warpPerspective(big, K_big @ np.linalg.inv(K), (W, H), flags=flags)
    b = cv2.warpPerspective(big, K_big @ R_pc @ np.linalg.inv(K), (W, H), flags=flags)
    dt = 0.05
    t = np.arange(-2, 13) * 0.005  # 200 Hz, spanning the frame interval
    w_I = R_IC @ phi_C / dt  # constant body rate in I
    imu = ImuData((t * 1e9).astype(np.int64) + 1_000_000_000, np.tile(w_I, (len(t), 1)), np.zeros((len(t), 3)))
    return a, b, Hm, R_IC, imu


def test_integrate_gyro_constant_rate():
    w = np.array([0.3, -0.2, 0.5])
    t = (np.arange(0, 21) * 5_000_000).astype(np.int64)
    imu = ImuData(t, np.tile(w, (len(t), 1)), np.zeros((len(t), 3)))
    R = integrate_gyro(imu, 12_000_000, 62_000_000)  # not on sample times
    assert np.allclose(R, so3_exp(w * 0.05), atol=1e-12)
    assert np.allclose(integrate_gyro(imu, 5, 5), np.eye(3))
    T_IC = make_transform(so3_exp([0.1, 0.2, -0.3]), [0.1, 0, 0])
    R_C = camera_rotation(R, T_IC)
    assert np.allclose(R_C, so3_exp(T_IC[:3, :3].T @ w * 0.05), atol=1e-12)


def test_gyro_prediction_keeps_tracks_through_a_fast_rotation():
    a, b, Hm, R_IC, imu = rotation_case(11.0)
    calib = pinhole_rig(R_IC=R_IC)
    results = {}
    for use_gyro in (True, False):
        tr = Tracker(calib, TrackerConfig(ransac="none"))
        f0 = tr.track(frame(1_000_000_000, 0, a))
        f1 = tr.track(frame(1_050_000_000, 1, b), imu if use_gyro else None)
        # features whose true position stays well inside the image
        ids0 = f0.cameras[0].ids
        p0 = f0.cameras[0].uv
        ph = np.c_[p0, np.ones(len(p0))] @ Hm.T
        truth = ph[:, :2] / ph[:, 2:]
        visible = np.all((truth > 20) & (truth < [W - 21, H - 21]), axis=1)
        tracked = dict(zip(f1.cameras[0].ids.tolist(), f1.cameras[0].uv))
        kept = [i for i, v in zip(ids0, visible) if v and int(i) in tracked]
        err = [np.linalg.norm(tracked[int(i)] - truth[k])
               for k, i in enumerate(ids0) if visible[k] and int(i) in tracked]
        results[use_gyro] = (len(kept) / max(visible.sum(), 1), np.array(err))
    surv_gyro, err_gyro = results[True]
    surv_plain, _ = results[False]
    assert surv_gyro > 0.9
    assert np.percentile(err_gyro, 98) < 0.5
    assert surv_gyro > surv_plain + 0.3, f"gyro {surv_gyro:.2f} vs without {surv_plain:.2f}"


# ------------------------------------------------------------------------------------------------
# RANSAC
# ------------------------------------------------------------------------------------------------
def two_view(rng, n=200, outlier_frac=0.2, noise_px=0.3, f=458.0):
    P0 = np.c_[rng.uniform(-4, 4, (n, 2)), rng.uniform(3, 12, n)]
    R_10 = so3_exp([0.02, -0.05, 0.03])
    t_10 = np.array([-0.25, 0.05, 0.1])
    P1 = P0 @ R_10.T + t_10
    x0 = P0[:, :2] / P0[:, 2:] + rng.normal(0, noise_px / f, (n, 2))
    x1 = P1[:, :2] / P1[:, 2:] + rng.normal(0, noise_px / f, (n, 2))
    m = int(outlier_frac * n)
    out = np.zeros(n, bool)
    out[rng.choice(n, m, replace=False)] = True
    ang = rng.uniform(0, 2 * np.pi, m)
    x1[out] += np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(5, 40, (m, 1)) / f
    # outliers that happen to move along their epipolar line cannot be detected by any two-view test
    d_true = sampson_distance(essential_from_pose(R_10, t_10), x0, x1) * f
    detectable = out & (d_true > 3.0)
    return x0, x1, R_10, t_10, out, detectable


@pytest.mark.parametrize("method", ["2pt", "2pt-biased", "fundamental", "essential"])
def test_ransac_removes_injected_outliers(method):
    rng = np.random.default_rng(7)
    f = 458.0
    x0, x1, R_10, t_10, out, detectable = two_view(rng)
    thr = 1.0 / f
    if method.startswith("2pt"):
        R_gyro = R_10 if method == "2pt" else R_10 @ so3_exp([0.004, -0.003, 0.002])  # gyro bias over 50 ms
        inl, R_hat, t_hat = ransac_2pt(x0, x1, R_gyro, thr, 64, rng)
        if method == "2pt-biased":  # the local optimisation removes most of the gyro bias
            assert np.linalg.norm(so3_log(R_hat.T @ R_10)) < 0.3 * np.linalg.norm(so3_log(R_gyro.T @ R_10))
        assert abs(abs(t_hat @ t_10 / np.linalg.norm(t_10)) - 1) < 1e-3
    elif method == "fundamental":
        inl = ransac_fundamental(x0, x1, thr, 0.99)
    else:
        inl = ransac_essential(x0, x1, thr, 0.999)
    assert detectable.sum() > 25
    assert not np.any(inl[detectable]), f"{np.sum(inl[detectable])} outliers kept"
    assert inl[~out].mean() > 0.95


def test_long_baseline_check_catches_slow_drift():
    from frontend.tracker import long_baseline_inliers

    rng = np.random.default_rng(11)
    cam = Pinhole(np.array([458.0, 458.0, 376.0, 240.0]), W, H)
    n, k = 150, 5
    P0 = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(3, 10, n)]
    t_step = np.array([0.04, 0.01, 0.02])  # per frame, no rotation
    xy = [P0[:, :2] / P0[:, 2:]]
    drifting = np.zeros(n, bool)
    drifting[:20] = True
    for j in range(1, k + 1):
        P = P0 - j * t_step
        x = P[:, :2] / P[:, 2:]
        # drift 0.45 px per frame perpendicular to the epipolar line (the epipole is fixed: t is constant)
        e = t_step[:2] / t_step[2]
        d = x - e
        perp = np.c_[-d[:, 1], d[:, 0]] / np.linalg.norm(d, axis=1, keepdims=True)
        x[drifting] += j * 0.45 / 458.0 * perp[drifting]
        xy.append(x + rng.normal(0, 0.1 / 458.0, x.shape))
    thr = 1.0 / 458.0
    # frame to frame every drifting track is within the threshold ...
    per_frame = [ransac_2pt(xy[j - 1], xy[j], np.eye(3), thr, 64, rng, rotation_only_ratio=0)[0]
                 for j in range(1, k + 1)]
    assert all(m[drifting].all() for m in per_frame)
    # ... over five frames it is not
    uv_old = cam.normalized_to_pixel(xy[0])
    uv_old[-10:] = np.nan  # younger tracks are kept
    keep = long_baseline_inliers(cam, uv_old, xy[k], thr)
    assert not keep[drifting].any()
    assert keep[~drifting].mean() > 0.95 and keep[-10:].all()


def test_2pt_ransac_pure_rotation_and_few_points():
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-0.5, 0.5, (100, 2))
    R = so3_exp([0.01, 0.02, -0.01])
    b = np.c_[x0, np.ones(100)] @ R.T
    x1 = b[:, :2] / b[:, 2:]
    ang = rng.uniform(0, 2 * np.pi, 10)
    x1[:10] += 0.02 * np.c_[np.cos(ang), np.sin(ang)]  # 9 px at f = 458, random directions
    inl, _, t = ransac_2pt(x0, x1, R, 1.0 / 458, 64, rng)
    assert inl[10:].all() and not inl[:10].any()
    assert np.all(t == 0)  # the rotation-only model was selected
    R_biased = R @ so3_exp([0.003, -0.004, 0.002])  # gyro bias: ~2.5 px
    inl, R_hat, _ = ransac_2pt(x0, x1, R_biased, 1.0 / 458, 64, rng)
    assert inl[10:].all() and not inl[:10].any()
    assert np.linalg.norm(so3_log(R_hat.T @ R)) < 1e-5
    inl2, _, _ = ransac_2pt(x0[:2], x1[:2], R, 1.0 / 458)
    assert inl2.all()


# ------------------------------------------------------------------------------------------------
# stereo
# ------------------------------------------------------------------------------------------------
def test_stereo_check_rejects_wrong_matches():
    calib = euroc_calibration(True)
    T_10 = transform_inverse(calib.T_IC[1]) @ calib.T_IC[0]
    R, t = T_10[:3, :3], T_10[:3, 3]
    rng = np.random.default_rng(0)
    P0 = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(1.5, 20, 300)]
    P1 = P0 @ R.T + t
    x0, x1 = P0[:, :2] / P0[:, 2:], P1[:, :2] / P1[:, 2:]
    f = 457.0
    thr = 1.5 / f
    ok = stereo_check(x0, x1, R, t, thr, 0.1, thr)
    assert ok.all()
    assert np.allclose(1.0 / inverse_depth(x0, x1, R, t), P0[:, 2], rtol=1e-9)
    # off the epipolar line (the stereo pair is nearly rectified: lines are nearly horizontal)
    bad_v = x1 + [0.0, 4.0 / f]
    assert not stereo_check(x0, bad_v, R, t, thr, 0.1, thr).any()
    # on the line but on the wrong side of the epipole (negative depth), or much too close
    P_neg = np.c_[x0 * -3.0, np.full(300, -3.0)] @ R.T + t
    wrong_side = P_neg[:, :2] / P_neg[:, 2:]
    assert not stereo_check(x0, wrong_side, R, t, thr, 0.1, thr).any()
    P_close = np.c_[x0 * 0.05, np.full(300, 0.05)] @ R.T + t
    assert not stereo_check(x0, P_close[:, :2] / P_close[:, 2:], R, t, thr, 0.1, thr).any()


def stereo_plane_pair(depth: float = 4.0, v_shift: float = 0.0):
    calib = pinhole_rig(stereo=True)
    T_10 = transform_inverse(calib.T_IC[1]) @ calib.T_IC[0]
    R, t = T_10[:3, :3], T_10[:3, 3]
    Hm = K @ (R + np.outer(t, [0, 0, 1.0]) / depth) @ np.linalg.inv(K)  # plane Z0 = depth
    left = texture(6)
    right = cv2.warpPerspective(left, Hm, (W, H), flags=cv2.INTER_CUBIC)
    if v_shift:
        right = shift_image(right, 0.0, v_shift)
    return calib, left, right, Hm


def test_stereo_matches_share_ids_and_are_accurate():
    calib, left, right, Hm = stereo_plane_pair(4.0)
    tr = Tracker(calib, TrackerConfig())
    ft = tr.track(frame(0, 0, left, right))
    c0, c1 = ft.cameras[0], ft.cameras[1]
    assert set(c1.ids) <= set(c0.ids)
    assert len(c1) > 0.85 * len(c0)
    uv0 = dict(zip(c0.ids.tolist(), c0.uv))
    p = np.array([uv0[i] for i in c1.ids.tolist()])
    ph = np.c_[p, np.ones(len(p))] @ Hm.T
    err = np.linalg.norm(c1.uv - ph[:, :2] / ph[:, 2:], axis=1)
    assert np.percentile(err, 98) < 0.3
    assert np.allclose(c1.xy, calib.cameras[1].pixel_to_normalized(c1.uv), atol=1e-9)
    # second frame: the initial guess comes from the previous disparity
    ft2 = tr.track(frame(50_000_000, 1, left, right))
    assert len(ft2.cameras[1]) >= len(c1) - 5


def test_stereo_epipolar_check_rejects_a_misaligned_right_image():
    calib, left, right, _ = stereo_plane_pair(4.0, v_shift=5.0)  # right image 5 px lower: off the lines
    tr = Tracker(calib, TrackerConfig())
    ft = tr.track(frame(0, 0, left, right))
    assert tr.stats["stereo_epipolar"] > 0.8 * len(ft.cameras[0])
    assert len(ft.cameras[1]) < 0.03 * len(ft.cameras[0])


# ------------------------------------------------------------------------------------------------
# tracker over a sequence, bad input, debug image, undistortion
# ------------------------------------------------------------------------------------------------
def test_local_retry_on_crops_matches_the_whole_image():
    from frontend.klt import track_fb_local

    a, b, _ = occluded_pair()  # 3.3, -2.2 px shift with an occluded block
    pts = detect_features(a, np.zeros((0, 2)), 120, TrackerConfig(min_distance=10.0))
    init = pts + np.float32([1.5, -1.0])
    params = LKParams(window=9, levels=3)
    p_full, k_full, c_full = track_fb(a, b, pts, init, params, 0.5, 30.0)
    p_loc, k_loc, c_loc = track_fb_local(a, b, pts, init, params, 0.5, 30.0)
    inner = np.all((pts > 60) & (pts < [W - 60, H - 60]), axis=1)  # crops reach the border elsewhere
    assert inner.sum() > 60 and (~k_full).sum() > 5
    assert np.array_equal(k_full[inner], k_loc[inner])
    assert np.abs(p_full[inner & k_full] - p_loc[inner & k_full]).max() < 0.01
    assert sum(c_loc.values()) == (~k_loc).sum()


def test_flow_prediction_tracks_a_steady_shift_with_one_level():
    """12 px per frame without gyro: the first frame needs the full pyramid (retry), later ones are
    predicted from the last flow and tracked by the first pass with no pyramid at all."""
    base = texture(7, W + 200, H)
    cfg = TrackerConfig(pyramid_levels_predicted=0, retry_lost_ratio=0.05, stereo=False)
    tr = Tracker(pinhole_rig(), cfg)
    stats = []
    for k in range(5):
        img = np.ascontiguousarray(base[:, 12 * k:12 * k + W][:, ::-1])  # content moves 12 px right
        tr.track(frame(k * 50_000_000, k, img))
        stats.append(dict(tr.stats))
    assert stats[1]["lk_retried"] > 0.5 * stats[1]["previous"]  # no prediction yet: the first pass fails
    assert stats[1]["lk_recovered"] > 0.9 * stats[1]["lk_retried"]
    for st in stats[2:]:
        assert "lk_retried" not in st and st["tracked"] >= 0.9 * st["previous"]
    assert np.allclose(np.median(tr.flow[tr.has_flow], axis=0), [12.0, 0.0], atol=0.2)
    without = Tracker(pinhole_rig(), TrackerConfig(pyramid_levels_predicted=0, flow_prediction=False,
                                                   pyramid_levels=0, stereo=False))
    for k in range(3):
        without.track(frame(k * 50_000_000, k, np.ascontiguousarray(base[:, 12 * k:12 * k + W][:, ::-1])))
    assert without.stats["tracked"] < 0.3 * without.stats["previous"]  # 12 px is beyond one level's reach


def test_tracker_sequence_keeps_count_ids_and_ages():
    big = texture(8, W + 200, H + 100)
    calib = pinhole_rig()
    tr = Tracker(calib, TrackerConfig(ransac="fundamental"))
    seen: dict[int, int] = {}
    for k in range(12):
        x0 = 10 + 7 * k
        img = np.ascontiguousarray(big[40:40 + H, x0:x0 + W])
        ft = tr.track(frame(k * 50_000_000, k, img))
        c = ft.cameras[0]
        assert 0.95 * 200 <= len(c) <= 200  # redetect_ratio 0.95
        assert len(np.unique(c.ids)) == len(c)
        for i, a in zip(c.ids.tolist(), c.ages.tolist()):
            assert a == seen.get(i, 0) + 1
            seen[i] = a
        assert np.allclose(c.xy, calib.cameras[0].pixel_to_normalized(c.uv))
    assert set(tr.timing) >= {"klt", "ransac", "detect", "total"}
    assert tr.stats["tracked"] >= 170  # features move out of the left edge only


def test_max_track_length_ends_tracks():
    big = texture(8, W + 200, H + 100)
    tr = Tracker(pinhole_rig(), TrackerConfig(max_track_length=4, ransac="none"))
    ended = 0
    for k in range(8):
        img = np.ascontiguousarray(big[40:40 + H, 10 + 3 * k:10 + 3 * k + W])
        ft = tr.track(frame(k * 50_000_000, k, img))
        assert ft.cameras[0].ages.max() <= 4
        ended += tr.stats.get("too_long", 0)
    assert ended >= 150


def test_tracker_rejects_bad_frames():
    calib = pinhole_rig()
    tr = Tracker(calib)
    with pytest.raises(InputError, match="752x480"):
        tr.track(CameraFrame(0, 0, {0: np.zeros((100, 100), np.uint8)}, paths={0: "img0.png"}))
    tr.track(frame(10, 0, texture(0)))
    with pytest.raises(InputError, match="not after"):
        tr.track(frame(10, 1, texture(0)))
    with pytest.raises(InputError, match="camera 0"):
        tr.track(CameraFrame(20, 2, {}))


def test_clahe_and_colour_input():
    calib = pinhole_rig()
    img = (texture(9) // 8 + 40).astype(np.uint8)  # dark, low contrast: 32 grey levels
    cfg = dict(fast_threshold_min=10)
    plain = Tracker(calib, TrackerConfig(clahe=False, **cfg)).track(frame(0, 0, img))
    eq = Tracker(calib, TrackerConfig(clahe=True, **cfg)).track(frame(0, 0, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)))
    assert len(plain.cameras[0]) < 20 and len(eq.cameras[0]) == 200


def test_tracker_masks():
    big = texture(10, W + 200, H + 100)
    mask = np.full((H, W), 255, np.uint8)
    mask[:, 500:] = 0
    tr = Tracker(pinhole_rig(), TrackerConfig(ransac="none"), masks={0: mask})
    for k in range(5):
        x0 = 100 - 8 * k  # the scene moves right: features walk into the masked part
        ft = tr.track(frame(k * 50_000_000, k, np.ascontiguousarray(big[40:40 + H, x0:x0 + W])))
        assert np.all(ft.cameras[0].uv[:, 0] < 500.5)
    assert tr.stats["masked"] > 0
    with pytest.raises(ConfigError, match="mask"):
        Tracker(pinhole_rig(), masks={0: np.zeros((10, 10), np.uint8)})


def test_debug_image_stereo_side_by_side():
    calib, left, right, _ = stereo_plane_pair(4.0)
    tr = Tracker(calib)
    f = frame(0, 0, left, right)
    ft = tr.track(f)
    img = tr.debug_image(f, ft)
    assert img.shape == (H, 2 * W, 3) and img.dtype == np.uint8
    status = {int(i): ("msckf" if i % 2 else "slam") for i in ft.cameras[0].ids}
    img2 = tr.debug_image(f, ft, status)
    assert img2.shape == img.shape and not np.array_equal(img, img2)


def test_undistort_points_matches_camera_model():
    cam = euroc_camera(0)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [751, 479], (300, 2))
    xy = undistort_points(cam, uv)
    assert np.abs(cam.normalized_to_pixel(xy) - uv).max() < 1e-6
    assert np.allclose(xy, cam.pixel_to_normalized(uv), atol=1e-9)
