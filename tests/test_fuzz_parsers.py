"""Fuzzing of the text parsers that ``test_io_property.py`` does not cover: any input gives a parsed result
or a :class:`vio.errors.VioError` naming the file, never another exception.

Covered here: TUM / ASL (EuRoC) / KITTI trajectories and the format detection, external track files, query
time files (``vio traj --times``), covariance.csv, the aiding CSVs (GNSS, UWB, anchors), Kalibr camchain and
imu.yaml with structured random fields, and configuration YAML through ``load_config`` / ``from_dict``
(random keys of the real sections with random values). ``test_io_property.py`` has the IMU and camera CSVs,
EuRoC sensor.yaml, unstructured YAML, one random file in a sequence and damaged bags.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vio.calib import Calibration, euroc_calibration
from vio.errors import VioError

#: Examples per test; raise it for a deeper local run (VIO_FUZZ_EXAMPLES=2000 pytest tests/test_fuzz_parsers.py).
N = int(os.environ.get("VIO_FUZZ_EXAMPLES", "80"))
SETTINGS = settings(max_examples=N, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
#: For the slower properties (each example builds a whole configuration or calibration).
FEWER = settings(SETTINGS, max_examples=max(N // 2, 10))

_tokens = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", " ", "nan", "inf", "-inf", "1e400", "1e-400", "abc", "#", "%", "0x10", "1_0", "１",
                     "1.5e9", "-0", "\t", "1403715273.262142976", "1403715273262142976", "0.0", "1.0"]),
    st.text(max_size=6),
)


def _line(sep: str) -> st.SearchStrategy[str]:
    return st.lists(_tokens, min_size=0, max_size=13).map(sep.join)


_lines = st.one_of(st.lists(st.one_of(_line(","), _line(" ")), max_size=10).map("\n".join),
                   st.text(max_size=200), st.binary(max_size=120).map(lambda b: b.decode("latin-1")))


def _write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8", errors="replace"))
    return p


def _names_file(e: VioError, p) -> None:
    assert str(p) in str(e), f"the message names the file: {e}"


# -- trajectories -------------------------------------------------------------------------------------------
_TUM_OK = ["1403715273.262142976 0.1 0.2 0.3 0 0 0 1", "1403715273.312142976 0.2 0.2 0.3 0 0 0.1 0.995"]
_ASL_OK = ["1403715273262142976,0.1,0.2,0.3,1,0,0,0", "1403715273312142976,0.2,0.2,0.3,0.995,0,0,0.1"]
_KITTI_OK = ["1 0 0 0.1 0 1 0 0.2 0 0 1 0.3", "1 0 0 0.2 0 1 0 0.2 0 0 1 0.3"]


def _check_trajectory(traj) -> None:
    n = len(traj)
    assert n >= 1 and traj.t_ns.dtype == np.int64 and traj.positions_xyz.shape == (n, 3)
    assert np.all(np.isfinite(traj.positions_xyz)) and np.all(np.isfinite(traj.quat_xyzw))
    from vio.trajectory import QUAT_NORM_TOLERANCE

    # kept as written, within the reader's tolerance
    assert np.all(np.abs(np.linalg.norm(traj.quat_xyzw, axis=1) - 1.0) <= QUAT_NORM_TOLERANCE)


@SETTINGS
@given(fmt=st.sampled_from(["tum", "asl", "kitti", "auto"]), prefix=st.integers(0, 2), body=_lines,
       duplicates=st.sampled_from(["error", "drop", "keep"]))
def test_trajectory_random(tmp_path, fmt, prefix, body, duplicates):
    from vio.trajectory import read_trajectory

    ok = {"tum": _TUM_OK, "asl": _ASL_OK, "kitti": _KITTI_OK, "auto": _TUM_OK}[fmt][:prefix]
    header = {"asl": ["#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z"], "tum": ["# t x y z qx qy qz qw"]}.get(fmt, [])
    p = _write(tmp_path, "traj.txt" if fmt != "asl" else "data.csv", "\n".join(header + ok + [body]))
    try:
        traj = read_trajectory(p, fmt, duplicates) if fmt != "kitti" else read_trajectory(p, fmt)
    except VioError as e:
        _names_file(e, p)
        return
    _check_trajectory(traj)
    if duplicates == "error":
        assert np.all(np.diff(traj.t_ns) > 0)


# -- external tracks ------------------------------------------------------------------------------------------
_CALIB = euroc_calibration(False)
_track_rows = st.lists(st.tuples(st.integers(0, 5), st.sampled_from([0, 1, 2, -1]), st.integers(-2, 50),
                                 st.one_of(st.floats(-10, 800), st.sampled_from([math.nan, math.inf])),
                                 st.one_of(st.floats(-10, 500), st.just(math.nan))), max_size=30)


@SETTINGS
@given(rows=_track_rows, junk=st.one_of(st.just(""), _lines), normalized=st.booleans(),
       header=st.sampled_from(["#timestamp [ns],cam_id,feature_id,u,v", "#timestamp [ns],cam_id,feature_id,x,y",
                               "#t,c", ""]),
       end=st.sampled_from(["\n", ""]), cut=st.integers(0, 20))
def test_tracks_random(tmp_path, rows, junk, normalized, header, end, cut):
    from vio.io.tracks import check_track_times, read_tracks

    scale = 1e-3 if normalized else 1.0
    body = [f"{1000 + 50 * t},{c},{f},{u * scale:.4f},{v * scale:.4f}" for t, c, f, u, v in rows]
    text = "\n".join([header] + body + ([junk] if junk else [])) + end
    if cut and end == "":
        text = text[:-cut]  # a writer interrupted mid-line
    p = _write(tmp_path, "tracks.csv", text)
    try:
        check_track_times(p, np.array([1000 + 50 * k for k in range(6)], dtype=np.int64))
    except VioError as e:
        _names_file(e, p)
    try:
        frames = read_tracks(p, _CALIB, normalized=normalized)
    except VioError as e:
        _names_file(e, p)
        return
    assert frames and all(np.diff([f.t_ns for f in frames]) > 0)
    for f in frames:
        for k, ct in f.cameras.items():
            assert k in _CALIB.cameras and ct.uv.shape == ct.xy.shape == (len(ct.ids), 2)
            assert np.all(np.isfinite(ct.uv)) and np.all(np.isfinite(ct.xy)) and np.all(ct.ids >= 0)
            assert len(set(ct.ids.tolist())) == len(ct.ids) and np.all(ct.ages >= 1)


@pytest.mark.parametrize("tail", ["\x1f\U000c81ce\U000d94f2øWEó\xa0", "1300,0,3,1.0,2.0é"])
def test_non_ascii_numbers_are_an_error_not_a_crash(tmp_path, tail):
    """numpy's number parser (2.x) can kill the process on characters beyond ASCII (found by the fuzzing above):
    track and IMU files with them give an error that names the file."""
    from vio.io.asl import read_imu_csv
    from vio.io.tracks import check_track_times, read_tracks

    p = _write(tmp_path, "tracks.csv", "#t,c\n1200,0,22,1.0,2.0\n1050,2,19,3.0,0.3985\n" + tail)
    assert check_track_times(p, np.array([1050, 1200], dtype=np.int64)) == -1
    with pytest.raises(VioError) as e:
        read_tracks(p, _CALIB, normalized=False)
    _names_file(e.value, p)
    imu = _write(tmp_path, "data.csv", "#t,wx,wy,wz,ax,ay,az\n1000,0,0,0,0,0,9.8\n" + tail + ",0,0,0,0,0\n")
    with pytest.raises(VioError) as e:
        read_imu_csv(imu)
    _names_file(e.value, imu)


# -- query times, covariance.csv, aiding --------------------------------------------------------------------
@SETTINGS
@given(body=_lines)
def test_query_times_random(tmp_path, body):
    from vio.cli.cmd_traj import read_times

    p = _write(tmp_path, "times.txt", body)
    try:
        t = read_times(p)
    except VioError as e:
        _names_file(e, p)
        return
    assert t.dtype == np.int64 and len(t) > 0 and np.all(np.diff(t) >= 0)


@SETTINGS
@given(rows=st.lists(st.lists(_tokens, min_size=20, max_size=23).map(",".join), max_size=4),
       valid=st.integers(0, 2))
def test_covariance_csv_random(tmp_path, rows, valid):
    from vio.trajectory import covariance_line, read_covariance_csv

    ok = [covariance_line(1000 + i, np.eye(6) * 0.01) for i in range(valid)]
    p = _write(tmp_path, "covariance.csv", "\n".join(["#timestamp [ns],c_00"] + ok + rows))
    try:
        t, cov = read_covariance_csv(p)
    except VioError as e:
        _names_file(e, p)
        return
    assert t.dtype == np.int64 and cov.shape == (len(t), 6, 6)
    assert np.allclose(cov, np.swapaxes(cov, 1, 2), equal_nan=True)


@SETTINGS
@given(which=st.sampled_from(["gnss", "uwb", "anchors"]), body=_lines, valid=st.integers(0, 2))
def test_aiding_csv_random(tmp_path, which, body, valid):
    from vio.io.aiding import read_anchors_csv, read_gnss_csv, read_uwb_csv

    good = {"gnss": [f"{1000 + i},{1000 + i},1.0,2.0,3.0,0.5,0.5,1.0" for i in range(valid)],
            "uwb": [f"{1000 + i},{1000 + i},0,3.5,0.1" for i in range(valid)],
            "anchors": [f"{i},1.0,2.0,3.0" for i in range(valid)]}[which]
    p = _write(tmp_path, f"{which}.csv", "\n".join(["# header"] + good + [body]))
    fn = {"gnss": read_gnss_csv, "uwb": read_uwb_csv, "anchors": read_anchors_csv}[which]
    try:
        out = fn(p)
    except VioError as e:
        _names_file(e, p)
        return
    assert isinstance(out, (list, dict))


# -- Kalibr camchain and imu.yaml, structured ---------------------------------------------------------------
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=8),
                     st.sampled_from(["pinhole", "omni", "ds", "eucm", "radtan", "equidistant", "none", "fov"]))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=17),
                                                         st.dictionaries(st.text(max_size=5), inner, max_size=4)),
                       max_leaves=40)
_cam_keys = st.sampled_from(["camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution",
                             "T_cam_imu", "T_cn_cnm1", "timeshift_cam_imu", "rostopic", "cam_overlaps"])
_imu_keys = st.sampled_from(["accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                             "gyroscope_random_walk", "update_rate", "rate_hz", "T_i_b", "rostopic"])


def _camchain() -> dict:
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.0]
    cam = {"camera_model": "pinhole", "intrinsics": [458.6, 457.3, 367.2, 248.4], "distortion_model": "radtan",
           "distortion_coeffs": [-0.28, 0.07, 0.0002, 0.00002], "resolution": [752, 480],
           "T_cam_imu": np.eye(4).tolist(), "timeshift_cam_imu": 0.001}
    return {"cam0": dict(cam), "cam1": {**cam, "T_cn_cnm1": T.tolist(), "T_cam_imu": None}}


@FEWER
@given(cam=st.sampled_from(["cam0", "cam1", "cam7"]), overrides=st.dictionaries(_cam_keys, _values, max_size=3),
       drop=st.sets(_cam_keys, max_size=3), imu=st.dictionaries(_imu_keys, _values, max_size=3),
       imu_nested=st.booleans())
def test_kalibr_camchain_random_fields(tmp_path, cam, overrides, drop, imu, imu_nested):
    from vio.io.calib import read_calibration, read_kalibr_camchain

    d = _camchain()
    del d["cam1"]["T_cam_imu"]
    d.setdefault(cam, {}).update(overrides)
    for k in drop:
        d[cam].pop(k, None)
    p = _write(tmp_path, "camchain-imucam.yaml", yaml.safe_dump(d))
    imu_d = {"accelerometer_noise_density": 2e-3, "accelerometer_random_walk": 3e-3,
             "gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 1.9e-5, "update_rate": 200.0, **imu}
    q = _write(tmp_path, "imu.yaml", yaml.safe_dump({"imu0": imu_d} if imu_nested else imu_d))
    for call in (lambda: read_kalibr_camchain(p, q), lambda: read_calibration(p)):
        try:
            c = call()
        except VioError as e:
            assert str(p) in str(e) or str(q) in str(e), e
            continue
        assert isinstance(c, Calibration) and c.cam_ids
        for k in c.cam_ids:
            assert c.T_IC[k].shape == (4, 4) and np.all(np.isfinite(c.T_IC[k]))
            assert c.cameras[k].width > 0 and c.cameras[k].height > 0


# -- configuration --------------------------------------------------------------------------------------------
def _section_fields() -> dict[str, list[str]]:
    from vio.config import SECTIONS, _load_sections

    secs = _load_sections()
    return {name: [f.name for f in dataclasses.fields(secs[name]) if f.init] for name in SECTIONS}


try:
    FIELDS = _section_fields()
except Exception:  # noqa: BLE001 - the back end cannot be imported: the config tests say so below
    FIELDS = {}

_config_values = st.one_of(_scalars, st.lists(_scalars, max_size=4), st.dictionaries(st.text(max_size=4), _scalars,
                                                                                     max_size=2),
                           st.sampled_from([0, 1, -1, 3, 0.5, -3, 1e9, "auto", "mono", "stereo", "yes", [], {}]))


@st.composite
def _config_dicts(draw, sections_are_mappings: bool = True):
    d: dict = {}
    for name in draw(st.sets(st.sampled_from(sorted(FIELDS) + ["bogus"]), max_size=3)):
        keys = FIELDS.get(name, ["x"]) + ["no_such_key"]
        section = st.dictionaries(st.sampled_from(keys), _config_values, max_size=3)
        d[name] = draw(section if sections_are_mappings else st.one_of(section, _config_values))
    if draw(st.booleans()):
        d["preset"] = draw(st.one_of(st.sampled_from(["sim", "euroc-mono", "euroc-stereo", "tumvi-stereo", "x"]),
                                     _scalars))
    return d


@FEWER
@given(data=st.one_of(_config_dicts(), _values))
def test_config_from_dict_random(data):
    if not FIELDS:
        pytest.fail("the configuration sections cannot be imported")
    from vio.config import VioConfig, from_dict

    try:
        cfg = from_dict(data, source="fuzz.yaml")
    except VioError:  # (that every message names the file and section is a case of test_cli_bad_input)
        return
    assert isinstance(cfg, VioConfig)
    assert from_dict(yaml.safe_load(cfg.to_yaml())).to_dict() == cfg.to_dict()  # what it shows, it reads back


@FEWER
@given(data=_config_dicts(sections_are_mappings=False))
def test_config_section_that_is_not_a_mapping(data):
    from vio.config import from_dict

    try:
        from_dict(data, source="fuzz.yaml")
    except VioError:
        pass


@FEWER
@given(text=st.one_of(_config_dicts().map(lambda d: yaml.safe_dump(d, allow_unicode=True)), st.text(max_size=200),
                      st.sampled_from(["pipeline: [1, 2\n", "---\n...\n", "pipeline: !!python/object:os.system x\n",
                                       "&a [*a]\n", "\t- x\n"])))
def test_load_config_random_text(tmp_path, text):
    from vio.config import load_config

    p = _write(tmp_path, "config.yaml", text)
    try:
        load_config(p)
    except VioError:
        pass
