"""Allan deviation: known slopes, recovery of synthetic densities, the ASL reader, the real EuRoC start."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from vio.allan import allan_deviation, analyse_imu, fit_allan, octave_clusters, read_asl_imu_csv
from vio.errors import InputError, VioError
from vio.imu import ImuNoise


def test_white_noise_and_random_walk_have_the_textbook_curves(rng):
    f, n = 100.0, 200_000
    w = rng.normal(size=n)                                    # density 1/√f
    tau, adev, _ = allan_deviation(w, f, per_octave=1, full_overlap=True)
    np.testing.assert_allclose(adev[:8] * np.sqrt(tau[:8]), 1 / np.sqrt(f), rtol=0.03)
    rw = np.cumsum(rng.normal(size=n)) / np.sqrt(f)           # density K = 1: σ = √(τ/3)
    tau, adev, _ = allan_deviation(rw, f, per_octave=1)
    sel = (tau > 0.5) & (tau < 50)
    np.testing.assert_allclose(adev[sel] / np.sqrt(tau[sel] / 3), 1.0, rtol=0.15)
    slope = np.polyfit(np.log(tau[sel]), np.log(adev[sel]), 1)[0]
    assert slope == pytest.approx(0.5, abs=0.05)


def test_strided_clusters_match_full_overlap(rng):
    y = rng.normal(size=50_000)
    tau, a, _ = allan_deviation(y, 200.0)
    _, b, _ = allan_deviation(y, 200.0, full_overlap=True)
    np.testing.assert_allclose(a, b, rtol=0.08)
    np.testing.assert_array_equal(a[:4], b[:4])              # m < 16: identical (every start used)


def test_recovers_synthetic_densities_of_a_two_hour_static_recording():
    # 2 h at 200 Hz, white noise + bias random walk with known densities, discretised by ImuNoise.discrete.
    noise = ImuNoise(gyro_noise=1.7e-4, gyro_walk=2.0e-5, accel_noise=2.0e-3, accel_walk=3.0e-3, rate_hz=200.0)
    d = noise.discrete()
    n = int(2 * 3600 * noise.rate_hz)
    rng = np.random.default_rng(11)
    gyro = d["gyro_noise"] * rng.normal(size=(n, 3)) + np.cumsum(d["gyro_walk"] * rng.normal(size=(n, 3)), axis=0)
    gyro += [0.01, -0.02, 0.005]                               # constant bias: no effect on the Allan curve
    accel = d["accel_noise"] * rng.normal(size=(n, 3)) + np.cumsum(d["accel_walk"] * rng.normal(size=(n, 3)),
                                                                     axis=0)
    accel += [0.0, 0.0, 9.81]
    t_ns = np.arange(n, dtype=np.int64) * 5_000_000
    res = analyse_imu(t_ns, gyro, accel)
    assert res.rate_hz == pytest.approx(200.0)
    s = res.summary()                                          # mean of the three axes of each sensor
    for key in ("gyro_noise", "gyro_walk", "accel_noise", "accel_walk"):
        assert s[key] == pytest.approx(getattr(noise, key), rel=0.10), key
    for f in res.fits:                                         # white noise is sharp on every axis
        want = noise.gyro_noise if f in res.fits[:3] else noise.accel_noise
        assert f.white_noise == pytest.approx(want, rel=0.02)
    # the classic "slope" reading on the same curves: white noise as good, random walk rougher
    for k, key in enumerate(("gyro", "gyro", "gyro", "accel", "accel", "accel")):
        f = fit_allan(res.tau, res.adev[:, k], method="slope")
        assert f.white_noise == pytest.approx(getattr(noise, key + "_noise"), rel=0.05)
        assert f.random_walk == pytest.approx(getattr(noise, key + "_walk"), rel=0.4)


def test_asl_reader_errors(tmp_path):
    p = tmp_path / "data.csv"
    p.write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n100,0,0,0,0,0,9.8\n200,0,0,x,0,0,9.8\n")
    with pytest.raises(InputError, match=r"line 3.*field 'gyro_z'"):
        read_asl_imu_csv(p)
    p.write_text("100,0,0,0,0,0\n")
    with pytest.raises(InputError, match=r"line 1.*7 comma-separated"):
        read_asl_imu_csv(p)
    p.write_text("100,0,0,0,0,0,1\n100,0,0,0,0,0,1\n")
    with pytest.raises(InputError, match=r"line 2.*duplicate timestamp"):
        read_asl_imu_csv(p)
    p.write_text("1.5,0,0,0,0,0,1\n")
    with pytest.raises(InputError, match=r"line 1.*field 'timestamp'"):
        read_asl_imu_csv(p)
    with pytest.raises(InputError, match="file not found"):
        read_asl_imu_csv(tmp_path / "nope.csv")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no imu0/data.csv"):
        read_asl_imu_csv(tmp_path / "empty")
    p.write_text("# only a header\n")
    with pytest.raises(InputError, match="no IMU samples"):
        read_asl_imu_csv(p)
    with pytest.raises(VioError):
        octave_clusters(3)


def test_euroc_static_start_white_noise_level():
    p = shared_path("euroc", "V1_01_easy_micro", "mav0", "imu0", "data.csv")
    t, g, a = read_asl_imu_csv(p.parent.parent)               # the mav0 folder works too
    assert t.size > 20_000 and g.shape == (t.size, 3)
    sel = t < t[0] + 4_500_000_000                             # static (mean constant) until take-off at ~4.5 s
    res = analyse_imu(t[sel], g[sel], a[sel])
    s = res.summary()
    # Rotor vibration is included, so the measured level lies well above the sensor.yaml densities
    # (an order of magnitude; see docs/motion.md for the figures) but is the right kind of number.
    ref = ImuNoise()
    assert ref.gyro_noise < s["gyro_noise"] < 30 * ref.gyro_noise
    assert ref.accel_noise < s["accel_noise"] < 30 * ref.accel_noise


def test_cli_imu_allan(tmp_path, capsys):
    from vio.cli import main

    rng = np.random.default_rng(3)
    n = 20_000
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    g = 1e-3 * rng.normal(size=(n, 3))
    a = 1e-2 * rng.normal(size=(n, 3)) + [0, 0, 9.81]
    p = tmp_path / "imu0"
    p.mkdir()
    rows = "\n".join(f"{ti}," + ",".join(f"{v:.9e}" for v in (*x, *y)) for ti, x, y in zip(t, g, a))
    (p / "data.csv").write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + rows + "\n")
    png = tmp_path / "allan.png"
    assert main(["imu", "allan", str(p), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "| gyro_x |" in out and png.stat().st_size > 1000
    gyro_n = float(out.split("mean: gyro N ")[1].split()[0])
    assert gyro_n == pytest.approx(1e-3 / np.sqrt(200), rel=0.05)
    assert main(["imu", "allan", str(p), "--yaml", "--duration", "50"]) == 0
    assert "gyroscope_noise_density" in capsys.readouterr().out
    assert main(["imu", "allan", str(tmp_path / "nothing.csv")]) == 2
