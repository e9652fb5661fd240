"""The bad-input matrix: each case builds a broken copy of a sequence (or a bad argument), runs the CLI in a
subprocess as a user would, and checks the exit code, the message and that no traceback is printed.

What a user gets is one of: exit 2 with ``vio CMD: error: FILE, line N, field 'F': what was expected`` (or
argparse's ``usage: ... error: argument --x: ...``); a counted skip with a warning and exit 0; an event in the
run's ``events.csv``. Never a traceback, never a "finished" run whose result is silently wrong, nothing the user
gave overwritten without ``--force``.

Bases: ``sim`` is an 8 s features-only simulated sequence (tracks.csv beside it), made once per module;
``micro`` is the real EuRoC slice ``../shared/data/euroc/V1_01_easy_micro``. Each case works on a copy whose
images are symlinks (the shared data is never written: every edit replaces a file, never writes through one).
Cases the back end / pipeline must fix are ``xfail(strict=True)``: they turn into failures to remove the
mark once fixed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import default_sigint, shared_path

ROOT = Path(__file__).resolve().parents[1]
SIM_SECONDS = 8
LEAD = "pipeline/back end: lead"


# -- running the CLI --------------------------------------------------------------------------------------
def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "VIO_PROGRESS"}
    env["PYTHONPATH"] = str(ROOT)
    return env


def vio(*args: str, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vio", *args], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


# -- building broken copies -------------------------------------------------------------------------------
def copy_sequence(src: Path, dst: Path) -> Path:
    """A copy of ``src`` with the images (and other big binary files) as symlinks, the text files copied."""
    for d, _, files in os.walk(src):
        rel = Path(d).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            s, t = Path(d) / f, dst / rel / f
            if s.suffix.lower() in (".png", ".jpg", ".jpeg"):
                t.symlink_to(s.resolve())
            else:
                shutil.copyfile(s, t)
    return dst


def put(path: Path, data: str | bytes) -> None:
    """Replace ``path`` (never write through a symlink into the original)."""
    if path.is_symlink() or path.exists():
        path.unlink()
    path.write_bytes(data.encode() if isinstance(data, str) else data)


def lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def set_line(path: Path, n: int, text: str) -> None:
    ls = lines(path)
    ls[n - 1] = text
    put(path, "\n".join(ls) + "\n")


def set_field(path: Path, n: int, index: int, value: str) -> None:
    """Field ``index`` (comma-separated, from 0) of line ``n`` (from 1) becomes ``value``."""
    fields = lines(path)[n - 1].split(",")
    fields[index] = value
    set_line(path, n, ",".join(fields))


def swap_lines(path: Path, n: int) -> None:
    """Lines ``n`` and ``n + 1`` (from 1) change places."""
    ls = lines(path)
    ls[n - 1], ls[n] = ls[n], ls[n - 1]
    put(path, "\n".join(ls) + "\n")


def repeat_line(path: Path, n: int) -> None:
    """Line ``n + 1`` (from 1) becomes a copy of line ``n``."""
    ls = lines(path)
    ls[n] = ls[n - 1]
    put(path, "\n".join(ls) + "\n")


def imu(seq: Path) -> Path:
    return seq / "mav0" / "imu0" / "data.csv"


def cam(seq: Path, k: int = 0) -> Path:
    return seq / "mav0" / f"cam{k}" / "data.csv"


def sensor(seq: Path, k: int = 0) -> Path:
    return seq / "mav0" / f"cam{k}" / "sensor.yaml"


def image(seq: Path, i: int, k: int = 0) -> Path:
    name = lines(cam(seq, k))[i].split(",")[1].strip()  # line 0 is the header
    return seq / "mav0" / f"cam{k}" / "data" / name


def png(width: int, height: int) -> bytes:
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".png", np.full((height, width), 128, np.uint8))
    assert ok
    return buf.tobytes()


def keep_imu(seq: Path, keep: Callable[[float], bool]) -> None:
    """Keep the IMU samples whose time (s since the first sample) passes ``keep``."""
    ls = lines(imu(seq))
    t0 = int(ls[1].split(",")[0])
    put(imu(seq), "\n".join([ls[0]] + [ln for ln in ls[1:] if keep((int(ln.split(",")[0]) - t0) * 1e-9)]) + "\n")


def edit_yaml(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    put(path, text.replace(old, new))


def shift_tracks(seq: Path, dt_ns: int) -> None:
    p = seq / "tracks.csv"
    out = []
    for ln in lines(p):
        if ln.startswith("#"):
            out.append(ln)
        else:
            t, rest = ln.split(",", 1)
            out.append(f"{int(t) + dt_ns},{rest}")
    put(p, "\n".join(out) + "\n")


def cut_last_line(path: Path, keep_chars: int) -> None:
    text = path.read_text().rstrip("\n")
    last = text.rsplit("\n", 1)[1]
    put(path, text[: len(text) - len(last) + keep_chars])


# -- checks after a run -------------------------------------------------------------------------------------
def summary(tmp: Path) -> dict:
    return json.loads((tmp / "out" / "summary.json").read_text())


def events(tmp: Path) -> str:
    return (tmp / "out" / "events.csv").read_text()


def run_finished(tmp: Path, out: str) -> None:
    assert summary(tmp)["status"] == "finished"


def skipped_count(s: dict) -> int:
    """summary.json's skipped frames: a SkipReport.as_dict(), or (as the pipeline writes it now) its repr."""
    sk = s["skipped_frames"]
    return int(sk["count"]) if isinstance(sk, dict) else str(sk).count("SkippedFrame(")


def skipped_at_least(n: int) -> Callable[[Path, str], None]:
    def check(tmp: Path, out: str) -> None:
        s = summary(tmp)
        assert s["status"] == "finished" and skipped_count(s) >= n, s["skipped_frames"]
    return check


def untouched(name: str) -> Callable[[Path, str], None]:
    def check(tmp: Path, out: str) -> None:
        assert (tmp / name).read_text() == "mine\n"
    return check


# -- the cases ----------------------------------------------------------------------------------------------
@dataclass
class Case:
    id: str
    argv: list[str]                                  # {seq} {out} {tmp} {tracks} are filled in
    rc: int | tuple[int, ...]                          # the exit code (or the ones allowed)
    expect: list[str] = field(default_factory=list)  # regexes that must match stdout + stderr
    base: str | None = "sim"                          # sim, micro, moving or None
    mutate: Callable[[Path, Path], None] | None = None  # (sequence copy, tmp)
    check: Callable[[Path, str], None] | None = None    # (tmp, output)
    absent: list[str] = field(default_factory=list)
    slow: bool = False
    xfail: bool = False


RUN = ["run", "{seq}", "--tracks", "{tracks}", "--out", "{out}"]
RUN2 = RUN + ["--duration", "2"]       # stops after 2 s of data
INFO = ["info", "{seq}"]
E2 = "vio \\w+: error: "               # the CLI's one-line error

CASES = [
    # -- the sequence folder ------------------------------------------------------------------------------
    Case("no-such-sequence", ["run", "{tmp}/nope", "--out", "{out}"], 2, [E2 + r".*nope: sequence not found"],
         base=None),
    Case("folder-is-no-sequence", ["info", "{tmp}/empty"], 2, [E2 + r".*empty: folder is neither an ASL sequence"],
         base=None, mutate=lambda s, t: (t / "empty").mkdir()),
    Case("unknown-file-type", ["info", "{tmp}/notes.txt"], 2, [r"unknown sequence type '\.txt'"], base=None,
         mutate=lambda s, t: put(t / "notes.txt", "hello\n")),
    Case("imu-file-missing", INFO, 2, [E2 + r".*imu0/data\.csv: IMU file not found"],
         mutate=lambda s, t: imu(s).unlink()),
    Case("imu-file-empty", INFO, 2, [r"imu0/data\.csv: empty file \(expected a header line"],
         mutate=lambda s, t: put(imu(s), "")),
    Case("imu-header-only", INFO, 2, [r"imu0/data\.csv: no IMU samples"],
         mutate=lambda s, t: put(imu(s), lines(imu(s))[0] + "\n")),
    Case("imu-wrong-column-count", INFO, 2, [r"imu0/data\.csv, line 10: expected 7 comma-separated columns"],
         mutate=lambda s, t: set_line(imu(s), 10, lines(imu(s))[9].rsplit(",", 1)[0])),
    Case("imu-not-a-number", INFO, 2, [r"imu0/data\.csv, line 10, field 'gyro_y': expected a number, found 'abc'"],
         mutate=lambda s, t: set_field(imu(s), 10, 2, "abc")),
    Case("imu-nan", INFO, 2, [r"imu0/data\.csv, line 12, field 'accel_x': expected a finite number"],
         mutate=lambda s, t: set_field(imu(s), 12, 4, "nan")),
    Case("imu-time-goes-back", INFO, 2, [r"imu0/data\.csv, line 21, field 'timestamp': non-monotonic timestamp"],
         mutate=lambda s, t: swap_lines(imu(s), 20)),
    Case("imu-duplicate-time", INFO, 2, [r"imu0/data\.csv, line 21, field 'timestamp': duplicate timestamp"],
         mutate=lambda s, t: repeat_line(imu(s), 20)),
    Case("imu-not-text", INFO, 2, [r"imu0/data\.csv: not a UTF-8 text file"],
         mutate=lambda s, t: put(imu(s), b"\x89PNG\r\n\x1a\n\xff\xfe" * 20)),
    Case("camera-csv-wrong-column-count", INFO, 2, [r"cam0/data\.csv, line 5: expected 2 comma-separated columns"],
         mutate=lambda s, t: set_line(cam(s), 5, lines(cam(s))[4] + ",extra")),
    Case("camera-csv-bad-timestamp", INFO, 2,
         [r"cam0/data\.csv, line 5, field 'timestamp': expected an integer timestamp in ns, found '1\.5e9'"],
         mutate=lambda s, t: set_field(cam(s), 5, 0, "1.5e9")),
    Case("camera-time-goes-back", INFO, 2, [r"cam0/data\.csv, line 6, field 'timestamp': non-monotonic"],
         mutate=lambda s, t: swap_lines(cam(s), 5)),
    Case("image-missing", INFO, 2, [r"field 'filename': image .* is listed but does not exist",
                                   r"--missing-images skip"],
         mutate=lambda s, t: image(s, 8).unlink()),
    Case("image-missing-skipped-on-request", RUN2 + ["--missing-images", "skip"], 0,
         [r"skipping frame .*image listed but missing"], mutate=lambda s, t: image(s, 8).unlink(),
         check=skipped_at_least(1), slow=True),
    Case("image-truncated", RUN2, 0, [r"skipping frame t=\d+ ns \(cam0\): .*truncated PNG",
                                      r"^  1 frame\(s\) skipped; first: t=\d+ ns cam0"],
         mutate=lambda s, t: put(image(s, 8), image(s, 8).read_bytes()[:300]), check=skipped_at_least(1)),
    Case("image-empty-file", RUN2, 0, [r"skipping frame .*: empty file"],
         mutate=lambda s, t: put(image(s, 8, 1), b""), check=skipped_at_least(1), slow=True),
    Case("image-wrong-size-first", INFO, 2, [r"image is 376x240 but the calibration of cam0 says 752x480"],
         mutate=lambda s, t: put(image(s, 1), png(376, 240))),
    Case("image-wrong-size-later-is-skipped", RUN2, 0,
         [r"skipping frame .*image is 376x240 but the calibration of cam0 says 752x480"],
         mutate=lambda s, t: put(image(s, 10), png(376, 240)), check=skipped_at_least(1)),
    Case("image-wrong-size-later-seen-by-info", INFO, 0,
         [r"skipped frames: 1 \(first t=\d+ ns cam0 .*image is 376x240"],
         mutate=lambda s, t: put(image(s, 10), png(376, 240))),
    Case("sensor-yaml-missing", INFO, 2, [r"cam0/sensor\.yaml: calibration file not found"], base="micro",
         mutate=lambda s, t: sensor(s).unlink()),
    Case("sensor-yaml-missing-but-a-camchain", INFO, 0, [r"no cam\*/sensor\.yaml: using the Kalibr calibration .*"
                                                       r"camchain-imucam\.yaml"],
         mutate=lambda s, t: sensor(s).unlink()),
    Case("sensor-yaml-malformed", INFO, 2, [r"cam0/sensor\.yaml, line \d+: malformed YAML"],
         mutate=lambda s, t: edit_yaml(sensor(s), "resolution: [752, 480]", "resolution: [752, 480")),
    Case("sensor-yaml-unknown-model", INFO, 2, [r"cam0/sensor\.yaml.*field 'camera_model'.*fisheye9"],
         mutate=lambda s, t: edit_yaml(sensor(s), "camera_model: pinhole", "camera_model: fisheye9")),
    Case("sensor-yaml-no-intrinsics", INFO, 2, [r"cam0/sensor\.yaml.*intrinsics"],
         mutate=lambda s, t: edit_yaml(sensor(s), "intrinsics:", "intrinsix:")),
    Case("sensor-yaml-bad-T_BS", INFO, 2, [r"cam0/sensor\.yaml.*T_BS"],
         mutate=lambda s, t: edit_yaml(sensor(s), "0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 0.0]")),
    Case("groundtruth-malformed", INFO, 2, [r"state_groundtruth_estimate0/data\.csv, line 7"],
         mutate=lambda s, t: set_line(s / "mav0/state_groundtruth_estimate0/data.csv", 7, "1,2,3"), slow=True),
    Case("cam1-has-fewer-frames", INFO, 0,
         [r"cam0: 80 of its 161 images have no cam1 partner .* dropped: the stereo stream has 81 frames",
          r"vio run --mono"],
         mutate=lambda s, t: put(cam(s, 1), "\n".join(lines(cam(s, 1))[:82]) + "\n")),
    # -- configuration ------------------------------------------------------------------------------------
    Case("config-no-such-file", RUN + ["--config", "{tmp}/nope.yaml"], 2,
         [r"nope\.yaml' is neither a preset \(.*\) nor a YAML file"], base=None, slow=True),
    Case("config-malformed-yaml", RUN + ["--config", "{tmp}/c.yaml"], 2, [r"c\.yaml, line 2: malformed YAML"],
         mutate=lambda s, t: put(t / "c.yaml", "pipeline: [1, 2\n")),
    Case("config-unknown-key", RUN + ["--config", "{tmp}/c.yaml"], 2,
         [r"c\.yaml: pipeline: unknown key\(s\) bogus; known keys: .*cameras"],
         mutate=lambda s, t: put(t / "c.yaml", "pipeline:\n  bogus: 1\n")),
    Case("config-wrong-type", RUN + ["--config", "{tmp}/c.yaml"], 2,
         [r"c\.yaml: pipeline\.max_lost_s: expected a number, got 'abc'"],
         mutate=lambda s, t: put(t / "c.yaml", "pipeline:\n  max_lost_s: abc\n"), slow=True),
    Case("config-bad-value-names-file-and-section", RUN + ["--config", "{tmp}/c.yaml"], 2,
         [r"c\.yaml: backend\.window_size must be at least 3"],
         mutate=lambda s, t: put(t / "c.yaml", "backend:\n  window_size: -3\n")),
    Case("config-section-not-a-mapping", RUN + ["--config", "{tmp}/c.yaml"], 2, [r"c\.yaml.*aiding"],
         mutate=lambda s, t: put(t / "c.yaml", "aiding: true\n")),
    Case("calibrate-unknown-part", RUN + ["--calibrate", "extrinsics,wheels"], 2,
         [r"--calibrate: unknown part\(s\) \['wheels'\]"], slow=True),
    # -- external tracks ----------------------------------------------------------------------------------
    Case("tracks-missing", ["run", "{seq}", "--tracks", "{tmp}/nope.csv", "--out", "{out}"], 2,
         [r"nope\.csv: track file not found"], slow=True),
    Case("tracks-empty", RUN, 2, [r"tracks\.csv: no observations"], mutate=lambda s, t: put(s / "tracks.csv", "")),
    Case("tracks-header-only", RUN, 2, [r"tracks\.csv: no observations"],
         mutate=lambda s, t: put(s / "tracks.csv", lines(s / "tracks.csv")[0] + "\n"), slow=True),
    Case("tracks-cut-mid-line", RUN2, 0, [r"tracks\.csv: last line \d+ is cut \(no line end"],
         mutate=lambda s, t: cut_last_line(s / "tracks.csv", 28), check=run_finished),
    Case("tracks-cut-in-a-number", RUN2, 0, [r"tracks\.csv: last line \d+ is cut .*fewer decimals"],
         mutate=lambda s, t: cut_last_line(s / "tracks.csv", len(lines(s / "tracks.csv")[-1]) - 2),
         check=run_finished, slow=True),
    Case("tracks-bad-line", RUN, 2, [r"tracks\.csv, line 100: expected 5 comma-separated values"],
         mutate=lambda s, t: set_line(s / "tracks.csv", 100, "1,2,3"), slow=True),
    Case("tracks-time-goes-back", RUN, 2, [r"tracks\.csv, line \d+, field 'timestamp': .* time order"],
         mutate=lambda s, t: set_field(s / "tracks.csv", 5000, 0, "5"), slow=True),
    Case("tracks-unknown-camera", RUN, 2, [r"tracks\.csv, line 50, field 'cam_id': camera 5 is not in the calibration"],
         mutate=lambda s, t: set_field(s / "tracks.csv", 50, 1, "5"), slow=True),
    Case("tracks-pixel-outside-image", RUN, 2, [r"tracks\.csv, line 50, field 'u': pixel \(9000.*752x480"],
         mutate=lambda s, t: set_field(s / "tracks.csv", 50, 3, "9000.0"), slow=True),
    Case("tracks-normalised-file-read-as-pixels", RUN, 2, [r"tracks\.csv, line 1: .*--tracks-normalized"],
         mutate=lambda s, t: set_line(s / "tracks.csv", 1, "#timestamp [ns],cam_id,feature_id,x,y")),
    Case("tracks-pixel-file-read-as-normalised", RUN + ["--tracks-normalized"], 2,
         [r"tracks\.csv, line 1: the header names pixel coordinates \(u, v\).*without --tracks-normalized"]),
    Case("tracks-of-another-sequence", RUN, 2, [r"tracks\.csv, field 'timestamp': no track timestamp is the time of a "
                                                r"frame of the sequence.*another sequence"],
         mutate=lambda s, t: shift_tracks(s, 1_000_000_007)),
    Case("tracks-help-names-both-headers", ["run", "--help"], 0,
         [r"feature_id,u,v", r"feature_id,x,y"], base=None),
    # -- outputs ------------------------------------------------------------------------------------------
    Case("out-is-a-file", ["run", "{seq}", "--tracks", "{tracks}", "--out", "{tmp}/mine.txt"], 2,
         [E2 + r".*mine\.txt: --out must name a directory"], mutate=lambda s, t: put(t / "mine.txt", "mine\n"),
         check=untouched("mine.txt")),
    Case("out-under-a-file", ["run", "{seq}", "--tracks", "{tracks}", "--out", "{tmp}/mine.txt/run"], 2,
         [r"--out: '.*mine\.txt' is a file"], mutate=lambda s, t: put(t / "mine.txt", "mine\n"),
         check=untouched("mine.txt")),
    Case("out-exists-without-force", RUN, 2, [r"out: run directory exists and is not empty.*--force"],
         mutate=lambda s, t: ((t / "out").mkdir(), put(t / "out" / "summary.json", "{}"))),
    Case("out-is-not-a-run-even-with-force", RUN + ["--force"], 2,
         [r"refusing to replace a non-empty directory that is not a vio run"],
         mutate=lambda s, t: ((t / "out").mkdir(), put(t / "out" / "thesis.tex", "mine\n")),
         check=lambda t, o: untouched("out/thesis.tex")(t, o), slow=True),
    Case("simulate-into-a-sequence-without-force", ["simulate", "--features-only", "--duration", "0.3", "--out",
                                                    "{seq}"], 2,
         [r"already holds a sequence \(mav0/\); choose another folder or replace it \(vio simulate --force"]),
    Case("simulate-force-and-its-synonym", ["simulate", "--features-only", "--duration", "0.3", "--overwrite",
                                            "--out", "{seq}"], 0, [r"wrote .*: 0\.3 s"], slow=True),
    Case("eval-json-under-a-file", ["eval", "{seq}/groundtruth.txt", "{seq}/groundtruth.txt", "--json",
                                    "{tmp}/mine.txt/e.json"], 2, [r"--json: '.*mine\.txt' is a file"],
         mutate=lambda s, t: put(t / "mine.txt", "mine\n"), check=untouched("mine.txt")),
    Case("full-disk", RUN2, 1, [r"^ERROR .*out: cannot write \S+: No space left on device; the run stops"],
         check=lambda t, o: (
             summary(t)["status"] == "failed" or pytest.fail(f"summary says {summary(t)['status']}"),
             not (t / "out" / "summary.json.tmp").exists() or pytest.fail("summary.json.tmp left")),
         mutate=lambda s, t: _small_tmpfs(t / "out"), slow=True),
    # -- numbers on the command line -------------------------------------------------------------------
    Case("traj-rate-nan", ["traj", "{seq}/groundtruth.txt", "{tmp}/up.txt", "--rate", "nan"], 2,
         [r"error: argument --rate: expected a finite number, got 'nan'"]),
    Case("traj-rate-huge", ["traj", "{seq}/groundtruth.txt", "{tmp}/up.txt", "--rate", "1e9"], 2,
         [E2 + r"field '--rate': 1e\+09 Hz over the input's 8\.000 s would be 8e\+09 poses; expected at most"]),
    Case("traj-rate-negative", ["traj", "{seq}/groundtruth.txt", "{tmp}/up.txt", "--rate", "-5"], 2,
         [r"argument --rate: expected a number > 0, got '-5'"]),
    Case("traj-times-bad-line", ["traj", "{seq}/groundtruth.txt", "{tmp}/up.txt", "--times", "{tmp}/t.txt"], 2,
         [r"t\.txt, line 3, field 't': not a time: 'soon'"],
         mutate=lambda s, t: put(t / "t.txt", "1600000001.0\n1600000002.0\nsoon\n")),
    Case("simulate-duration-nan", ["simulate", "--duration", "nan", "--out", "{tmp}/s"], 2,
         [r"argument --duration: expected a finite number, got 'nan'"], base=None),
    Case("simulate-duration-negative", ["simulate", "--duration", "-1", "--out", "{tmp}/s"], 2,
         [r"argument --duration: expected a number > 0"], base=None),
    Case("simulate-probability-above-one", ["simulate", "--gnss", "--gnss-outliers", "2", "--out", "{tmp}/s"], 2,
         [r"argument --gnss-outliers: expected a number <= 1"], base=None),
    Case("run-duration-inf", RUN + ["--duration", "inf"], 2, [r"argument --duration: expected a finite number"]),
    # -- trajectories ---------------------------------------------------------------------------------------
    Case("eval-a-bag", ["eval", "{tmp}/rec.bag", "{seq}/groundtruth.txt"], 2,
         [r"rec\.bag: a ROS bag is a recording, not a trajectory"], mutate=lambda s, t: put(t / "rec.bag", b"#ROSBAG")),
    Case("eval-no-such-file", ["eval", "{tmp}/nope.txt", "{seq}/groundtruth.txt"], 2, [r"nope\.txt: no such file"]),
    Case("eval-malformed-tum-line", ["eval", "{tmp}/est.txt", "{seq}/groundtruth.txt"], 2, [r"est\.txt, line 3"],
         mutate=lambda s, t: put(t / "est.txt", "\n".join(lines(s / "groundtruth.txt")[:2] + ["1 2 3"]) + "\n")),
    Case("eval-binary-file", ["eval", "{tmp}/est.txt", "{seq}/groundtruth.txt"], 2, [r"est\.txt.*not a UTF-8"],
         mutate=lambda s, t: put(t / "est.txt", bytes(range(256))), slow=True),
    Case("eval-no-common-time", ["eval", "{seq}/groundtruth.txt",
                                 str(ROOT / "data" / "trajectories" / "euroc_V1_02_medium_40s.txt")], 2,
         [r"no matching timestamps between"], slow=True),
    # -- play -------------------------------------------------------------------------------------------
    Case("play-prints-a-rerun-that-exists", ["play", "{tmp}/run"], 0, [r"open it with: \S+ .*play\.rrd"],
         base=None, mutate=lambda s, t: _fake_run(t / "run"), check=lambda t, o: _command_exists(
             re.search(r"open it with: (\S+)", o).group(1))),
    Case("play-not-a-run", ["play", "{tmp}/empty"], 2, [r"empty: run directory holds none of trajectory\.txt"],
         base=None,
         mutate=lambda s, t: (t / "empty").mkdir()),
    # -- the real EuRoC slice -------------------------------------------------------------------------------
    Case("micro-corrupt-png-body", ["run", "{seq}", "--config", "euroc-mono", "--mono", "--out", "{out}",
                                    "--duration", "2.5"], 0, [r"skipping frame .*cannot decode image"], base="micro",
         mutate=lambda s, t: _scramble_png_body(image(s, 5)), check=skipped_at_least(1), slow=True),
    Case("micro-imu-gaps-reported", INFO, 0, [r"IMU: \d+ samples at 200 Hz.*gaps > 5x period: 1, longest 0\.500 s"],
         base="micro", mutate=lambda s, t: keep_imu(s, lambda x: not 10.0 < x < 10.5)),
    Case("micro-cam1-extra-images", INFO, 0, [r"cam1: 4 of its 99 images have no cam0 partner"], base="micro",
         absent=[r"--mono"]),
    # -- the run: IMU gaps, an IMU that starts late, too short to initialise -----------------------------------
    Case("imu-gap-while-moving-is-an-event", RUN, 0, [r"imu_gap: no IMU sample .*: the filter is reset"],
         check=lambda t, o: re.search(r"(?i)gap", events(t)) or pytest.fail(
             f"no IMU-gap event in events.csv:\n{events(t)}"),
         mutate=lambda s, t: keep_imu(s, lambda x: not 4.0 < x < 6.0), slow=True),
    Case("imu-gap-while-standing-warns-once", RUN, 0, [], check=lambda t, o: len(
        [ln for ln in o.splitlines() if "WARNING" in ln and "IMU" in ln]) <= 2 or pytest.fail(
        "repeated IMU warnings:\n" + "\n".join(ln for ln in o.splitlines() if "WARNING" in ln)),
        mutate=lambda s, t: keep_imu(s, lambda x: not 0.3 < x < 1.8), slow=True),
    Case("imu-starting-after-the-first-image-warns", RUN2, 0,
         [r"(?i)WARNING.*(first IMU sample|IMU (starts|begins)|before the IMU)"],
         mutate=lambda s, t: keep_imu(s, lambda x: x >= 1.0), slow=True),
    Case("moving-slice-too-short-says-why", ["run", "{seq}", "--config", "euroc-stereo", "--out", "{out}"], 1,
         [r"(?i)(WARNING|error).*(not|never) initiali[sz]ed", r"status: not_initialised"], base="moving",
         slow=True),
]


def _fake_run(where: Path) -> None:
    from test_viz_rerun import write_run_dir

    write_run_dir(where, n=3)


def _command_exists(cmd: str) -> None:
    assert Path(cmd).is_file() or shutil.which(cmd), f"'{cmd}' is neither a file nor on the PATH"


def _small_tmpfs(where: Path) -> None:
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(where)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.decode().strip()}")


def _scramble_png_body(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[200:-200] = bytes(len(data) - 400)  # header and IEND kept: only a decoder can tell
    put(p, bytes(data))


# -- fixtures --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_base(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("base") / "sim"
    r = vio("simulate", "--features-only", "--duration", str(SIM_SECONDS), "--seed", "3", "--out", str(out),
            cwd=out.parent)
    assert r.returncode == 0, r.stderr
    return out


def _base(name: str | None, sim_base: Path) -> Path | None:
    if name is None:
        return None
    if name == "sim":
        return sim_base
    if name == "micro":
        return shared_path("euroc", "V1_01_easy_micro")
    if name == "moving":
        return shared_path("euroc", "V1_01_easy_moving")
    raise ValueError(name)


def _params() -> list:
    out = []
    for c in CASES:
        marks = []
        if c.slow:
            marks.append(pytest.mark.slow)
        if c.xfail:
            marks.append(pytest.mark.xfail(strict=True, reason=LEAD))
        out.append(pytest.param(c, id=c.id, marks=marks))
    return out


@pytest.mark.parametrize("case", _params())
def test_bad_input(case: Case, sim_base: Path, tmp_path: Path) -> None:
    base = _base(case.base, sim_base)
    seq = copy_sequence(base, tmp_path / "seq") if base is not None else tmp_path / "seq"
    if case.mutate is not None:
        case.mutate(seq, tmp_path)
    fill = {"seq": str(seq), "out": str(tmp_path / "out"), "tmp": str(tmp_path), "tracks": str(seq / "tracks.csv")}
    argv = [a.format(**fill) for a in case.argv]
    try:
        r = vio(*argv, cwd=tmp_path)
        out = r.stdout + r.stderr
        assert "Traceback" not in out, out
        assert r.returncode in (case.rc if isinstance(case.rc, tuple) else (case.rc,)), out
        for pat in case.expect:
            assert re.search(pat, out, re.M), f"{pat!r} not in:\n{out}"
        for pat in case.absent:
            assert not re.search(pat, out), f"{pat!r} in:\n{out}"
        if r.returncode == 2:
            errors = [ln for ln in r.stderr.splitlines() if " error: " in ln or ln.startswith("usage:")]
            assert errors, "an error line on stderr"
        if case.check is not None:
            case.check(tmp_path, out)
    finally:
        if os.path.ismount(tmp_path / "out"):
            subprocess.run(["umount", str(tmp_path / "out")], capture_output=True)


def test_the_matrix_covers_each_case_once():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


# -- Ctrl-C ----------------------------------------------------------------------------------------------------
def test_ctrl_c_keeps_every_file_valid(sim_base: Path, tmp_path: Path) -> None:
    seq = copy_sequence(sim_base, tmp_path / "seq")
    out = tmp_path / "out"
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "vio", "run", str(seq), "--tracks", str(seq / "tracks.csv"),
                                 "--out", str(out)], cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=err,
                                text=True, preexec_fn=default_sigint)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120 and proc.poll() is None:  # interrupt once 10 poses are written
            time.sleep(0.02)
            traj = out / "trajectory.txt"
            if traj.exists() and traj.read_text().count("\n") > 10:
                proc.send_signal(signal.SIGINT)
                break
        stdout, _ = proc.communicate(timeout=120)
    text = (tmp_path / "stderr.txt").read_text()
    assert "Traceback" not in text
    assert proc.returncode == 130, text
    assert "vio run: interrupted" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and 0 < s["frames"] < SIM_SECONDS * 20
    for name in ("trajectory.txt", "trajectory_imu_rate.txt"):
        rows = [ln for ln in lines(out / name) if not ln.startswith("#")]
        assert rows and all(len(ln.split()) == 8 for ln in rows), name
    timing = lines(out / "timing.csv")
    assert len(timing) == s["frames"] + 1 and {len(ln.split(",")) for ln in timing} == {len(timing[0].split(","))}
    cov = [ln for ln in lines(out / "covariance.csv") if not ln.startswith("#")]
    assert len({len(ln.split(",")) for ln in cov}) == 1
    assert not list(out.glob("*.tmp"))
