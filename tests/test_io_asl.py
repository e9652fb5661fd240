"""ASL folder reader and the Sequence API: real EuRoC slices and synthetic folders."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from io_testutil import T0, make_asl, small_camera, synth_image

from vio.calib import EUROC_T_IC0
from vio.cli import main
from vio.io.asl import read_imu_csv
from vio.io.sequence import open_sequence
from vio.io.sequence_base import match_stereo
from vio.types import CameraFrame, ImuSample


def test_euroc_micro():
    seq = open_sequence(shared_path("euroc", "V1_01_easy_micro"))
    assert seq.cam_ids == [0, 1] and seq.num_frames == 95
    assert seq.frame_times_ns.dtype == np.int64 and np.all(np.diff(seq.frame_times_ns) > 0)
    # cam1 lists 4 more images (beyond the cam0 slice, not copied): reported, not used
    assert len(seq.unmatched[0]) == 0 and len(seq.unmatched[1]) == 4
    assert len(seq.imu) == 29120
    info = seq.info()
    assert abs(info["imu"]["rate_hz"] - 200.0) < 0.01 and abs(info["imu"]["duration_s"] - 145.6) < 0.01
    assert info["frames"] == 95 and abs(info["frame_rate_hz"] - 20.0) < 1e-6 and info["imu"]["gaps"] == []
    cam = seq.calib.cameras[0]
    assert np.allclose(cam.intrinsics, [458.654, 457.296, 367.215, 248.375])
    assert np.allclose(cam.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert np.allclose(seq.calib.T_IC[0], EUROC_T_IC0)
    assert seq.calib.imu.gyro_noise == pytest.approx(1.6968e-04) and seq.calib.imu.rate_hz == 200
    assert seq.groundtruth is not None and len(seq.groundtruth) == 2895
    # first IMU line of the file, exactly
    assert seq.imu.t_ns[0] == 1403715273262142976
    assert seq.imu.gyro[0, 0] == -0.0020943951023931952 and seq.imu.accel[0, 2] == -3.6938381666666662
    f = next(seq.frames(10, 11))
    assert f.index == 10 and f.t_ns == seq.frame_times_ns[10] and f.image(0).shape == (480, 752)
    assert f.image(0).dtype == np.uint8 and f.image(1).shape == (480, 752)


def test_euroc_micro_mono_and_cam1_missing_images():
    root = shared_path("euroc", "V1_01_easy_micro")
    assert open_sequence(root, cameras=[0]).num_frames == 95
    from vio.errors import InputError

    with pytest.raises(InputError, match=r"cam1/data.csv, line 97, field 'filename'.*does not exist"):
        open_sequence(root, cameras=[1])
    seq = open_sequence(root, cameras=[1], missing_images="skip")
    assert seq.num_frames == 95 and seq.skipped.count == 4


def test_euroc_moving_jpeg():
    seq = open_sequence(shared_path("euroc", "V1_01_easy_moving"))
    assert seq.num_frames == 10 and seq.is_stereo
    frames = list(seq.frames(decode=True))
    assert len(frames) == 10 and seq.skipped.count == 0
    assert frames[0].paths[0].endswith(".jpg") and frames[0].image(1).shape == (480, 752)
    assert seq.groundtruth is not None


def test_cli_info_micro(capsys):
    assert main(["info", str(shared_path("euroc", "V1_01_easy_micro"))]) == 0
    out = capsys.readouterr().out
    assert "frames: 95 stereo (cam0+cam1) at 20 Hz" in out
    assert "IMU: 29120 samples at 200 Hz over 145.6 s" in out
    assert "cam0: pinhole/radtan 752x480 fx=458.654 fy=457.296 cx=367.215 cy=248.375" in out
    assert "4 without partner" in out


def test_cli_info_error_exit_code(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope")]) == 2
    assert "sequence not found" in capsys.readouterr().err


def test_synthetic_roundtrip_and_events(tmp_path):
    root = make_asl(tmp_path / "s", n_frames=5)
    seq = open_sequence(root)
    assert seq.num_frames == 5 and seq.cam_ids == [0, 1]
    for i, f in enumerate(seq.frames()):
        assert not f.images  # lazy until asked
        assert np.array_equal(f.image(0), synth_image(i, 0)) and np.array_equal(f.image(1), synth_image(i, 1))
    assert seq.calib.cameras[1].intrinsics[0] == small_camera(1).intrinsics[0]
    ev = list(seq.events())
    assert len(ev) == len(seq.imu) + 5
    t = [e.t_ns for e in ev]
    assert t == sorted(t)
    # IMU first at equal time: frame 0 is at T0, as is the first IMU sample
    assert isinstance(ev[0], ImuSample) and isinstance(ev[1], CameraFrame) and ev[1].t_ns == T0 == ev[0].t_ns
    # frames slicing
    assert [f.index for f in seq.frames(1, 3)] == [1, 2]
    assert [f.index for f in seq.frames(-2)] == [3, 4]


def test_mav0_folder_and_mono(tmp_path):
    root = make_asl(tmp_path / "s", n_frames=3, cams=(0,))
    seq = open_sequence(root / "mav0")
    assert seq.cam_ids == [0] and not seq.is_stereo and seq.num_frames == 3


def test_unmatched_stereo_reported(tmp_path):
    root = make_asl(tmp_path / "s", n_frames=4)
    csv = root / "mav0" / "cam1" / "data.csv"
    lines = csv.read_text().splitlines()
    del lines[2]  # drop the second cam1 image
    csv.write_text("\n".join(lines) + "\n")
    seq = open_sequence(root)
    assert seq.num_frames == 3 and len(seq.unmatched[0]) == 1 and len(seq.unmatched[1]) == 0
    assert seq.info()["cameras"]["cam0"]["unmatched"] == 1
    assert open_sequence(root, cameras=[0]).num_frames == 4


def test_match_stereo_tolerance():
    t0 = np.array([0, 100, 200, 300], dtype=np.int64)
    t1 = np.array([2, 99, 260, 301], dtype=np.int64)
    ft, idx, un = match_stereo({0: t0, 1: t1}, tolerance_ns=0)
    assert len(ft) == 0
    ft, idx, un = match_stereo({0: t0, 1: t1}, tolerance_ns=5)
    assert ft.tolist() == [0, 100, 300] and idx[1].tolist() == [0, 1, 3] and un[1].tolist() == [260]


def test_imu_csv_fast_path_exact_ints(tmp_path):
    p = tmp_path / "imu.csv"
    p.write_text("#t,wx,wy,wz,ax,ay,az\n9223372036854775000,1,2,3,4,5,6\n9223372036854775807,1e-3,2,3,4,5,6.5\n")
    imu, gaps = read_imu_csv(p)
    assert imu.t_ns.tolist() == [9223372036854775000, 9223372036854775807]
    assert imu.gyro[1, 0] == 1e-3 and imu.accel[1, 2] == 6.5 and gaps == []


def test_memory_flat_over_frames(tmp_path):
    import tracemalloc

    root = make_asl(tmp_path / "s", n_frames=120, cams=(0,), groundtruth=False)
    seq = open_sequence(root)
    tracemalloc.start()
    peaks = []
    for i, f in enumerate(seq.frames()):
        f.image(0)
        if i in (10, 119):
            peaks.append(tracemalloc.get_traced_memory()[0])
    tracemalloc.stop()
    assert peaks[1] - peaks[0] < 200_000  # no per-frame growth (one image is 3 kB, 110 more frames)


def test_tumvi_style_16bit_png_and_dso_camchain(tmp_path):
    """TUM-VI: 16-bit PNGs (read as 8-bit gray) and the Kalibr calibration in ROOT/dso/camchain.yaml."""
    import cv2

    root = make_asl(tmp_path / "tumvi", n_frames=3, cams=(0,))
    for p in sorted((root / "mav0" / "cam0" / "data").iterdir()):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.uint16) * 257
        cv2.imwrite(str(p), img)
    (root / "mav0" / "cam0" / "sensor.yaml").unlink()
    (root / "dso").mkdir()
    cam = small_camera(0)
    (root / "dso" / "camchain.yaml").write_text(
        f"cam0:\n  camera_model: pinhole\n  intrinsics: {cam.intrinsics.tolist()}\n  distortion_model: equidistant\n"
        f"  distortion_coeffs: [0.01, 0.001, 0.0, 0.0]\n  resolution: [{cam.width}, {cam.height}]\n"
        "  T_cam_imu: [[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    seq = open_sequence(root)
    assert seq.calib.cameras[0].distortion_name == "equidistant"
    assert np.allclose(seq.calib.T_IC[0][:3, 3], [-0.05, 0, 0])
    for i, f in enumerate(seq.frames()):
        img = f.image(0)
        assert img.dtype == np.uint8 and np.array_equal(img, synth_image(i, 0))


def test_frames_are_picklable(tmp_path):
    import pickle

    seq = open_sequence(make_asl(tmp_path / "s", n_frames=2))
    f = pickle.loads(pickle.dumps(next(seq.frames())))
    assert np.array_equal(f.image(1), synth_image(0, 1))


def test_groundtruth_option(tmp_path):
    from vio.trajectory import write_tum

    root = make_asl(tmp_path / "s", n_frames=3)
    seq = open_sequence(root)
    assert len(seq.groundtruth) == 3
    assert open_sequence(root, groundtruth=False).groundtruth is None
    write_tum(seq.groundtruth.select(slice(0, 2)), tmp_path / "gt.txt")
    assert len(open_sequence(root, groundtruth=tmp_path / "gt.txt").groundtruth) == 2


def test_crlf_and_spaces(tmp_path):
    """CRLF line ends and spaces after commas (as in some EuRoC / TUM-VI files) read the same."""
    root = make_asl(tmp_path / "s", n_frames=3)
    ref = open_sequence(root)
    for p in (root / "mav0" / "imu0" / "data.csv", root / "mav0" / "cam0" / "data.csv"):
        p.write_bytes(p.read_text().replace(",", ", ").replace("\n", "\r\n").encode())
    seq = open_sequence(root)
    assert np.array_equal(seq.imu.t_ns, ref.imu.t_ns) and np.array_equal(seq.imu.gyro, ref.imu.gyro)
    assert np.array_equal(seq.frame_times_ns, ref.frame_times_ns)
    assert np.array_equal(next(seq.frames()).image(0), synth_image(0, 0))


def test_time_offset_from_a_camchain_beside_sensor_yaml_and_events_lead(tmp_path):
    """sensor.yaml has no camera-IMU time offset; a Kalibr camchain beside it (vio simulate writes one) gives it.
    ``events(lead_ns)`` holds each frame back until the IMU has reached ``t_frame + lead``."""
    root = make_asl(tmp_path / "s", n_frames=5)
    assert open_sequence(root).calib.time_offset_s == 0.0
    (root / "camchain-imucam.yaml").write_text("cam0:\n  timeshift_cam_imu: 0.004\n")
    seq = open_sequence(root)
    assert seq.calib.time_offset_s == 0.004
    ev = list(seq.events(lead_ns=12_000_000))
    assert len(ev) == len(seq.imu) + 5
    last_imu = None
    for e in ev:
        if isinstance(e, ImuSample):
            last_imu = e.t_ns
        elif e.t_ns + 12_000_000 <= int(seq.imu.t_ns[-1]):
            assert last_imu >= e.t_ns + 12_000_000 - 5_000_000   # within one IMU period (200 Hz) of the lead
