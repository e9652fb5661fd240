"""Back-end benchmark: the MSCKF on simulated features-only sequences along EuRoC ground truths.

For each sequence (V1_01, V1_02, V2_01, MH_01 from ``../shared/data/groundtruth/euroc_mav``) the simulator
(:mod:`vio.sim`, features-only mode, EuRoC rig and ADIS16448 noise, 200 features) produces ``--duration`` s of
IMU and feature tracks starting a few seconds before the device moves off (static initialisation).
The estimator runs stereo and mono over ``--runs`` Monte Carlo seeds. Printed per sequence and mode:
ATE RMSE after SE(3) alignment [m], rotation RMSE [deg], average position / orientation NEES (truth
expressed in the filter's gauge: position and yaw of the first estimate), back-end time per frame (median,
wall clock and CPU). A robustness row blanks 2 s of features mid-sequence.

    .venv/bin/python benchmarks/backend_bench.py [--runs 3] [--duration 60] [--sequences V1_01 ...]

Set ``OPENBLAS_NUM_THREADS=1`` (done here before numpy is imported): the matrices are small and BLAS
threads only contend with each other.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend.estimator import Estimator, EstimatorConfig  # noqa: E402
from backend.synthetic import ate, gauge_align, nees  # noqa: E402
from vio.geometry import quat_to_rot  # noqa: E402

GT_DIR = ROOT.parent / "shared" / "data" / "groundtruth" / "euroc_mav"
SEQUENCES = {"V1_01": "V1_01_easy.txt", "V1_02": "V1_02_medium.txt", "V2_01": "V2_01_easy.txt",
             "MH_01": "MH_01_easy.txt"}


def motion_start_s(path: Path, lead_s: float = 3.0) -> float:
    """Start the window ``lead_s`` before the device first moves after a still period (static init)."""
    d = np.loadtxt(path)
    t = d[:, 0] - d[0, 0]
    v = np.linalg.norm(np.diff(d[:, 1:4], axis=0), axis=1) / np.maximum(np.diff(t), 1e-6)
    tv = t[1:]
    still_since = None
    for k in range(tv.size):
        if v[k] < 0.05:
            still_since = tv[k] if still_since is None else still_since
        else:
            if still_since is not None and tv[k] - still_since >= lead_s:
                return float(max(tv[k] - lead_s, 0.0))
            still_since = None
    return 0.0


def score(spline, t_ns, Rs: list, ps: list, covs: list) -> dict:
    """Estimates (rotations, positions, 6x6 pose covariances at ``t_ns``) against the simulated truth
    ``spline``: ATE after SE(3) alignment [m] and its rotation RMSE [deg], the per-pose position/orientation
    NEES after the gauge alignment at the first pose, and the stacked arrays."""
    t = np.asarray(t_ns, dtype=np.int64)
    R, p, cov = np.stack(Rs), np.stack(ps), np.stack(covs)
    Rt, pt = spline.pose(t)
    a_m, a_d = ate(p, pt, R, Rt)
    Rg, pg = gauge_align(Rt, pt, R[0], p[0], Rt[0], pt[0])
    n_p, n_t = nees(R, p, Rg, pg, cov)
    return {"ate": a_m, "rot": a_d, "n_p": n_p, "n_t": n_t, "t": t, "R": R, "p": p, "Rt": Rt, "pt": pt, "pg": pg}


def run_one(res, calib, config: EstimatorConfig) -> dict:
    est = Estimator(calib, config)
    imu = res.imu
    n_imu = len(imu)
    j = 0
    ts, Rs, ps, covs, wall, cpu = [], [], [], [], [], []
    for fr in res.tracks:
        t_imu = fr.t_ns + int(round(calib.time_offset_s * 1e9))
        while j < n_imu and imu.t_ns[j] <= t_imu:
            est.feed_imu(imu[j])
            j += 1
        c0, w0 = time.process_time(), time.perf_counter()
        e = est.feed_tracks(fr)
        c1, w1 = time.process_time(), time.perf_counter()
        if e is None:
            continue
        ts.append(t_imu)
        Rs.append(quat_to_rot(e.quat_xyzw))
        ps.append(e.p_IinG)
        covs.append(e.cov_pose)
        wall.append(w1 - w0)
        cpu.append(c1 - c0)
        if not (np.all(np.isfinite(e.p_IinG)) and np.all(np.isfinite(e.cov_pose))):
            raise RuntimeError("NaN in the estimate")
    sc = score(res.spline, ts, Rs, ps, covs)
    spd = est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])
    return {"ate": sc["ate"], "rot": sc["rot"], "nees_p": float(sc["n_p"].mean()), "nees_t": float(sc["n_t"].mean()),
            "wall_ms": 1e3 * float(np.median(wall)), "cpu_ms": 1e3 * float(np.median(cpu)),
            "init_s": (sc["t"][0] - res.camera_times_ns[0]) * 1e-9, "spd": spd, "t": sc["t"], "p": sc["p"],
            "pt": sc["pt"], "R": sc["R"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="Monte Carlo seeds per sequence and mode")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*", default=list(SEQUENCES))
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--no-blank", action="store_true", help="skip the 2 s blank robustness run")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "img" / "backend_V1_01_stereo.png"))
    ap.add_argument("--real-imu", action="store_true",
                    help="also run V1_01 with its recorded IMU (../shared/data/euroc/V1_01_easy_micro) against "
                         "simulated tracks of its ground truth, to the end of the recording")
    ap.add_argument("--real-imu-inflation", type=float, default=1.0, help="IMU noise inflation for that run")
    args = ap.parse_args(argv)

    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    config = EstimatorConfig()
    rows = []
    plot_data = None
    for name in args.sequences:
        path = GT_DIR / SEQUENCES[name]
        start = motion_start_s(path)
        for mode in args.modes:
            runs = []
            for seed in range(args.runs):
                cfg = SimConfig(trajectory=str(path), start_s=start, duration_s=args.duration, features_only=True,
                                stereo=(mode == "stereo"), seed=seed)
                res = make_sequence_in_memory(cfg)
                r = run_one(res, res.calibration, config)
                runs.append(r)
                print(f"  {name} {mode} seed {seed}: ATE {r['ate']:.3f} m, {r['rot']:.2f} deg, NEES "
                      f"{r['nees_p']:.2f}/{r['nees_t']:.2f}, {r['cpu_ms']:.1f} ms cpu/frame", file=sys.stderr)
                if plot_data is None and mode == "stereo":
                    plot_data = (name, r)
            rows.append((name, mode, start, runs))
    blank_row = None
    if not args.no_blank and "V1_01" in args.sequences:
        path = GT_DIR / SEQUENCES["V1_01"]
        start = motion_start_s(path)
        cfg = SimConfig(trajectory=str(path), start_s=start, duration_s=args.duration, features_only=True, stereo=True,
                        seed=100)
        res = make_sequence_in_memory(cfg)
        # blank images -> frames without features (the features-only simulator renders no blanks)
        t_rel = (res.camera_times_ns - res.camera_times_ns[0]) * 1e-9
        for k, fr in enumerate(res.tracks):
            if args.duration / 2 <= t_rel[k] < args.duration / 2 + 2.0:
                for c in fr.cameras.values():
                    keep = np.zeros(len(c), dtype=bool)
                    c.ids, c.uv, c.xy = c.ids[keep], c.uv[keep], c.xy[keep]
        blank_row = run_one(res, res.calibration, config)

    real_rows = []
    if args.real_imu:
        imu_csv = ROOT.parent / "shared" / "data" / "euroc" / "V1_01_easy_micro" / "mav0" / "imu0" / "data.csv"
        path = GT_DIR / SEQUENCES["V1_01"]
        start = motion_start_s(path)
        # the real drone vibrates on the ground (accelerometer std ≈ 0.2 m/s²): a looser stillness test
        rcfg = EstimatorConfig().with_changes({"imu_noise_inflation": args.real_imu_inflation,
                                               "init.max_accel_std": 0.4,
                                               "init.max_gyro_std": 0.05})
        for mode in args.modes:
            cfg = SimConfig(trajectory=str(path), start_s=start, duration_s=None, features_only=True,
                            stereo=(mode == "stereo"), seed=200, real_imu=str(imu_csv))
            res = make_sequence_in_memory(cfg)
            real_rows.append((mode, (res.camera_times_ns[-1] - res.camera_times_ns[0]) * 1e-9,
                              run_one(res, res.calibration, rcfg)))

    print(f"\nBack end (MSCKF, m = {config.window_size}, 200 features, EuRoC rig/noise), {args.duration:g} s "
          f"features-only simulations, {args.runs} run(s) each\n")
    print("| sequence | mode | start [s] | ATE [m] | rot [deg] | NEES pos | NEES rot | ms/frame (wall) | "
          "ms/frame (cpu) | P SPD |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    agg = {}
    for name, mode, start, runs in rows:
        m = {k: float(np.mean([r[k] for r in runs])) for k in ("ate", "rot", "nees_p", "nees_t", "wall_ms", "cpu_ms")}
        agg.setdefault(mode, []).append(m)
        print(f"| {name} | {mode} | {start:.1f} | {m['ate']:.3f} | {m['rot']:.2f} | {m['nees_p']:.2f} | "
              f"{m['nees_t']:.2f} | {m['wall_ms']:.1f} | {m['cpu_ms']:.1f} | {all(r['spd'] for r in runs)} |")
    for mode, ms in agg.items():
        print(f"| **mean** | {mode} | | {np.mean([m['ate'] for m in ms]):.3f} | "
              f"{np.mean([m['rot'] for m in ms]):.2f} | "
              f"{np.mean([m['nees_p'] for m in ms]):.2f} | {np.mean([m['nees_t'] for m in ms]):.2f} | "
              f"{np.mean([m['wall_ms'] for m in ms]):.1f} | {np.mean([m['cpu_ms'] for m in ms]):.1f} | |")
    if blank_row is not None:
        b = blank_row
        print(f"\nRobustness (V1_01 stereo, 2 s without features at {args.duration / 2:g} s): ATE {b['ate']:.3f} m, "
              f"rot {b['rot']:.2f} deg, NEES {b['nees_p']:.2f}/{b['nees_t']:.2f}, no NaN, P SPD: {b['spd']}")
    for mode, dur, b in real_rows:
        print(f"\nReal IMU (V1_01 recorded ADIS16448, {dur:.0f} s, {mode}, noise inflation "
              f"{args.real_imu_inflation:g}): ATE {b['ate']:.3f} m, rot {b['rot']:.2f} deg, "
              f"NEES {b['nees_p']:.2f}/{b['nees_t']:.2f}, {b['cpu_ms']:.1f} ms cpu/frame, P SPD: {b['spd']}")
    if plot_data is not None and args.plot:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            from backend.synthetic import align_se3

            name, r = plot_data
            Ra, ta = align_se3(r["p"], r["pt"])
            pa = r["p"] @ Ra.T + ta
            fig, ax = plt.subplots(figsize=(6, 5))
            ax.plot(r["pt"][:, 0], r["pt"][:, 1], "k-", lw=1, label="ground truth")
            ax.plot(pa[:, 0], pa[:, 1], "r--", lw=1, label=f"MSCKF stereo (ATE {r['ate']:.3f} m)")
            ax.set_aspect("equal")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_title(f"{name}, {args.duration:g} s simulated features")
            ax.legend()
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(args.plot, dpi=100, bbox_inches="tight")
            print(f"\nplot: {args.plot}")
        except ImportError:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
