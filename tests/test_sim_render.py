"""Renderer self-checks: a 3D point projects onto the pixel where the renderer draws it (centre and
periphery, both cameras), landmark corners are where the images show them, KLT keeps enough features,
determinism, occlusion and near-plane clipping."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vio.calib import euroc_calibration
from vio.geometry import so3_exp
from vio.sim import SimConfig, make_sequence_in_memory
from vio.sim.render import CameraRenderer, RenderOptions
from vio.sim.scene import Box, Scene, Tile, _mipmaps

TEXEL = 0.002


def marker_scene(X: np.ndarray, e_u: np.ndarray, e_v: np.ndarray, size_px: int = 16) -> Scene:
    """One 1 m tile, dark, with a bright square of ``size_px`` texels centred on ``X``."""
    n = 500
    tex = np.full((n, n), 40, np.uint8)
    c = n // 2
    h = size_px // 2
    tex[c - h:c + h, c - h:c + h] = 240
    # edge coordinate c is the square's centre -> O = X - TEXEL·c·(e_u + e_v)
    O = X - TEXEL * c * (e_u + e_v)
    corners = np.array([O, O + n * TEXEL * e_u, O + n * TEXEL * (e_u + e_v), O + n * TEXEL * e_v])
    t = Tile(O, e_u, e_v, TEXEL, _mipmaps(tex), corners, 0)
    return Scene([t], [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64),
                 np.full(3, -10.0), np.full(3, 10.0))


def blob_centroid(img: np.ndarray, uv: np.ndarray, r: int = 14) -> np.ndarray:
    x, y = int(round(uv[0])), int(round(uv[1]))
    win = img[y - r:y + r + 1, x - r:x + r + 1].astype(float) - 40.0
    win = np.clip(win, 0, None)
    yy, xx = np.mgrid[y - r:y + r + 1, x - r:x + r + 1]
    return np.array([np.sum(win * xx), np.sum(win * yy)]) / np.sum(win)


@pytest.mark.parametrize("cam_id", [0, 1])
@pytest.mark.parametrize("target", [(376.0, 240.0), (60.0, 50.0), (700.0, 430.0), (200.0, 400.0)])
def test_projected_point_falls_where_the_renderer_draws_it(cam_id: int, target: tuple[float, float]) -> None:
    cam = euroc_calibration().cameras[cam_id]
    R_GC = so3_exp(np.array([0.1, -0.2, 0.3]))
    p_GC = np.array([0.5, -0.3, 1.2])
    depth = 2.0
    b = cam.unproject(np.array(target))
    X = R_GC @ (b / b[2] * depth) + p_GC
    # texture plane facing the camera: n = e_u x e_v = -z_C
    e_u, e_v = -R_GC[:, 0], R_GC[:, 1]
    r = CameraRenderer(marker_scene(X, e_u, e_v), cam)
    img = r.render(R_GC, p_GC, RenderOptions(noise_sigma=0.0))
    uv = cam.project((X - p_GC) @ R_GC)
    assert np.allclose(uv, target, atol=1e-6)
    c = blob_centroid(img, uv)
    assert np.linalg.norm(c - uv) < 0.15, f"drawn at {c}, projected at {uv}"


def _subpix_errors(img: np.ndarray, uv: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    start = (uv + rng.uniform(-1.0, 1.0, uv.shape)).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    ref = cv2.cornerSubPix(img, start.copy(), (4, 4), (-1, -1), crit).reshape(-1, 2)
    return np.linalg.norm(ref - uv, axis=1)


def frontal(scene, idx: np.ndarray, p_GC: np.ndarray, max_dist: float = 4.5, min_cos: float = 0.7) -> np.ndarray:
    """Mask of landmarks seen from the front and near enough for cornerSubPix to be unbiased (far or
    foreshortened markers are only a few pixels wide and their other corners fall into the window)."""
    d = p_GC - scene.landmarks[idx]
    dist = np.linalg.norm(d, axis=1)
    return (dist < max_dist) & (np.sum(d * scene.landmark_normals[idx], axis=1) / dist > min_cos)


@pytest.fixture(scope="module")
def seq():
    return make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=2.0, seed=4, image_noise=0.0,
                                             static_s=0.0))


def test_landmark_corners_are_where_the_images_show_them(seq) -> None:
    rng = np.random.default_rng(0)
    k = 10
    imgs = seq.render_frame(k)
    R, p = seq.spline.pose([seq.exposure_time_ns(k)])
    errs = []
    for c in seq.calibration.cam_ids:
        T = seq.calibration.T_IC[c]
        p_GC = R[0] @ T[:3, 3] + p[0]
        idx, uv = seq.scene.visible_landmarks(R[0] @ T[:3, :3], p_GC, seq.calibration.cameras[c], border_px=10)
        assert idx.size > 200
        m = frontal(seq.scene, idx, p_GC)
        assert m.sum() > 30
        errs.append(_subpix_errors(imgs[c], uv[m], rng))
    e = np.concatenate(errs)
    # an isolated rendered corner refines to ~0.2 px with cornerSubPix (see the marker test for the exact check)
    assert np.median(e) < 0.3, f"median corner error {np.median(e):.3f} px"
    assert np.mean(e < 0.5) > 0.6


def test_klt_keeps_enough_features(seq) -> None:
    a, b = seq.render_frame(20)[0], seq.render_frame(21)[0]
    pts = cv2.goodFeaturesToTrack(a, 400, 0.01, 10)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None, winSize=(21, 21), maxLevel=3)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < 1.0)
    assert ok.sum() >= 150


def test_rendering_is_deterministic_and_seed_dependent() -> None:
    cfg = SimConfig(trajectory="handheld", duration_s=1.0, seed=7)
    a = make_sequence_in_memory(cfg)
    b = make_sequence_in_memory(cfg)
    c = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=1.0, seed=8))
    ia, ib, ic = a.render_frame(5), b.render_frame(5), c.render_frame(5)
    assert np.array_equal(ia[0], ib[0]) and np.array_equal(ia[1], ib[1])
    assert not np.array_equal(ia[0], ic[0])
    assert np.array_equal(a.imu.gyro, b.imu.gyro) and np.array_equal(a.scene.landmarks, b.scene.landmarks)


def test_stereo_consistency(seq) -> None:
    """The same landmark seen by both cameras: both projections match the drawn corners."""
    k = 15
    imgs = seq.render_frame(k)
    vis = {}
    for c in (0, 1):
        _, p_GC = seq.camera_pose(k, c)
        idx, uv = seq.visible_landmarks(k, c, border_px=10)
        m = frontal(seq.scene, idx, p_GC)
        vis[c] = dict(zip(idx[m].tolist(), uv[m]))
    common = sorted(set(vis[0]) & set(vis[1]))
    assert len(common) > 20
    rng = np.random.default_rng(1)
    for c in (0, 1):
        e = _subpix_errors(imgs[c], np.array([vis[c][i] for i in common]), rng)
        assert np.median(e) < 0.3


def test_occlusion_by_a_box() -> None:
    box = Box(np.array([2.0, 0.0, 0.5]), np.eye(3), np.array([0.5, 0.5, 0.5]))
    s = Scene([], [box], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64),
              np.full(3, -5.0), np.full(3, 5.0))
    cam = np.array([0.0, 0.0, 0.5])
    pts = np.array([[4.0, 0.0, 0.5],      # behind the box
                    [4.0, 3.0, 0.5],      # beside it
                    [1.5, 0.0, 0.5],      # on the box's near face (visible)
                    [1.0, 0.0, 0.5]])     # in front of it
    assert s.occluded(cam, pts).tolist() == [True, False, False, False]


def test_near_plane_clipping_draws_the_floor_around_the_camera() -> None:
    """A camera looking down at a floor that extends behind it: no garbage from behind-camera geometry."""
    n = 400
    tex = np.full((n, n), 200, np.uint8)
    O = np.array([-4.0, -4.0, 0.0])
    e_u, e_v = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    corners = np.array([O, O + 8 * e_u, O + 8 * (e_u + e_v), O + 8 * e_v])
    t = Tile(O, e_u, e_v, 0.02, _mipmaps(tex), corners, 0)
    s = Scene([t], [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64),
              np.full(3, -5.0), np.full(3, 5.0))
    cam = euroc_calibration().cameras[0]
    r = CameraRenderer(s, cam)
    # camera 1 m above the floor, looking horizontally along +x (horizon in the middle of the image)
    R_GC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    img = r.render(R_GC, np.array([0.0, 0.0, 1.0]), RenderOptions(noise_sigma=0.0))
    assert np.all(img[-50:, 200:550] == 200)         # floor below the horizon
    assert np.all(img[:150, 200:550] == 90)          # background above it, nothing mirrored from behind


def test_painter_order_near_box_hides_far_box() -> None:
    """A small box in front of a long box whose centre is farther: the near box is drawn on top."""
    from vio.sim.scene import _box_faces, _surface

    rng = np.random.default_rng(0)
    boxes = [Box(np.array([6.0, 0.0, 0.0]), np.eye(3), np.array([4.0, 0.6, 0.6])),    # spans x 2..10
             Box(np.array([1.0, 0.0, 0.0]), np.eye(3), np.array([0.2, 0.2, 0.2]))]
    tiles: list = []
    for bid, b in enumerate(boxes):
        for O, eu, ev, w, h in _box_faces(b):
            _surface(O, eu, ev, w, h, 0.01, rng, bid, bid, 128.0, tiles, [], [], [], [])
    for t in tiles:
        t.mean_gray = 30 if t.box == 0 else 230
    s = Scene(tiles, boxes, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64),
              np.full(3, -20.0), np.full(3, 20.0))
    cam = euroc_calibration().cameras[0]
    R_GC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])     # looking along +x
    p = np.array([-1.0, 0.0, 0.0])
    img = CameraRenderer(s, cam).render(R_GC, p, RenderOptions(noise_sigma=0.0, flat=True))
    uv_near = cam.project((np.array([0.8, 0.0, 0.0]) - p) @ R_GC)
    uv_far = cam.project((np.array([2.0, 0.5, 0.5]) - p) @ R_GC)
    assert img[int(round(uv_near[1])), int(round(uv_near[0]))] == 230
    assert img[int(round(uv_far[1])), int(round(uv_far[0]))] == 30


def test_depth_image_matches_landmarks(seq) -> None:
    k = 12
    for c in (0, 1):
        D = seq.depth(k, c)
        assert D.shape == (480, 752) and np.all(np.isfinite(D)) and D.min() > 0
        R_GC, p_GC = seq.camera_pose(k, c)
        idx, uv = seq.visible_landmarks(k, c, border_px=10)
        z = ((seq.scene.landmarks[idx] - p_GC) @ R_GC)[:, 2]
        iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        rel = np.abs(D[iv, iu] - z) / z
        # nearest-pixel sampling: a landmark on a box edge may see the background; most agree closely
        assert np.median(rel) < 0.003 and np.mean(rel < 0.05) > 0.97
