"""The external track file: round trip (pixels and normalised), ages, and bad input naming file/line/field."""

from __future__ import annotations

import numpy as np
import pytest

from vio.calib import euroc_calibration
from vio.errors import InputError
from vio.io.tracks import HEADER_NORMALIZED, HEADER_PIXELS, TrackWriter, read_tracks, write_tracks
from vio.types import CameraTracks, FrameTracks


def make_frames(calib, n_frames=5, seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    ids = np.arange(30)
    for k in range(n_frames):
        ids = np.unique(np.concatenate([ids[rng.random(len(ids)) > 0.2], np.arange(30 + 10 * k, 35 + 10 * k)]))
        cams = {}
        for cam_id in (0, 1):
            sel = ids if cam_id == 0 else ids[rng.random(len(ids)) > 0.3]
            cam = calib.cameras[cam_id]
            uv = rng.uniform([5, 5], [cam.width - 6, cam.height - 6], (len(sel), 2))
            cams[cam_id] = CameraTracks(cam_id, sel.astype(np.int64), uv, cam.pixel_to_normalized(uv))
        frames.append(FrameTracks(1_000_000_000 + k * 50_000_000, cams, k))
    return frames


@pytest.mark.parametrize("normalized", [False, True])
def test_round_trip(tmp_path, normalized):
    calib = euroc_calibration(True)
    frames = make_frames(calib)
    path = tmp_path / "tracks.csv"
    rows = write_tracks(path, frames, normalized=normalized)
    assert rows == sum(len(c) for f in frames for c in f.cameras.values())
    assert path.read_text().splitlines()[0] == (HEADER_NORMALIZED if normalized else HEADER_PIXELS)
    back = read_tracks(path, calib, normalized=normalized)
    assert len(back) == len(frames)
    seen: dict[int, int] = {}
    for f, g in zip(frames, back):
        assert g.t_ns == f.t_ns and set(g.cameras) == set(f.cameras)
        for i in np.unique(np.concatenate([c.ids for c in f.cameras.values()])).tolist():
            seen[i] = seen.get(i, 0) + 1
        for k, c in f.cameras.items():
            d = g.cameras[k]
            np.testing.assert_array_equal(d.ids, c.ids)
            np.testing.assert_allclose(d.uv, c.uv, atol=1e-4 if not normalized else 1e-6)
            np.testing.assert_allclose(d.xy, c.xy, atol=1e-9 if normalized else 1e-6)  # 1e-4 px rounding
            np.testing.assert_array_equal(d.ages, [seen[i] for i in c.ids.tolist()])


def test_incremental_writer_and_tracker_output(tmp_path):
    calib = euroc_calibration(False)
    frames = make_frames(euroc_calibration(True), 3)
    mono = [FrameTracks(f.t_ns, {0: f.cameras[0]}, f.frame_index) for f in frames]
    path = tmp_path / "t.csv"
    with TrackWriter(path) as w:
        for f in mono:
            w.write(f)
            w.flush()
        with pytest.raises(InputError, match="before the previous"):
            w.write(mono[0])
    assert len(read_tracks(path, calib)) == 3


def write(tmp_path, text):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    return p


@pytest.mark.parametrize("body, line, field, match", [
    ("1000,0,1,10.0\n", 2, None, "expected 5"),
    ("1000.5,0,1,10.0,20.0\n", 2, "timestamp", "integer"),
    ("1000,cam0,1,10.0,20.0\n", 2, "cam_id", "integer"),
    ("1000,3,1,10.0,20.0\n", 2, "cam_id", "not in the calibration"),
    ("1000,0,-4,10.0,20.0\n", 2, "feature_id", ">= 0"),
    ("1000,0,1,nan,20.0\n", 2, "u", "finite"),
    ("1000,0,1,10.0,abc\n", 2, "v", "finite"),
    ("1000,0,1,10.0,20.0\n900,0,2,10.0,20.0\n", 3, "timestamp", "time order"),
    ("1000,0,1,10.0,20.0\n1000,0,1,11.0,20.0\n", 3, "feature_id", "twice"),
    ("1000,0,1,10.0,20.0\n1000,0,2,900.0,20.0\n", 3, "u", "outside"),
])
def test_bad_input_names_file_line_field(tmp_path, body, line, field, match):
    p = write(tmp_path, HEADER_PIXELS + "\n" + body)
    with pytest.raises(InputError, match=match) as e:
        read_tracks(p, euroc_calibration(False))
    assert e.value.file == str(p) and e.value.line == line and e.value.field == field


def test_wrong_form_and_missing_file(tmp_path):
    calib = euroc_calibration(False)
    p = write(tmp_path, HEADER_NORMALIZED + "\n1000,0,1,0.1,0.2\n")
    with pytest.raises(InputError, match="normalized=True") as e:
        read_tracks(p, calib)
    assert e.value.line == 1
    assert read_tracks(p, calib, normalized=True)[0].cameras[0].uv.shape == (1, 2)
    p2 = write(tmp_path, HEADER_PIXELS + "\n1000,0,1,10,20\n")
    with pytest.raises(InputError, match="normalized=False"):
        read_tracks(p2, calib, normalized=True)
    with pytest.raises(InputError, match="not found"):
        read_tracks(tmp_path / "nope.csv", calib)
    for empty in ("", HEADER_PIXELS + "\n", "\n# just a comment\n"):
        with pytest.raises(InputError, match="no observations") as e:
            read_tracks(write(tmp_path, empty), calib)
        assert e.value.file is not None
    # no header, blank lines and comments between rows are fine
    frames = read_tracks(write(tmp_path, "1000,0,1,10,20\n\n# note\n2000,0,1,11,20\n"), calib)
    assert [f.cameras[0].ages.tolist() for f in frames] == [[1], [2]]


@pytest.mark.parametrize("last, kept", [
    ("2000,0,1,11.0000,20.0000", True),    # complete, only the line end is missing
    ("2000,0,1,11.0000,20.00", False),     # cut in v: fewer decimals than the row before
    ("2000,0,1,11.00", False),             # cut in u: 4 values
    ("2000,0,", False),                    # cut in the ids
    ("20", False),                         # cut in the timestamp
])
def test_last_line_cut_mid_line_is_dropped_with_a_warning(tmp_path, caplog, last, kept):
    calib = euroc_calibration(False)
    p = write(tmp_path, HEADER_PIXELS + "\n1000,0,1,10.0000,20.0000\n1000,0,2,30.0000,40.0000\n" + last)
    frames = read_tracks(p, calib)
    assert len(frames) == (2 if kept else 1)
    assert ("cut" in caplog.text) == (not kept)
    if not kept:
        assert "last line 4 is cut" in caplog.text and str(p) in caplog.text


def test_a_bad_line_with_a_line_end_is_still_an_error(tmp_path):
    p = write(tmp_path, HEADER_PIXELS + "\n1000,0,1,10.0000,20.0000\n2000,0,1,11.00\n")
    with pytest.raises(InputError, match="expected 5") as e:
        read_tracks(p, euroc_calibration(False))
    assert e.value.line == 3


def test_check_track_times(tmp_path, caplog):
    from vio.io.tracks import check_track_times

    p = write(tmp_path, HEADER_PIXELS + "\n1000,0,1,10,20\n2000,0,1,11,20\n")
    assert check_track_times(p, np.array([1000, 2000, 3000])) == 2
    assert "only" not in caplog.text
    assert check_track_times(p, np.array([1000, 1500, 1700, 3000])) == 1
    assert "only 1 of the sequence's 4 frames have tracks" in caplog.text
    with pytest.raises(InputError, match="another sequence") as e:
        check_track_times(p, np.array([5, 6]))
    assert e.value.field == "timestamp"
    assert check_track_times(write(tmp_path, "1000.5,0,1,10,20\n"), np.array([1000])) == -1  # read_tracks reports


def _same_frames(a: list[FrameTracks], b: list[FrameTracks]) -> None:
    assert len(a) == len(b)
    for f, g in zip(a, b):
        assert (f.t_ns, f.frame_index, list(f.cameras)) == (g.t_ns, g.frame_index, list(g.cameras))
        for k, c in f.cameras.items():
            d = g.cameras[k]
            for name in ("ids", "uv", "xy", "ages"):
                x, y = getattr(c, name), getattr(d, name)
                assert x.dtype == y.dtype and x.shape == y.shape
                np.testing.assert_array_equal(x.view(np.int64), y.view(np.int64))   # to the bit


@pytest.mark.parametrize("normalized", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_plain_files_are_parsed_in_one_pass_to_the_same_frames(tmp_path, normalized, seed):
    """A file as TrackWriter writes it takes the vectorised parser; the result is the line-by-line one's."""
    from vio.io import tracks

    calib = euroc_calibration(True)
    frames = make_frames(calib, n_frames=12, seed=seed)
    if seed == 3:   # frames with a single camera, or none, ids in any order, negative zero
        frames[2] = FrameTracks(frames[2].t_ns, {1: frames[2].cameras[1]}, 2)
        frames[5] = FrameTracks(frames[5].t_ns, {}, 5)
        c = frames[7].cameras[0]
        frames[7].cameras[0] = CameraTracks(0, c.ids[::-1].copy(), c.uv[::-1].copy(), c.xy[::-1].copy())
    path = tmp_path / "t.csv"
    write_tracks(path, frames, normalized=normalized)
    text = path.read_text()
    if seed == 2:
        text = text.split("\n", 1)[1]          # no header
    if seed == 3 and normalized:
        text = text.replace(",0.0000000000,", ",-0.0000000000,")
    path.write_text(text)
    assert tracks._parse_plain(path, calib, normalized) is not None
    _same_frames(read_tracks(path, calib, normalized=normalized),
                 tracks._frames(*tracks._parse_lines(path, calib, normalized)))


@pytest.mark.parametrize("text", [
    "1000,0,1,10.0,20.0\n\n2000,0,1,11.0,20.0\n",           # a blank line
    "1000,0,1,10.0,20.0\n# note\n2000,0,1,11.0,20.0\n",     # a comment between rows
    "1000,0,1,10.0,20.0\n2000,0,1,11.0,20.0",                # no line end at the end
    "1000,0,1,10.0,20.0\r\n2000,0,1,11.0,20.0\r\n",          # Windows line ends
    " 1000,0,1,10.0,20.0\n",                                 # spaces
    "1000,0,1,1e1,20.0\n",                                   # exponent
    "+1000,0,1,10.0,20.0\n",                                 # sign
    "99999999999999999999,0,1,10.0,20.0\n",                  # beyond int64
])
def test_other_files_are_read_line_by_line(tmp_path, text):
    from vio.io import tracks

    calib = euroc_calibration(False)
    p = write(tmp_path, HEADER_PIXELS + "\n" + text)
    assert tracks._parse_plain(p, calib, False) is None
    if "9999" in text:
        with pytest.raises(InputError, match="outside the range of int64") as e:
            read_tracks(p, calib)
        assert e.value.line == 2 and e.value.field == "timestamp"
    else:
        assert len(read_tracks(p, calib)) >= 1
