"""``vio eval``: errors of an estimated trajectory against a reference (ATE, RPE, NEES)."""

from __future__ import annotations

import argparse

from vio.cli.common import check_output_dir, check_output_file, positive, positive_int

COMMAND = "eval"
HELP = "evaluate trajectories against a reference: ATE, RPE, NEES; JSON, Markdown and plots"
DESCRIPTION = """Evaluate EST against REF (TUM/ASL/KITTI files, run directories with covariance.csv, or a
`vio reference` directory). Examples:
  vio eval run/ groundtruth.txt --align posyaw --json e.json --plot plots/
  vio eval --compare runA/ runB/ runC/ --ref V1_02/ --markdown table.md --plot cmp/"""


def _list(parse, what: str):
    """An argparse type: comma-separated values, each read by ``parse``; at least one."""
    def read(text: str) -> list:
        try:
            out = [parse(v) for v in text.split(",") if v.strip()]
        except argparse.ArgumentTypeError:
            out = []
        if not out:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got '{text}'")
        return out

    return read


_floats = _list(positive, "positive numbers")
_ints = _list(positive_int, "positive integers")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("paths", nargs="*", metavar="EST REF", help="estimate and reference")
    p.add_argument("--compare", nargs="+", metavar="RUN", help="several estimates side by side (with --ref)")
    p.add_argument("--ref", help="reference for --compare")
    p.add_argument("--align", default="auto", choices=["auto", "se3", "sim3", "posyaw", "none"],
                   help="alignment (auto: posyaw, or sim3 when the reference has no metric scale)")
    p.add_argument("--nees-gauge", default="first_pose", choices=["first_pose", "alignment"],
                   help="NEES in the estimator's gauge (first_pose: the reference moved onto the estimate's first "
                        "pose by yaw and translation, right for a filter) or after the ATE alignment")
    p.add_argument("--align-frames", type=positive_int, default=None, metavar="N",
                   help="align on the first N associated poses (default: all)")
    p.add_argument("--max-dt", type=positive, default=0.01, metavar="S",
                   help="association tolerance in seconds (default 0.01)")
    p.add_argument("--interpolate", action="store_true",
                   help="interpolate the reference at the estimate times instead of taking the nearest pose")
    p.add_argument("--interp-method", default="linear", metavar="METHOD",
                   help="interpolation method of vio.motion.interpolation (default linear)")
    p.add_argument("--rpe-distances", type=_floats, default=None, metavar="M,M,...",
                   help="RPE segment lengths in metres (default: 10,20,30,40,50 %% of the path)")
    p.add_argument("--rpe-fractions", type=_floats, default=[0.1, 0.2, 0.3, 0.4, 0.5], metavar="F,F,...",
                   help="RPE segment lengths as fractions of the reference path length")
    p.add_argument("--rpe-times", type=_floats, default=[1.0], metavar="S,S,...", help="RPE time deltas (s)")
    p.add_argument("--rpe-frames", type=_ints, default=[1], metavar="N,N,...", help="RPE frame deltas")
    p.add_argument("--all-pairs", action="store_true", help="RPE by frames over all pairs (evo's --all_pairs)")
    p.add_argument("--duplicates", choices=["keep", "drop", "error"], default="keep",
                   help="repeated timestamps in a file (keep: as evo)")
    p.add_argument("--json", metavar="OUT", help="write the result as JSON (a list with --compare)")
    p.add_argument("--markdown", metavar="OUT", help="write the Markdown table")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from vio.errors import InputError
    from vio.eval import evaluate
    from vio.eval.report import markdown

    if args.compare:
        if not args.ref:
            raise InputError("--compare needs --ref REF")
        if args.paths:
            raise InputError("give either EST REF or --compare RUN... --ref REF, not both")
        ests, ref = list(args.compare), args.ref
    else:
        if len(args.paths) != 2:
            raise InputError(f"expected EST REF (two paths), got {len(args.paths)}")
        ests, ref = [args.paths[0]], args.paths[1]
    for opt, path in (("--json", args.json), ("--markdown", args.markdown)):
        if path:
            check_output_file(path, opt)
    if args.plot:
        check_output_dir(args.plot, "--plot")
    kw = dict(align=args.align, align_frames=args.align_frames, max_dt_s=args.max_dt,
              association=f"interpolate:{args.interp_method}" if args.interpolate else "nearest",
              rpe_distances_m=args.rpe_distances, rpe_fractions=args.rpe_fractions, rpe_time_deltas_s=args.rpe_times,
              rpe_frame_deltas=args.rpe_frames, rpe_all_pairs=args.all_pairs, duplicates=args.duplicates,
              nees_gauge=args.nees_gauge)
    results = []
    names = set()
    for e in ests:
        r = evaluate(e, ref, **kw)
        base, k = r.name, 2
        while r.name in names:  # keep names unique in tables and legends
            r.name = f"{base}#{k}"
            k += 1
        names.add(r.name)
        results.append(r)
    md = markdown(results if args.compare else results[0])
    print(md)
    if args.json:
        data = [r.to_dict() for r in results] if args.compare else results[0].to_dict()
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(md + "\n")
    if args.plot:
        from vio.eval.plots import write_plots

        for p in write_plots(results, args.plot):
            print(f"wrote {p}")
    return 0
