"""Sequence I/O benchmark: image decoding throughput, open/parse times, bag reading, memory over a long sequence.

Run: ``.venv/bin/python benchmarks/io_bench.py [--passes 3] [--long 3000] [--render DIR]``. Prints Markdown
tables and saves ``docs/img/io_memory.png``. Uses ``../shared/data/euroc`` (V1_01_easy_micro, V1_01_easy_moving).
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from vio.bench.paths import REPO, SHARED_DATA
from vio.bench.table import markdown_table

DATA = SHARED_DATA / "euroc"


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Timer:
    """Wall and CPU (this process) time: the machine is shared, CPU time is the one-core figure."""

    def __enter__(self) -> Timer:
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def bench_decode(path: Path, passes: int) -> list[tuple[str, float, float, int]]:
    import cv2

    from vio.io.sequence import open_sequence

    seq = open_sequence(path)
    rows = []
    paths = [(seq.image_path(i, 0), seq.image_path(i, 1)) for i in range(seq.num_frames)]

    def run(name, fn):
        with Timer() as t:
            n = fn()
        rows.append((name, n / t.cpu if n else 0.0, n / t.wall if n else 0.0, n))

    def baseline(flag):
        n = 0
        for _ in range(passes):
            for a, b in paths:
                cv2.imread(a, flag)
                cv2.imread(b, flag)
                n += 1
        return n

    def lazy():
        n = 0
        for _ in range(passes):
            for f in seq.frames():
                f.image(0)
                f.image(1)
                n += 1
        return n

    def eager():
        n = 0
        for _ in range(passes):
            for _f in seq.frames(decode=True):
                n += 1
        return n

    def events():
        n = 0
        for _ in range(passes):
            for ev in seq.events():
                if hasattr(ev, "loaders"):
                    ev.image(0)
                    ev.image(1)
                    n += 1
        return n

    def fast_png():
        from vio.io.png import decode_gray8

        data = [(np.fromfile(a, np.uint8), np.fromfile(b, np.uint8)) for a, b in paths]
        n = 0
        for _ in range(passes):
            for a, b in data:
                if decode_gray8(a) is None or decode_gray8(b) is None:
                    return 0  # not this decoder's kind of PNG
                n += 1
        return n

    run("cv2.imread UNCHANGED (baseline)", lambda: baseline(cv2.IMREAD_UNCHANGED))
    run("cv2.imread GRAYSCALE (baseline)", lambda: baseline(cv2.IMREAD_GRAYSCALE))
    run("Sequence.frames() + frame.image(k) (lazy)", lazy)
    run("Sequence.frames(decode=True)", eager)
    run("Sequence.events() (all IMU samples + frames)", events)
    if paths and paths[0][0].lower().endswith(".png"):
        run("vio.io.png.decode_gray8 (bytes in memory; 0 pairs: not its kind of PNG)", fast_png)
    return rows


def bench_open() -> list[tuple[str, float, float]]:
    from vio.io.asl import read_imu_csv
    from vio.io.sequence import open_sequence

    micro = DATA / "V1_01_easy_micro"
    out = []
    with Timer() as t:
        for _ in range(5):
            read_imu_csv(micro / "mav0" / "imu0" / "data.csv")
    out.append(("read_imu_csv (29 120 lines)", t.cpu / 5 * 1e3, t.wall / 5 * 1e3))
    with Timer() as t:
        for _ in range(5):
            open_sequence(micro)
    out.append(("open_sequence(V1_01_easy_micro) (IMU + 2 cams + ground truth + calibration)",
                t.cpu / 5 * 1e3, t.wall / 5 * 1e3))
    return out


def bench_bags(tmp: Path, passes: int) -> list[tuple[str, float, float, float]]:
    from vio.io.asl_writer import AslWriter
    from vio.io.bag import write_bag
    from vio.io.sequence import open_sequence
    from vio.types import ImuData

    src = open_sequence(DATA / "V1_01_easy_micro")
    small = tmp / "asl"
    m = src.imu.t_ns <= src.frame_times_ns[-1]
    with AslWriter(small) as w:  # the 4.7 s with images (the full IMU would make the bag mostly IMU)
        w.write_imu(ImuData(src.imu.t_ns[m], src.imu.gyro[m], src.imu.accel[m]), src.calib.imu)
        for k in src.cam_ids:
            w.write_camera_calibration(k, src.calib.cameras[k], src.calib.T_IC[k], 20.0)
        for f in src.frames():
            for k in src.cam_ids:
                w.add_image(k, f.t_ns, f.image(k))
    a = open_sequence(small)
    rows = []
    for name, storage, comp in (("ROS 1 .bag, Image mono8", "ros1", False),
                                ("ROS 1 .bag, CompressedImage PNG", "ros1", True),
                                ("ROS 2 sqlite3, Image mono8", "sqlite3", False),
                                ("ROS 2 mcap, Image mono8", "mcap", False)):
        p = tmp / (name.split(",")[0].replace(" ", "_") + storage + str(comp) + (".bag" if storage == "ros1" else ""))
        write_bag(a, p, storage=storage, compressed=comp)
        t = time.perf_counter()
        b = open_sequence(p, calib=small)
        t_open = time.perf_counter() - t
        n = 0
        with Timer() as tm:
            for _ in range(passes):
                for f in b.frames():
                    f.image(0)
                    f.image(1)
                    n += 1
        rows.append((name, t_open * 1e3, n / tm.cpu, n / tm.wall))
    return rows


def bench_memory(tmp: Path, n_frames: int) -> tuple[list[int], list[float], list[float]]:
    """A long stereo sequence (20 Hz, ``n_frames``) whose images are links to the 95 real pairs."""
    from vio.io.asl_writer import CAM_HEADER, write_imu_csv
    from vio.io.sequence import open_sequence
    from vio.types import ImuData

    micro = DATA / "V1_01_easy_micro" / "mav0"
    src = open_sequence(micro.parent)
    root = tmp / "long" / "mav0"
    t_cam = src.frame_times_ns[0] + 50_000_000 * np.arange(n_frames, dtype=np.int64)
    for k in (0, 1):
        d = root / f"cam{k}" / "data"
        d.mkdir(parents=True)
        shutil.copy(micro / f"cam{k}" / "sensor.yaml", root / f"cam{k}" / "sensor.yaml")
        rows = [CAM_HEADER]
        for i, t in enumerate(t_cam):
            name = f"{t}.png"
            os.symlink(src.image_path(i % src.num_frames, k), d / name)
            rows.append(f"{t},{name}")
        (root / f"cam{k}" / "data.csv").write_text("\n".join(rows) + "\n")
    (root / "imu0").mkdir()
    shutil.copy(micro / "imu0" / "sensor.yaml", root / "imu0" / "sensor.yaml")
    t_imu = src.imu.t_ns[0] + 5_000_000 * np.arange(10 * n_frames, dtype=np.int64)
    reps = int(np.ceil(len(t_imu) / len(src.imu)))
    write_imu_csv(root / "imu0" / "data.csv", ImuData(t_imu, np.tile(src.imu.gyro, (reps, 1))[:len(t_imu)],
                                                      np.tile(src.imu.accel, (reps, 1))[:len(t_imu)]))
    seq = open_sequence(root.parent)
    gc.collect()
    tracemalloc.start()
    marks, rss, traced = [], [], []
    step = max(n_frames // 30, 1)
    for ev in seq.events():
        if hasattr(ev, "loaders"):
            ev.image(0)
            ev.image(1)
            if ev.index % step == 0 or ev.index == n_frames - 1:
                marks.append(ev.index)
                rss.append(rss_mb())
                traced.append(tracemalloc.get_traced_memory()[0] / 2**20)
    tracemalloc.stop()
    return marks, rss, traced


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--passes", type=int, default=3, help="passes over the 95 pairs")
    ap.add_argument("--long", type=int, default=3000, help="frames of the long synthetic sequence (memory)")
    ap.add_argument("--render", help="also decode this ASL folder (a vio simulate render: OpenCV-written PNGs)")
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if not DATA.exists():
        print(f"shared data not found: {DATA}")
        return 1
    print(f"cv2 {cv2.__version__}, cv2.setNumThreads(1), {os.cpu_count()} CPUs on the machine (shared; "
          f"load average {os.getloadavg()[0]:.1f})\n")
    print("## Decoding stereo 752x480 pairs (one core)\n")
    rows = []
    for name in ("V1_01_easy_micro", "V1_01_easy_moving"):
        passes = args.passes if name.endswith("micro") else 10 * args.passes
        kind = "PNG" if name.endswith("micro") else "JPEG"
        for label, cpu, wall, n in bench_decode(DATA / name, passes):
            rows.append([f"{name} ({kind})", label, f"{cpu:.0f}", f"{wall:.0f}", n])
    if args.render:
        for label, cpu, wall, n in bench_decode(Path(args.render), 1):
            rows.append([f"{Path(args.render).name} (render, PNG)", label, f"{cpu:.0f}", f"{wall:.0f}", n])
    print(markdown_table(["slice", "reader", "pairs/s (CPU time)", "pairs/s (wall)", "pairs"], rows, "llrrr"))
    print("\n## Opening\n")
    print(markdown_table(["what", "ms (CPU time)", "ms (wall)"],
                         [[label, f"{cpu:.0f}", f"{wall:.0f}"] for label, cpu, wall in bench_open()], "lrr"))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print("\n## Bags (95 stereo PNG pairs of V1_01_easy_micro + 941 IMU messages)\n")
        print(markdown_table(["bag", "open + index ms (wall)", "pairs/s (CPU time)", "pairs/s (wall)"],
                             [[label, f"{ms:.0f}", f"{cpu:.0f}", f"{wall:.0f}"]
                              for label, ms, cpu, wall in bench_bags(tmp, args.passes)], "lrrr"))
        marks, rss, traced = bench_memory(tmp, args.long)
    print(f"\n## Memory over a long sequence ({args.long} stereo frames, {args.long / 20:.0f} s, "
          f"{10 * args.long} IMU samples; events() + decode both images)\n")
    print(markdown_table(["frame", "RSS MB", "Python heap (tracemalloc) MB"],
                         [[marks[i], f"{rss[i]:.1f}", f"{traced[i]:.2f}"]
                          for i in sorted({0, len(marks) // 4, len(marks) // 2, 3 * len(marks) // 4, len(marks) - 1})],
                         "rrr"))
    growth = rss[-1] - rss[len(rss) // 10]
    print(f"\nRSS change from frame {marks[len(rss) // 10]} to {marks[-1]}: {growth:+.1f} MB; "
          f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3))
        ax.plot(marks, rss, label="RSS")
        ax.plot(marks, traced, label="Python heap (tracemalloc)")
        ax.set_xlabel("frame")
        ax.set_ylabel("MB")
        ax.set_ylim(bottom=0)
        ax.legend()
        ax.set_title(f"vio I/O memory while streaming {args.long} stereo frames")
        fig.tight_layout()
        out = REPO / "docs" / "img" / "io_memory.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100)
        print(f"\nplot: {out.relative_to(REPO)}")
    except ImportError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
