"""Feature-update benchmark: the default back end against variants (SLAM landmarks, track model, robust cost).

The same simulated features-only sequences along the EuRoC ground truths as ``benchmarks/backend_bench.py``
(EuRoC rig, ADIS16448 noise, 200 features, static start), optionally with the errors of real tracks added
(``tests/track_testutil.py``): ``--drift PX`` a random walk per track [px per sqrt(frame)], ``--jumps F`` a
fraction of the tracks following a wrong point (5-30 px) from some frame on, ``--slides F`` a fraction sliding at
0.3-2 px per frame, ``--outliers P`` one-frame gross
outliers per observation (the simulator's), ``--pixel-sigma`` the white noise. Each sequence, mode and seed is
simulated once and run with the default configuration (``slam.max_features=0``, MSCKF only; ``--baseline``
overrides) and with every variant (``--slam N`` landmarks plus the ``--variant`` overrides). ``--realistic-tracks``
uses the simulator's own realistic tracks (``TrackOptions.realistic()``) in the ideal IMU world, ``--realism real``
its realistic world (tracks and the recorded IMU vibration). Prints a Markdown
table per variant: ATE [m] (SE(3) alignment), rotation RMSE [deg], NEES, CPU time per frame (median), and the ATE
change against the baseline (per sequence: of the seed means; the **mean** row: the mean of the per-sequence
changes and the change of the mean ATE).

    .venv/bin/python benchmarks/slam_bench.py [--slam 40] [--duration 60] [--runs 1] [--modes stereo mono]
        [--drift 0.2] [--jumps 0.02] [--outliers 0.01] [--pixel-sigma 0.5] [--realistic-tracks] [--realism real]
        [--baseline key=value,...]
        [--variant NAME:key=value,key=value ...]     # e.g. --variant aid:slam.parametrization=anchored_inverse_depth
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
sys.path.insert(0, str(ROOT / "benchmarks"))

sys.path.insert(0, str(ROOT / "tests"))

from backend_bench import GT_DIR, SEQUENCES, motion_start_s, run_one  # noqa: E402
from track_testutil import drifted, jumped, slid  # noqa: E402

from backend.estimator import EstimatorConfig  # noqa: E402


def parse_variant(text: str, base: EstimatorConfig) -> tuple[str, EstimatorConfig]:
    """``name:key=value,key=value`` (dotted keys of the nested backend configuration, e.g.
    ``slam.parametrization=anchored_inverse_depth``) -> (name, config); values read as YAML scalars."""
    import yaml

    from vio.errors import ConfigError

    name, _, body = text.partition(":")
    kw = {k: yaml.safe_load(v) for k, _, v in (item.partition("=") for item in filter(None, body.split(",")))}
    try:
        return name, base.with_changes(kw)
    except ConfigError as e:
        raise SystemExit(f"--variant {text!r}: {e}") from None


def _differences(cfg: EstimatorConfig, base: EstimatorConfig) -> dict[str, object]:
    """Dotted keys whose value differs between two configurations."""
    a, b = cfg.to_dict(), base.to_dict()
    out: dict[str, object] = {}
    for k, v in a.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items() if vv != b[k].get(kk)})
        elif v != b.get(k):
            out[k] = v
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--slam", type=int, default=40, help="slam.max_features of the hybrid runs")
    ap.add_argument("--runs", type=int, default=1, help="Monte Carlo seeds per sequence and mode")
    ap.add_argument("--seed0", type=int, default=0, help="first seed")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequences", nargs="*", default=list(SEQUENCES))
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--variant", nargs="*", default=None,
                    help="variants NAME:key=value,... over the default with slam.max_features=--slam (default: one "
                         "variant 'hybrid' with --slam only)")
    ap.add_argument("--baseline", default="", help="key=value,... overrides of the baseline configuration")
    ap.add_argument("--drift", type=float, default=0.0, help="track random walk [px per sqrt(frame) and axis]")
    ap.add_argument("--drift-per-camera", action="store_true", help="one walk per camera (default: shared)")
    ap.add_argument("--jumps", type=float, default=0.0, help="fraction of the tracks that jump 5-30 px once")
    ap.add_argument("--slides", type=float, default=0.0, help="fraction of the tracks that slide 0.3-2 px per frame")
    ap.add_argument("--outliers", type=float, default=0.0, help="gross one-frame outliers per observation")
    ap.add_argument("--pixel-sigma", type=float, default=None, help="white track noise [px] (simulator default)")
    ap.add_argument("--track-length", type=float, default=None, help="mean track length [frames]")
    ap.add_argument("--realistic-tracks", action="store_true",
                    help="the simulator's realistic tracks (TrackOptions.realistic(): sparse, drifting, jumps, bad "
                         "tracks, gross outliers) in the ideal IMU world")
    ap.add_argument("--realism", default="ideal", choices=["ideal", "real"],
                    help="the simulator's world (real: realistic tracks and the recorded IMU vibration)")
    args = ap.parse_args(argv)

    from vio.sim.features import TrackOptions
    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    base = parse_variant("baseline:" + args.baseline, EstimatorConfig())[1]
    hyb = EstimatorConfig().with_changes({"slam.max_features": args.slam})
    variants = [parse_variant(v, hyb) for v in (args.variant or ["hybrid:"])]
    topt = {k: v for k, v in (("pixel_sigma", args.pixel_sigma), ("mean_track_length", args.track_length),
                              ("outlier_prob", args.outliers)) if v}
    t_start = time.strftime("%H:%M UTC", time.gmtime())
    results: dict[tuple[str, str, str], list[dict]] = {}
    for name in args.sequences:
        path = GT_DIR / SEQUENCES[name]
        start = motion_start_s(path)
        for mode in args.modes:
            for seed in range(args.seed0, args.seed0 + args.runs):
                tracks = TrackOptions.realistic(**topt) if args.realistic_tracks else \
                    (TrackOptions(**topt) if topt or args.realism == "ideal" else None)
                cfg = SimConfig(trajectory=str(path), start_s=start, duration_s=args.duration, features_only=True,
                                stereo=(mode == "stereo"), seed=seed, tracks=tracks, realism=args.realism)
                res = make_sequence_in_memory(cfg)
                if args.drift > 0:
                    res.tracks = drifted(res.tracks, res.calibration, args.drift, seed, not args.drift_per_camera)
                if args.jumps > 0:
                    res.tracks = jumped(res.tracks, res.calibration, args.jumps, seed=seed)[0]
                if args.slides > 0:
                    res.tracks = slid(res.tracks, res.calibration, args.slides, seed=seed)[0]
                for vname, vcfg in [("MSCKF", base), *variants]:
                    r = run_one(res, res.calibration, vcfg)
                    results.setdefault((name, mode, vname), []).append(r)
                    print(f"  {name} {mode} seed {seed} {vname}: ATE {r['ate']:.4f} m, rot {r['rot']:.3f} deg, "
                          f"NEES {r['nees_p']:.2f}/{r['nees_t']:.2f}, cpu {r['cpu_ms']:.1f} ms", file=sys.stderr,
                          flush=True)

    def mean(runs, k):
        return float(np.mean([r[k] for r in runs]))

    errors = ", ".join(f"{k} {v:g}" for k, v in (("drift", args.drift), ("jumps", args.jumps), ("slides", args.slides),
                                                  ("outliers", args.outliers), ("pixel sigma", args.pixel_sigma),
                                                  ("track length", args.track_length)) if v)
    world = f"realism {args.realism}" + (", realistic tracks" if args.realistic_tracks else "")
    print(f"\nstarted {t_start}; {args.duration:g} s features-only simulations ({world}), seeds {args.seed0}.."
          f"{args.seed0 + args.runs - 1}, track errors added: {errors or 'none'}; baseline: "
          f"`{args.baseline or 'default'}`")
    for vname, vcfg in variants:
        diff = _differences(vcfg, base)
        print(f"\n**{vname}**: " + ", ".join(f"`{k}={v}`" for k, v in diff.items()) + "\n")
        print("| sequence | mode | ATE base [m] | ATE variant [m] | change | rot base / variant [deg] | "
              "NEES pos/rot base | NEES pos/rot variant | ms/frame cpu base / variant | P SPD |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        agg: dict[str, list[tuple[float, float]]] = {}
        for name in args.sequences:
            for mode in args.modes:
                rb, rh = results[(name, mode, "MSCKF")], results[(name, mode, vname)]
                a0, a1 = mean(rb, "ate"), mean(rh, "ate")
                agg.setdefault(mode, []).append((a0, a1))
                print(f"| {name} | {mode} | {a0:.4f} | {a1:.4f} | {100 * (a1 - a0) / a0:+.0f} % | "
                      f"{mean(rb, 'rot'):.2f} / {mean(rh, 'rot'):.2f} | {mean(rb, 'nees_p'):.2f} / "
                      f"{mean(rb, 'nees_t'):.2f} | {mean(rh, 'nees_p'):.2f} / {mean(rh, 'nees_t'):.2f} | "
                      f"{mean(rb, 'cpu_ms'):.1f} / {mean(rh, 'cpu_ms'):.1f} | {all(r['spd'] for r in rb + rh)} |")
        for mode, v in agg.items():
            a0, a1 = float(np.mean([x[0] for x in v])), float(np.mean([x[1] for x in v]))
            per = float(np.mean([(x[1] - x[0]) / x[0] for x in v]))
            print(f"| **mean** | {mode} | {a0:.4f} | {a1:.4f} | {100 * (a1 - a0) / a0:+.0f} % "
                  f"(per-sequence mean {100 * per:+.0f} %) | | | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
