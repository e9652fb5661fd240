"""Aiding streams: simulated noise/outliers/dropouts/latency statistics, CSV round trip beside imu0, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from vio.errors import ConfigError, InputError
from vio.geometry import quat_to_rot, rot_to_quat, so3_exp
from vio.io.aiding import (
    AidingData,
    PositionFix,
    RangeMeasurement,
    by_arrival,
    read_aiding,
    read_anchors_csv,
    read_gnss_csv,
    read_uwb_csv,
    write_aiding,
)
from vio.sim.aiding import (
    GnssSimOptions,
    UwbSimOptions,
    default_anchors,
    simulate_aiding,
    simulate_gnss,
    simulate_ranges,
)
from vio.trajectory import Trajectory

T0 = 1_600_000_000_000_000_000


@pytest.fixture(scope="module")
def truth() -> Trajectory:
    t = np.arange(0.0, 200.0, 0.01)
    p = np.stack([5 * np.cos(0.05 * t), 5 * np.sin(0.05 * t), 1.0 + 0.2 * np.sin(0.3 * t)], -1)
    z = np.zeros_like(t)
    q = rot_to_quat(so3_exp(np.stack([0.1 * np.sin(0.2 * t), z, 0.05 * t + np.pi / 2], -1)))
    return Trajectory(T0 + np.round(t * 1e9).astype(np.int64), p, q)


def _truth_tag(truth, t_ns, lever):
    k = np.searchsorted(truth.t_ns, t_ns)
    return truth.positions_xyz[k] + quat_to_rot(truth.quat_xyzw[k]) @ np.asarray(lever)


def test_gnss_noise_outliers_dropouts_latency(truth):
    lever = (0.2, 0.0, 0.5)
    o = GnssSimOptions(rate_hz=5.0, sigma_xy=0.4, sigma_z=0.9, latency_s=0.3, latency_jitter_s=0.05, outlier_prob=0.05,
                       outlier_sigma=30.0, dropout_prob=0.1, dropouts=[(50.0, 20.0)], lever_arm=lever)
    fixes, out = simulate_gnss(truth, o, seed=1)
    n_nominal = 200 * 5
    assert 0.8 * 0.9 * n_nominal < len(fixes) < 0.92 * 0.9 * n_nominal
    t_rel = np.array([(f.t_ns - T0) * 1e-9 for f in fixes])
    assert not np.any((t_rel >= 50) & (t_rel < 70))
    assert np.all(np.diff([f.t_ns for f in fixes]) > 0)
    lat = np.array([(f.arrival - f.t_ns) * 1e-9 for f in fixes])
    assert lat.min() >= 0.3 and 0.32 < lat.mean() < 0.36           # 0.3 + E|N(0, 0.05²)| = 0.34
    err = np.array([f.p_G - _truth_tag(truth, f.t_ns, lever) for f in fixes])
    inl = err[~out]
    np.testing.assert_allclose(inl.std(axis=0), [0.4, 0.4, 0.9], rtol=0.12)
    assert np.abs(inl.mean(axis=0)).max() < 0.1
    assert 0.03 < out.mean() < 0.08 and np.linalg.norm(err[out], axis=1).mean() > 20
    np.testing.assert_allclose(fixes[0].cov, np.diag([0.16, 0.16, 0.81]))
    # deterministic for a seed
    again, _ = simulate_gnss(truth, o, seed=1)
    np.testing.assert_array_equal(again[10].p_G, fixes[10].p_G)


def test_uwb_round_robin_nlos_and_range_limit(truth):
    anchors = default_anchors(truth.positions_xyz, n=6)
    assert len({round(a[2], 3) for a in anchors.values()}) == 2       # two heights
    o = UwbSimOptions(rate_hz=20.0, sigma=0.05, outlier_prob=0.1, outlier_bias_m=(1.0, 4.0), latency_s=0.02)
    ranges, out = simulate_ranges(truth, anchors, o, seed=2)
    ids = np.array([r.anchor_id for r in ranges])
    assert set(ids) == set(anchors) and np.ptp(np.bincount(ids)) <= 2
    res = np.array([r.range_m - np.linalg.norm(_truth_tag(truth, r.t_ns, (0, 0, 0)) - anchors[r.anchor_id])
                    for r in ranges])
    assert res[~out].std() == pytest.approx(0.05, rel=0.1)
    assert np.all(res[out] > 0.8) and 0.07 < out.mean() < 0.13        # NLOS: positive bias
    assert all(r.arrival - r.t_ns == 20_000_000 for r in ranges)
    # anchors out of reach are not measured
    short, _ = simulate_ranges(truth, anchors, UwbSimOptions(rate_hz=6.0, max_range_m=6.0), seed=3)
    for r in short:
        assert np.linalg.norm(_truth_tag(truth, r.t_ns, (0, 0, 0)) - anchors[r.anchor_id]) <= 6.0 + 1e-9
    assert len(short) < 6.0 * 200


def test_bad_sim_options(truth):
    with pytest.raises(ConfigError):
        simulate_gnss(truth, GnssSimOptions(sigma_xy=0.0))
    with pytest.raises(ConfigError):
        simulate_ranges(truth, {0: np.zeros(3)}, UwbSimOptions(outlier_prob=2.0))
    with pytest.raises(ConfigError):
        default_anchors(truth.positions_xyz, n=2)


def test_round_trip_beside_imu0(truth, tmp_path):
    data = simulate_aiding(truth, GnssSimOptions(rate_hz=1.0, latency_s=0.2, lever_arm=(0.1, 0.2, 0.3)),
                           UwbSimOptions(rate_hz=5.0, lever_arm=(0.0, 0.0, 0.1)), seed=4)
    (tmp_path / "mav0" / "imu0").mkdir(parents=True)
    write_aiding(tmp_path, data)
    assert (tmp_path / "mav0" / "gnss0" / "data.csv").read_text().startswith("#timestamp [ns],p_x [m]")
    assert (tmp_path / "mav0" / "uwb0" / "anchors.csv").is_file()
    back = read_aiding(tmp_path)
    assert len(back.fixes) == len(data.fixes) and len(back.ranges) == len(data.ranges)
    for a, b in zip(data.fixes, back.fixes):
        assert a.t_ns == b.t_ns and a.arrival == b.arrival
        np.testing.assert_allclose(a.p_G, b.p_G, rtol=1e-8)
        np.testing.assert_allclose(a.cov, b.cov, rtol=1e-8)
    r0, r1 = data.ranges[7], back.ranges[7]
    assert (r0.t_ns, r0.anchor_id, r0.arrival) == (r1.t_ns, r1.anchor_id, r1.arrival)
    assert r1.range_m == pytest.approx(r0.range_m, rel=1e-8)
    np.testing.assert_allclose(back.gnss_lever_arm, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(back.uwb_lever_arm, [0.0, 0.0, 0.1])
    assert back.anchors.keys() == data.anchors.keys()
    # mav0 itself works too; a folder without aiding gives empty streams
    assert len(read_aiding(tmp_path / "mav0").fixes) == len(data.fixes)
    empty = read_aiding(tmp_path / "nothing")
    assert empty.fixes == [] and empty.ranges == []
    # arrival order merges the streams
    merged = by_arrival(back.fixes, back.ranges)
    assert len(merged) == len(back.fixes) + len(back.ranges)
    assert all(a.arrival <= b.arrival for a, b in zip(merged, merged[1:]))


GNSS_OK = "1000,1.0,2.0,3.0,0.25,0,0,0.25,0,1.0,1200"


@pytest.mark.parametrize("line, lineno, field", [
    ("1000,1.0,2.0,3.0,0.25,0,0,0.25,0,1.0", 3, None),                 # missing field
    ("1000,1.0,abc,3.0,0.25,0,0,0.25,0,1.0,1200", 3, "p_y"),
    ("1000,1.0,2.0,nan,0.25,0,0,0.25,0,1.0,1200", 3, "p_z"),
    ("10.5,1.0,2.0,3.0,0.25,0,0,0.25,0,1.0,1200", 3, "timestamp"),
    ("1000,1.0,2.0,3.0,-0.25,0,0,0.25,0,1.0,1200", 3, "cov_xx"),
    ("1000,1.0,2.0,3.0,0.25,0.9,0,0.25,0,1.0,1200", 3, "cov_xy"),   # not positive definite
    ("1000,1.0,2.0,3.0,0.25,0,0,0.25,0,1.0,900", 3, "arrival_timestamp"),
    ("999,1.0,2.0,3.0,0.25,0,0,0.25,0,1.0,1200", 3, "timestamp"),     # goes back in time
])
def test_gnss_bad_input_names_file_line_field(tmp_path, line, lineno, field):
    p = tmp_path / "data.csv"
    p.write_text("#header\n" + GNSS_OK + "\n" + line + "\n")
    with pytest.raises(InputError) as ei:
        read_gnss_csv(p)
    assert ei.value.file == str(p) and ei.value.line == lineno and ei.value.field == field


@pytest.mark.parametrize("line, field", [
    ("1000,7,5.0,0.1,1000", "anchor_id"),        # unknown anchor
    ("1000,0,-5.0,0.1,1000", "range"),
    ("1000,0,5.0,0,1000", "sigma"),
    ("1000,x,5.0,0.1,1000", "anchor_id"),
])
def test_uwb_bad_input(tmp_path, line, field):
    p = tmp_path / "data.csv"
    p.write_text("#h\n" + line + "\n")
    with pytest.raises(InputError) as ei:
        read_uwb_csv(p, {0: np.zeros(3)})
    assert ei.value.line == 2 and ei.value.field == field


def test_anchor_and_sensor_yaml_errors(tmp_path):
    a = tmp_path / "anchors.csv"
    a.write_text("#h\n0,1,2,3\n0,4,5,6\n")
    with pytest.raises(InputError) as ei:
        read_anchors_csv(a)
    assert ei.value.line == 3 and ei.value.field == "anchor_id"
    with pytest.raises(InputError, match="not found"):
        read_gnss_csv(tmp_path / "missing.csv")
    write_aiding(tmp_path, AidingData(fixes=[PositionFix(5, np.zeros(3), np.eye(3))]))
    (tmp_path / "mav0" / "gnss0" / "sensor.yaml").write_text("p_AinI: [1, 2]\n")
    with pytest.raises(InputError) as ei:
        read_aiding(tmp_path)
    assert ei.value.field == "p_AinI"
    # ranges without anchors.csv: the reader names the missing file
    write_aiding(tmp_path / "u", AidingData(ranges=[RangeMeasurement(5, 0, 1.0, 0.1)], anchors={0: np.zeros(3)}))
    (tmp_path / "u" / "mav0" / "uwb0" / "anchors.csv").unlink()
    with pytest.raises(InputError, match="anchors.csv"):
        read_aiding(tmp_path / "u")
