"""End-to-end simulator tests: the ASL folder it writes (read back with the sequence reader), recorded
trajectories, real-IMU replay, features-only tracks, time offset, blank stretches, the CLI, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from vio.errors import ConfigError, InputError
from vio.sim import SimConfig, TrackOptions, make_sequence_in_memory, simulate
from vio.trajectory import read_trajectory


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    res = simulate(SimConfig(trajectory="figure8", duration_s=1.0, seed=2), out)
    return out, res


def test_asl_folder_is_complete_and_readable(written) -> None:
    from vio.io.sequence import open_sequence

    out, res = written
    for rel in ("mav0/cam0/data.csv", "mav0/cam1/sensor.yaml", "mav0/imu0/data.csv", "mav0/imu0/sensor.yaml",
                "mav0/state_groundtruth_estimate0/data.csv", "groundtruth.txt", "landmarks.csv", "simulation.yaml"):
        assert (out / rel).is_file(), rel
    seq = open_sequence(out)
    assert seq.is_stereo and seq.num_frames == 21
    assert len(seq.imu) == 201
    assert np.array_equal(seq.imu.t_ns, res.imu.t_ns)
    assert np.allclose(seq.imu.gyro, res.imu.gyro) and np.allclose(seq.imu.accel, res.imu.accel)
    frames = list(seq.frames())
    assert [f.t_ns for f in frames] == res.camera_times_ns.tolist()
    img = frames[3].image(0)
    assert img.shape == (480, 752) and img.dtype == np.uint8
    assert np.array_equal(img, res.render_frame(3)[0])
    # calibration round trip (EuRoC by default)
    assert np.allclose(seq.calib.cameras[0].intrinsics, res.calibration.cameras[0].intrinsics)
    assert np.allclose(seq.calib.T_IC[1], res.calibration.T_IC[1])
    assert seq.calib.imu.gyro_noise == pytest.approx(res.calibration.imu.gyro_noise)


def test_groundtruth_files(written) -> None:
    out, res = written
    gt = read_trajectory(out / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    assert gt.velocities is not None and gt.biases is not None
    assert np.array_equal(gt.t_ns, res.imu.t_ns)
    assert np.allclose(gt.positions_xyz, res.groundtruth.positions_xyz, atol=1e-6)
    assert np.allclose(gt.biases, res.groundtruth.biases, atol=1e-9)
    # biased IMU model: non-zero initial biases
    assert np.abs(gt.biases[0]).max() > 0
    tum = read_trajectory(out / "groundtruth.txt")
    assert len(tum) == len(gt)
    assert np.allclose(tum.positions_xyz, gt.positions_xyz, atol=1e-6)
    lm = np.loadtxt(out / "landmarks.csv", delimiter=",", comments="#")
    assert lm.shape == (res.scene.num_landmarks, 9)
    assert np.allclose(lm[:, 1:4], res.scene.landmarks, atol=1e-6)


def test_refuses_to_overwrite(written) -> None:
    out, _ = written
    with pytest.raises(InputError):
        simulate(SimConfig(trajectory="figure8", duration_s=0.5), out)


def test_overwrite_replaces_the_sequence(tmp_path) -> None:
    out = tmp_path / "o"
    simulate(SimConfig(trajectory="drone", duration_s=0.5, features_only=True), out)
    simulate(SimConfig(trajectory="drone", duration_s=0.2, stereo=False, overwrite=True), out)
    assert len(list((out / "mav0" / "cam0" / "data").glob("*.png"))) == 5
    assert not (out / "mav0" / "cam1").exists() and not (out / "tracks.csv").exists()


def test_velocity_in_groundtruth_matches_positions(written) -> None:
    _, res = written
    gt = res.groundtruth
    dt = np.diff(gt.t_ns) * 1e-9
    v_num = np.diff(gt.positions_xyz, axis=0) / dt[:, None]
    v_mid = 0.5 * (gt.velocities[1:] + gt.velocities[:-1])
    assert np.max(np.abs(v_num - v_mid)) < 1e-3


def test_recorded_trajectory_window() -> None:
    path = shared_path("groundtruth", "euroc_mav", "V1_02_medium.txt")
    res = make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=10.0, duration_s=2.0, seed=1))
    src = read_trajectory(path)
    t0 = int(src.t_ns[0]) + 10_000_000_000
    assert res.imu.t_ns[0] == t0 and res.imu.t_ns[-1] == t0 + 2_000_000_000
    near = src.time_slice(t0, t0 + 2_000_000_000)
    R, p = res.spline.pose(near.t_ns)
    assert np.max(np.linalg.norm(p - near.positions_xyz, axis=1)) < 0.01
    # the scene is built around the path: every camera position is inside the room
    assert np.all(p > res.scene.room_min) and np.all(p < res.scene.room_max)
    img = res.render_frame(0)[0]
    assert img.std() > 20


def test_real_imu_replay(tmp_path) -> None:
    gt = shared_path("groundtruth", "euroc_mav", "V1_01_easy.txt")
    imu_csv = shared_path("euroc", "V1_01_easy_micro", "mav0", "imu0", "data.csv")
    res = make_sequence_in_memory(SimConfig(trajectory=str(gt), start_s=5.0, duration_s=2.0, real_imu=str(imu_csv)))
    from vio.io.asl import read_imu_csv

    real, _ = read_imu_csv(imu_csv)
    m = (real.t_ns >= res.imu.t_ns[0]) & (real.t_ns <= res.imu.t_ns[-1])
    assert np.array_equal(res.imu.gyro, real.gyro[m])
    assert np.array_equal(res.groundtruth.t_ns, res.imu.t_ns)
    # on average (the drone vibrates), the replayed IMU agrees with the spline's specific force and
    # angular velocity up to the biases: the time bases and frames match
    f = res.spline.specific_force(res.imu.t_ns)
    w = res.spline.angular_velocity_body(res.imu.t_ns)
    assert np.linalg.norm(np.mean(res.imu.accel - f, axis=0)) < 0.3
    assert np.linalg.norm(np.mean(res.imu.gyro - w, axis=0)) < 0.1
    assert np.all(res.groundtruth.biases == 0)          # the TUM file has no biases
    with pytest.raises(InputError):
        make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1.0, real_imu=str(imu_csv)))
    # an ASL ground truth with state provides the biases
    asl = shared_path("groundtruth", "euroc_mav", "V1_01_easy.csv")
    res2 = make_sequence_in_memory(SimConfig(trajectory=str(asl), start_s=5.0, duration_s=1.0, real_imu=str(imu_csv)))
    src = read_trajectory(asl)
    assert np.abs(res2.groundtruth.biases).max() > 1e-3
    assert np.allclose(res2.groundtruth.biases.mean(axis=0), src.biases[np.abs(src.t_ns - res2.imu.t_ns[100]).argmin()],
                       atol=0.01)


def test_features_only_tracks(tmp_path) -> None:
    from vio.io.tracks import read_tracks

    cfg = SimConfig(trajectory="handheld", duration_s=2.0, seed=5, features_only=True, static_s=0.0,
                    tracks=TrackOptions(pixel_sigma=0.0, max_features=150, mean_track_length=10))
    res = simulate(cfg, tmp_path / "f")
    from vio.io.sequence import open_sequence

    seq = open_sequence(tmp_path / "f")          # placeholder images keep it a sequence (vio run --tracks)
    assert seq.num_frames == len(res.camera_times_ns)
    header = (tmp_path / "f" / "tracks.csv").read_text().splitlines()[0]
    assert header == "#timestamp [ns],cam_id,feature_id,u,v"
    frames = read_tracks(tmp_path / "f" / "tracks.csv", res.calibration)
    assert len(frames) == len(res.camera_times_ns)
    counts = [len(f.cameras[0]) for f in frames]
    assert min(counts) > 100 and max(counts) <= 150
    # noise-free pixels are the projections of the associated landmarks
    truth = res.track_landmarks
    lengths: dict[int, int] = {}
    for k, f in enumerate(frames):
        R, p = res.spline.pose([res.exposure_time_ns(k)])
        for c, ct in f.cameras.items():
            T = res.calibration.T_IC[c]
            R_GC, p_GC = R[0] @ T[:3, :3], R[0] @ T[:3, 3] + p[0]
            X = res.scene.landmarks[[truth[int(i)] for i in ct.ids]]
            uv = res.calibration.cameras[c].project((X - p_GC) @ R_GC)
            assert np.allclose(uv, ct.uv, atol=1e-3)
            assert res.calibration.cameras[c].in_image(ct.uv).all()
            if c == 0:
                for i in ct.ids.tolist():
                    lengths[i] = lengths.get(i, 0) + 1
        # stereo observations share ids with cam0
        assert set(f.cameras[1].ids.tolist()) <= set(f.cameras[0].ids.tolist())
    L = np.array(list(lengths.values()))
    assert np.mean(L == len(frames)) < 0.05 and 4 < L.mean() < 25      # finite track lengths


def test_features_only_noise() -> None:
    cfg = SimConfig(trajectory="figure8", duration_s=1.0, seed=1, features_only=True,
                    tracks=TrackOptions(pixel_sigma=0.7))
    res = make_sequence_in_memory(cfg)
    errs = []
    for k, f in enumerate(res.tracks):
        R, p = res.spline.pose([res.exposure_time_ns(k)])
        T = res.calibration.T_IC[0]
        ct = f.cameras[0]
        X = res.scene.landmarks[[res.track_landmarks[int(i)] for i in ct.ids]]
        uv = res.calibration.cameras[0].project((X - (R[0] @ T[:3, 3] + p[0])) @ (R[0] @ T[:3, :3]))
        errs.append(ct.uv - uv)
    e = np.concatenate(errs)
    assert np.std(e) == pytest.approx(0.7, rel=0.1)


def test_features_only_outliers() -> None:
    cfg = SimConfig(trajectory="figure8", duration_s=1.0, seed=2, features_only=True,
                    tracks=TrackOptions(pixel_sigma=0.0, outlier_prob=0.1))
    res = make_sequence_in_memory(cfg)
    err = []
    for k, f in enumerate(res.tracks):
        R_GC, p_GC = res.camera_pose(k, 0)
        ct = f.cameras[0]
        X = res.scene.landmarks[[res.track_landmarks[int(i)] for i in ct.ids]]
        err.append(np.linalg.norm(res.calibration.cameras[0].project((X - p_GC) @ R_GC) - ct.uv, axis=1))
    e = np.concatenate(err)
    assert np.all((e < 1e-6) | ((e > 4.99) & (e < 30.01)))
    assert 0.07 < np.mean(e > 1.0) < 0.13


def test_time_offset_shifts_exposure() -> None:
    a = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=1.0, seed=3, image_noise=0.0, static_s=0))
    b = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=1.0, seed=3, image_noise=0.0, static_s=0,
                                          time_offset_s=0.05))
    assert b.calibration.time_offset_s == 0.05
    # image k of b (stamp t) shows the scene at t + 50 ms, i.e. what a shows one frame later
    k = int(np.searchsorted(a.camera_times_ns, b.camera_times_ns[2]))
    assert a.camera_times_ns[k] == b.camera_times_ns[2]
    assert np.array_equal(b.render_frame(2)[0], a.render_frame(k + 1)[0])
    assert b.camera_times_ns[-1] + 50_000_000 <= b.spline.t_max_ns


def test_kalibr_calibration_carries_the_time_offset(tmp_path) -> None:
    from vio.io.calib import read_calibration

    simulate(SimConfig(trajectory="drone", duration_s=0.3, time_offset_s=-0.012, features_only=True), tmp_path / "k")
    cal = read_calibration(tmp_path / "k" / "camchain-imucam.yaml")
    ref = SimConfig().resolved_calibration()
    assert cal.time_offset_s == pytest.approx(-0.012)
    assert np.allclose(cal.T_IC[1], ref.T_IC[1]) and np.allclose(cal.cameras[0].distortion, ref.cameras[0].distortion)
    assert cal.imu.accel_walk == pytest.approx(ref.imu.accel_walk)


def test_blank_stretch_is_feature_poor() -> None:
    import cv2

    res = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=2.0, blank=[(0.5, 0.5)]))
    normal, blank = res.render_frame(2)[0], res.render_frame(13)[0]
    # the same absolute corner-strength threshold in both images (relative ones adapt to noise)
    e_normal = cv2.cornerMinEigenVal(normal, 5)
    e_blank = cv2.cornerMinEigenVal(blank, 5)
    thr = 0.05 * float(e_normal.max())
    strong_normal, strong_blank = int((e_normal > thr).sum()), int((e_blank > thr).sum())
    assert strong_blank < strong_normal / 10, (strong_normal, strong_blank)
    assert res.render_frame(25)[0].std() > 20        # textures are back after the stretch


def test_mono_motion_blur_and_exposure() -> None:
    res = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=1.0, stereo=False, static_s=0.0,
                                            motion_blur_s=0.02, exposure_variation=0.3))
    assert res.calibration.cam_ids == [0]
    img = res.render_frame(4)
    assert list(img) == [0] and img[0].shape == (480, 752)


def test_noise_free_sensor_yaml_keeps_nominal_densities(tmp_path) -> None:
    from vio.io.sequence import open_sequence

    simulate(SimConfig(trajectory="figure8", duration_s=0.3, noise_scale=0.0, features_only=True), tmp_path / "n")
    seq = open_sequence(tmp_path / "n")
    assert seq.calib.imu.gyro_noise > 0 and seq.calib.imu.accel_walk > 0


def test_static_start_for_initialisation() -> None:
    res = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=4.0, static_s=2.0, image_noise=0.0))
    t = res.imu.t_ns
    still = t < t[0] + 2_000_000_000
    v = np.linalg.norm(res.groundtruth.velocities, axis=1)
    assert v[still].max() < 1e-9 and v[~still][-50:].min() > 0.1
    w = res.spline.angular_velocity_body(t)
    assert np.abs(w[still]).max() < 1e-9
    # the images do not change while standing still
    assert np.array_equal(res.render_frame(0)[0], res.render_frame(30)[0])
    assert not np.array_equal(res.render_frame(0)[0], res.render_frame(79)[0])


def test_imu_rate_and_noise_scale() -> None:
    res = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1.0, imu_rate_hz=400.0,
                                            noise_scale=0.0, imu_model="ideal", camera_rate_hz=10.0))
    assert np.all(np.diff(res.imu.t_ns) == 2_500_000)
    assert np.all(np.diff(res.camera_times_ns) == 100_000_000)
    f = res.spline.specific_force(res.imu.t_ns)
    assert np.allclose(res.imu.accel, f, atol=1e-12)
    assert np.allclose(res.imu.gyro, res.spline.angular_velocity_body(res.imu.t_ns), atol=1e-12)


def test_explicit_imu_error_model(tmp_path) -> None:
    """``SimConfig.imu_error`` replaces the preset: the noise-free readings are exactly the lecture's model
    applied to the true motion, and the folder's simulation.yaml records it."""
    from vio.imu import ImuErrorModel

    T_a = np.array([[1.01, 0, 0], [0.003, 0.99, 0], [0, 0, 1.0]])
    T_g = np.array([[0.99, 0, 0], [0, 1.0, 0], [0.002, 0, 1.01]])
    T_s = np.full((3, 3), 1e-3)
    model = ImuErrorModel(T_a, T_g, T_s, bg0=np.array([1e-3, 0, 0]), ba0=np.array([0, 0.02, 0]))
    cfg = SimConfig(trajectory="figure8", duration_s=1.0, noise_scale=0.0, imu_error=model, features_only=True)
    res = make_sequence_in_memory(cfg)
    f = res.spline.specific_force(res.imu.t_ns)
    w = res.spline.angular_velocity_body(res.imu.t_ns)
    assert np.allclose(res.imu.accel, f @ T_a.T + model.ba0, atol=1e-12)
    assert np.allclose(res.imu.gyro, w @ T_g.T + f @ T_s.T + model.bg0, atol=1e-12)
    simulate(cfg, tmp_path / "seq")
    import yaml

    saved = yaml.safe_load((tmp_path / "seq" / "simulation.yaml").read_text())
    assert np.allclose(saved["imu_error"]["T_a"], T_a)


def test_bad_input(tmp_path) -> None:
    with pytest.raises(InputError):
        make_sequence_in_memory(SimConfig(trajectory="no_such_shape_or_file"))
    with pytest.raises(ConfigError):
        make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=-1))
    with pytest.raises(ConfigError):
        make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1.0, imu_model="perfect"))
    path = shared_path("groundtruth", "euroc_mav", "V1_02_medium.txt")
    with pytest.raises(InputError):
        make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=80.0, duration_s=30.0))
    bad = tmp_path / "bad.txt"
    bad.write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n1 0 0 zero 0 0 0 1\n")
    with pytest.raises(InputError):
        make_sequence_in_memory(SimConfig(trajectory=str(bad), duration_s=None))


def test_cli(tmp_path, capsys) -> None:
    from vio.cli import main

    rc = main(["-q", "simulate", "--trajectory", "drone", "--duration", "0.5", "--seed", "3", "--out",
               str(tmp_path / "c"), "--mono", "--no-progress", "--blank", "0.1:0.1"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    assert (tmp_path / "c" / "mav0" / "cam0" / "data.csv").is_file()
    assert not (tmp_path / "c" / "mav0" / "cam1").exists()
    rc = main(["-q", "simulate", "-t", "figure8", "--duration", "0.5", "--features-only", "--max-features", "50",
               "--outliers", "0.05", "--track-length", "5", "--out", str(tmp_path / "t")])
    assert rc == 0
    lines = (tmp_path / "t" / "tracks.csv").read_text().splitlines()[1:]
    per_frame: dict[str, int] = {}
    for ln in lines:
        t, cam = ln.split(",")[:2]
        if cam == "0":
            per_frame[t] = per_frame.get(t, 0) + 1
    assert max(per_frame.values()) <= 50
    rc = main(["-q", "simulate", "--trajectory", "nowhere.txt", "--out", str(tmp_path / "d")])
    assert rc == 2
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path / "e"), "--blank", "oops"])


def test_features_only_blank_window() -> None:
    """Features-only sequences honour ``blank``: no observation inside the window, new track ids after it."""
    res = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=4.0, seed=2, features_only=True,
                                            blank=[(1.5, 1.0)]))
    t = (res.camera_times_ns - res.camera_times_ns[0]) * 1e-9
    before = {int(i) for fr, tk in zip(res.tracks, t) if tk < 1.5 for ct in fr.cameras.values() for i in ct.ids}
    after = {int(i) for fr, tk in zip(res.tracks, t) if tk >= 2.5 for ct in fr.cameras.values() for i in ct.ids}
    inside = [fr.num_features for fr, tk in zip(res.tracks, t) if 1.5 <= tk < 2.5]
    assert inside and max(inside) == 0
    assert before and after and not (before & after)
    assert all(i in res.track_landmarks for i in after)
