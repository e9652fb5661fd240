"""End-to-end: simulate -> vio run -> evaluate; run-directory contract; failure handling."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from vio.cli import main
from vio.errors import InputError


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    from vio.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(SimConfig(trajectory="figure8", duration_s=7.0, seed=3, stereo=True, static_s=1.5), out)
    return out


@pytest.mark.slow
def test_run_stereo_end_to_end(sim_dir, tmp_path):
    from vio.eval import evaluate

    run_dir = tmp_path / "run"
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--config", "sim", "--no-progress"]) == 0
    for name in ("trajectory.txt", "trajectory_imu_rate.txt", "covariance.csv", "timing.csv", "summary.json",
                 "tracks.csv", "feature_status.csv", "events.csv"):
        assert (run_dir / name).is_file(), name
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "finished"
    assert s["frames"] == 141
    for key in ("duration_s", "wall_time_s", "real_time_factor", "frame_time_median_ms", "frame_time_p95_ms",
                "tracks_per_frame_mean", "config", "versions", "input_fingerprint"):
        assert s[key] is not None, key
    assert s["initialised_at_s"] is not None and s["initialised_at_s"] < 1.5
    timing = np.genfromtxt(run_dir / "timing.csv", delimiter=",", names=True)
    assert len(timing) == 141
    ev = evaluate(run_dir, sim_dir / "groundtruth.txt", align="se3")
    assert ev.ate_trans_rmse_m < 0.05
    assert ev.ate_rot_rmse_deg < 1.0
    d = ev.to_dict()
    assert d["nees_pos"] is not None
    # the IMU-rate output is denser than the per-frame one
    n_imu = sum(1 for line in open(run_dir / "trajectory_imu_rate.txt") if not line.startswith("#"))
    n_frames = sum(1 for line in open(run_dir / "trajectory.txt") if not line.startswith("#"))
    assert n_imu > 5 * n_frames
    # an existing run directory is not overwritten without --force
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--no-progress", "--duration", "1"]) == 2
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--no-progress", "--duration", "1", "--force"]) == 0


@pytest.mark.slow
def test_python_api_streaming_and_interrupt(sim_dir, tmp_path, monkeypatch):
    import vio
    from vio.config import load_config
    from vio.io.sequence import open_sequence
    from vio.pipeline import Pipeline

    seq = open_sequence(sim_dir)
    cfg = load_config("sim").replace(pipeline={"progress": False, "duration_s": 3.0})
    res = vio.run(seq, cfg)
    assert res.summary["frames"] == 61
    traj = res.trajectory()
    assert len(traj) == res.summary["frames_with_estimate"] > 0
    # streaming form: feed events one by one
    pipe = Pipeline(seq.calib, cfg)
    n = 0
    for item in seq.events():
        r = pipe.feed(item)
        if r is not None:
            n += 1
            if n == 30:
                break
    assert pipe.initialised_at_ns is not None
    # an interrupted run keeps what it wrote
    calls = {"n": 0}
    orig = Pipeline.feed_frame

    def flaky(self, frame):
        calls["n"] += 1
        if calls["n"] == 40:
            raise KeyboardInterrupt
        return orig(self, frame)

    monkeypatch.setattr(Pipeline, "feed_frame", flaky)
    with pytest.raises(KeyboardInterrupt):
        vio.run(seq, cfg, tmp_path / "int")
    s = json.loads((tmp_path / "int" / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["frames"] == 39
    lines = [ln for ln in open(tmp_path / "int" / "trajectory.txt") if not ln.startswith("#")]
    assert len(lines) > 10


@pytest.mark.slow
def test_external_tracks(tmp_path):
    from vio.eval import evaluate
    from vio.sim import SimConfig, simulate

    seq = tmp_path / "feat"
    simulate(SimConfig(trajectory="handheld", duration_s=8.0, seed=1, features_only=True, static_s=1.5), seq)
    run_dir = tmp_path / "run"
    assert main(["run", str(seq), "--out", str(run_dir), "--tracks", str(seq / "tracks.csv"), "--no-progress"]) == 0
    ev = evaluate(run_dir, seq / "groundtruth.txt", align="se3")
    assert ev.ate_trans_rmse_m < 0.05


@pytest.mark.slow
def test_euroc_micro_static(tmp_path):
    """Real images, almost still: static initialisation succeeds, the estimate moves < 5 cm over 4.7 s."""
    import vio
    from vio.config import load_config

    seq = shared_path("euroc", "V1_01_easy_micro")
    res = vio.run(seq, load_config("euroc-stereo").replace(pipeline={"progress": False}), tmp_path / "run")
    assert res.summary["status"] == "finished"
    traj = res.trajectory()
    assert len(traj) > 50
    moved = np.linalg.norm(traj.positions_xyz - traj.positions_xyz[0], axis=1).max()
    assert moved < 0.05


def test_run_dir_refuses_foreign_directory(tmp_path):
    from vio.io.run_writer import RunWriter

    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(InputError, match="not empty"):
        RunWriter(tmp_path)
    with pytest.raises(InputError, match="not a vio run"):
        RunWriter(tmp_path, force=True)
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_cli_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("run", "demo", "eval", "simulate", "info", "config", "traj", "imu", "reference", "play", "bench"):
        assert cmd in out
