"""Broken sequences: every case raises InputError naming file, line/field and the expectation,
or follows the documented skip-and-count policy (docs/io.md)."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from io_testutil import make_asl

from vio.errors import InputError
from vio.io.images import CorruptImageError
from vio.io.sequence import open_sequence


@pytest.fixture
def seq_root(tmp_path):
    return make_asl(tmp_path / "seq", n_frames=6)


def imu_csv(root):
    return root / "mav0" / "imu0" / "data.csv"


def cam_csv(root, k=0):
    return root / "mav0" / f"cam{k}" / "data.csv"


def edit_line(path, line_no, new):
    lines = path.read_text().splitlines()
    lines[line_no - 1] = new
    path.write_text("\n".join(lines) + "\n")


def raises(root, pattern, **kw):
    with pytest.raises(InputError, match=pattern) as e:
        open_sequence(root, **kw)
    return e.value


# -- missing things ---------------------------------------------------------------------------
def test_missing_folder(tmp_path):
    e = raises(tmp_path / "nope", "sequence not found")
    assert e.file == str(tmp_path / "nope")


def test_folder_that_is_no_sequence(tmp_path):
    (tmp_path / "x").mkdir()
    raises(tmp_path / "x", "neither an ASL sequence")


def test_missing_imu_file(seq_root):
    imu_csv(seq_root).unlink()
    e = raises(seq_root, "IMU file not found")
    assert e.file.endswith("imu0/data.csv")


def test_missing_camera_and_unknown_camera(seq_root):
    shutil.rmtree(seq_root / "mav0" / "cam1")
    assert open_sequence(seq_root).cam_ids == [0]
    e = raises(seq_root, r"camera 1 requested but not found", cameras=[0, 1])
    assert e.file.endswith("cam1/data.csv")


def test_missing_sensor_yaml(seq_root):
    (seq_root / "mav0" / "cam0" / "sensor.yaml").unlink()
    e = raises(seq_root, "calibration file not found")
    assert e.file.endswith("cam0/sensor.yaml")


# -- CSV content ------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["imu", "cam"])
def test_empty_csv(seq_root, which):
    p = imu_csv(seq_root) if which == "imu" else cam_csv(seq_root)
    p.write_text("")
    e = raises(seq_root, "empty file")
    assert e.file == str(p)


@pytest.mark.parametrize("which", ["imu", "cam"])
def test_header_only_csv(seq_root, which):
    p = imu_csv(seq_root) if which == "imu" else cam_csv(seq_root)
    p.write_text(p.read_text().splitlines()[0] + "\n")
    e = raises(seq_root, "only a header")
    assert e.file == str(p)


def test_wrong_column_count_imu(seq_root):
    p = imu_csv(seq_root)
    edit_line(p, 5, "1403715273282142976,0.1,0.2,0.3,0.4,0.5")
    e = raises(seq_root, r"line 5: expected 7 comma-separated columns .*found 6")
    assert e.line == 5 and e.file == str(p)


def test_wrong_column_count_cam(seq_root):
    p = cam_csv(seq_root, 1)
    edit_line(p, 3, "1403715273312142976,a.png,extra")
    e = raises(seq_root, r"expected 2 comma-separated columns")
    assert e.line == 3 and e.file == str(p)


def test_non_numeric_field(seq_root):
    p = imu_csv(seq_root)
    lines = p.read_text().splitlines()
    f = lines[3].split(",")
    f[4] = "abc"
    edit_line(p, 4, ",".join(f))
    e = raises(seq_root, r"line 4, field 'accel_x': expected a number, found 'abc'")
    assert e.field == "accel_x"


def test_non_integer_timestamp(seq_root):
    p = cam_csv(seq_root)
    edit_line(p, 2, "1.4e18,x.png")
    e = raises(seq_root, r"field 'timestamp': expected an integer timestamp in ns, found '1.4e18'")
    assert e.line == 2


@pytest.mark.parametrize("bad", ["nan", "inf", "-Inf", "NaN"])
def test_nan_inf_imu(seq_root, bad):
    p = imu_csv(seq_root)
    f = p.read_text().splitlines()[6].split(",")
    f[2] = bad
    edit_line(p, 7, ",".join(f))
    e = raises(seq_root, r"line 7, field 'gyro_y': expected a finite number")
    assert e.line == 7


@pytest.mark.parametrize("which", ["imu", "cam"])
@pytest.mark.parametrize("kind", ["duplicate", "non-monotonic"])
def test_bad_timestamps(seq_root, which, kind):
    p = imu_csv(seq_root) if which == "imu" else cam_csv(seq_root)
    lines = p.read_text().splitlines()
    t_prev = int(lines[2].split(",")[0])
    f = lines[3].split(",")
    f[0] = str(t_prev if kind == "duplicate" else t_prev - 1000)
    edit_line(p, 4, ",".join(f))
    e = raises(seq_root, rf"line 4, field 'timestamp': {kind} timestamp")
    assert e.file == str(p)


def test_imu_gap_warns_and_is_reported(seq_root, caplog):
    p = imu_csv(seq_root)
    lines = p.read_text().splitlines()
    del lines[10:20]  # 50 ms gap at 200 Hz = 11 periods
    p.write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(seq_root)
    assert "IMU gap" in caplog.text
    gaps = seq.info()["imu"]["gaps"]
    assert len(gaps) == 1 and gaps[0][1] == pytest.approx(0.055, abs=1e-6)
    e = raises(seq_root, r"IMU gap.*max_imu_gap_s=0.02", max_imu_gap_s=0.02)
    assert e.line == 11
    assert open_sequence(seq_root, max_imu_gap_s=0.1).imu_gaps == seq.imu_gaps


# -- images -----------------------------------------------------------------------------------
def test_image_listed_but_missing(seq_root):
    img = sorted((seq_root / "mav0" / "cam0" / "data").iterdir())[2]
    img.unlink()
    e = raises(seq_root, r"line 4, field 'filename': image .* is listed but does not exist")
    assert e.file.endswith("cam0/data.csv")
    seq = open_sequence(seq_root, missing_images="skip")
    assert seq.num_frames == 5 and seq.skipped.count == 1 and "missing" in seq.skipped.frames[0].reason


def test_truncated_image_skipped_and_counted(seq_root, caplog):
    imgs = sorted((seq_root / "mav0" / "cam1" / "data").iterdir())
    data = imgs[3].read_bytes()
    imgs[3].write_bytes(data[: len(data) // 2])
    seq = open_sequence(seq_root)
    assert seq.num_frames == 6  # detected while streaming, not at open
    with caplog.at_level(logging.WARNING):
        got = [f.index for f in seq.frames()]
    assert got == [0, 1, 2, 4, 5]
    assert seq.skipped.count == 1 and "truncated PNG" in seq.skipped.frames[0].reason
    assert seq.info()["skipped"]["count"] == 1 and "skipping frame" in caplog.text


def test_corrupt_image_body(seq_root):
    """Valid PNG signature and end marker but garbage inside: found by the decoder."""
    imgs = sorted((seq_root / "mav0" / "cam0" / "data").iterdir())
    data = bytearray(imgs[1].read_bytes())
    data[40:-20] = bytes(len(data) - 60)
    imgs[1].write_bytes(bytes(data))
    seq = open_sequence(seq_root)
    lazy = list(seq.frames())
    assert len(lazy) == 6
    with pytest.raises(CorruptImageError, match="cannot decode"):
        lazy[1].image(0)
    assert seq.skipped.count == 1
    seq2 = open_sequence(seq_root)
    assert [f.index for f in seq2.frames(decode=True)] == [0, 2, 3, 4, 5] and seq2.skipped.count == 1
    assert all(0 in f.images for f in seq2.frames(decode=True))


def test_empty_image_file(seq_root):
    imgs = sorted((seq_root / "mav0" / "cam0" / "data").iterdir())
    imgs[0].write_bytes(b"")
    seq = open_sequence(seq_root)  # the size check at open cannot read it: the frame is skipped later
    assert [f.index for f in seq.frames()] == [1, 2, 3, 4, 5] and seq.skipped.frames[0].reason == "empty file"


def test_image_size_differs_from_calibration(seq_root):
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text().replace("resolution: [64, 48]", "resolution: [752, 480]"))
    e = raises(seq_root, r"image is 64x48 but the calibration of cam0 says 752x480")
    assert e.file.endswith(".png")


def test_image_size_differs_later_is_skipped_like_a_corrupt_one(seq_root, caplog):
    import cv2

    from vio.io.asl import load_checked_image
    from vio.io.sequence_base import SkipReport

    imgs = sorted((seq_root / "mav0" / "cam0" / "data").iterdir())
    cv2.imwrite(str(imgs[2]), np.zeros((10, 20), np.uint8))
    seq = open_sequence(seq_root)
    assert seq.scan_images() == 1  # seen without decoding (what `vio info` reports)
    assert seq.skipped.frames[0].reason == "image is 20x10 but the calibration of cam0 says 64x48"
    seq = open_sequence(seq_root)
    frames = list(seq.frames())
    assert len(frames) == seq.num_frames - 1 and seq.skipped.count == 1
    assert "image is 20x10 but the calibration of cam0 says 64x48" in caplog.text
    # a decoder that finds the wrong size (formats without a size in the header) skips it the same way
    rep = SkipReport()
    with pytest.raises(CorruptImageError, match="image is 20x10"):
        load_checked_image(str(imgs[2]), 0, 7, (64, 48), rep)
    assert rep.count == 1


def test_skip_warnings_are_limited(caplog):
    from vio.io.sequence_base import SKIP_WARNINGS, SkipReport

    rep = SkipReport()
    for i in range(3 * SKIP_WARNINGS):
        rep.add(i * 1000, 0, f"img{i}.png", "truncated PNG")
    assert rep.count == 3 * SKIP_WARNINGS
    assert caplog.text.count("skipping frame") == SKIP_WARNINGS
    assert caplog.text.count("counted, not logged") == 1


# -- calibration ------------------------------------------------------------------------------
def test_unknown_camera_model(seq_root):
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text().replace("camera_model: pinhole", "camera_model: orthographic"))
    e = raises(seq_root, r"field 'camera_model': unknown camera model 'orthographic'")
    assert e.file == str(y)


def test_unknown_distortion_model(seq_root):
    y = seq_root / "mav0" / "cam1" / "sensor.yaml"
    y.write_text(y.read_text().replace("distortion_model: radial-tangential", "distortion_model: fov"))
    e = raises(seq_root, r"field 'distortion_model': unknown distortion model 'fov'")
    assert e.file == str(y)


def test_wrong_distortion_count(seq_root):
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    t = y.read_text()
    i = t.index("distortion_coefficients:")
    y.write_text(t[:i] + "distortion_coefficients: [0.1, 0.2]\n")
    raises(seq_root, r"field 'distortion_coefficients': radial-tangential distortion needs 4")


def test_malformed_yaml(seq_root):
    y = seq_root / "mav0" / "imu0" / "sensor.yaml"
    y.write_text(y.read_text() + "rate_hz: [200\nfoo: }\n")
    e = raises(seq_root, "malformed YAML")
    assert e.file == str(y) and e.line is not None


def test_yaml_not_a_mapping(seq_root):
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text("- 1\n- 2\n")
    raises(seq_root, "expected a YAML mapping")


@pytest.mark.parametrize("data, pattern", [
    ("[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]", "rotation block is not a rotation"),
    ("[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1]", r"last row .* must be \[0, 0, 0, 1\]"),
    ("[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]", "expected 16 numbers, found 12"),
    ("[1, 0, 0, x, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]", "expected a number, found 'x'"),
])
def test_bad_transform(seq_root, data, pattern):
    import re

    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    t = re.sub(r"data: \[[^\]]*\]", "data: " + data, y.read_text(), count=1)
    y.write_text(t)
    raises(seq_root, rf"field 'T_BS': {pattern}")


def test_missing_yaml_field(seq_root):
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text("\n".join(ln for ln in y.read_text().splitlines() if not ln.startswith("intrinsics")))
    e = raises(seq_root, r"field 'intrinsics': missing field")
    assert e.field == "intrinsics"


def test_unknown_option(seq_root):
    raises(seq_root, "unknown option", colour=True)


def test_unknown_sequence_type(tmp_path):
    p = tmp_path / "x.zip"
    p.write_bytes(b"PK")
    raises(p, "unknown sequence type")


# -- bags ---------------------------------------------------------------------------------------
def test_corrupt_bag_file(tmp_path):
    p = tmp_path / "x.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    e = raises(p, "cannot open bag")
    assert e.file == str(p)
    q = tmp_path / "y.mcap"
    q.write_bytes(b"garbage")
    raises(q, "cannot open bag")


def test_bag_without_imu_or_images(tmp_path):
    from conftest import shared_path

    bag = shared_path("eval", "evo", "ROS_example.bag")  # poses only
    raises(bag, r"field 'imu_topic': no sensor_msgs/Imu topic", require_calib=False)


def test_bag_without_calibration(tmp_path, seq_root):
    from vio.io.bag import write_bag

    bag = write_bag(open_sequence(seq_root), tmp_path / "x.bag")
    raises(bag, "no calibration for this bag")
    assert open_sequence(bag, require_calib=False).calib is None
    raises(bag, r"camera 0: no image topic '/nope'", image_topics={0: "/nope"}, require_calib=False)
    raises(bag, r"IMU topic '/cam0/image_raw' not in the bag or not sensor_msgs/Imu",
           imu_topic="/cam0/image_raw", require_calib=False)
    y = seq_root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text().replace("resolution: [64, 48]", "resolution: [640, 480]"))
    raises(bag, r"images on /cam0/image_raw are 64x48 but the calibration of cam0 says 640x480", calib=seq_root)


def test_damaged_bag(tmp_path, seq_root):
    from vio.io.bag import write_bag

    bag = write_bag(open_sequence(seq_root), tmp_path / "x.bag")
    data = bytearray(bag.read_bytes())
    (tmp_path / "trunc.bag").write_bytes(bytes(data[: len(data) // 2]))  # recording killed: no index
    raises(tmp_path / "trunc.bag", "cannot open bag", calib=seq_root)
    mid = len(data) // 2
    data[mid:mid + 2000] = bytes(2000)  # damaged chunk
    (tmp_path / "mid.bag").write_bytes(bytes(data))
    raises(tmp_path / "mid.bag", "damaged bag: cannot read message", calib=seq_root)


def test_cli_info_check_reports_skipped(seq_root, capsys, caplog):
    from vio.cli import main

    imgs = sorted((seq_root / "mav0" / "cam0" / "data").iterdir())
    imgs[4].write_bytes(imgs[4].read_bytes()[:100])
    with caplog.at_level(logging.WARNING):
        assert main(["info", str(seq_root), "--check"]) == 0
    out = capsys.readouterr().out
    assert "skipped frames: 1 (first t=" in out and "truncated PNG" in out
    assert "1 frame(s) skipped in this pass" in caplog.text


def test_imu_duplicates_drop_option(seq_root, caplog):
    p = imu_csv(seq_root)
    lines = p.read_text().splitlines()
    lines.insert(5, lines[4])  # an exact repeat of line 5 as line 6
    p.write_text("\n".join(lines) + "\n")
    raises(seq_root, r"line 6, field 'timestamp': duplicate timestamp")
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(seq_root, imu_duplicates="drop")
    assert "dropped 1 IMU sample(s) with a repeated timestamp (first line 6)" in caplog.text
    assert np.all(np.diff(seq.imu.t_ns) > 0)
    raises(seq_root, "imu_duplicates must be", imu_duplicates="maybe")


def test_bag_imu_out_of_order(tmp_path, seq_root):
    """An IMU stamp that goes backwards (the bag reader returns recording order, here = stamp order, so it
    shows as a repeated stamp): InputError naming the topic."""
    from vio.io.bag import write_bag

    seq = open_sequence(seq_root)
    seq.imu.t_ns[5] = seq.imu.t_ns[3]
    with pytest.raises(InputError, match=r"\[/imu0\], field 'timestamp': (duplicate|non-monotonic) timestamp"):
        open_sequence(write_bag(seq, tmp_path / "x.bag"), calib=seq_root)
