"""Property tests: random CSV / YAML content gives InputError or a valid result, never another exception."""

from __future__ import annotations

import os
import shutil

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from io_testutil import make_asl

from vio.calib import Calibration
from vio.errors import InputError
from vio.io.asl import read_camera_csv, read_imu_csv
from vio.io.calib import read_calibration, read_euroc_camera, read_kalibr_camchain
from vio.io.sequence import open_sequence

#: Examples per test; raise it for a deeper local run (VIO_FUZZ_EXAMPLES=2000 pytest tests/test_io_property.py).
N = int(os.environ.get("VIO_FUZZ_EXAMPLES", "80"))
SETTINGS = settings(max_examples=N, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

_tokens = st.one_of(
    st.integers(min_value=-(2**64), max_value=2**64).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", " ", "nan", "inf", "-inf", "1e400", "abc", "#", "%", "0x10", "1_0", "１", "1,5", "\t"]),
    st.text(max_size=6),
)
_line = st.lists(_tokens, min_size=0, max_size=9).map(",".join)
_csv = st.one_of(st.lists(_line, max_size=12).map("\n".join), st.text(max_size=200),
                 st.binary(max_size=100).map(lambda b: b.decode("latin-1")))


def _valid_imu_line(t: int) -> str:
    return f"{t},0.1,0.2,0.3,9.8,0.1,-0.1"


@SETTINGS
@given(body=_csv, prefix=st.integers(0, 4))
def test_imu_csv_random(tmp_path, body, prefix):
    p = tmp_path / "imu.csv"
    lines = ["#timestamp,wx,wy,wz,ax,ay,az"] + [_valid_imu_line(1000 + 5 * i) for i in range(prefix)] + [body]
    p.write_bytes("\n".join(lines).encode("utf-8", errors="replace"))
    try:
        imu, gaps = read_imu_csv(p)
    except InputError as e:
        assert str(p) in str(e)
        return
    assert len(imu) > 0 and imu.t_ns.dtype == np.int64 and imu.gyro.shape == (len(imu), 3)
    assert np.all(np.isfinite(imu.gyro)) and np.all(np.isfinite(imu.accel)) and np.all(np.diff(imu.t_ns) > 0)


@SETTINGS
@given(body=_csv)
def test_camera_csv_random(tmp_path, body):
    p = tmp_path / "data.csv"
    p.write_bytes(("#timestamp [ns],filename\n" + body).encode("utf-8", errors="replace"))
    try:
        t, names, lines = read_camera_csv(p)
    except InputError as e:
        assert str(p) in str(e)
        return
    assert len(t) == len(names) == len(lines) > 0 and np.all(np.diff(t) > 0) and all(names)


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=8),
                     st.sampled_from(["pinhole", "radtan", "equidistant", "radial-tangential", "none", "omni"]))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=17),
                                                         st.dictionaries(st.text(max_size=5), inner, max_size=4)),
                       max_leaves=40)
_keys = st.sampled_from(["sensor_type", "T_BS", "rate_hz", "resolution", "camera_model", "intrinsics",
                         "distortion_model", "distortion_coefficients", "cols", "rows", "data"])


@SETTINGS
@given(overrides=st.dictionaries(_keys, _values, max_size=4), drop=st.sets(_keys, max_size=3))
def test_euroc_camera_yaml_random_fields(tmp_path, overrides, drop):
    base = {"sensor_type": "camera", "T_BS": {"cols": 4, "rows": 4, "data": np.eye(4).reshape(-1).tolist()},
            "rate_hz": 20, "resolution": [64, 48], "camera_model": "pinhole", "intrinsics": [50, 50, 32, 24],
            "distortion_model": "radial-tangential", "distortion_coefficients": [0.1, 0.01, 0.0, 0.0]}
    base.update(overrides)
    for k in drop:
        base.pop(k, None)
    p = tmp_path / "sensor.yaml"
    p.write_text("%YAML:1.0\n" + yaml.safe_dump(base))
    try:
        cam, T, rate = read_euroc_camera(p)
    except InputError as e:
        assert str(p) in str(e)
        return
    assert cam.width > 0 and T.shape == (4, 4) and rate > 0 and np.all(np.isfinite(cam.intrinsics))


@SETTINGS
@given(text=st.one_of(st.text(max_size=300),
                      st.lists(st.tuples(_keys, st.text(max_size=20)), max_size=8).map(
                          lambda kv: "\n".join(f"{k}: {v}" for k, v in kv)),
                      _values.map(lambda v: yaml.safe_dump(v))))
def test_yaml_random_text(tmp_path, text):
    p = tmp_path / "camchain.yaml"
    p.write_bytes(text.encode("utf-8", errors="replace"))
    for fn in (read_calibration, read_kalibr_camchain, read_euroc_camera):
        try:
            out = fn(p)
        except InputError as e:
            assert str(p) in str(e)
            continue
        assert isinstance(out, (Calibration, tuple))


@settings(max_examples=max(N // 4, 10), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["imu0/data.csv", "cam0/data.csv", "cam1/sensor.yaml", "imu0/sensor.yaml",
                              "state_groundtruth_estimate0/data.csv"]),
       body=st.one_of(_csv, _values.map(lambda v: yaml.safe_dump(v))))
def test_open_sequence_with_one_random_file(tmp_path_factory, which, body):
    root = tmp_path_factory.mktemp("seq") / "s"
    make_asl(root, n_frames=3)
    (root / "mav0" / which).write_bytes(body.encode("utf-8", errors="replace"))
    try:
        seq = open_sequence(root)
    except InputError:
        shutil.rmtree(root)
        return
    assert seq.num_frames >= 0 and len(seq.imu) > 0
    for f in seq.frames():
        for k in f.loaders:
            f.image(k)
    shutil.rmtree(root)


@settings(max_examples=max(N // 2, 10), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["x.bag", "x.mcap"]), cuts=st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=1,
                                                                                                     max_size=64)),
                                                               min_size=1, max_size=3), truncate=st.floats(0.0, 1.0))
def test_damaged_bag_bytes(tmp_path_factory, kind, cuts, truncate):
    """A valid bag with random bytes overwritten (and maybe truncated): InputError or a valid sequence."""
    from vio.io.bag import write_bag

    d = tmp_path_factory.mktemp("bag")
    root = make_asl(d / "s", n_frames=2)
    bag = write_bag(open_sequence(root), d / kind, storage="ros1" if kind.endswith(".bag") else "mcap")
    f = bag if bag.is_file() else next(bag.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    for pos, b in cuts:
        i = int(pos * (len(data) - 1))
        data[i:i + len(b)] = b
    if truncate < 0.3:
        data = data[: int(len(data) * (0.5 + truncate))]
    f.write_bytes(bytes(data))
    try:
        seq = open_sequence(f, calib=root)
        for fr in seq.frames():
            for k in fr.loaders:
                try:
                    fr.image(k)
                except InputError:
                    pass
    except InputError:
        pass
    finally:
        shutil.rmtree(d)
