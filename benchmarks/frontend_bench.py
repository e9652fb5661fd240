"""Front-end benchmark: accuracy against simulated truth, behaviour and speed on the real EuRoC slices.

    .venv/bin/python benchmarks/frontend_bench.py [--sim-duration 10] [--repeats 3] [--no-sim]

1. Simulated sequences (``vio.sim``, rendered images, exact poses): every track's first observation is
   ray-cast onto the scene's textured surfaces at the true pose; later observations (left and right
   camera) are compared with the projection of that 3D point. Reported: the share of observations
   within 1 px of the true projection, the share beyond 3 px ("outliers"), mean track length,
   features and stereo matches per frame.
2. Real slices ``../shared/data/euroc/V1_01_easy_micro`` (95 stereo PNG frames, almost still) and
   ``V1_01_easy_moving`` (10 JPEG stereo frames): features and stereo matches per frame, track survival
   over the slice, mean track length, and a picture (docs/img/frontend_tracks.png).
3. Speed: median ms per frame (752x480, 200 features), mono and stereo, with ``cv2.setNumThreads(1)``
   and OpenCV's default. Wall-clock time and, for one thread, the thread's CPU time (``time.thread_time``)
   — the machine is shared, so the CPU time is the figure that does not depend on the neighbours' load.
4. ``--render DIR`` (an ASL folder from ``vio simulate``): ms per frame by stage on that render — image
   decoding (``vio.io.images.read_image_file``), temporal KLT, RANSAC, detection, stereo, the whole
   tracker and decoding + tracker — mono and stereo. Each figure is the median over frames of the
   fastest of ``--passes`` passes (the work per frame is deterministic, so the fastest pass is the
   least disturbed by other processes). ``--compare ROOT`` runs the same measurement with another
   checkout of vio (``PYTHONPATH=ROOT``) in alternation with this one (``--ab-runs`` each) and prints
   both, as medians over the runs. Then the effect of :class:`vio.io.prefetch.Prefetcher`: wall time of
   ``Sequence.events()`` + tracking with lazy decoding in the loop against decoding in the prefetch
   thread, on one core and on two (``os.sched_setaffinity``).

Prints Markdown tables. Run it under ``taskset -c 1`` for one-core figures (the prefetch table sets its
own affinity).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from frontend import Tracker, TrackerConfig
from vio.calib import Calibration, euroc_calibration
from vio.types import CameraFrame, FrameTracks, ImuData

#: This checkout: where the pictures go, and the first side of ``--compare`` (its workers import vio from the
#: PYTHONPATH they are given, so the worker code imports nothing newer than the front end and vio's base).
ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def gyro_between(imu: ImuData, t0: int | None, t1: int, offset_ns: int = 0) -> ImuData | None:
    """IMU samples covering ``[t0, t1]`` (camera clock) plus one sample either side."""
    if t0 is None:
        return None
    a, b = t0 + offset_ns, t1 + offset_ns
    i0 = max(int(np.searchsorted(imu.t_ns, a, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(imu.t_ns, b, side="left")) + 1, len(imu))
    return ImuData(imu.t_ns[i0:i1], imu.gyro[i0:i1], imu.accel[i0:i1])


def load_slice(path: Path) -> tuple[list[CameraFrame], ImuData, str]:
    """Frames (decoded, stereo) and IMU of an ASL slice: ``vio.io`` when available, else cv2 directly."""
    try:
        from vio.io.sequence import open_sequence

        seq = open_sequence(path, cameras=[0, 1])
        frames = list(seq.frames(decode=True))
        return frames, seq.imu, "vio.io.open_sequence"
    except ImportError:  # pragma: no cover - fallback before vio.io existed
        pass
    mav0 = path / "mav0"
    rows = {k: [ln.strip().split(",") for ln in open(mav0 / f"cam{k}" / "data.csv")
                if ln.strip() and not ln.startswith("#")] for k in (0, 1)}
    frames = []
    for i, (r0, r1) in enumerate(zip(rows[0], rows[1])):
        imgs = {k: cv2.imread(str(mav0 / f"cam{k}" / "data" / r[1].strip()), cv2.IMREAD_GRAYSCALE)
                for k, r in ((0, r0), (1, r1))}
        frames.append(CameraFrame(int(r0[0]), i, imgs))
    a = np.loadtxt(mav0 / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = ImuData(a[:, 0].astype(np.int64), a[:, 1:4].copy(), a[:, 4:7].copy())
    return frames, imu, "cv2 (data.csv)"


def run_tracker(calib: Calibration, config: TrackerConfig, frames: list[CameraFrame], imu: ImuData | None
                ) -> tuple[list[FrameTracks], list[dict], list[dict], list[float], Tracker]:
    tr = Tracker(calib, config)
    out, timings, stats, cpu = [], [], [], []
    prev = None
    off = int(round(calib.time_offset_s * 1e9))
    for f in frames:
        g = gyro_between(imu, prev, f.t_ns, off) if imu is not None else None
        c0 = time.thread_time()
        ft = tr.track(f, g)
        cpu.append(time.thread_time() - c0)
        prev = f.t_ns
        out.append(ft)
        timings.append(dict(tr.timing))
        stats.append(dict(tr.stats))
    return out, timings, stats, cpu, tr


def track_lengths(tracks: list[FrameTracks], cam: int = 0) -> np.ndarray:
    count: dict[int, int] = {}
    for ft in tracks:
        c = ft.cameras.get(cam)
        if c is None:
            continue
        for i in c.ids.tolist():
            count[i] = count.get(i, 0) + 1
    return np.array(list(count.values()), dtype=float)


def survival(tracks: list[FrameTracks]) -> float:
    first = set(tracks[0].cameras[0].ids.tolist())
    last = set(tracks[-1].cameras[0].ids.tolist())
    return len(first & last) / max(len(first), 1)


def table(header: list[str], rows: list[list]) -> str:
    """A Markdown table, floats to 3 significant digits."""
    from vio.bench.table import markdown_table

    return markdown_table(header, [[f"{v:.3g}" if isinstance(v, float) else v for v in r] for r in rows])


# ----------------------------------------------------------------------------------------------
# simulated truth
# ----------------------------------------------------------------------------------------------
class RayCaster:
    """Nearest intersection of rays with the scene's textured rectangles (tiles)."""

    def __init__(self, scene) -> None:
        C = np.array([t.corners for t in scene.tiles], dtype=float)  # (T, 4, 3)
        self.C0 = C[:, 0]
        self.eu = C[:, 1] - C[:, 0]
        self.ev = C[:, 3] - C[:, 0]
        n = np.cross(self.eu, self.ev)
        self.n = n / np.linalg.norm(n, axis=1, keepdims=True)

    def cast(self, p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` where rays ``p + s d`` (s > 0) first hit a tile (NaN when none)."""
        d = np.asarray(d, dtype=float).reshape(-1, 3)
        denom = d @ self.n.T  # (N, T)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((self.C0 - p) * self.n).sum(axis=1)[None, :] / denom
        X = p[None, None, :] + s[..., None] * d[:, None, :]  # (N, T, 3)
        rel = X - self.C0[None]
        u = (rel * self.eu[None]).sum(-1) / (self.eu * self.eu).sum(-1)[None]
        v = (rel * self.ev[None]).sum(-1) / (self.ev * self.ev).sum(-1)[None]
        ok = (s > 1e-3) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1) & np.isfinite(s)
        s = np.where(ok, s, np.inf)
        k = np.argmin(s, axis=1)
        best = s[np.arange(len(d)), k]
        out = p[None, :] + best[:, None] * d
        out[~np.isfinite(best)] = np.nan
        return out


def sim_case(name: str, trajectory: str, duration: float, stereo: bool, configs: dict[str, TrackerConfig],
             seed: int = 1) -> list[dict]:
    """Render one simulated sequence and score each tracker configuration on it."""
    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    res = make_sequence_in_memory(SimConfig(trajectory=trajectory, duration_s=duration, seed=seed, stereo=stereo))
    calib = res.calibration
    t0 = time.perf_counter()
    frames = list(res.frames())
    t_render = time.perf_counter() - t0
    caster = RayCaster(res.scene)
    renderer = res.renderer
    poses = []
    for k in range(len(frames)):
        R, p = res.spline.pose([res.exposure_time_ns(k)])
        poses.append({c: renderer.camera_pose(c, R[0], p[0]) for c in calib.cam_ids})
    out = []
    for cname, config in configs.items():
        tracks, _, stats, _, _ = run_tracker(calib, config, frames, res.imu)
        X_of: dict[int, np.ndarray] = {}
        errs: dict[int, list[np.ndarray]] = {k: [] for k in calib.cam_ids}
        ages_of: dict[int, list[np.ndarray]] = {}
        depth_cache: dict[int, np.ndarray] = {}
        n_new = n_no_truth = 0
        for k, ft in enumerate(tracks):
            c0 = ft.cameras[calib.cam_ids[0]]
            new = np.array([i not in X_of for i in c0.ids.tolist()], dtype=bool)
            if np.any(new):
                R_GC, p_GC = poses[k][calib.cam_ids[0]]
                b = np.c_[c0.xy[new], np.ones(int(new.sum()))]
                X = caster.cast(p_GC, b @ R_GC.T)
                if hasattr(res, "depth"):
                    # the renderer paints tiles in order: where it shows another surface than the nearest
                    # one (its depth image disagrees), there is no truth for the track: leave it out
                    if k not in depth_cache:
                        depth_cache.clear()
                        depth_cache[k] = res.depth(k, calib.cam_ids[0])
                    D = depth_cache[k]
                    iu = np.clip(np.round(c0.uv[new]).astype(int), 0, [D.shape[1] - 1, D.shape[0] - 1])
                    z_img = D[iu[:, 1], iu[:, 0]]
                    z_ray = ((X - p_GC) @ R_GC)[:, 2]
                    bad = ~(np.abs(z_ray - z_img) < 0.05 * np.maximum(z_img, 1e-3))
                    X[bad] = np.nan
                    n_no_truth += int(bad.sum())
                n_new += int(new.sum())
                for i, x in zip(c0.ids[new].tolist(), X):
                    X_of[i] = x
            for cam_id, ct in ft.cameras.items():
                if len(ct) == 0:
                    continue
                R_GC, p_GC = poses[k][cam_id]
                X = np.array([X_of.get(i, np.full(3, np.nan)) for i in ct.ids.tolist()])
                with np.errstate(invalid="ignore"):
                    uv_true = calib.cameras[cam_id].project((X - p_GC) @ R_GC)
                e = np.linalg.norm(ct.uv - uv_true, axis=1)
                ages = ct.ages
                if cam_id == calib.cam_ids[0]:  # first left observations define the truth: skip them
                    e, ages = e[ct.ages > 1], ages[ct.ages > 1]
                fin = np.isfinite(e)
                errs[cam_id].append(e[fin])
                ages_of.setdefault(cam_id, []).append(ages[fin])
        all_e = np.concatenate([np.concatenate(v) for v in errs.values() if v])
        all_a = np.concatenate([np.concatenate(v) for v in ages_of.values() if v])
        lengths = track_lengths(tracks)
        n_feat = [len(ft.cameras[calib.cam_ids[0]]) for ft in tracks]
        n_st = [len(ft.cameras[calib.cam_ids[1]]) for ft in tracks] if stereo else [0]
        per_cam = {k: np.concatenate(v) for k, v in errs.items() if v}
        by_age = {}
        for lo, hi in ((1, 5), (5, 10), (10, 20), (20, 40), (40, 10**9)):
            m = (all_a >= lo) & (all_a < hi)
            if m.any():
                by_age[f"{lo}-{hi - 1}" if hi < 10**9 else f"{lo}+"] = (float(np.mean(all_e[m] < 1.0)),
                                                                       float(np.median(all_e[m])), int(m.sum()))
        out.append({
            "name": name, "config": cname, "frames": len(frames), "render_s": t_render,
            "within_1px": float(np.mean(all_e < 1.0)), "beyond_3px": float(np.mean(all_e > 3.0)),
            "median_err": float(np.median(all_e)), "p98_err": float(np.percentile(all_e, 98)),
            "within_1px_cam": {k: float(np.mean(v < 1.0)) for k, v in per_cam.items()},
            "mean_track_len": float(lengths.mean()), "features": float(np.mean(n_feat)),
            "stereo": float(np.mean(n_st)), "n_obs": int(all_e.size),
            "ransac_rejected": float(np.mean([s.get("ransac", 0) for s in stats[1:]])),
            "errors": all_e, "ages": all_a, "by_age": by_age,
            "no_truth": n_no_truth / max(n_new, 1),
        })
    return out


# ----------------------------------------------------------------------------------------------
# prediction quality and the first pass's pyramid levels, from the same inputs
# ----------------------------------------------------------------------------------------------
def levels_study(trajectory: str, duration: float, levels: tuple[int, ...] = (0, 1, 2, 3)) -> list[list]:
    """Run the default tracker over a rendered mono sequence, recording each frame's LK inputs; then track
    the same points from the same predictions with a first pass of each number of levels and compare
    with the true displacement (ray-cast at the previous true pose, projected at the current one).
    Also returns the prediction errors (rotation only; rotation + last unexplained flow)."""
    import frontend.tracker as tracker_module
    from frontend.klt import LKParams, track_fb
    from frontend.undistort import undistort_points
    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    res = make_sequence_in_memory(SimConfig(trajectory=trajectory, duration_s=duration, seed=1, stereo=False))
    calib, cam = res.calibration, res.calibration.cameras[0]
    frames = list(res.frames())
    caster = RayCaster(res.scene)
    poses = [res.renderer.camera_pose(0, *(a[0] for a in res.spline.pose([res.exposure_time_ns(k)])))
             for k in range(len(frames))]
    rec: list[tuple[int, np.ndarray, np.ndarray]] = []
    pred_err: list[np.ndarray] = []
    rot_err: list[np.ndarray] = []
    orig = tracker_module.track_fb_retry
    k_now = [0]

    def spy(prev, nxt, pts, init, *a):
        uv, keep, counts = orig(prev, nxt, pts, init, *a)
        rec.append((k_now[0], np.array(pts, np.float32).reshape(-1, 2), np.array(init, np.float32).reshape(-1, 2)))
        pred_err.append(np.linalg.norm(uv - init, axis=1)[keep])
        return uv, keep, counts

    tracker_module.track_fb_retry = spy
    try:
        tr = Tracker(calib, TrackerConfig())
        prev = None
        for k, f in enumerate(frames):
            k_now[0] = k
            tr.track(f, gyro_between(res.imu, prev, f.t_ns))
            prev = f.t_ns
            if tr.has_flow.any():
                rot_err.append(np.linalg.norm(tr.flow[tr.has_flow], axis=1))
    finally:
        tracker_module.track_fb_retry = orig
    imgs = [f.image(0) for f in frames]
    name = Path(trajectory).stem

    def row(what: str, lost: int | str, e: np.ndarray) -> list:
        return [name, what, lost, e.size, float(np.median(e)), float(np.percentile(e, 90)),
                float(np.percentile(e, 99)), f"{np.mean(e > 1):.3%}", f"{np.mean(e > 3):.3%}"]

    rows = [row("prediction error, rotation only", "-", np.concatenate(rot_err)),
            row("prediction error, rotation + last flow", "-", np.concatenate(pred_err))]
    for L in levels:
        errs, lost = [], 0
        for k, pts, init in rec:
            (R0, p0), (R1, p1) = poses[k - 1], poses[k]
            X = caster.cast(p0, np.c_[undistort_points(cam, pts), np.ones(len(pts))] @ R0.T)
            with np.errstate(invalid="ignore"):
                truth = cam.project((X - p1) @ R1)
            has_truth = np.all(np.isfinite(truth), axis=1)
            uv, keep, _ = track_fb(imgs[k - 1], imgs[k], pts, init, LKParams(9, L, 15, 0.03), 0.5, 30.0)
            errs.append(np.linalg.norm(uv - truth, axis=1)[keep & has_truth])
            lost += int(np.sum(~keep & has_truth))
        rows.append(row(f"first pass, {L} level(s): error", lost, np.concatenate(errs)))
    return rows


# ----------------------------------------------------------------------------------------------
# speed by stage on a render, A/B against another checkout
# ----------------------------------------------------------------------------------------------
STAGES = ["decode", "klt", "ransac", "detect", "stereo", "tracker", "decode + tracker"]
#: Column titles of STAGES (medians over frames, detection: the mean).
TITLES = ["decode", "temporal KLT", "RANSAC", "detection (mean)", "stereo", "tracker", "decode + tracker"]


def stage_worker(render: str, mono: bool, frames: int, passes: int) -> dict:
    """Per-stage ms per frame of the vio on ``sys.path`` (run in a subprocess by :func:`stage_ab`).

    The tracker's stage clock is switched to the thread's CPU time (``time.thread_time``; about 9 µs a
    call here, ~0.1 ms per frame), so that the stages do not count the time other processes hold the core.
    """
    import types

    import frontend.tracker

    frontend.tracker.time = types.SimpleNamespace(perf_counter=time.thread_time)
    cv2.setNumThreads(1)
    from vio.io.images import read_image_file
    from vio.io.sequence import open_sequence

    seq = open_sequence(render, cameras=[0] if mono else [0, 1])
    n = min(frames, seq.num_frames)
    paths = [[seq.image_path(i, k) for k in seq.cam_ids] for i in range(n)]
    decode = np.full((passes, n), np.inf)
    for p in range(passes):
        for i, pp in enumerate(paths):
            t = time.thread_time()
            for q in pp:
                read_image_file(q)
            decode[p, i] = time.thread_time() - t
    frame_list = [f for _, f in zip(range(n), seq.frames(decode=True))]
    calib = seq.calib
    stage = {k: np.full((passes, n), np.nan) for k in ("klt", "ransac", "detect", "stereo", "tracker")}
    feats, matches = [], []
    for p in range(passes):
        tracks, timing, _, _, _ = run_tracker(calib, TrackerConfig(), frame_list, seq.imu)
        for i, tm in enumerate(timing):
            for k in ("klt", "ransac", "detect", "stereo"):
                stage[k][p, i] = tm.get(k, 0.0)
            stage["tracker"][p, i] = tm["total"]
        feats = [len(t.cameras[seq.cam_ids[0]]) for t in tracks]
        matches = [len(t.cameras[seq.cam_ids[1]]) for t in tracks] if not mono else [0]
    best = {k: np.nanmin(v[:, 1:], axis=0) for k, v in stage.items()}  # first frame excluded
    best["decode"] = decode[:, 1:].min(axis=0)
    best["decode + tracker"] = best["decode"] + best["tracker"]
    out = {k: 1e3 * float(np.median(v)) for k, v in best.items()}
    out["detect"] = 1e3 * float(np.mean(best["detect"]))  # most frames detect nothing: the mean is the cost
    out["p95 decode + tracker"] = 1e3 * float(np.percentile(best["decode + tracker"], 95))
    out["features"] = float(np.mean(feats))
    out["stereo matches"] = float(np.mean(matches))
    return out


def stage_ab(render: str, compare: str | None, runs: int, frames: int, passes: int) -> None:
    """Print the per-stage table for this checkout (and ``compare``), mono and stereo, runs alternated."""
    roots = {"this branch": str(ROOT)} | ({"compare": str(Path(compare).resolve())} if compare else {})
    res: dict[tuple[str, bool], list[dict]] = {}
    for _ in range(runs):
        for label, root in roots.items():
            for mono in (True, False):
                env = dict(os.environ, PYTHONPATH=root)
                arg = json.dumps({"render": render, "mono": mono, "frames": frames, "passes": passes})
                r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--stage-worker", arg], env=env,
                                   capture_output=True, text=True, check=True)
                res.setdefault((label, mono), []).append(json.loads(r.stdout.strip().splitlines()[-1]))
    cols = STAGES + ["p95 decode + tracker", "features", "stereo matches"]
    rows = []
    for (label, mono), rs in res.items():
        name = roots[label] if label == "compare" else "this branch"
        rows.append([name, "mono" if mono else "stereo"] + [float(np.median([r[c] for r in rs])) for c in cols])
    print(f"## Speed by stage on {render} ({frames} frames, CPU ms per frame, one OpenCV thread; median over "
          f"{runs} alternated runs of the per-frame fastest of {passes} passes)\n")
    print(table(["code", "mode"] + TITLES + cols[len(STAGES):], rows))
    print(f"\nload average now: {os.getloadavg()[0]:.2f}\n")


def prefetch_effect(render: str, frames: int, repeats: int) -> None:
    """Wall ms per frame of events() + tracking: lazy decoding in the loop vs the prefetch thread."""
    from vio.io.prefetch import Prefetcher
    from vio.io.sequence import open_sequence
    from vio.types import CameraFrame as Frame

    seq = open_sequence(render, cameras=[0, 1])
    n = min(frames, seq.num_frames)
    stop_ns = int(seq.frame_times_ns[n - 1])

    def consume(events) -> tuple[float, float]:
        tr = Tracker(seq.calib, TrackerConfig())
        imu_t, imu_g, prev, k = [], [], None, 0
        t0, c0 = time.perf_counter(), time.process_time()
        for ev in events:
            if isinstance(ev, Frame):
                g = None
                if prev is not None and imu_t:
                    g = ImuData(np.array(imu_t, np.int64), np.array(imu_g), np.zeros((len(imu_t), 3)))
                tr.track(ev, g)
                prev, k = ev.t_ns, k + 1
                imu_t, imu_g = imu_t[-1:], imu_g[-1:]
                if ev.t_ns >= stop_ns:
                    break
            else:
                imu_t.append(ev.t_ns)
                imu_g.append(ev.gyro)
        return (time.perf_counter() - t0) / k, (time.process_time() - c0) / k

    rows = []
    cores0 = os.sched_getaffinity(0)
    for cores in ({1}, {0, 1}):
        os.sched_setaffinity(0, cores)
        cv2.setNumThreads(1)
        for name in ("events(), lazy decoding in the loop", "Prefetcher(events(decode=True), depth=4)"):
            walls, cpus = [], []
            for _ in range(repeats):
                if name.startswith("Prefetcher"):
                    with Prefetcher(seq.events(decode=True), depth=4,
                                    batch_until=lambda ev: isinstance(ev, Frame)) as it:
                        w, c = consume(it)
                else:
                    w, c = consume(seq.events())
                walls.append(w)
                cpus.append(c)
            wall = 1e3 * float(np.median(walls))
            rows.append([len(cores), name, wall, 1e3 * float(np.median(cpus)), 50.0 / wall])
    os.sched_setaffinity(0, cores0)
    print(f"## Prefetch: Sequence.events() + stereo tracking on {render} ({n} frames; median of {repeats})\n")
    print(table(["cores", "reading", "wall ms per frame", "process CPU ms per frame", "x real time (20 Hz)"], rows))
    print(f"\nload average now: {os.getloadavg()[0]:.2f}\n")


# ----------------------------------------------------------------------------------------------
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-duration", type=float, default=10.0, help="seconds per simulated sequence")
    ap.add_argument("--repeats", type=int, default=5, help="passes over each slice for the timing")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulated part")
    ap.add_argument("--no-real", action="store_true", help="skip the real slices")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--render", help="ASL folder of a render (vio simulate): speed by stage and prefetch")
    ap.add_argument("--compare", metavar="ROOT", help="another vio checkout to compare with (--render)")
    ap.add_argument("--ab-runs", type=int, default=3, help="alternated runs per checkout (--render)")
    ap.add_argument("--passes", type=int, default=3, help="passes per run (--render)")
    ap.add_argument("--frames", type=int, default=200, help="frames of the render to use")
    ap.add_argument("--levels", action="store_true",
                    help="only the prediction / pyramid-levels study on rendered mono sequences")
    ap.add_argument("--stage-worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.stage_worker:
        print(json.dumps(stage_worker(**json.loads(args.stage_worker))))
        return 0
    from vio.bench.paths import EUROC_GT, SHARED_DATA

    if args.levels:
        rows = [r for t in ("figure8", "drone", "handheld", str(EUROC_GT / "V1_02_medium.txt"))
                for r in levels_study(t, args.sim_duration)]
        print(f"## Prediction and first-pass pyramid levels ({args.sim_duration:g} s rendered mono, seed 1; "
              "the same inputs for every level; error against the true displacement)\n")
        print(table(["sequence", "what", "lost", "kept", "median px", "p90 px", "p99 px", "beyond 1 px",
                     "beyond 3 px"], rows))
        return 0
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores, shared machine)\n")
    if args.render:
        stage_ab(args.render, args.compare, args.ab_runs, args.frames, args.passes)
        prefetch_effect(args.render, args.frames, args.ab_runs)

    # ---- real slices: behaviour
    data = SHARED_DATA / "euroc"
    slices = {"V1_01_easy_micro": data / "V1_01_easy_micro", "V1_01_easy_moving": data / "V1_01_easy_moving"}
    loaded = {}
    for name, path in slices.items():
        if args.no_real:
            break
        if not path.exists():
            print(f"(skipping {name}: {path} not found)")
            continue
        loaded[name] = load_slice(path)
    rows = []
    picture = None
    for name, (frames, imu, _reader) in loaded.items():
        for stereo in (False, True):
            calib = euroc_calibration(stereo)
            tracks, timing, stats, _, tr = run_tracker(calib, TrackerConfig(), frames, imu)
            feats = np.mean([len(t.cameras[0]) for t in tracks])
            st = np.mean([len(t.cameras[1]) for t in tracks]) / feats if stereo else float("nan")
            st_n = np.mean([len(t.cameras[1]) for t in tracks]) if stereo else float("nan")
            rej = np.mean([s.get("ransac", 0) for s in stats[1:]])
            fb = np.mean([s.get("forward_backward", 0) for s in stats[1:]])
            new = np.mean([s.get("new", 0) for s in stats[1:]])
            rows.append([name, "stereo" if stereo else "mono", len(frames), feats,
                         st_n if stereo else "-", f"{st:.1%}" if stereo else "-",
                         f"{survival(tracks):.1%}", float(track_lengths(tracks).mean()), new, fb, rej])
            if stereo and name.endswith("moving"):
                picture = tr.debug_image(frames[-1], tracks[-1])
    if not loaded:
        return 0 if args.no_sim else sim_part(args)
    print(f"## Real slices (reader: {next(iter(loaded.values()))[2]})\n")
    print(table(["slice", "mode", "frames", "features/frame", "stereo matches/frame", "stereo share",
                 "survival first->last", "mean track length", "new/frame", "FB rejected/frame",
                 "RANSAC rejected/frame"], rows))
    print()
    if picture is not None and not args.no_plot:
        IMG.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(IMG / "frontend_tracks.png"), picture)
        print(f"picture: {IMG / 'frontend_tracks.png'} (V1_01_easy_moving, last frame, colour = track age)\n")

    # ---- speed
    speed_rows = []
    stage_rows = []
    default_threads = cv2.getNumThreads()
    for name, (frames, imu, _) in loaded.items():
        for stereo in (False, True):
            calib = euroc_calibration(stereo)
            for threads in (1, default_threads):
                cv2.setNumThreads(threads)
                wall, cpu, stages = [], [], {}
                for _ in range(args.repeats):
                    _, timing, _, c, _ = run_tracker(calib, TrackerConfig(), frames, imu)
                    wall.append([t["total"] for t in timing[1:]])
                    cpu.append(c[1:])
                    for t in timing[1:]:
                        for k, v in t.items():
                            stages.setdefault(k, []).append(v)
                wall_a, cpu_a = np.array(wall), np.array(cpu)
                # the tracker is deterministic, so every pass does the same work per frame: the fastest
                # pass of each frame is the best estimate of its uncontended time on a shared machine
                speed_rows.append([name, "stereo" if stereo else "mono", threads, wall_a.size,
                                   1e3 * float(np.median(wall_a)),
                                   1e3 * float(np.median(cpu_a)) if threads == 1 else "-",
                                   1e3 * float(np.median(wall_a.min(axis=0))),
                                   1e3 * float(np.median(cpu_a.min(axis=0))) if threads == 1 else "-",
                                   1e3 * float(np.percentile(wall_a, 90))])
                if threads == 1:
                    order = ["preprocess", "predict", "klt", "undistort", "ransac", "detect", "stereo", "total"]
                    stage_rows.append([name, "stereo" if stereo else "mono"]
                                      + [1e3 * float(np.median(stages[k])) if k in stages else "-" for k in order])
    cv2.setNumThreads(default_threads)
    print("## Speed (752x480, 200 features; ms per frame, first frame excluded)\n")
    print(table(["slice", "mode", "OpenCV threads", "frames timed", "median wall ms", "median CPU ms",
                 "median of per-frame fastest pass, wall ms", "same, CPU ms", "p90 wall ms"], speed_rows))
    print(f"\nload average now: {os.getloadavg()[0]:.2f}\n")
    print("Median wall ms per stage (1 thread):\n")
    print(table(["slice", "mode", "preprocess", "predict", "klt", "undistort", "ransac", "detect", "stereo",
                 "total"], stage_rows))
    print()

    return 0 if args.no_sim else sim_part(args)


def sim_part(args: argparse.Namespace) -> int:
    """Track accuracy on simulated sequences against the true projections."""
    try:
        import vio.sim.simulate  # noqa: F401
    except ImportError:
        print("(vio.sim not available: simulated part skipped)")
        return 0
    cases = [("figure8 stereo", "figure8", True), ("handheld stereo", "handheld", True),
             ("drone mono", "drone", False)]
    configs = {"default": TrackerConfig(), "max_track_length=10": TrackerConfig(max_track_length=10)}
    sims = [r for n, tr, st in cases for r in sim_case(n, tr, args.sim_duration, st, configs)]
    print(f"## Simulated sequences ({args.sim_duration:g} s each, EuRoC rig, rendered images, exact truth)\n")
    srows = []
    for r in sims:
        cams = ", ".join(f"cam{k} {v:.1%}" for k, v in r["within_1px_cam"].items())
        srows.append([r["name"], r["config"], r["frames"], r["n_obs"], f"{r['within_1px']:.2%}", cams,
                      f"{r['beyond_3px']:.2%}", r["median_err"], r["p98_err"], r["mean_track_len"], r["features"],
                      r["stereo"] if r["stereo"] else "-", r["ransac_rejected"], f"{r['no_truth']:.1%}"])
    print(table(["sequence", "config", "frames", "observations", "within 1 px", "per camera",
                 "beyond 3 px (outliers)", "median err px", "p98 err px", "mean track length", "features/frame",
                 "stereo matches/frame", "RANSAC rejected/frame", "tracks without truth"], srows))
    print("\nWithin 1 px (and median error, px) by track age, default configuration:\n")
    ages = list(next(r for r in sims if r["config"] == "default")["by_age"])
    print(table(["sequence"] + [f"age {a}" for a in ages],
                [[r["name"]] + [f"{r['by_age'][a][0]:.1%} ({r['by_age'][a][1]:.2f})" if a in r["by_age"] else "-"
                                for a in ages] for r in sims if r["config"] == "default"]))
    sims = [r for r in sims if r["config"] == "default"]
    if not args.no_plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.2))
        bins = np.logspace(-3, 2, 60)
        for r in sims:
            ax.hist(np.clip(r["errors"], 1e-3, 100), bins=bins, histtype="step", label=r["name"])
        ax.axvline(1.0, color="k", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("distance to the true projection [px]")
        ax.set_ylabel("observations")
        ax.set_title("Front end on simulated sequences")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(IMG / "frontend_sim_errors.png", dpi=120)
        print(f"\nplot: {IMG / 'frontend_sim_errors.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
