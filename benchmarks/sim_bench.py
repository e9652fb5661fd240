"""Simulator benchmark: rendered frames/s per camera (one core) and KLT features kept between frames.

Run: ``.venv/bin/python benchmarks/sim_bench.py [--frames N] [--shapes figure8,handheld,drone]``.
Prints a Markdown table; wall-clock and CPU (process) time are both reported, because the machine may be
shared (CPU time is what one core spends). Saves docs/img/sim_frame.png (a stereo pair) and
docs/img/sim_klt.png (features tracked between two frames).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from vio.bench.paths import REPO
from vio.bench.table import markdown_table
from vio.sim import SimConfig, make_sequence_in_memory


def klt_kept(a: np.ndarray, b: np.ndarray, max_corners: int = 400) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Features detected in ``a`` (goodFeaturesToTrack) and tracked into ``b`` (pyramidal LK, forward-backward
    check 1 px)."""
    pts = cv2.goodFeaturesToTrack(a, max_corners, 0.01, 10)
    if pts is None:
        return 0, 0, np.zeros((0, 2)), np.zeros((0, 2))
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None, winSize=(21, 21), maxLevel=3)
    fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)
    return int(len(pts)), int(ok.sum()), pts.reshape(-1, 2)[ok], nxt.reshape(-1, 2)[ok]


def bench(shape: str, frames: int, seed: int, rig: str = "euroc") -> dict:
    cfg = SimConfig(trajectory=shape, duration_s=frames / 20.0 + 0.2, seed=seed, static_s=0.0, rig=rig)
    t0 = time.perf_counter()
    res = make_sequence_in_memory(cfg)
    _ = res.renderer
    setup = time.perf_counter() - t0
    n = min(frames, len(res.camera_times_ns))
    w0, c0 = time.perf_counter(), time.process_time()
    imgs = [res.render_frame(k) for k in range(n)]
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    ncam = len(res.calibration.cam_ids)
    kept = [klt_kept(imgs[k - 1][0], imgs[k][0])[1] for k in range(1, n)]
    name = shape if rig == "euroc" else f"{shape} ({rig} rig)"
    return {"shape": name, "frames": n, "cams": ncam, "setup_s": setup, "wall_fps": n * ncam / wall,
            "cpu_fps": n * ncam / cpu, "klt_min": int(np.min(kept)), "klt_median": float(np.median(kept)),
            "imgs": imgs, "res": res}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--shapes", default="figure8,handheld,drone")
    ap.add_argument("--rigs", default="euroc,tumvi", help="rigs; the first shape is also rendered with the others")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (1 = the one-core figure)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    rows = []
    first = None
    for shape in args.shapes.split(","):
        r = bench(shape, args.frames, args.seed)
        rows.append(r)
        first = first or r
    others = [rg for rg in args.rigs.split(",") if rg != "euroc"]
    extra = {rg: bench(args.shapes.split(",")[0], args.frames, args.seed, rg) for rg in others}
    rows += list(extra.values())
    print(f"Simulator benchmark: {args.frames} stereo frames per shape (EuRoC rig 752x480, TUM-VI rig 512x512 "
          f"fisheye), OpenCV threads = {args.threads}\n")
    print(markdown_table(["trajectory", "frames x cams", "set-up [s]", "frames/s per camera (CPU)",
                          "frames/s per camera (wall)", "KLT kept min", "KLT kept median"],
                         [[r["shape"], f"{r['frames']} x {r['cams']}", f"{r['setup_s']:.1f}", f"{r['cpu_fps']:.1f}",
                           f"{r['wall_fps']:.1f}", r["klt_min"], f"{r['klt_median']:.0f}"] for r in rows]))
    img_dir = REPO / "docs" / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    pair = first["imgs"][len(first["imgs"]) // 2]
    cv2.imwrite(str(img_dir / "sim_frame.png"), np.hstack([pair[0], pair[min(1, len(pair) - 1)]]))
    if "tumvi" in extra:
        fe = extra["tumvi"]["imgs"][len(extra["tumvi"]["imgs"]) // 2]
        cv2.imwrite(str(img_dir / "sim_tumvi_frame.png"), np.hstack([fe[0], fe[min(1, len(fe) - 1)]]))
    k = len(first["imgs"]) // 2
    a, b = first["imgs"][k - 1][0], first["imgs"][k][0]
    _, _, p0, p1 = klt_kept(a, b)
    vis = cv2.cvtColor(b, cv2.COLOR_GRAY2BGR)
    for (x0, y0), (x1, y1) in zip(p0, p1):
        cv2.line(vis, (int(x0), int(y0)), (int(x1), int(y1)), (0, 255, 0), 1, cv2.LINE_AA)
        cv2.circle(vis, (int(x1), int(y1)), 2, (0, 0, 255), -1, cv2.LINE_AA)
    cv2.imwrite(str(img_dir / "sim_klt.png"), vis)
    long = make_sequence_in_memory(SimConfig(trajectory=first["shape"], duration_s=30.0, seed=args.seed))
    topview(long, img_dir / "sim_topview.png")
    imu_plot(long, img_dir / "sim_imu.png")
    print(f"\nsaved {img_dir / 'sim_frame.png'}, {img_dir / 'sim_klt.png'}, {img_dir / 'sim_topview.png'} and "
          f"{img_dir / 'sim_imu.png'}")


def imu_plot(res, path: Path, seconds: float = 10.0) -> None:
    """Synthesised IMU (ADIS16448 noise, random biases) against the ideal readings of the spline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.imu.t_ns
    m = t <= t[0] + int(seconds * 1e9)
    ts = (t[m] - t[0]) * 1e-9
    w = res.spline.angular_velocity_body(t[m])
    f = res.spline.specific_force(t[m])
    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for j, c in enumerate("rgb"):
        ax[0].plot(ts, res.imu.gyro[m, j], c, lw=0.5, alpha=0.6)
        ax[0].plot(ts, w[:, j], "k--", lw=0.8)
        ax[1].plot(ts, res.imu.accel[m, j], c, lw=0.5, alpha=0.6)
        ax[1].plot(ts, f[:, j], "k--", lw=0.8)
    ax[0].set_ylabel("gyro [rad/s]")
    ax[1].set_ylabel("accel [m/s²]")
    ax[1].set_xlabel("t [s]")
    ax[0].set_title(f"synthesised IMU ({res.config.trajectory}): x/y/z measured (colour), ideal ω_I and a_I (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def topview(res, path: Path) -> None:
    """Room outline, boxes, landmarks and the trajectory seen from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = res.scene
    fig, ax = plt.subplots(figsize=(6, 6))
    lo, hi = sc.room_min, sc.room_max
    ax.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], "k-", lw=2)
    wall = np.abs(sc.landmark_normals[:, 2]) < 0.5
    ax.scatter(sc.landmarks[wall & (sc.landmark_box < 0), 0], sc.landmarks[wall & (sc.landmark_box < 0), 1], s=1,
               c="0.6", label="wall landmarks")
    for b in sc.boxes:
        c = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * b.half[:2]
        xy = c @ b.R[:2, :2].T + b.center[:2]
        ax.fill(xy[:, 0], xy[:, 1], color="tab:orange", alpha=0.6)
    p = res.groundtruth.positions_xyz
    ax.plot(p[:, 0], p[:, 1], "b-", lw=1.5, label=f"trajectory ({res.config.trajectory})")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("simulated room (top view): walls, boxes, path")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
