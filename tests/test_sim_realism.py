"""The realistic simulator (``realism="real"``): synthesised IMU vibration matches the bundled spectrum, the
regime schedule, realistic tracks (drift increments, outlier fractions, sparse tracks), and the sequences it
writes are read back."""

from __future__ import annotations

import numpy as np
import pytest

from vio.errors import ConfigError, InputError
from vio.imu import (
    EUROC_ADIS16448,
    VibrationSpectrum,
    load_vibration_spectrum,
    measure_noise_density,
    synthesize_vibration,
    write_vibration_spectrum,
)
from vio.sim import SimConfig, TrackOptions, VibrationOptions, load_sim_config, make_sequence_in_memory, simulate
from vio.sim.realism import regime_weights
from vio.sim.simulate import simulate_imu

BANDS = [(1, 5), (5, 10), (10, 20), (20, 40), (40, 60), (60, 80), (80, 99)]


def _band_rms(freq, dens, lo, hi):
    return VibrationSpectrum(freq, {"x": dens}, 200.0).band_rms("x", lo, hi)


@pytest.mark.parametrize("regime", ["ground", "flying"])
def test_synthesised_vibration_has_the_bundled_band_powers(regime) -> None:
    spec = load_vibration_spectrum()
    assert spec.regimes == ["ground", "flying"] and spec.rate_hz == 200 and spec.freq_hz[-1] == 100
    x = synthesize_vibration(spec, 200 * 300, 200.0, np.random.default_rng(1), regime)
    f, d = measure_noise_density(x, 200.0, nperseg=1000)     # 0.2 Hz bins: no leakage across the 5 Hz step
    for lo, hi in BANDS:
        want = spec.band_rms(regime, lo, hi)
        got = _band_rms(f, d, lo, hi)
        assert np.all(np.abs(got / want - 1) < 0.08), f"{regime} {lo}-{hi} Hz: {got} vs {want}"


def test_vibration_on_top_of_white_noise_keeps_the_total_spectrum() -> None:
    """White noise at the datasheet density + ``above_floor`` vibration = the tabulated total (where it is above
    the floor), so the lecture's white noise is not counted twice."""
    spec = load_vibration_spectrum()
    rng = np.random.default_rng(2)
    n = 200 * 300
    d = EUROC_ADIS16448.discrete(200.0)
    white = np.hstack([rng.normal(0, d["gyro_noise"], (n, 3)), rng.normal(0, d["accel_noise"], (n, 3))])
    x = white + synthesize_vibration(spec.above_floor(EUROC_ADIS16448), n, 200.0, rng, "flying")
    f, dens = measure_noise_density(x, 200.0)
    for lo, hi in BANDS[1:]:
        assert np.all(np.abs(_band_rms(f, dens, lo, hi) / spec.band_rms("flying", lo, hi) - 1) < 0.08)


def test_regime_mix_and_schedule() -> None:
    spec = load_vibration_spectrum()
    n = 200 * 200
    w = np.linspace(0, 1, n) > 0.5
    x = synthesize_vibration(spec, n, 200.0, np.random.default_rng(3), {"ground": 1.0 - w, "flying": w * 1.0})
    for part, regime in ((slice(0, n // 2), "ground"), (slice(n // 2, n), "flying")):
        f, d = measure_noise_density(x[part], 200.0)
        assert np.all(np.abs(_band_rms(f, d, 10, 40) / spec.band_rms(regime, 10, 40) - 1) < 0.1)
    t = 1_000_000_000 + np.arange(2001, dtype=np.int64) * 5_000_000     # 10 s at 200 Hz
    speed = np.where((t - t[0] > 3e9) & (t - t[0] < 8e9), 0.5, 0.0)
    wts = regime_weights(t, speed, VibrationOptions(ramp_s=0.5))
    ts = (t - t[0]) * 1e-9
    assert np.all(wts["flying"][ts < 2.49] == 0) and np.all(wts["flying"][(ts > 3.01) & (ts < 7.99)] == 1)
    assert 0 < wts["flying"][np.searchsorted(ts, 2.75)] < 1 and np.all(wts["flying"][ts > 8.51] == 0)
    assert np.allclose(wts["ground"] + wts["flying"], 1)
    assert np.all(regime_weights(t, speed * 0, VibrationOptions())["ground"] == 1)
    assert np.all(regime_weights(t, speed, VibrationOptions(regime="flying"))["flying"] == 1)


def test_realistic_imu_at_rest_vibrates_like_the_recorded_one() -> None:
    """A built-in shape standing still (rotors on): the accelerometer std is the bundled ground spectrum's
    (the recorded V1_01 stand-still: 0.44, 0.58, 0.22 m/s²), about 15x the datasheet's 0.028."""
    spec = load_vibration_spectrum()
    cfg = SimConfig(trajectory="drone", duration_s=8.0, static_s=5.0, seed=1, realism="real")
    imu, gt, _ = simulate_imu(cfg)
    rest = (imu.t_ns - imu.t_ns[0]) < 4.4e9
    want = np.sqrt(spec.band_rms("ground", 0.5, 100) ** 2 + 2 * EUROC_ADIS16448.accel_noise ** 2 * 99.5)
    got = imu.accel[rest].std(axis=0)
    assert np.all(np.abs(got / want[3:] - 1) < 0.2), (got, want[3:])
    ideal, _, _ = simulate_imu(SimConfig(trajectory="drone", duration_s=8.0, static_s=5.0, seed=1))
    assert np.all(ideal.accel[rest].std(axis=0) < 0.05) and np.all(got > 0.15)
    assert np.allclose(gt.positions_xyz, simulate_imu(cfg)[1].positions_xyz)     # deterministic
    again, _, _ = simulate_imu(cfg)
    assert np.array_equal(again.accel, imu.accel)


def test_vibration_table_round_trip_and_bad_files(tmp_path) -> None:
    spec = load_vibration_spectrum()
    p = tmp_path / "v.csv"
    write_vibration_spectrum(p, spec, ["a test table"])
    back = load_vibration_spectrum(p)
    assert back.regimes == spec.regimes
    assert np.allclose(back.density["flying"], spec.density["flying"], rtol=1e-4)
    lines = p.read_text().splitlines()
    bad = lines[:12] + [lines[12].replace(",", ",x", 1)] + lines[13:]
    (tmp_path / "b1.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(InputError, match="line 13"):
        load_vibration_spectrum(tmp_path / "b1.csv")
    (tmp_path / "b2.csv").write_text("\n".join(x for x in lines if "rate_hz" not in x) + "\n")
    with pytest.raises(InputError, match="rate_hz"):
        load_vibration_spectrum(tmp_path / "b2.csv")
    (tmp_path / "b3.csv").write_text("\n".join(lines[:12] + [lines[12].rsplit(",", 1)[0]]) + "\n")
    with pytest.raises(InputError, match="expected 13 values"):
        load_vibration_spectrum(tmp_path / "b3.csv")
    with pytest.raises(InputError):
        load_vibration_spectrum(tmp_path / "missing.csv")
    with pytest.raises(ConfigError):
        synthesize_vibration(spec, 100, 200.0, np.random.default_rng(0), "hovering")
    with pytest.raises(ConfigError):
        make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1, realism="unreal"))
    with pytest.raises(ConfigError):
        make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=1, rig="no-such-rig"))


# ------------------------------------------------------------------------------------------------
def _static_tracks(options: TrackOptions, seconds: float = 6.0, seed: int = 0):
    """Features-only along a standing camera, so that the image error of a track changes only by its drift."""
    return make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=seconds, static_s=seconds + 1,
                                             seed=seed, features_only=True, stereo=False, tracks=options))


def _errors(res):
    """Per feature id: the frames and the image error against the true landmark's projection (cam0)."""
    cam = res.calibration.cameras[0]
    out: dict[int, tuple[list[int], list[np.ndarray]]] = {}
    for k, fr in enumerate(res.tracks):
        ct = fr.cameras[0]
        R, p = res.camera_pose(k, 0)
        X = res.scene.landmarks[[res.track_landmarks[int(i)] for i in ct.ids]]
        e = ct.uv - cam.project((X - p) @ R) if len(ct.ids) else np.zeros((0, 2))
        for i, fid in enumerate(ct.ids):
            ks, es = out.setdefault(int(fid), ([], []))
            ks.append(k)
            es.append(e[i])
    return out


def _increments(res):
    inc = []
    for ks, es in _errors(res).values():
        if len(ks) > 5 and np.all(np.diff(ks) == 1):
            inc.append(np.diff(np.array(es), axis=0))
    return inc


def test_track_drift_increments_have_the_configured_statistics() -> None:
    res = _static_tracks(TrackOptions(pixel_sigma=0.0, max_features=80, mean_track_length=40, drift_px=0.2), 4.0)
    inc = _increments(res)
    d = np.concatenate(inc)
    assert d.shape[0] > 2000
    assert np.std(d, axis=0) == pytest.approx([0.2, 0.2], rel=0.06)
    assert np.all(np.abs(d.mean(axis=0)) < 0.02)
    lag = np.concatenate([(a[1:] * a[:-1]).ravel() for a in inc])
    assert abs(lag.mean()) / np.mean(d ** 2) < 0.05                     # independent steps: a random walk
    # per-track rates: log-normal around drift_px with the configured spread
    res = _static_tracks(TrackOptions(pixel_sigma=0.0, max_features=250, mean_track_length=40, drift_px=0.1,
                                      drift_spread=0.7), seed=1)
    rates = np.array([np.std(a) for a in _increments(res) if len(a) > 20])
    assert rates.size > 300
    assert np.median(rates) == pytest.approx(0.1, rel=0.15)
    assert np.std(np.log(rates)) == pytest.approx(0.7, rel=0.2)


def test_outlier_fractions_are_as_configured() -> None:
    opt = TrackOptions(pixel_sigma=0.0, max_features=60, mean_track_length=30, outlier_prob=0.05, jump_prob=0.01,
                       bad_track_prob=0.1)
    res = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=10.0, seed=4, features_only=True,
                                            stereo=False, tracks=opt))
    kinds = np.concatenate([f[0] for f in res.track_outliers])
    assert kinds.size > 10000
    # gross outliers: a fraction of the otherwise clean observations (the few pushed out of the image are dropped)
    assert np.sum(kinds == 1) / np.sum(kinds <= 1) == pytest.approx(0.05, rel=0.15)
    per_track: dict[int, list[int]] = {}
    errs = _errors(res)
    for fr, fl in zip(res.tracks, res.track_outliers):
        for fid, kd in zip(fr.cameras[0].ids, fl[0]):
            per_track.setdefault(int(fid), []).append(int(kd))
    bad = [fid for fid, kd in per_track.items() if 3 in kd]
    assert len(bad) / len(per_track) == pytest.approx(0.1, abs=0.04)
    # jumps: events per track-frame at risk
    jumps, exposure = 0, 0
    for kd in per_track.values():
        if 3 in kd:
            continue
        k2 = [k for k in kd if k != 1]
        first = k2.index(2) if 2 in k2 else None
        jumps += first is not None
        exposure += (first if first is not None else len(k2) - 1)
    assert jumps / exposure == pytest.approx(0.01, rel=0.3)
    # the flagged observations are off; the clean ones are exact (no noise, no drift)
    for fid, (_, es) in errs.items():
        e = np.linalg.norm(np.array(es), axis=1)
        kd = np.array(per_track[fid])
        assert np.all(e[kd == 0] < 1e-6)
        assert np.all(e[kd == 1] > 4.9)
    jumped = np.concatenate([np.linalg.norm(np.array(errs[f][1]), axis=1)[np.array(per_track[f]) == 2]
                             for f in per_track if 2 in per_track[f]])
    assert np.median(jumped) > 3.0


def test_realistic_tracks_are_sparse_and_drift() -> None:
    res = make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=5.0, seed=5, features_only=True,
                                            realism="real"))
    assert res.config.tracks == TrackOptions.realistic()
    n = np.array([len(fr.cameras[0].ids) for fr in res.tracks])
    assert n.min() >= 19 and n.max() <= 30 and 20 <= np.median(n) <= 30
    kinds = np.concatenate([f[c] for f in res.track_outliers for c in f])
    assert 0.01 < np.mean(kinds > 0) < 0.1
    # clean observations: median error grows with the age like a random walk (~0.1 px·√age)
    by_age: dict[int, list[float]] = {}
    for _, es in _errors(res).values():
        for a, e in enumerate(es):
            by_age.setdefault(a, []).append(float(np.linalg.norm(e)))
    m2 = np.median(np.concatenate([by_age[a] for a in (1, 2, 3)]))
    m20 = np.median(np.concatenate([by_age[a] for a in range(16, 25)]))
    assert 0.08 < m2 < 0.3 and 1.8 < m20 / m2 < 5.0


def test_realistic_sequence_is_readable(tmp_path) -> None:
    from vio.io.sequence import open_sequence
    from vio.io.tracks import read_tracks

    cfg = SimConfig(trajectory="drone", duration_s=1.0, seed=6, realism="real", features_only=True, static_s=0.5)
    res = simulate(cfg, tmp_path / "r")
    seq = open_sequence(tmp_path / "r")
    assert seq.cam_ids == [0, 1] and len(seq.imu) == len(res.imu)
    assert np.allclose(seq.imu.accel, res.imu.accel, atol=1e-9)
    tracks = read_tracks(tmp_path / "r" / "tracks.csv", seq.calib)
    assert sum(len(f.cameras[0].ids) for f in tracks) == sum(len(f.cameras[0].ids) for f in res.tracks)
    rows = (tmp_path / "r" / "track_outliers.csv").read_text().splitlines()
    n_out = sum(int((f[c] > 0).sum()) for f in res.track_outliers for c in f)
    assert rows[0].startswith("#timestamp") and len(rows) - 1 == n_out > 0
    again = load_sim_config(tmp_path / "r")
    assert again.realism == "real" and again.tracks == res.config.tracks and again.vibration == res.config.vibration
    imu2, _, _ = simulate_imu(again)
    assert np.array_equal(imu2.accel, res.imu.accel)
    # a rendered realistic sequence too
    res = simulate(SimConfig(trajectory="figure8", duration_s=0.2, seed=6, realism="real", stereo=False),
                   tmp_path / "img")
    seq = open_sequence(tmp_path / "img")
    assert len(list(seq.frames())) == len(res.camera_times_ns) and seq.groundtruth is not None


def test_cli_realism_and_rig(tmp_path, capsys) -> None:
    import yaml

    from vio.cli import main

    out = tmp_path / "c"
    assert main(["-q", "simulate", "-t", "handheld", "--duration", "0.5", "--features-only", "--realism", "real",
                 "--max-features", "25", "--jumps", "0.01", "--out", str(out)]) == 0
    saved = yaml.safe_load((out / "simulation.yaml").read_text())
    assert saved["realism"] == "real" and saved["imu_model"] == "full" and saved["vibration"]["scale"] == 1.0
    assert saved["tracks"]["max_features"] == 25 and saved["tracks"]["min_features"] == 20
    assert saved["tracks"]["jump_prob"] == 0.01 and saved["tracks"]["drift_px"] == 0.085
    assert main(["-q", "simulate", "-t", "handheld", "--duration", "0.2", "--rig", "tumvi", "--vibration", "0.5",
                 "--vibration-regime", "flying", "--no-progress", "--out", str(tmp_path / "tv")]) == 0
    saved = yaml.safe_load((tmp_path / "tv" / "simulation.yaml").read_text())
    assert saved["rig"] == "tumvi" and saved["vibration"] == dict(VibrationOptions(scale=0.5, regime="flying").__dict__)
    assert "equidistant" in (tmp_path / "tv" / "mav0" / "cam0" / "sensor.yaml").read_text()
    assert main(["-q", "simulate", "-t", "handheld", "--duration", "0.3", "--rig", "nowhere", "--out",
                 str(tmp_path / "x")]) == 2
    assert main(["-q", "simulate", "-t", "handheld", "--duration", "0.3", "--features-only", "--jumps", "2",
                 "--out", str(tmp_path / "y")]) == 2
