"""ROS 1 / ROS 2 bags written with the rosbags writer read back identically to their ASL folder."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import SHARED_DATA
from io_testutil import make_asl, small_camera

from vio.io.asl_writer import AslWriter
from vio.io.bag import COMPRESSED, IMAGE, IMU, detect_topics, image_from_msg, write_bag
from vio.io.sequence import open_sequence
from vio.types import CameraFrame, ImuData

MICRO = SHARED_DATA / "euroc" / "V1_01_easy_micro"


@pytest.fixture(scope="module")
def asl_folder(tmp_path_factory) -> Path:
    """4 stereo frames of the EuRoC micro slice (real images) with their IMU; synthetic when absent."""
    root = tmp_path_factory.mktemp("asl") / "seq"
    if not MICRO.exists():
        return make_asl(root, n_frames=4)
    src = open_sequence(MICRO)
    t1 = src.frame_times_ns[3]
    m = src.imu.t_ns <= t1 + 10_000_000
    with AslWriter(root) as w:
        w.write_imu(ImuData(src.imu.t_ns[m], src.imu.gyro[m], src.imu.accel[m]), src.calib.imu)
        for k in src.cam_ids:
            w.write_camera_calibration(k, src.calib.cameras[k], src.calib.T_IC[k], 20.0)
        for f in src.frames(0, 4):
            for k in src.cam_ids:
                w.add_image(k, f.t_ns, f.image(k))
    return root


def assert_same(a, b):
    assert a.cam_ids == b.cam_ids
    assert np.array_equal(a.imu.t_ns, b.imu.t_ns)
    assert np.array_equal(a.imu.gyro, b.imu.gyro) and np.array_equal(a.imu.accel, b.imu.accel)
    assert np.array_equal(a.frame_times_ns, b.frame_times_ns)
    ea, eb = list(a.events()), list(b.events())
    assert [(type(e).__name__, e.t_ns) for e in ea] == [(type(e).__name__, e.t_ns) for e in eb]
    fa = [e for e in ea if isinstance(e, CameraFrame)]
    fb = [e for e in eb if isinstance(e, CameraFrame)]
    assert len(fa) == a.num_frames > 0
    for x, y in zip(fa, fb):
        assert x.index == y.index
        for k in a.cam_ids:
            assert np.array_equal(x.image(k), y.image(k))
    for k in a.cam_ids:
        assert np.allclose(a.calib.cameras[k].intrinsics, b.calib.cameras[k].intrinsics)
        assert np.allclose(a.calib.T_IC[k], b.calib.T_IC[k])


@pytest.mark.parametrize("name, storage, compressed", [
    ("ros1.bag", "ros1", False),
    ("ros1c.bag", "ros1", True),
    ("ros2_db3", "sqlite3", False),
    ("ros2_mcap", "mcap", True),
])
def test_bag_roundtrip(tmp_path, asl_folder, name, storage, compressed):
    a = open_sequence(asl_folder)
    bag = write_bag(a, tmp_path / name, storage=storage, compressed=compressed)
    b = open_sequence(bag, calib=asl_folder)
    assert b.format == ("ros1" if storage == "ros1" else "ros2")
    assert_same(a, b)
    info = b.info()
    assert info["frames"] == a.num_frames and info["imu"]["topic"] == "/imu0"
    if storage != "ros1":  # the storage file itself opens too
        f = next(bag.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
        assert_same(a, open_sequence(f, calib=asl_folder))


def test_bag_mono_and_slices(tmp_path, asl_folder):
    a = open_sequence(asl_folder, cameras=[1])
    bag = write_bag(open_sequence(asl_folder), tmp_path / "x.bag")
    b = open_sequence(bag, cameras=[1], calib=asl_folder)
    assert_same(a, b)
    got = [(f.index, f.image(1).sum()) for f in b.frames(1, 3)]
    want = [(f.index, f.image(1).sum()) for f in a.frames(1, 3)]
    assert got == want


def _write_custom_ros1(path: Path, seq, jpeg: bool) -> None:
    """A ROS 1 bag as a driver would record it: /left, /right, /imu/data; stamps != record times."""
    import cv2
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types

    def hdr(t):
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
            sec=t // 10**9, nanosec=t % 10**9), frame_id="x")

    with Writer(path) as w:
        typ = COMPRESSED if jpeg else IMAGE
        cl = w.add_connection("/left/image" + ("/compressed" if jpeg else ""), typ, typestore=ts)
        cr = w.add_connection("/right/image" + ("/compressed" if jpeg else ""), typ, typestore=ts)
        ci = w.add_connection("/imu/data", IMU, typestore=ts)
        V = T["geometry_msgs/msg/Vector3"]
        for i in range(len(seq.imu)):
            t = int(seq.imu.t_ns[i])
            g, a = seq.imu.gyro[i], seq.imu.accel[i]
            m = T[IMU](header=hdr(t), orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
                       orientation_covariance=np.zeros(9), angular_velocity=V(x=g[0], y=g[1], z=g[2]),
                       angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=a[0], y=a[1], z=a[2]),
                       linear_acceleration_covariance=np.zeros(9))
            w.write(ci, t + 1_000_000, ts.serialize_ros1(m, IMU))
        for f in seq.frames():
            for k, c in ((0, cl), (1, cr)):
                img = f.image(k)
                if jpeg:
                    m = T[COMPRESSED](header=hdr(f.t_ns), format="jpeg",
                                      data=cv2.imencode(".jpg", img)[1].reshape(-1))
                else:
                    m = T[IMAGE](header=hdr(f.t_ns), height=img.shape[0], width=img.shape[1], encoding="mono8",
                                 is_bigendian=0, step=img.shape[1], data=img.reshape(-1))
                # right image recorded 3 ms after the left one: header stamps still match
                w.write(c, f.t_ns + (5_000_000 if k else 2_000_000), ts.serialize_ros1(m, typ))


def test_custom_topics_autodetected(tmp_path):
    root = make_asl(tmp_path / "s", n_frames=5)
    a = open_sequence(root)
    _write_custom_ros1(tmp_path / "c.bag", a, jpeg=False)
    b = open_sequence(tmp_path / "c.bag", calib=root)
    assert b.topics == {0: "/left/image", 1: "/right/image"} and b.imu_topic == "/imu/data"
    assert_same(a, b)


def test_compressed_jpeg_and_camchain_beside_bag(tmp_path):
    root = make_asl(tmp_path / "s", n_frames=3)
    a = open_sequence(root)
    _write_custom_ros1(tmp_path / "j.bag", a, jpeg=True)
    cam = small_camera(0)
    (tmp_path / "rig-camchain.yaml").write_text(f"""
cam0:
  camera_model: pinhole
  intrinsics: {cam.intrinsics.tolist()}
  distortion_model: radtan
  distortion_coeffs: {cam.distortion.tolist()}
  resolution: [{cam.width}, {cam.height}]
  T_cam_imu: [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
  rostopic: /right/image/compressed
  timeshift_cam_imu: 0.002
""")
    b = open_sequence(tmp_path / "j.bag")
    assert b.cam_ids == [0] and b.topics == {0: "/right/image/compressed"}
    assert b.calib.time_offset_s == 0.002 and np.allclose(b.calib.T_IC[0][:3, 3], [-0.1, 0, 0])
    imgs = [f.image(0) for f in b.frames()]
    assert len(imgs) == 3
    ref = [f.image(1) for f in a.frames()]  # /right was cam1 of the folder; JPEG is lossy
    assert all(np.abs(x.astype(int) - y).mean() < 12 for x, y in zip(imgs, ref))


def test_detect_topics_rules():
    def c(topic, typ):
        return SimpleNamespace(topic=topic, msgtype=typ)

    cams, imu = detect_topics([c("/cam1/image_raw", IMAGE), c("/cam0/image_raw", IMAGE),
                               c("/cam0/image_raw/compressed", COMPRESSED), c("/imu0", IMU)], Path("x"))
    assert cams == {0: "/cam0/image_raw", 1: "/cam1/image_raw"} and imu == "/imu0"
    cams, imu = detect_topics([c("/front", COMPRESSED), c("/imu", IMU), c("/mavros/imu0", IMU)], Path("x"))
    assert cams == {0: "/front"} and imu == "/mavros/imu0"
    from vio.errors import InputError

    with pytest.raises(InputError, match="several IMU topics"):
        detect_topics([c("/a", IMU), c("/b", IMU)], Path("x"))
    with pytest.raises(InputError, match="several image topics for camera 0"):
        detect_topics([c("/cam0/a", IMAGE), c("/cam0/b", IMAGE)], Path("x"))


def test_image_encodings():
    import cv2

    rng = np.random.default_rng(1)
    gray = rng.integers(0, 256, (6, 5), dtype=np.uint8)

    def msg(enc, data, step, big=0):
        return SimpleNamespace(encoding=enc, height=6, width=5, step=step, data=data.reshape(-1), is_bigendian=big)

    padded = np.zeros((6, 8), np.uint8)
    padded[:, :5] = gray
    assert np.array_equal(image_from_msg(msg("mono8", padded, 8), "x"), gray)
    g16 = gray.astype("<u2") << 8
    assert np.array_equal(image_from_msg(msg("mono16", g16.view(np.uint8), 10), "x"), gray)
    bgr = np.dstack([gray, gray, gray])
    assert np.array_equal(image_from_msg(msg("bgr8", bgr, 15), "x"), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert image_from_msg(msg("bayer_rggb8", gray, 5), "x").shape == (6, 5)
    from vio.errors import InputError
    from vio.io.images import CorruptImageError

    with pytest.raises(InputError, match="unsupported image encoding 'yuv422'"):
        image_from_msg(msg("yuv422", gray, 10), "x")
    with pytest.raises(CorruptImageError, match="holds 15 bytes"):
        image_from_msg(msg("mono8", gray[:3], 5), "x")


def test_cli_info_bag(tmp_path, asl_folder, capsys):
    from vio.cli import main

    bag = write_bag(open_sequence(asl_folder), tmp_path / "x.bag")
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "(ros1)" in out and "topic /cam0/image_raw" in out and "calibration:\n  none" in out
    assert main(["info", str(bag), "--calib", str(asl_folder), "--cameras", "1", "--image-topic", "1=/cam1/image_raw",
                 "--imu-topic", "/imu0"]) == 0
    out = capsys.readouterr().out
    assert "frames: 4 mono (cam1)" in out and "cam1: pinhole/radtan" in out


def test_bag_frame_whose_message_never_comes_is_skipped_not_blocking(tmp_path, asl_folder):
    bag = write_bag(open_sequence(asl_folder), tmp_path / "x.bag")
    b = open_sequence(bag, calib=asl_folder)
    b._times[1] = b._times[1].copy()
    b._times[1][1] += 1  # as if frame 1's cam1 message were unreadable on the streaming pass
    got = [f.index for f in b.frames()]
    assert got == [0, 2, 3] and b.skipped.count == 1 and b.skipped.frames[0].cam_id == 1


@pytest.mark.parametrize("ros1", [True, False])
def test_imu_fast_path_matches_rosbags(ros1):
    from rosbags.typesys import Stores, get_typestore

    from vio.io.bag import imu_from_raw

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    V = T["geometry_msgs/msg/Vector3"]
    rng = np.random.default_rng(3)
    for frame_id in ("", "i", "imu", "imu_link", "a" * 13):
        stamp = T["builtin_interfaces/msg/Time"](sec=1403715273, nanosec=262142976)
        hdr = (T["std_msgs/msg/Header"](seq=7, stamp=stamp, frame_id=frame_id) if ros1
               else T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id))
        g, a = rng.normal(size=3), rng.normal(size=3)
        m = T[IMU](header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.1, y=0.2, z=0.3, w=0.9),
                   orientation_covariance=rng.normal(size=9), angular_velocity=V(x=g[0], y=g[1], z=g[2]),
                   angular_velocity_covariance=rng.normal(size=9), linear_acceleration=V(x=a[0], y=a[1], z=a[2]),
                   linear_acceleration_covariance=rng.normal(size=9))
        raw = bytes(ts.serialize_ros1(m, IMU) if ros1 else ts.serialize_cdr(m, IMU))
        t, v = imu_from_raw(raw, ros1)
        assert t == 1403715273262142976 and v == (*g, *a)
        assert imu_from_raw(raw[:-1], ros1) is None and imu_from_raw(raw + b"\0", ros1) is None


def test_corrupt_image_message_skipped_and_counted(tmp_path):
    """A CompressedImage holding a truncated PNG: skipped and counted (decode=True), or CorruptImageError lazily."""
    import cv2
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from vio.io.images import CorruptImageError

    root = make_asl(tmp_path / "s", n_frames=3, cams=(0,))
    a = open_sequence(root)
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer(tmp_path / "c.bag") as w:
        c = w.add_connection("/cam0/image_raw/compressed", COMPRESSED, typestore=ts)
        ci = w.add_connection("/imu0", IMU, typestore=ts)
        V = T["geometry_msgs/msg/Vector3"]
        for i in range(len(a.imu)):
            t = int(a.imu.t_ns[i])
            hdr = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9,
                                                                                           nanosec=t % 10**9),
                                           frame_id="")
            m = T[IMU](header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
                       orientation_covariance=np.zeros(9), angular_velocity=V(x=0, y=0, z=0),
                       angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=0, y=0, z=9.8),
                       linear_acceleration_covariance=np.zeros(9))
            w.write(ci, t, ts.serialize_ros1(m, IMU))
        for f in a.frames():
            png = cv2.imencode(".png", f.image(0))[1].reshape(-1)
            if f.index == 1:
                png = png[: len(png) // 2]
            hdr = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
                sec=f.t_ns // 10**9, nanosec=f.t_ns % 10**9), frame_id="")
            w.write(c, f.t_ns, ts.serialize_ros1(T[COMPRESSED](header=hdr, format="png", data=png), COMPRESSED))
    b = open_sequence(tmp_path / "c.bag", calib=root)
    assert b.num_frames == 3
    assert [f.index for f in b.frames(decode=True)] == [0, 2]
    assert b.skipped.count == 1 and "truncated PNG" in b.skipped.frames[0].reason
    lazy = list(open_sequence(tmp_path / "c.bag", calib=root).frames())
    with pytest.raises(CorruptImageError):
        lazy[1].image(0)
