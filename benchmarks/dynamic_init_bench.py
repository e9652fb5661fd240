"""Dynamic initialisation benchmark: simulated windows that start at speed, in an ideal and in a hard world.

Run: ``.venv/bin/python benchmarks/dynamic_init_bench.py [--seeds 5] [--mono] [--world ideal|hard]
[--trajectories a,b] [-v]`` (``-v`` prints every case; ``--set key=value`` overrides a
:class:`DynamicInitConfig` field). Saves ``docs/img/dynamic_init_errors_{stereo,mono}[_hard].png``.

Worlds (features-only sequences of 2.3 s, ``vio.sim``, EuRoC rig):

* ``ideal``: simulated ADIS16448 IMU with random biases, 200 tracks per frame, 0.5 px white noise; the built-in
  shapes at t = 0 and the EuRoC ground truths at a random time in their first 60 s of motion where the speed
  is ≥ 0.5 m/s.
* ``hard``: the **recorded** V1_01 IMU (``../shared/data/euroc/V1_01_easy_micro/mav0/imu0/data.csv``: real
  vibration and a 0.08 rad/s gyro bias) along the V1_01 ground truth (the only trajectory recorded with that
  IMU) at random moving starts; tracks sparse (25 per frame in mono, 60 in stereo) and corrupted like a real
  front end's (:func:`corrupt`): 15 % of the tracks jump by 5-40 px at a random frame and follow the wrong
  point from then on, 2 % slide at 0.3-2 px per frame, 1 % of the observations are off by 5-30 px for one
  frame.

:func:`backend.dynamic_init.dynamic_initialize` is called as the estimator would: from 0.75 s after the first
frame, every 5 frames, until it returns a state (or 2 s have passed). Errors are at the initialisation frame
against the simulator's truth:

* velocity error: ``|R̂ᵀ v̂ - Rᵀ v|`` (body frame, independent of the yaw gauge) [m/s];
* gravity direction error: angle between the estimated and the true up vector in the body [deg];
* bias errors ``|b̂_g - b_g|`` [rad/s], ``|b̂_a - b_a|`` [m/s²];
* scale error of the window: ``|p̂_N - p̂_0| / |p_N - p_0| - 1``;
* NEES of ``[δθ, δv]`` (6 dof; truth rotated into the estimate's yaw gauge);
* ok: initialised within 2 s with velocity error < 0.1 m/s and gravity error < 1°.

Columns with two numbers are median / worst (largest magnitude) over the initialised cases; the start speed
is the true speed at the first frame (min / mean over the seeds). Time per attempt: process CPU time of each
call, median / max over all calls (refused ones included), with BLAS pinned to one thread
(``OPENBLAS_NUM_THREADS=1``, as ``vio`` does).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from backend.dynamic_init import DynamicInitConfig, dynamic_initialize  # noqa: E402
from vio.bench.paths import EUROC_GT, REPO, SHARED_DATA  # noqa: E402
from vio.bench.table import table_header, table_row  # noqa: E402
from vio.geometry import quat_to_rot, rot_z, so3_log, yaw_of  # noqa: E402
from vio.sim import SimConfig, make_sequence_in_memory  # noqa: E402
from vio.trajectory import read_trajectory  # noqa: E402
from vio.types import CameraTracks, FrameTracks  # noqa: E402

REAL_IMU = SHARED_DATA / "euroc" / "V1_01_easy_micro" / "mav0" / "imu0" / "data.csv"
TRAJECTORIES = ["figure8", "handheld", "drone", "V1_01_easy", "V1_02_medium", "V2_01_easy", "MH_01_easy"]


def corrupt(tracks: list[FrameTracks], focal: float, rng: np.random.Generator, jump_frac: float = 0.15,
            slide_frac: float = 0.02, gross_prob: float = 0.01) -> list[FrameTracks]:
    """Tracks with the errors of a real front end (module doc): jumped, sliding and gross-outlier
    observations; the same image offset is applied in every camera that shares the feature id."""
    ids = np.unique(np.concatenate([ct.ids for f in tracks for ct in f.cameras.values()]))
    start = {int(f): None for f in ids}
    for f in tracks:                                   # first frame of each track
        for ct in f.cameras.values():
            for i in ct.ids:
                if start[int(i)] is None:
                    start[int(i)] = f.t_ns
    u = rng.random(ids.size)
    jump = {int(i): (start[int(i)] + int(rng.uniform(0.1, 1.5) * 1e9), _ring(rng, 5.0, 40.0))
            for i in ids[u < jump_frac]}
    slide = {int(i): _ring(rng, 0.3, 2.0) for i in ids[(u >= jump_frac) & (u < jump_frac + slide_frac)]}
    out = []
    for f in tracks:
        gross = {}
        cams = {}
        for c, ct in f.cameras.items():
            xy = ct.xy.copy()
            for n, i in enumerate(ct.ids):
                i = int(i)
                d = np.zeros(2)
                if i in jump and f.t_ns >= jump[i][0]:
                    d += jump[i][1]
                if i in slide:
                    d += slide[i] * round((f.t_ns - start[i]) / 5e7)
                if i not in gross:
                    gross[i] = _ring(rng, 5.0, 30.0) if rng.random() < gross_prob else np.zeros(2)
                xy[n] += (d + gross[i]) / focal
            cams[c] = CameraTracks(c, ct.ids, ct.uv, xy, ct.ages)
        out.append(FrameTracks(f.t_ns, cams, f.frame_index))
    return out


def _ring(rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi)
    return rng.uniform(lo, hi) * np.array([np.cos(a), np.sin(a)])


def make_window(traj: str, seed: int, stereo: bool, world: str, seconds: float = 2.3):
    """The simulated sequence of one case and its start time [s] (module doc)."""
    from vio.sim.features import TrackOptions

    rng = np.random.default_rng([seed, 99])
    if world == "hard":
        path = EUROC_GT / "V1_01_easy.csv"
        start = moving_start(path, rng, length_s=seconds)
        sim = make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=start, duration_s=seconds + 0.1,
                                                seed=seed, features_only=True, stereo=stereo, real_imu=str(REAL_IMU),
                                                tracks=TrackOptions(max_features=60 if stereo else 25)))
        sim.tracks = [f for f in sim.tracks if f.t_ns >= sim.imu.t_ns[0]]
        focal = float(sim.calibration.cameras[sim.calibration.cam_ids[0]].intrinsics[0])
        sim.tracks = corrupt(sim.tracks, focal, np.random.default_rng([seed, 7]))
        return sim, start
    if traj in ("figure8", "handheld", "drone"):
        spec, start = traj, 0.0
    else:
        path = EUROC_GT / f"{traj}.txt"
        spec, start = str(path), moving_start(path, rng, length_s=seconds)
    return make_sequence_in_memory(SimConfig(trajectory=spec, start_s=start, duration_s=seconds, seed=seed,
                                             features_only=True, stereo=stereo)), start


def moving_start(path: Path, rng: np.random.Generator, min_speed: float = 0.5, span_s: float = 60.0,
                 length_s: float = 2.3) -> float:
    """A start time [s after the first pose] in the first ``span_s`` of motion where the speed ≥ min_speed."""
    tr = read_trajectory(path)
    t = tr.t_s - tr.t_s[0]
    p = tr.positions_xyz
    step = max(1, int(round(0.05 / np.median(np.diff(t)))))
    ts, ps = t[::step], p[::step]
    v = np.linalg.norm(np.gradient(ps, ts, axis=0), axis=1)
    moving = np.nonzero(v > 0.2)[0]
    t_move = ts[moving[0]] if moving.size else 0.0
    ok = np.nonzero((v >= min_speed) & (ts >= t_move + 1.0) & (ts <= t_move + span_s) & (ts < ts[-1] - length_s - 1))[0]
    return float(ts[rng.choice(ok)])


def truth_at(gt, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    i = int(np.argmin(np.abs(gt.t_ns - t_ns)))
    return quat_to_rot(gt.quat_xyzw[i]), gt.positions_xyz[i], gt.velocities[i], gt.biases[i]


def errors(res, gt) -> dict:
    R, p, v, b = truth_at(gt, res.t_ns)
    R0, p0, _, _ = truth_at(gt, res.frames[0].t_ns)
    z = np.array([0.0, 0.0, 1.0])
    # yaw gauge: rotation about z taking the true G into the estimate's G (from the first frame)
    Ry = rot_z(yaw_of(res.frames[0].R_GI @ R0.T))
    e = np.concatenate([so3_log(res.R_GI.T @ Ry @ R), Ry @ v - res.v_IinG])
    C = res.cov[np.ix_(np.r_[0:3, 6:9], np.r_[0:3, 6:9])]
    return {
        "v_err": float(np.linalg.norm(res.R_GI.T @ res.v_IinG - R.T @ v)),
        "g_err_deg": float(np.degrees(np.arccos(np.clip((R.T @ z) @ (res.R_GI.T @ z), -1, 1)))),
        "bg_err": float(np.linalg.norm(res.bg - b[:3])),
        "ba_err": float(np.linalg.norm(res.ba - b[3:])),
        "scale_err": float(np.linalg.norm(res.p_IinG - res.frames[0].p_IinG) / max(np.linalg.norm(p - p0), 1e-9) - 1),
        "nees": float(e @ np.linalg.solve(C, e)),
    }


def run_case(traj: str, seed: int, cfg: DynamicInitConfig, stereo: bool, world: str = "ideal") -> dict:
    sim, start = make_window(traj, seed, stereo, world)
    tracks = sim.tracks
    t0 = tracks[0].t_ns
    out = {"traj": traj, "seed": seed, "start_s": start, "ok": False, "initialised": False, "calls": 0,
           "wall_s": [], "cpu_s": [], "speed": float(np.linalg.norm(truth_at(sim.groundtruth, t0)[2]))}
    k = next(i for i, f in enumerate(tracks) if f.t_ns - t0 >= cfg.min_window_s * 1e9 - 1e6)
    while k < len(tracks) and tracks[k].t_ns - t0 <= 2.0e9 + 1e6:
        info: dict = {}
        w0, c0 = time.perf_counter(), time.process_time()
        res = dynamic_initialize(sim.imu, tracks[:k + 1], sim.calibration, cfg, info)
        out["wall_s"].append(time.perf_counter() - w0)
        out["cpu_s"].append(time.process_time() - c0)
        out["calls"] += 1
        out["reason"] = info.get("reason")
        out.setdefault("reasons", []).append(out["reason"])
        if res is not None:
            out.update(errors(res, sim.groundtruth))
            out["initialised"] = True
            out["t_init_s"] = (tracks[k].t_ns - t0) * 1e-9
            out["reproj_px"] = info["reproj_rms_px"]
            out["cond"] = info["condition_number"]
            out["sigma_v"] = float(np.sqrt(np.trace(res.cov[6:9, 6:9])))
            out["ok"] = out["v_err"] < 0.1 and out["g_err_deg"] < 1.0
            break
        k += 5
    return out


def estimator_run(traj: str, seed: int, seconds: float, stereo: bool = True, world: str = "ideal") -> dict:
    """ATE of :class:`backend.estimator.Estimator` started by its own dynamic initialisation (fed every frame
    from the first one; it tries the static initialiser, then ``dynamic_initialize`` from 0.75 s on, every
    ``dynamic_init_every`` frames) vs the same estimator started at the same frame from the true state with the
    static initialiser's covariance (the "static-start" reference: a still start knows v = 0)."""
    from backend.estimator import Estimator
    from backend.state import ImuState, StateManager
    from vio.eval.align import align_posyaw

    sim, _ = make_window(traj, seed, stereo, world, seconds)
    tracks, imu, gt = sim.tracks, sim.imu, sim.groundtruth
    t0 = tracks[0].t_ns
    out = {"traj": traj, "seed": seed}
    for mode in ("dynamic", "truth"):
        est = Estimator(sim.calibration)
        j, started, pos, ref = 0, False, [], []
        for fr in tracks:
            while j < len(imu) and imu.t_ns[j] <= fr.t_ns:
                est.feed_imu(imu[j])
                j += 1
            if mode == "truth" and not started:
                if "t_init_s" not in out or fr.t_ns - t0 < out["t_init_s"] * 1e9 - 1e6:
                    continue
                R, p, v, b = truth_at(gt, fr.t_ns)
                c = est.config.init
                P = np.zeros((15, 15))
                P[ImuState.TH, ImuState.TH] = R.T @ np.diag([c.sigma_rollpitch ** 2] * 2 + [c.sigma_yaw ** 2]) @ R
                P[ImuState.P, ImuState.P] = np.eye(3) * c.sigma_p ** 2
                P[ImuState.V, ImuState.V] = np.eye(3) * c.sigma_v ** 2
                P[ImuState.BG, ImuState.BG] = np.eye(3) * c.sigma_bg ** 2
                P[ImuState.BA, ImuState.BA] = np.eye(3) * c.sigma_ba ** 2
                est.sm = StateManager(ImuState(fr.t_ns, R, p, v, b[:3], b[3:]), P)
                started = True
            e = est.feed_tracks(fr)
            if e is None:
                continue
            if mode == "dynamic" and not started:
                out["t_init_s"] = (fr.t_ns - t0) * 1e-9
                out["reason"] = est.init_info.get("reason")
                started = True
            pos.append(e.p_IinG)
            ref.append(truth_at(gt, e.t_ns)[1])
        if len(pos) < 10:
            out[mode] = float("nan")
            continue
        x, y = np.array(pos), np.array(ref)
        Rz, t, _ = align_posyaw(x, y)
        out[mode] = float(np.sqrt(np.mean(np.sum((x @ Rz.T + t - y) ** 2, axis=1))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--mono", action="store_true", help="first camera only")
    ap.add_argument("--world", choices=("ideal", "hard"), default="ideal",
                    help="hard: recorded IMU, sparse and corrupted tracks (module doc)")
    ap.add_argument("--trajectories", default=",".join(TRAJECTORIES))
    ap.add_argument("--window", type=float, default=None, help="DynamicInitConfig.window_s")
    ap.add_argument("--stride", type=int, default=None, help="DynamicInitConfig.frame_stride")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any other DynamicInitConfig field (float/int/bool)")
    ap.add_argument("--estimator", type=float, default=None, metavar="SECONDS",
                    help="instead: ATE of the estimator started dynamically vs from the true state")
    ap.add_argument("--summary", action="store_true",
                    help="one table: ideal stereo (5 seeds), ideal mono (3), hard stereo (8), hard mono (8)")
    ap.add_argument("--timing", action="store_true",
                    help="CPU time per attempt on fixed windows, first call and with the preintegration cached")
    ap.add_argument("--no-plot", action="store_true", help="do not write docs/img/dynamic_init_errors_*.png")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    kw = {}
    if args.window is not None:
        kw["window_s"] = args.window
    if args.stride is not None:
        kw["frame_stride"] = args.stride
    for item in args.set:
        key, val = item.split("=", 1)
        default = getattr(DynamicInitConfig, key)
        kw[key] = (val.lower() in ("1", "true", "yes")) if isinstance(default, bool) else type(default)(val)
    cfg = DynamicInitConfig(**kw)
    trajectories = args.trajectories.split(",") if args.world == "ideal" else ["V1_01_easy"]
    if args.summary:
        summary(cfg)
        return
    if args.timing:
        timing(cfg)
        return
    if args.estimator:
        if kw:
            raise SystemExit("--estimator uses the estimator's own configuration (no --window/--stride/--set)")
        runs = [estimator_run(t, s, args.estimator, not args.mono, args.world) for t in trajectories
                for s in range(args.seeds)]
        rig = "mono" if args.mono else "stereo"
        print(f"\n### Estimator ATE after a dynamic start vs a start from the true state ({args.estimator:g} s, "
              f"{rig}, position+yaw alignment)\n")
        print(table_header(["trajectory", "seed", "t_init [s]", "ATE dynamic [m]", "ATE true-state start [m]",
                            "ratio"]))
        for r in runs:
            print(table_row([r["traj"], r["seed"], f"{r.get('t_init_s', float('nan')):.2f}", f"{r['dynamic']:.4f}",
                             f"{r['truth']:.4f}", f"{r['dynamic'] / r['truth']:.2f}"]))
        return
    rows = []
    for traj in trajectories:
        cases = [run_case(traj, s, cfg, not args.mono, args.world) for s in range(args.seeds)]
        rows.append((traj, cases))
        for c in cases:
            if args.verbose or not c["ok"]:
                print(f"  {traj} seed {c['seed']} start {c['start_s']:.1f}s: "
                      + (f"v {c['v_err']:.3f} g {c['g_err_deg']:.2f} deg scale {c['scale_err']:+.3f} "
                         f"nees {c['nees']:.1f} t {c['t_init_s']:.2f}s cond {c['cond']:.3g} σv {c['sigma_v']:.3f} "
                         f"{c['reasons']}" if c["initialised"] else
                         f"not initialised ({c['reason']})"))
    rig = "mono" if args.mono else "stereo"
    print(f"\n### Dynamic initialisation, {rig}, {args.world} world, {args.seeds} seeds per trajectory "
          f"(window {cfg.window_s:g} s, stride {cfg.frame_stride})\n")
    print(table_header(["trajectory", *ROW_COLUMNS]))
    allc = []
    for traj, cases in rows:
        allc += cases
        print(table_row(_row(traj, cases)))
    print(table_row(_row("**all**", allc)))
    if not args.no_plot:
        suffix = "" if args.world == "ideal" else f"_{args.world}"
        out = REPO / "docs" / "img" / f"dynamic_init_errors_{rig}{suffix}.png"
        plot(rows, out)
        print(f"\nplot: {out.relative_to(REPO)}")


def summary(cfg: DynamicInitConfig) -> None:
    """The docs' results table: every world and rig, all trajectories of the world pooled."""
    print(f"\n### Dynamic initialisation (window {cfg.window_s:g} s; all trajectories of each world pooled)\n")
    print(table_header(["world, rig", "seeds x trajectories", *ROW_COLUMNS]))
    for world, stereo, seeds in (("ideal", True, 5), ("ideal", False, 3), ("hard", True, 8), ("hard", False, 8)):
        trajs = TRAJECTORIES if world == "ideal" else ["V1_01_easy"]
        cases = [run_case(t, s, cfg, stereo, world) for t in trajs for s in range(seeds)]
        name = f"{world}, {'stereo' if stereo else 'mono'}"
        cells = _row(name, cases)
        print(table_row([cells[0], f"{seeds} x {len(trajs)}", *cells[1:]]), flush=True)


def timing(cfg: DynamicInitConfig, repeats: int = 5) -> None:
    """CPU time of one attempt on fixed windows: the first call (nothing cached) and a repeated one (the
    preintegration of the window's frames cached, as between the estimator's overlapping attempts)."""
    import backend.dynamic_init as di
    from vio.sim.features import TrackOptions

    def shape(traj: str, stereo: bool, n: int):
        return make_sequence_in_memory(SimConfig(trajectory=traj, duration_s=2.2, seed=1, features_only=True,
                                                 stereo=stereo, tracks=TrackOptions(max_features=n)))

    cases = [("stereo, 200 tracks, figure8", 2.0, lambda: shape("figure8", True, 200)),
             ("stereo, 200 tracks, figure8", 0.75, lambda: shape("figure8", True, 200)),
             ("mono, 25 tracks, drone", 2.0, lambda: shape("drone", False, 25)),
             ("hard world, stereo (60 tracks)", 2.0, lambda: make_window("V1_01_easy", 1, True, "hard")[0]),
             ("hard world, mono (25 tracks)", 2.0, lambda: make_window("V1_01_easy", 1, False, "hard")[0])]
    print(f"\n### CPU time per attempt (median of {repeats})\n")
    print(table_header(["window", "length [s]", "reason", "first call [ms]", "cached preintegration [ms]"]))
    for name, length, make in cases:
        sim = make()
        tr = sim.tracks
        k = next(i for i, f in enumerate(tr) if f.t_ns - tr[0].t_ns >= length * 1e9 - 1e6)
        cold, warm, info = [], [], {}
        for _ in range(repeats):
            di._CACHE.clear()
            for out in (cold, warm):
                c0 = time.process_time()
                dynamic_initialize(sim.imu, tr[:k + 1], sim.calibration, cfg, info)
                out.append(time.process_time() - c0)
        print(table_row([name, f"{length:g}", info["reason"], f"{np.median(cold) * 1e3:.0f}",
                         f"{np.median(warm) * 1e3:.0f}"]), flush=True)


def plot(rows: list, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.6))
    for i, (_traj, cases) in enumerate(rows):
        ini = [c for c in cases if c["initialised"]]
        x = np.full(len(ini), i) + np.linspace(-0.15, 0.15, max(len(ini), 1))[:len(ini)]
        for a, key in zip(ax, ("v_err", "g_err_deg", "scale_err")):
            a.plot(x, [abs(c[key]) for c in ini], "o", ms=4)
    for a, title, lim in zip(ax, ("velocity error [m/s]", "gravity direction error [deg]", "|scale error|"),
                             (0.1, 1.0, None)):
        a.set_title(title)
        a.set_xticks(range(len(rows)), [r[0] for r in rows], rotation=45, ha="right", fontsize=8)
        if lim is not None:
            a.axhline(lim, color="r", lw=0.8, ls="--")
        a.set_ylim(bottom=0)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


ROW_COLUMNS = ["start speed min / mean [m/s]", "ok", "init'd", "t_init [s]", "v err [m/s]", "g err [deg]",
               "bg err [rad/s]", "ba err [m/s²]", "scale err", "NEES θ,v (6)", "reproj [px]", "ms per attempt"]


def _row(name: str, cases: list[dict]) -> list[str]:
    ini = [c for c in cases if c["initialised"]]
    n = len(cases)

    def med(key: str, fmt: str) -> str:
        vals = [c[key] for c in ini]
        if not vals:
            return "-"
        return f"{np.median(vals):{fmt}} / {np.max(np.abs(vals)):{fmt}}"

    cpu = np.array([w for c in cases for w in c["cpu_s"]]) * 1e3
    nees = f"{np.mean([c['nees'] for c in ini]):.1f}" if ini else "-"
    speeds = [c["speed"] for c in cases]
    return [name, f"{np.min(speeds):.2f} / {np.mean(speeds):.2f}", f"{sum(c['ok'] for c in cases)}/{n}",
            f"{len(ini)}/{n}", med("t_init_s", ".2f"), med("v_err", ".3f"), med("g_err_deg", ".2f"),
            med("bg_err", ".1e"), med("ba_err", ".3f"), med("scale_err", "+.3f"), nees, med("reproj_px", ".2f"),
            f"{np.median(cpu):.0f} / {np.max(cpu):.0f}"]


if __name__ == "__main__":
    main()
