"""Cost of rerun logging per frame: RunLogger.log_frame with images every k frames, JPEG or raw, and disabled.

    .venv/bin/python benchmarks/viz_logging.py [--frames 60]

Uses the EuRoC V1_01_easy micro images when ../shared/data is there (752x480 stereo), otherwise synthetic
images of the same size; 200 tracked features per camera with random filter statuses, an estimate with a
covariance and four timing entries per frame. Prints a Markdown table (time per frame, recording size).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vio.bench.paths import SHARED_DATA
from vio.bench.table import markdown_table
from vio.calib import euroc_calibration
from vio.types import CameraFrame, CameraTracks, Estimate, FrameTracks
from vio.viz.rerun_log import STATUS_COLORS, RunLogger

EUROC = SHARED_DATA / "euroc" / "V1_01_easy_micro"


def load_frames(n: int) -> tuple[list[CameraFrame], str]:
    if EUROC.exists():
        from vio.io.sequence import open_sequence

        seq = open_sequence(EUROC)
        return list(seq.frames(stop=n, decode=True)), "EuRoC V1_01_easy (micro) images"
    rng = np.random.default_rng(0)
    base = (rng.random((480, 752)) * 255).astype(np.uint8)
    import cv2

    base = cv2.GaussianBlur(base, (0, 0), 3)
    return [CameraFrame(10**18 + i * 50_000_000, i, {0: np.roll(base, i, 1), 1: np.roll(base, i + 5, 1)})
            for i in range(n)], "synthetic images"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    frames, source = load_frames(args.frames)
    rng = np.random.default_rng(1)
    statuses = list(STATUS_COLORS)
    items = []
    for i, f in enumerate(frames):
        ids = np.arange(i, i + 200)
        cams = {k: CameraTracks(k, ids, rng.random((200, 2)) * [752, 480], np.zeros((200, 2))) for k in (0, 1)}
        st = {int(j): statuses[int(rng.integers(len(statuses)))] for j in ids}
        est = Estimate(f.t_ns, np.array([0, 0, 0, 1.0]), np.array([0.01 * i, 0, 0]), np.zeros(3), np.zeros(3),
                       np.zeros(3), np.eye(6) * 1e-3)
        items.append((f, FrameTracks(f.t_ns, cams, i), est, st))
    timing = {"tracking_s": 0.01, "propagation_s": 0.001, "update_s": 0.01, "total_s": 0.021}
    calib = euroc_calibration()
    print(f"{len(frames)} frames, {source}, 2 x 200 features per frame\n")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for every, jq in ((1, 80), (1, None), (5, 80), (None, 80)):
            path = Path(tmp) / "b.rrd"
            lg = RunLogger(calib, save=path, image_every=every or 10**9, jpeg_quality=jq)
            t = time.perf_counter()
            for f, tr, est, st in items:
                lg.log_frame(f, tr, est, st, timing)
            dt = time.perf_counter() - t
            lg.close()
            rows.append(["on", every or "never", "JPEG q=" + str(jq) if jq else "raw", f"{1e3 * dt / len(items):.2f}",
                         f"{path.stat().st_size / 1e3 / len(items):.1f}"])
        lg = RunLogger(calib, enabled=False)
        t = time.perf_counter()
        for f, tr, est, st in items:
            lg.log_frame(f, tr, est, st, timing)
        rows.append(["off", "-", "-", f"{1e3 * (time.perf_counter() - t) / len(items):.4f}", 0])
    print(markdown_table(["logging", "images every", "encoding", "log_frame [ms/frame]", "recording [kB/frame]"],
                         rows))


if __name__ == "__main__":
    main()
