"""The TUM-VI-like fisheye rig (``rig="tumvi"``): points project where the cube-map renderer draws them (centre,
periphery, across the cube-face seams, up to 85° off the axis), depth along the ray, the dark border of the
image circle, and a written sequence that the readers accept."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_render import blob_centroid, marker_scene

from vio.camera import PinholeEquidistant
from vio.geometry import so3_exp
from vio.sim import SimConfig, make_sequence_in_memory, simulate
from vio.sim.realism import rig_calibration
from vio.sim.render import CameraRenderer, RenderOptions


@pytest.fixture(scope="module")
def rig():
    return rig_calibration("tumvi")


def _marker_along(cam, R_GC, p_GC, theta_deg: float, phi_deg: float, rng_m: float = 2.0):
    """A marker centred on the ray ``(θ from the axis, φ around it)``, its plane facing the camera."""
    th, ph = np.radians(theta_deg), np.radians(phi_deg)
    b = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    X = R_GC @ (b * rng_m) + p_GC
    n = -(R_GC @ b)
    e_u = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    e_u /= np.linalg.norm(e_u)
    e_v = np.cross(n, e_u)
    return X, e_u, e_v


@pytest.mark.parametrize("cam_id", [0, 1])
@pytest.mark.parametrize("angles", [(0, 0), (30, 20), (45, 0), (54.7, 45), (45, 90), (70, 200), (85, 300), (80, 135)])
def test_fisheye_projected_point_falls_where_the_renderer_draws_it(rig, cam_id: int, angles) -> None:
    cam = rig.cameras[cam_id]
    assert isinstance(cam, PinholeEquidistant) and (cam.width, cam.height) == (512, 512)
    R_GC = so3_exp(np.array([0.2, -0.1, 0.4]))
    p_GC = np.array([0.3, 0.2, 1.1])
    X, e_u, e_v = _marker_along(cam, R_GC, p_GC, *angles)
    r = CameraRenderer(marker_scene(X, e_u, e_v, size_px=12), cam)
    assert r.is_cube_map
    img = r.render(R_GC, p_GC, RenderOptions(noise_sigma=0.0))
    uv = cam.project((X - p_GC) @ R_GC)
    assert cam.in_image(uv, 10)
    c = blob_centroid(img, uv, r=8)
    assert np.linalg.norm(c - uv) < 0.15, f"drawn at {c}, projected at {uv}"
    depth = r.render_depth(R_GC, p_GC)
    z = ((X - p_GC) @ R_GC)[2]
    u, v = np.round(uv).astype(int)
    assert abs(depth[v, u] - z) < 0.02 * max(z, 0.2)


def test_fisheye_border_is_dark_and_the_euroc_lens_keeps_one_canvas(rig) -> None:
    from vio.calib import euroc_calibration

    cam = rig.cameras[0]
    X, e_u, e_v = _marker_along(cam, np.eye(3), np.zeros(3), 0, 0)
    r = CameraRenderer(marker_scene(X, e_u, e_v), cam)
    img = r.render(np.eye(3), np.zeros(3), RenderOptions(noise_sigma=0.0))
    beyond = ~np.all(np.isfinite(cam.pixel_to_normalized(np.array([[1.0, 1.0], [510.0, 510.0]]))), axis=1)
    assert beyond.all() and img[1, 1] == 0 and img[510, 510] == 0      # corners: beyond 90°
    assert img[256, 5] > 0 and img[5, 256] > 0                        # the edges' middles: inside the circle
    assert not CameraRenderer(marker_scene(X, e_u, e_v), euroc_calibration().cameras[0]).is_cube_map


def test_tumvi_rig_sequence_is_readable(tmp_path) -> None:
    from vio.io.sequence import open_sequence

    res = simulate(SimConfig(trajectory="handheld", duration_s=0.5, seed=2, rig="tumvi", realism="real"),
                   tmp_path / "tv")
    seq = open_sequence(tmp_path / "tv")
    assert seq.cam_ids == [0, 1]
    for c in (0, 1):
        cam = seq.calib.cameras[c]
        assert isinstance(cam, PinholeEquidistant)
        assert np.allclose(cam.intrinsics, res.calibration.cameras[c].intrinsics)
        assert np.allclose(seq.calib.T_IC[c], res.calibration.T_IC[c], atol=1e-9)
    assert seq.calib.imu.accel_noise == pytest.approx(0.0028)
    frames = list(seq.frames())
    assert len(frames) == len(res.camera_times_ns)
    img = frames[3].image(0)
    assert img.shape == (512, 512) and img[256, 256] != img[1, 1]


def test_tumvi_features_only_tracks(rig) -> None:
    res = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=2.0, seed=3, rig="tumvi",
                                            features_only=True))
    n = [len(fr.cameras[0].ids) for fr in res.tracks]
    assert min(n) > 100
    # noise-free reprojection of the truth through the fisheye model (no points beyond the model's 90°)
    k = 10
    fr = res.tracks[k].cameras[0]
    R, p = res.camera_pose(k, 0)
    X = res.scene.landmarks[[res.track_landmarks[int(i)] for i in fr.ids]]
    uv = rig.cameras[0].project((X - p) @ R)
    assert np.median(np.linalg.norm(uv - fr.uv, axis=1)) < 1.0
