"""Unit tests of vio.reference: pose conversion, scale from baseline, pairs, cache reuse, error messages."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from conftest import shared_path

from vio.geometry import make_transform, rotation_to_z, so3_exp, transform_inverse, transform_points
from vio.reference import (
    DegenerateMotionError,
    DisconnectedModelsError,
    PairOptions,
    TooFewRegisteredError,
    body_from_camera_pose,
    make_pairs,
    scale_from_baseline,
    select_frames,
    stereo_from_extrinsics,
)
from vio.reference.build import body_poses, gravity_up, rotate_world
from vio.reference.cloud import clean_cloud
from vio.reference.colmap import ColmapOptions, colmap_camera_params, image_set
from vio.reference.keyframes import KeyframeOptions, klt_track, select_keyframes
from vio.reference.pairs import keyframes, sequential_offsets
from vio.reference.poses import motion_extent, rigid_to_matrix


def _random_T(rng: np.random.Generator, t_scale: float = 1.0) -> np.ndarray:
    return make_transform(so3_exp(rng.normal(size=3)), t_scale * rng.normal(size=3))


# ----------------------------------------------------------------------------------------------
# poses
# ----------------------------------------------------------------------------------------------
def test_body_from_camera_pose_recovers_known_body_pose(rng):
    T_IC = _random_T(rng, 0.1)
    T_GI = np.stack([_random_T(rng, 3.0) for _ in range(5)])
    # the camera sees world points p_C = T_CW p_G with T_CW = (T_GI T_IC)^-1
    T_CW = transform_inverse(T_GI @ T_IC)
    np.testing.assert_allclose(body_from_camera_pose(T_CW, T_IC), T_GI, atol=1e-12)
    np.testing.assert_allclose(body_from_camera_pose(T_CW[2], T_IC), T_GI[2], atol=1e-12)
    # a point fixed in the body frame lands where T_GI puts it
    p_I = np.array([0.3, -0.2, 0.5])
    p_C = transform_points(transform_inverse(T_IC), p_I)
    p_G_via_cam = transform_points(transform_inverse(T_CW[0]), p_C)
    np.testing.assert_allclose(p_G_via_cam, transform_points(T_GI[0], p_I), atol=1e-12)


def test_body_pose_is_not_the_camera_pose(rng):
    """Guards against forgetting T_CI: with a non-identity T_IC the body and camera centres differ."""
    T_IC = make_transform(so3_exp([0.0, 0.0, np.pi / 2]), [0.0, 0.1, 0.0])
    T_CW = np.eye(4)
    T_GI = body_from_camera_pose(T_CW, T_IC)
    # the camera sits at the world origin; the IMU is 0.1 m from it
    assert np.isclose(np.linalg.norm(T_GI[:3, 3]), 0.1)


def test_euroc_stereo_extrinsics_give_the_known_baseline():
    from vio.calib import EUROC_T_IC0, EUROC_T_IC1

    T_C1C0 = stereo_from_extrinsics(EUROC_T_IC0, EUROC_T_IC1)
    assert abs(np.linalg.norm(T_C1C0[:3, 3]) - 0.110078) < 1e-5
    # cam0's origin seen from cam1: mostly along -x of cam1 (cam1 is right of cam0)
    assert T_C1C0[0, 3] < -0.10
    p_C0 = np.array([0.2, -0.1, 2.0])
    p_I = transform_points(EUROC_T_IC0, p_C0)
    np.testing.assert_allclose(transform_points(T_C1C0, p_C0), transform_points(transform_inverse(EUROC_T_IC1), p_I),
                               atol=1e-12)


def test_rigid_to_matrix_reads_pycolmap_rigid3d(rng):
    pycolmap = pytest.importorskip("pycolmap")
    T = _random_T(rng)
    r = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])
    np.testing.assert_allclose(rigid_to_matrix(r), T, atol=1e-12)


def test_body_poses_use_the_lowest_registered_camera(rng):
    T_IC = {0: _random_T(rng, 0.1), 1: _random_T(rng, 0.1)}
    T_GI = [_random_T(rng) for _ in range(3)]
    frames = {0: {0: transform_inverse(T_GI[0] @ T_IC[0]), 1: transform_inverse(T_GI[0] @ T_IC[1])},
              2: {1: transform_inverse(T_GI[2] @ T_IC[1])}}  # frame 1 missing, frame 2 only cam1
    idx, T = body_poses(frames, T_IC)
    assert idx.tolist() == [0, 2]
    np.testing.assert_allclose(T[0], T_GI[0], atol=1e-12)
    np.testing.assert_allclose(T[1], T_GI[2], atol=1e-12)


# ----------------------------------------------------------------------------------------------
# scale from the stereo baseline
# ----------------------------------------------------------------------------------------------
def test_scale_from_baseline_recovers_the_model_scale(rng):
    from vio.calib import EUROC_T_IC0, EUROC_T_IC1

    b = float(np.linalg.norm(stereo_from_extrinsics(EUROC_T_IC0, EUROC_T_IC1)[:3, 3]))
    true_scale = 3.7  # model units are metres / 3.7
    T_GI = [_random_T(rng, 2.0) for _ in range(12)]
    T_C0W, T_C1W = [], []
    for T in T_GI:
        for T_IC, acc in ((EUROC_T_IC0, T_C0W), (EUROC_T_IC1, T_C1W)):
            T_GC = T @ T_IC
            T_GC[:3, 3] /= true_scale
            acc.append(transform_inverse(T_GC))
    s, spread, n = scale_from_baseline(T_C0W, T_C1W, b)
    assert n == 12
    assert abs(s - true_scale) < 1e-9
    assert spread < 1e-9
    # a noisy pair does not move the median much
    T_C1W[0] = T_C1W[0].copy()
    T_C1W[0][:3, 3] += 0.5
    s2, spread2, _ = scale_from_baseline(T_C0W, T_C1W, b)
    assert abs(s2 - true_scale) < 0.05 * true_scale and spread2 < 0.05


def test_scale_from_baseline_rejects_bad_input():
    from vio.errors import InputError

    with pytest.raises(InputError, match="matching non-empty"):
        scale_from_baseline(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), 0.1)
    with pytest.raises(InputError, match="positive"):
        scale_from_baseline([np.eye(4)], [np.eye(4)], 0.0)
    with pytest.raises(InputError, match="coincide"):
        scale_from_baseline([np.eye(4)], [np.eye(4)], 0.1)


def test_motion_extent():
    T = np.stack([make_transform(so3_exp([0, 0, 0.1 * i]), [0.5 * i, 0, 0]) for i in range(4)])
    d, r = motion_extent(T)
    assert np.isclose(d, 1.5) and np.isclose(r, np.degrees(0.3))


# ----------------------------------------------------------------------------------------------
# gravity
# ----------------------------------------------------------------------------------------------
def test_gravity_up_and_rotation_to_z(rng):
    R_WG = so3_exp([0.4, -1.1, 0.3])  # the model world W is tilted against the gravity frame G
    t_ns = np.arange(10, dtype=np.int64) * 50_000_000
    imu_t = np.arange(0, 10 * 50_000_000, 5_000_000, dtype=np.int64)
    T_WI, acc = [], np.empty((len(imu_t), 3))
    R_GI_all = [so3_exp(rng.normal(size=3) * 0.5) for _ in t_ns]
    for R_GI in R_GI_all:
        T_WI.append(make_transform(R_WG @ R_GI, rng.normal(size=3)))
    for j, t in enumerate(imu_t):
        k = min(int(round(t / 50_000_000)), len(t_ns) - 1)
        acc[j] = R_GI_all[k].T @ np.array([0.0, 0.0, 9.81])  # at rest: specific force = -g, up
    up, spread, used = gravity_up(np.stack(T_WI), t_ns, imu_t, acc, window_s=0.01)
    assert used == 10
    np.testing.assert_allclose(up, R_WG @ [0, 0, 1], atol=1e-9)
    assert spread < 1e-6
    R = rotation_to_z(up)
    np.testing.assert_allclose(R @ up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_to_z([0, 0, -1]) @ [0, 0, -1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_to_z([0, 0, 2]), np.eye(3), atol=1e-12)


def test_gravity_up_compensates_the_motion_with_a_metric_model(rng):
    from vio.reference.build import frame_accelerations

    a_G = np.array([1.0, -0.5, 0.2])  # constant acceleration: the plain mean would tilt by ~6.6 deg
    t_ns = np.cumsum(rng.integers(40_000_000, 60_000_000, size=12)).astype(np.int64)
    ts = t_ns * 1e-9
    pos = 0.5 * np.outer(ts**2, a_G) + np.outer(ts, [0.3, 0.1, 0.0])
    acc, ok = frame_accelerations(t_ns, pos)
    np.testing.assert_allclose(acc[ok], np.tile(a_G, (ok.sum(), 1)), atol=1e-6)
    assert not ok[0] and not ok[-1] and ok[1:-1].all()
    R_GI = [so3_exp(rng.normal(size=3)) for _ in t_ns]
    T_GI = np.stack([make_transform(R, p) for R, p in zip(R_GI, pos)])
    imu_t = t_ns.copy()
    f = np.stack([R.T @ (a_G + [0.0, 0.0, 9.81]) for R in R_GI])  # a_m = R_IG (a_G - g_G)
    up, _, used = gravity_up(T_GI, t_ns, imu_t, f, window_s=0.001, metric=True)
    assert used == 10
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-6)
    naive, _, _ = gravity_up(T_GI, t_ns, imu_t, f, window_s=0.001, metric=False)
    assert np.degrees(np.arccos(naive[2])) > 5.0


# ----------------------------------------------------------------------------------------------
# frames and pairs
# ----------------------------------------------------------------------------------------------
def test_select_frames():
    from vio.errors import InputError

    assert select_frames(10, 3).tolist() == [0, 3, 6, 9]
    assert select_frames(10, 2, 3).tolist() == [0, 2, 4]
    with pytest.raises(InputError, match="--every"):
        select_frames(10, 0)
    with pytest.raises(InputError, match="--max-frames"):
        select_frames(10, 1, 1)


def test_pairs_sequential_stereo_and_loops():
    assert sequential_offsets(40, 3, True) == [1, 2, 3, 4, 8, 16, 32]
    assert sequential_offsets(40, 3, False) == [1, 2, 3]
    kf = keyframes(100, 5)
    assert kf[0] == 0 and kf[-1] == 99 and len(kf) == 5
    pairs = make_pairs(20, [0, 1], PairOptions(overlap=2, quadratic=False, loop_keyframes=0,
                                               all_cameras_temporal=True))
    assert len(pairs) == len(set(pairs))
    stereo = [p for p in pairs if p[0][0] == p[1][0]]
    assert len(stereo) == 20 and all(p[0][1] == 0 and p[1][1] == 1 for p in stereo)
    temporal = [p for p in pairs if p[0][0] != p[1][0]]
    assert all(p[0][1] == p[1][1] and 1 <= p[1][0] - p[0][0] <= 2 for p in temporal)
    assert len(temporal) == 2 * (19 + 18)
    cam0_only = make_pairs(20, [0, 1], PairOptions(overlap=2, quadratic=False, loop_keyframes=0))
    assert len(cam0_only) == 20 + 19 + 18 and all(p[0][1] == 0 for p in cam0_only)
    loops = make_pairs(100, [0], PairOptions(overlap=2, quadratic=False, loop_keyframes=6))
    far = [p for p in loops if p[1][0] - p[0][0] > 2]
    assert len(far) == 15  # 6 keyframes, all 15 pairs are far apart
    assert ((0, 0), (99, 0)) in loops  # the loop-closing pair first-last
    # retrieval candidates are added as first-camera pairs, whichever way round, once
    extra = make_pairs(20, [0, 1], PairOptions(overlap=2), loops=[(15, 3), (3, 15), (5, 5), (4, 40)])
    assert set(extra) - set(cam0_only) == {((3, 0), (15, 0))}


# ----------------------------------------------------------------------------------------------
# camera models and image names
# ----------------------------------------------------------------------------------------------
def test_colmap_camera_params():
    from vio.camera import Pinhole, PinholeEquidistant, euroc_camera

    m, p = colmap_camera_params(euroc_camera(0))
    assert m == "OPENCV" and len(p) == 8 and p[0] == 458.654 and p[4] == -0.28340811
    assert colmap_camera_params(PinholeEquidistant(np.array([1.0, 2, 3, 4]), 10, 10, np.ones(4)))[0] == \
        "OPENCV_FISHEYE"
    assert colmap_camera_params(Pinhole(np.array([1.0, 2, 3, 4]), 10, 10)) == ("PINHOLE", [1.0, 2.0, 3.0, 4.0])


def test_image_set_uses_asl_paths_directly_or_links(tmp_path):
    for k in (0, 1):
        (tmp_path / f"mav0/cam{k}/data").mkdir(parents=True)
        for t in (1, 2):
            (tmp_path / f"mav0/cam{k}/data/{t}.png").write_bytes(b"x")
    paths = {k: [str(tmp_path / f"mav0/cam{k}/data/{t}.png") for t in (1, 2)] for k in (0, 1)}
    s = image_set(paths, [1, 2], tmp_path / "links")
    assert not s.linked and s.root == (tmp_path / "mav0").resolve()
    assert s.names[1] == ["cam1/data/1.png", "cam1/data/2.png"] and s.prefixes == {0: "cam0/data/", 1: "cam1/data/"}
    mono = image_set({0: paths[0]}, [1, 2], tmp_path / "links")
    assert mono.prefixes[0] == "data/" and mono.names[0][0] == "data/1.png"
    # file names that differ between the cameras cannot be grouped into frames: symbolic links
    os.rename(tmp_path / "mav0/cam1/data/2.png", tmp_path / "mav0/cam1/data/2b.png")
    paths[1][1] = str(tmp_path / "mav0/cam1/data/2b.png")
    s2 = image_set(paths, [1000, 2000], tmp_path / "links")
    assert s2.linked and s2.names[1] == ["cam1/1000.png", "cam1/2000.png"]
    assert os.path.realpath(tmp_path / "links/cam1/2000.png") == os.path.realpath(paths[1][1])
    assert (tmp_path / "links/cam1/2000.png").is_symlink()


# ----------------------------------------------------------------------------------------------
# point cloud
# ----------------------------------------------------------------------------------------------
def test_clean_cloud_removes_outliers_and_downsamples(rng):
    pytest.importorskip("open3d")
    core = rng.uniform(0, 1, size=(3000, 3))
    outliers = rng.uniform(20, 30, size=(10, 3)) * rng.choice([-1, 1], size=(10, 3))
    pcd, st = clean_cloud(np.vstack([core, outliers]), voxel_size=0.1, nb_neighbors=20, std_ratio=2.0)
    pts = np.asarray(pcd.points)
    assert st["points_raw"] == 3010 and st["points_inliers"] <= 3000
    assert np.all(np.abs(pts) < 2.0)  # every far outlier gone
    assert st["points_final"] <= 11 ** 3 and st["points_final"] < st["points_inliers"]
    _, st0 = clean_cloud(core, voxel_size=0)
    assert st0["points_final"] == st0["points_inliers"]


# ----------------------------------------------------------------------------------------------
# error messages
# ----------------------------------------------------------------------------------------------
def test_error_messages_carry_the_numbers():
    e = TooFewRegisteredError(12, 40, 0.5)
    assert "12 of 40" in str(e) and "30.0 %" in str(e) and "50 %" in str(e)
    assert e.registered == 12 and e.given == 40
    d = DisconnectedModelsError([15, 12, 3], 40, 0.5)
    assert "3 disconnected models" in str(d) and "15, 12, 3" in str(d) and "37.5 %" in str(d)
    g = DegenerateMotionError(0.31, 9, "the camera is still")
    assert "0.31 px" in str(g) and "9 pairs" in str(g) and "still" in str(g)
    from vio.errors import VioError

    assert isinstance(e, VioError) and isinstance(d, VioError) and isinstance(g, VioError)


# ----------------------------------------------------------------------------------------------
# the feature cache (real pycolmap extraction on a few images)
# ----------------------------------------------------------------------------------------------
def test_feature_cache_is_reused_extended_and_invalidated(tmp_path):
    pytest.importorskip("pycolmap")
    from vio.camera import euroc_camera
    from vio.reference.colmap import match_pairs, prepare_database

    seq = shared_path("euroc", "V1_01_easy_moving", "mav0")
    files = sorted(os.listdir(seq / "cam0" / "data"))[:3]
    paths = {0: [str(seq / "cam0" / "data" / f) for f in files]}
    cams = {0: euroc_camera(0)}
    opts = ColmapOptions(max_features=300, num_threads=2, first_octave=0)
    out = tmp_path / "ref"
    out.mkdir()
    two = image_set({0: paths[0][:2]}, [0, 1], out / "images")
    db, st = prepare_database(out, two, cams, opts)
    assert (st.extraction, st.extracted_images) == ("fresh", 2)
    db, st = prepare_database(out, two, cams, opts)
    assert (st.extraction, st.extracted_images, st.reused_images) == ("reused", 0, 2)
    three = image_set(paths, [0, 1, 2], out / "images")
    db, st = prepare_database(out, three, cams, opts)
    assert (st.extraction, st.extracted_images, st.reused_images) == ("partial", 1, 2)
    cache = json.loads((out / "cache.json").read_text())
    assert len(cache["images"]) == 3 and len(set(cache["camera_ids"].values())) == 1
    # matches are kept as well
    pairs = [(three.names[0][0], three.names[0][1]), (three.names[0][1], three.names[0][2])]
    match_pairs(db, out, pairs, opts, st)
    assert st.matched_pairs == 2 and st.reused_pairs == 0
    match_pairs(db, out, pairs, opts, st)
    assert st.matched_pairs == 0 and st.reused_pairs == 2 and st.matching == "reused"
    # other extraction options: the database is rebuilt
    db, st = prepare_database(out, three, cams, ColmapOptions(max_features=200, num_threads=2, first_octave=0))
    assert (st.extraction, st.extracted_images) == ("fresh", 3)
    one = image_set({0: paths[0][:1]}, [0], out / "images")
    db, st = prepare_database(out, one, cams, opts, force=True)
    assert (st.extraction, st.extracted_images) == ("fresh", 1)


# ----------------------------------------------------------------------------------------------
# failures of a whole build (small synthetic ASL folders)
# ----------------------------------------------------------------------------------------------
def _asl_copy(tmp_path, images: list[np.ndarray], stereo: bool):
    from vio.calib import euroc_calibration
    from vio.io.asl_writer import AslWriter
    from vio.types import ImuData

    calib = euroc_calibration(stereo)
    w = AslWriter(tmp_path / "seq")
    t = (np.arange(len(images), dtype=np.int64) + 1) * 50_000_000
    n_imu = 10 * len(images) + 10
    imu_t = np.arange(n_imu, dtype=np.int64) * 5_000_000
    w.write_imu(ImuData(imu_t, np.zeros((n_imu, 3)), np.tile([0.0, 0.0, 9.81], (n_imu, 1))), calib.imu)
    for k in calib.cam_ids:
        w.write_camera_calibration(k, calib.cameras[k], calib.T_IC[k], 20.0)
        for ti, img in zip(t, images):
            w.add_image(k, int(ti), img)
    if hasattr(w, "close"):
        w.close()
    return tmp_path / "seq"


def test_unmatchable_images_raise_too_few_registered_and_write_a_report(tmp_path):
    pytest.importorskip("pycolmap")
    from vio.reference import ColmapOptions, ReferenceOptions, build_reference

    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, size=(480, 752), dtype=np.uint8) for _ in range(3)]
    seq = _asl_copy(tmp_path, imgs, stereo=False)
    opts = ReferenceOptions(colmap=ColmapOptions(max_features=300, num_threads=2, first_octave=0))
    with pytest.raises(TooFewRegisteredError) as ei:
        build_reference(seq, tmp_path / "ref", opts)
    assert "0 of 3" in str(ei.value)
    rep = json.loads((tmp_path / "ref" / "report.json").read_text())
    assert rep["status"] == "failed" and rep["frames_given"] == 3 and rep["frames_registered"] == 0
    assert "0 of 3" in rep["error"]


def test_still_monocular_camera_raises_degenerate_motion(tmp_path):
    pytest.importorskip("pycolmap")
    import cv2

    from vio.reference import ColmapOptions, KeyframeOptions, ReferenceOptions, build_reference

    src = shared_path("euroc", "V1_01_easy_moving", "mav0", "cam0", "data")
    base = cv2.imread(str(src / sorted(os.listdir(src))[0]), cv2.IMREAD_GRAYSCALE)
    rng = np.random.default_rng(4)
    imgs = [np.clip(base.astype(int) + rng.integers(-2, 3, size=base.shape), 0, 255).astype(np.uint8)
            for _ in range(3)]
    seq = _asl_copy(tmp_path, imgs, stereo=False)
    # every frame a keyframe: the test is about the diagnosis, not the keyframe choice
    opts = ReferenceOptions(keyframes=KeyframeOptions(flow_px=0),
                            colmap=ColmapOptions(max_features=500, num_threads=2, first_octave=0))
    with pytest.raises(DegenerateMotionError) as ei:
        build_reference(seq, tmp_path / "ref", opts)
    assert ei.value.median_flow_px < 1.0 and ei.value.num_pairs == 2
    rep = json.loads((tmp_path / "ref" / "report.json").read_text())
    assert rep["status"] == "failed" and "degenerate motion" in rep["error"]
    shutil.rmtree(tmp_path / "ref")


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------
def test_cli_passes_the_options_and_prints_the_report(monkeypatch, capsys, tmp_path):
    import argparse

    import vio.reference as ref_pkg
    from vio.cli import main
    from vio.cli.cmd_reference import _cameras
    from vio.reference import ReferenceResult
    from vio.trajectory import Trajectory

    assert _cameras("cam0,cam1") == [0, 1] and _cameras("1") == [1]
    for bad in ("camx", "cam0,cam0", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            _cameras(bad)
    seen = {}

    def fake_build(seq, out, opts):
        seen.update(seq=seq, out=out, opts=opts)
        report = {"frames_registered": 9, "frames_given": 10, "images_registered": 18, "images_given": 20,
                  "keyframes": {"count": 4, "registered": 4}, "localized": {"frames": 5}, "models_found": 1,
                  "mean_reprojection_error_px": 0.4, "mean_track_length": 5.0, "points": 100,
                  "cloud": {"points_final": 80}, "metric_scale": True, "scale_source": "rig",
                  "gravity": {"aligned": True}, "motion": {"degenerate": True, "translation_extent": 0.002,
                                                           "units": "m", "median_depth": 2.0},
                  "time_s": {"total": 10.0, "per_image": 0.5, "cpu_per_image": 0.25, "extraction": 1.0},
                  "cache": {"extraction": "reused", "matching": "partial"}}
        return ReferenceResult(tmp_path, Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))), report, None)

    monkeypatch.setattr(ref_pkg, "build_reference", fake_build)
    rc = main(["reference", "SEQ", "--out", str(tmp_path), "--every", "3", "--cameras", "cam0", "--max-frames", "50",
               "--force", "--no-rig", "--overlap", "7", "--keyframe-flow", "25", "--keyframe-gap", "6",
               "--retrieval", "4"])
    assert rc == 0
    o = seen["opts"]
    assert (o.every, o.cameras, o.max_frames, o.force, o.use_rig, o.pairs.overlap) == (3, [0], 50, True, False, 7)
    assert (o.keyframes.flow_px, o.keyframes.max_gap, o.pairs.retrieval) == (25.0, 6, 4)
    out = capsys.readouterr().out
    assert "registered 9/10 frames" in out and "4/4 keyframes" in out and "5 frames localised" in out
    assert "degenerate motion" in out and "cache: extraction reused" in out


def test_cli_turns_reference_errors_into_exit_code_2(monkeypatch, capsys, tmp_path):
    import vio.reference as ref_pkg
    from vio.cli import main

    def failing(seq, out, opts):
        raise TooFewRegisteredError(2, 40, 0.5)

    monkeypatch.setattr(ref_pkg, "build_reference", failing)
    assert main(["reference", "SEQ", "--out", str(tmp_path)]) == 2
    assert "too few frames registered: 2 of 40" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# keyframes, retrieval, localisation
# ----------------------------------------------------------------------------------------------
def _texture(rng: np.random.Generator, h: int = 200, w: int = 400) -> np.ndarray:
    import cv2

    img = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min())
    return (255 * img).astype(np.uint8)


def _shifted_images(tmp_path, shifts: list[int], rng) -> list[str]:
    import cv2

    tex = _texture(rng)
    paths = []
    for i, s in enumerate(shifts):
        p = tmp_path / f"{i:03d}.png"
        cv2.imwrite(str(p), tex[20:180, s:s + 200])
        paths.append(str(p))
    return paths


def test_klt_track_recovers_a_known_shift_and_drops_lost_points(rng):
    tex = _texture(rng)
    a, b = tex[20:180, 10:210], tex[20:180, 13:213]           # the scene moves 3 px left
    pts = np.array([[40.0, 50.0], [100.0, 80.0], [150.0, 120.0], [1.0, 60.0]])
    q, ok = klt_track(a, b, pts)
    assert ok[:3].all() and not ok[3]                          # the last point leaves the image
    np.testing.assert_allclose(q[:3], pts[:3] - [3.0, 0.0], atol=0.05)


def test_keyframes_follow_the_image_motion_and_the_gap_limit(tmp_path, rng):
    moving = _shifted_images(tmp_path, [4 * i for i in range(31)], rng)
    kf = select_keyframes(moving, KeyframeOptions(flow_px=30.0, min_tracked=0.0, max_gap=100), progress=False)
    # a keyframe once the median displacement exceeds 30 px: every 8 frames (32 px), plus the last frame
    assert kf.tolist() == [0, 8, 16, 24, 30]
    (tmp_path / "still").mkdir()
    still = _shifted_images(tmp_path / "still", [0] * 12, rng)
    assert select_keyframes(still, KeyframeOptions(max_gap=5), progress=False).tolist() == [0, 5, 10, 11]
    assert select_keyframes(still, KeyframeOptions(flow_px=0), progress=False).tolist() == list(range(12))


def test_retrieval_finds_the_revisited_place_and_keeps_the_gap(rng):
    from vio.reference.retrieval import bow_vectors, retrieval_pairs

    places = [rng.integers(0, 256, size=(80, 128)).astype(np.float32) for _ in range(3)]
    route = [0] * 5 + [1] * 5 + [2] * 5 + [0] * 5   # images 15-19 come back to place 0

    def image(place: int) -> np.ndarray:
        pick = rng.choice(80, 60, replace=False)
        return np.clip(places[place][pick] + rng.normal(0, 4, size=(60, 128)), 0, 255)

    desc = [image(p) for p in route]
    V = bow_vectors(desc, words=64, seed=0)
    np.testing.assert_allclose(np.linalg.norm(V, axis=1), 1.0)
    pairs = retrieval_pairs(V, top_k=1, min_gap=6)
    assert all(j - i >= 6 for i, j in pairs)
    for j in range(15, 20):   # every image of the revisit is paired with the first visit
        assert any(b == j and a < 5 for a, b in pairs), (j, pairs)
    assert retrieval_pairs(V, top_k=0, min_gap=6) == []


def test_rig_pose_from_2d_3d_correspondences_with_outliers(rng):
    pycolmap = pytest.importorskip("pycolmap")
    from vio.calib import EUROC_T_IC0, EUROC_T_IC1
    from vio.camera import euroc_camera
    from vio.reference.colmap import _camera
    from vio.reference.localize import LocalizeOptions, estimate_rig_pose

    cams = [_camera(pycolmap, euroc_camera(k)) for k in (0, 1)]
    T_C1C0 = stereo_from_extrinsics(EUROC_T_IC0, EUROC_T_IC1)
    rigs = [pycolmap.Rigid3d(), pycolmap.Rigid3d(pycolmap.Rotation3d(T_C1C0[:3, :3]), T_C1C0[:3, 3])]
    T_RW = make_transform(so3_exp([0.1, -0.3, 0.2]), [0.5, -0.2, 1.0])
    xy, xyz, idx = [], [], []
    for c, T_CR in enumerate((np.eye(4), T_C1C0)):
        T_CW = T_CR @ T_RW
        p_C = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(1.5, 6, 400)])
        uv = cams[c].img_from_cam(p_C)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < 752) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
        xy.append(uv[inside] + rng.normal(0, 0.3, size=(inside.sum(), 2)))
        xyz.append(transform_points(transform_inverse(T_CW), p_C[inside]))
        idx.append(np.full(inside.sum(), c))
    xy, xyz, idx = np.concatenate(xy), np.concatenate(xyz), np.concatenate(idx)
    bad = rng.random(len(xy)) < 0.2
    xy[bad] += rng.uniform(20, 80, size=(bad.sum(), 2))
    T, inliers, err = estimate_rig_pose(xy, xyz, idx, rigs, cams, LocalizeOptions(ransac_max_error_px=2.0))
    assert abs(inliers - (~bad).sum()) <= 0.01 * len(xy)
    assert 0.2 < err < 0.6
    dT = transform_inverse(T) @ T_RW
    assert np.linalg.norm(dT[:3, 3]) < 2e-3
    assert np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1))) < 0.05
    # too few correspondences: no pose
    assert estimate_rig_pose(xy[:20], xyz[:20], idx[:20], rigs, cams) is None


def test_rotate_world_moves_the_cameras_with_the_points(rng):
    T_CW = _random_T(rng)
    R = so3_exp(rng.normal(size=3))
    frames = rotate_world({3: {0: T_CW}}, R)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(frames[3][0], p @ R.T), transform_points(T_CW, p), atol=1e-12)
