"""Run-level bad input, end to end through `vio run`: IMU gaps and dropouts, an IMU that starts late, a sequence
too short to initialise, `--out` naming a file, a full disk (a patched writer, and a real 300 KiB tmpfs when the
tests may mount one). Each case: the exit code, the event or message, and a run directory that stays valid."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from vio.cli import main

T0 = 1_600_000_000_000_000_000


@pytest.fixture(scope="module")
def imu_cases(tmp_path_factory):
    """A 9 s mono features-only figure eight (still for the first 5 s) and copies with IMU samples removed."""
    import shutil

    from vio.sim import SimConfig, TrackOptions, simulate

    root = tmp_path_factory.mktemp("imu")
    src = root / "clean"
    simulate(SimConfig(trajectory="figure8", duration_s=9.0, seed=2, stereo=False, camera_rate_hz=10.0, static_s=5.0,
                       features_only=True, tracks=TrackOptions(max_features=60)), src)
    cases = {"clean": src}
    for name, (a, b) in {"gap_standing": (1.5, 3.5), "gap_moving": (6.0, 8.0), "dropout_moving": (6.0, 6.3),
                         "late": (-5.0, 1.0)}.items():
        dst = root / name
        shutil.copytree(src, dst)
        csv = dst / "mav0" / "imu0" / "data.csv"
        lines = csv.read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith("#") or not a <= (int(ln.split(",")[0]) - T0) * 1e-9 < b]
        assert len(keep) < len(lines)
        csv.write_text("\n".join(keep) + "\n")
        cases[name] = dst
    return cases


def _run_case(seq, out, *extra):
    import csv

    rc = main(["run", str(seq), "--tracks", str(seq / "tracks.csv"), "--out", str(out), "--no-progress", *extra])
    s = json.loads((out / "summary.json").read_text())
    with open(out / "events.csv") as fh:
        events = list(csv.DictReader(fh))
    assert [e["kind"] for e in events] == [e["kind"] for e in s["events"]]
    return rc, s, events


def _warnings(caplog, name):
    return [r.getMessage() for r in caplog.records if r.name == name and r.levelno >= 30]


def test_imu_gap_while_standing_is_one_event_and_a_reset(imu_cases, tmp_path, caplog):
    rc, s, events = _run_case(imu_cases["gap_standing"], tmp_path / "run")
    kinds = [e["kind"] for e in events]
    assert rc == 0 and kinds.count("imu_gap") == 1 and s["resets"] == 1, kinds
    (gap,) = [e for e in events if e["kind"] == "imu_gap"]
    assert "max_imu_gap_s = 0.5 s" in gap["message"] and "reset" in gap["message"]
    assert kinds.count("initialised") == 2                   # static again once the IMU is back
    assert _warnings(caplog, "backend.estimator") == []       # the filter never saw the gap (no "IMU ends ...")
    assert len(_warnings(caplog, "vio.pipeline.stream")) == 1


def test_imu_gap_while_moving_resets_the_filter(imu_cases, tmp_path, caplog):
    from vio.trajectory import read_trajectory

    rc, s, events = _run_case(imu_cases["gap_moving"], tmp_path / "run")
    kinds = [e["kind"] for e in events]
    assert rc == 0 and kinds.count("imu_gap") == 1 and s["resets"] == 1, kinds
    assert int(next(e["t_ns"] for e in events if e["kind"] == "imu_gap")) == T0 + 6_500_000_000
    assert _warnings(caplog, "backend.estimator") == []
    t = (read_trajectory(tmp_path / "run" / "trajectory.txt").t_ns - T0) * 1e-9
    assert not np.any((t > 6.05) & (t < 8.0)), t              # no pose from frames the IMU does not reach


def test_short_imu_dropout_is_bridged(imu_cases, tmp_path, caplog):
    from vio.eval import evaluate

    rc, s, events = _run_case(imu_cases["dropout_moving"], tmp_path / "run")
    kinds = [e["kind"] for e in events]
    assert rc == 0 and s["resets"] == 0 and "imu_gap" not in kinds and kinds.count("imu_bridged") == 1, kinds
    (w,) = _warnings(caplog, "vio.pipeline.stream")           # the one event, logged once
    assert "without IMU readings" in w and "bridged with the uncertainty" in w
    assert _warnings(caplog, "backend.estimator") == []
    assert s["frames_with_estimate"] == s["frames"] - 10 - 2    # before initialisation, and the dropout
    assert evaluate(tmp_path / "run", imu_cases["clean"] / "groundtruth.txt", align="se3").ate_trans_rmse_m < 0.1


def test_imu_starting_after_the_images_is_said(imu_cases, tmp_path, caplog, monkeypatch):
    """... and the progress goes to log lines, not carriage returns, when stderr is not a terminal."""
    import functools

    import vio.pipeline.runner
    from vio.progress import Progress

    monkeypatch.setattr(vio.pipeline.runner, "Progress", functools.partial(Progress, interval_s=0.0))
    caplog.set_level("INFO")
    seq = imu_cases["late"]
    rc = main(["run", str(seq), "--tracks", str(seq / "tracks.csv"), "--out", str(tmp_path / "run")])
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    (late,) = [e for e in s["events"] if e["kind"] == "imu_late"]
    assert rc == 0 and "the IMU starts 1.000 s after the first image" in late["message"]
    assert "10 frame(s)" in late["message"] and s["initialised_at_s"] >= 1.0
    lines = [r.getMessage() for r in caplog.records if r.name == "vio.progress"]
    n = s["frames"]
    assert len(lines) >= 10 and lines[-1].startswith(f"vio run: {n}/{n} (100 %)") and "x real time" in lines[-1]


def test_too_short_to_initialise_says_why(tmp_path, caplog):
    seq = shared_path("euroc", "V1_01_easy_moving")
    assert main(["run", str(seq), "--out", str(tmp_path / "run"), "--no-progress"]) == 1
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["status"] == "not_initialised" and s["frames"] == 10 and s["frames_with_estimate"] == 0
    assert s["error"].startswith("the filter never initialised: the sequence is too short, 0.45 s of frames")
    assert "backend.init.window_s" in s["error"]
    assert [e["kind"] for e in s["events"]] == ["not_initialised"]
    assert any("too short" in m for m in _warnings(caplog, "vio.pipeline.stream"))
    assert "not_initialised" in (tmp_path / "run" / "events.csv").read_text()


def test_out_naming_a_file(imu_cases, tmp_path, capsys):
    f = tmp_path / "taken.txt"
    f.write_text("keep")
    seq = imu_cases["clean"]
    assert main(["run", str(seq), "--tracks", str(seq / "tracks.csv"), "--out", str(f), "--no-progress"]) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "keep"


def _check_run_dir_valid(run, s):
    """Every file of a run directory parses, and holds the frames summary.json counts."""
    from vio.calib import Calibration, euroc_calibration
    from vio.io.tracks import read_tracks
    from vio.trajectory import read_covariance_csv, read_trajectory

    assert not list(run.glob("*.tmp")) and not (run / ".summary_reserve").exists()
    assert len((run / "timing.csv").read_text().splitlines()) - 1 == s["frames"]
    assert len(read_trajectory(run / "trajectory.txt")) == s["frames_with_estimate"]
    assert len(read_covariance_csv(run / "covariance.csv")[0]) == s["frames_with_estimate"]
    read_trajectory(run / "trajectory_imu_rate.txt")
    cal: Calibration = euroc_calibration(stereo=False)
    frames = {int(ln.split(",")[0]) for ln in (run / "timing.csv").read_text().splitlines()[1:]}
    assert {ft.t_ns for ft in read_tracks(run / "tracks.csv", cal)} <= frames
    for ln in (run / "feature_status.csv").read_text().splitlines()[1:]:
        assert len(ln.split(",")) == 3


def test_full_disk_stops_the_run_cleanly(imu_cases, tmp_path, monkeypatch, caplog):
    """The writer's files report ENOSPC after ~120 kB (a partial write first, like a real disk): the run fails
    with one error naming the directory and the cause, every file stays valid, summary.json says why."""
    import errno
    import io

    import vio
    import vio.io.run_writer as rw
    from vio.config import load_config

    budget = {"left": 120_000}

    class FullDisk(io.FileIO):
        def write(self, b):
            n = min(len(b), budget["left"])
            if n == 0:
                raise OSError(errno.ENOSPC, "No space left on device")
            budget["left"] -= n
            return super().write(bytes(b[:n]))

    monkeypatch.setattr(rw, "open", lambda path, mode, buffering: FullDisk(path, mode.replace("b", "")),
                        raising=False)
    seq = imu_cases["clean"]
    res = vio.run(seq, load_config(None).replace(pipeline={"progress": False}), tmp_path / "run",
                  tracks_file=seq / "tracks.csv")
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert res.summary["status"] == s["status"] == "failed" and 5 < s["frames"] < 90
    assert s["error"].startswith(f"{tmp_path / 'run'}: cannot write ") and s["error"].endswith(
        ".csv: No space left on device")
    (err,) = [r.getMessage() for r in caplog.records if r.levelno >= 40]
    assert str(tmp_path / "run") in err and "No space left on device" in err
    _check_run_dir_valid(tmp_path / "run", s)


def test_full_disk_on_a_small_tmpfs(imu_cases, tmp_path):
    """The same on a real 300 KiB file system (needs root and mount; skipped otherwise), through the CLI."""
    import os
    import subprocess
    import sys

    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        seq, run = imu_cases["clean"], mnt / "run"
        p = subprocess.run([sys.executable, "-m", "vio", "run", str(seq), "--tracks", str(seq / "tracks.csv"),
                            "--out", str(run), "--no-progress"], capture_output=True, text=True, timeout=120)
        assert p.returncode == 1, p.stderr
        assert "Traceback" not in p.stderr
        errors = [ln for ln in p.stderr.splitlines() if ln.startswith("ERROR")]
        assert len(errors) == 1 and str(run) in errors[0] and "No space left on device" in errors[0], p.stderr
        s = json.loads((run / "summary.json").read_text())
        assert s["status"] == "failed" and "No space left on device" in s["error"]
        _check_run_dir_valid(run, s)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
