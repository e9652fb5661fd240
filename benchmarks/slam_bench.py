"""SLAM-features benchmark: MSCKF only against the hybrid MSCKF + SLAM landmarks (issue 8.1).

The same simulated features-only sequences along the EuRoC ground truths as ``benchmarks/backend_bench.py``
(EuRoC rig, ADIS16448 noise, 200 features, static start), each run twice with the same seed: the default
configuration (``max_slam_features=0``) and with ``--slam N`` landmarks in the state. Prints a Markdown table:
ATE [m] (SE(3) alignment), rotation RMSE [deg], NEES, CPU time per frame, and the ATE change.

    .venv/bin/python benchmarks/slam_bench.py [--slam 25] [--duration 60] [--runs 1] [--modes stereo mono]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from backend_bench import GT_DIR, SEQUENCES, motion_start_s, run_one  # noqa: E402

from backend.estimator import EstimatorConfig  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--slam", type=int, default=25, help="max_slam_features of the hybrid run")
    ap.add_argument("--runs", type=int, default=1, help="Monte Carlo seeds per sequence and mode")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*", default=list(SEQUENCES))
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--pixel-noise", type=float, default=None, help="slam_pixel_noise (default: pixel_noise)")
    args = ap.parse_args(argv)

    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    base = EstimatorConfig()
    hyb = replace(base, max_slam_features=args.slam,
                  slam_pixel_noise=args.pixel_noise if args.pixel_noise else base.pixel_noise)
    rows = []
    for name in args.sequences:
        path = GT_DIR / SEQUENCES[name]
        start = motion_start_s(path)
        for mode in args.modes:
            rb, rh = [], []
            for seed in range(args.runs):
                cfg = SimConfig(trajectory=str(path), start_s=start, duration_s=args.duration, features_only=True,
                                stereo=(mode == "stereo"), seed=seed)
                res = make_sequence_in_memory(cfg)
                rb.append(run_one(res, res.calibration, base))
                rh.append(run_one(res, res.calibration, hyb))
                print(f"  {name} {mode} seed {seed}: ATE {rb[-1]['ate']:.4f} -> {rh[-1]['ate']:.4f} m, "
                      f"cpu {rb[-1]['cpu_ms']:.1f} -> {rh[-1]['cpu_ms']:.1f} ms", file=sys.stderr)
            rows.append((name, mode, rb, rh))

    def mean(runs, k):
        return float(np.mean([r[k] for r in runs]))

    print(f"\nMSCKF only vs hybrid (max_slam_features={args.slam}), {args.duration:g} s features-only simulations, "
          f"{args.runs} run(s) each\n")
    print("| sequence | mode | ATE MSCKF [m] | ATE hybrid [m] | change | rot MSCKF / hybrid [deg] | "
          "NEES pos/rot MSCKF | NEES pos/rot hybrid | ms/frame cpu MSCKF / hybrid | P SPD |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    agg: dict[str, list[tuple[float, float]]] = {}
    for name, mode, rb, rh in rows:
        a0, a1 = mean(rb, "ate"), mean(rh, "ate")
        agg.setdefault(mode, []).append((a0, a1))
        print(f"| {name} | {mode} | {a0:.4f} | {a1:.4f} | {100 * (a1 - a0) / a0:+.0f} % | "
              f"{mean(rb, 'rot'):.2f} / {mean(rh, 'rot'):.2f} | {mean(rb, 'nees_p'):.2f} / {mean(rb, 'nees_t'):.2f} | "
              f"{mean(rh, 'nees_p'):.2f} / {mean(rh, 'nees_t'):.2f} | {mean(rb, 'cpu_ms'):.1f} / "
              f"{mean(rh, 'cpu_ms'):.1f} | {all(r['spd'] for r in rb + rh)} |")
    for mode, v in agg.items():
        a0, a1 = float(np.mean([x[0] for x in v])), float(np.mean([x[1] for x in v]))
        print(f"| **mean** | {mode} | {a0:.4f} | {a1:.4f} | {100 * (a1 - a0) / a0:+.0f} % | | | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
