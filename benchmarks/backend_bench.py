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
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from backend.estimator import Estimator, EstimatorConfig  # noqa: E402
from vio.bench.runs import Step, record, truth_trajectory  # noqa: E402
from vio.bench.scenarios import (  # noqa: E402
    EUROC_GT,
    EUROC_SEQUENCES,
    REPO,
    blank_features,
    euroc_features,
    motion_start_s,
    shared_path,
)
from vio.bench.score import score as score_estimate  # noqa: E402
from vio.bench.table import markdown_table  # noqa: E402
from vio.errors import EstimationError  # noqa: E402

#: the names slam_bench.py imports from here
GT_DIR, SEQUENCES = EUROC_GT, EUROC_SEQUENCES
__all__ = ["GT_DIR", "SEQUENCES", "motion_start_s", "run_one"]


def run_one(res, calib, config: EstimatorConfig) -> dict:
    """The MSCKF on a simulated sequence ``res``: ATE, rotation RMSE, mean NEES, the median back-end time
    of the frames with an estimate, the start delay, and whether ``P`` stayed SPD."""
    est = Estimator(calib, config)

    def check(step: Step) -> None:
        e = step.estimate
        if e is not None and not (np.all(np.isfinite(e.p_IinG)) and np.all(np.isfinite(e.cov_pose))):
            raise EstimationError("NaN in the estimate", t_ns=step.frame.t_ns)

    rec = record(est, res.imu, res.tracks, imu_offset_ns=int(round(calib.time_offset_s * 1e9)), on_step=check)
    t = rec.estimate.t_ns
    R, p = res.spline.pose(t)
    sc = score_estimate(rec.estimate, truth_trajectory(t, R, p))
    spd = est.sm.is_spd(exclude=[next(reversed(est.sm.clones.values()))])
    k = rec.frames
    return {"ate": sc.ate_m, "rot": sc.rot_deg, "nees_p": sc.nees_pos, "nees_t": sc.nees_rot,
            "wall_ms": 1e3 * float(np.median(rec.wall_s[k])), "cpu_ms": 1e3 * float(np.median(rec.cpu_s[k])),
            "init_s": (t[0] - res.camera_times_ns[0]) * 1e-9, "spd": spd, "score": sc, "pt": p}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="Monte Carlo seeds per sequence and mode")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*", default=list(EUROC_SEQUENCES))
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--no-blank", action="store_true", help="skip the 2 s blank robustness run")
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "backend_V1_01_stereo.png"))
    ap.add_argument("--real-imu", action="store_true",
                    help="also run V1_01 with its recorded IMU (../shared/data/euroc/V1_01_easy_micro) against "
                         "simulated tracks of its ground truth, to the end of the recording")
    ap.add_argument("--real-imu-inflation", type=float, default=1.0, help="IMU noise inflation for that run")
    args = ap.parse_args(argv)

    config = EstimatorConfig()
    rows = []
    plot_data = None
    for name in args.sequences:
        for mode in args.modes:
            runs = []
            for seed in range(args.runs):
                res = euroc_features(name, stereo=mode == "stereo", duration_s=args.duration, seed=seed)
                r = run_one(res, res.calibration, config)
                runs.append(r)
                print(f"  {name} {mode} seed {seed}: ATE {r['ate']:.3f} m, {r['rot']:.2f} deg, NEES "
                      f"{r['nees_p']:.2f}/{r['nees_t']:.2f}, {r['cpu_ms']:.1f} ms cpu/frame", file=sys.stderr)
                if plot_data is None and mode == "stereo":
                    plot_data = (name, r)
            rows.append((name, mode, res.config.start_s, runs))
    blank_row = None
    if not args.no_blank and "V1_01" in args.sequences:
        res = euroc_features("V1_01", stereo=True, duration_s=args.duration, seed=100)
        blank_features(res, args.duration / 2, args.duration / 2 + 2.0)
        blank_row = run_one(res, res.calibration, config)

    real_rows = []
    if args.real_imu:
        imu_csv = shared_path("euroc", "V1_01_easy_micro", "mav0", "imu0", "data.csv")
        # the default stillness test is relative to the readings' own noise, so the rotor vibration on the
        # ground needs no looser threshold
        rcfg = EstimatorConfig().with_changes({"imu_noise_inflation": args.real_imu_inflation})
        for mode in args.modes:
            res = euroc_features("V1_01", stereo=mode == "stereo", duration_s=None, seed=200, real_imu=str(imu_csv))
            real_rows.append((mode, (res.camera_times_ns[-1] - res.camera_times_ns[0]) * 1e-9,
                              run_one(res, res.calibration, rcfg)))

    print(f"\nBack end (MSCKF, m = {config.window_size}, 200 features, EuRoC rig/noise), {args.duration:g} s "
          f"features-only simulations, {args.runs} run(s) each\n")
    table, agg = [], {}
    for name, mode, start, runs in rows:
        m = {k: float(np.mean([r[k] for r in runs])) for k in ("ate", "rot", "nees_p", "nees_t", "wall_ms", "cpu_ms")}
        agg.setdefault(mode, []).append(m)
        table.append([name, mode, f"{start:.1f}", f"{m['ate']:.3f}", f"{m['rot']:.2f}", f"{m['nees_p']:.2f}",
                      f"{m['nees_t']:.2f}", f"{m['wall_ms']:.1f}", f"{m['cpu_ms']:.1f}", all(r["spd"] for r in runs)])
    for mode, ms in agg.items():
        mean = {k: float(np.mean([m[k] for m in ms])) for k in ms[0]}
        table.append(["**mean**", mode, "", f"{mean['ate']:.3f}", f"{mean['rot']:.2f}", f"{mean['nees_p']:.2f}",
                      f"{mean['nees_t']:.2f}", f"{mean['wall_ms']:.1f}", f"{mean['cpu_ms']:.1f}", ""])
    print(markdown_table(["sequence", "mode", "start [s]", "ATE [m]", "rot [deg]", "NEES pos", "NEES rot",
                          "ms/frame (wall)", "ms/frame (cpu)", "P SPD"], table))
    if blank_row is not None:
        b = blank_row
        print(f"\nRobustness (V1_01 stereo, 2 s without features at {args.duration / 2:g} s): ATE {b['ate']:.3f} m, "
              f"rot {b['rot']:.2f} deg, NEES {b['nees_p']:.2f}/{b['nees_t']:.2f}, no NaN, P SPD: {b['spd']}")
    for mode, dur, b in real_rows:
        print(f"\nReal IMU (V1_01 recorded ADIS16448, {dur:.0f} s, {mode}, noise inflation "
              f"{args.real_imu_inflation:g}): ATE {b['ate']:.3f} m, rot {b['rot']:.2f} deg, "
              f"NEES {b['nees_p']:.2f}/{b['nees_t']:.2f}, {b['cpu_ms']:.1f} ms cpu/frame, P SPD: {b['spd']}")
    if plot_data is not None and args.plot:
        plot(*plot_data, args.duration, Path(args.plot))
    return 0


def plot(name: str, r: dict, duration: float, path: Path) -> None:
    """Top view of the SE(3)-aligned stereo estimate over the ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pa, pt = r["score"].aligned.positions_xyz, r["pt"]
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(pt[:, 0], pt[:, 1], "k-", lw=1, label="ground truth")
    ax.plot(pa[:, 0], pa[:, 1], "r--", lw=1, label=f"MSCKF stereo (ATE {r['ate']:.3f} m)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{name}, {duration:g} s simulated features")
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    print(f"\nplot: {path}")


if __name__ == "__main__":
    raise SystemExit(main())
