"""``vio traj IN OUT``: resample, interpolate or extrapolate a trajectory with a chosen motion model."""

from __future__ import annotations

import argparse
from pathlib import Path

from vio.cli.common import check_output_file, finite, positive, positive_int

COMMAND = "traj"
HELP = "resample / interpolate / extrapolate a trajectory (linear, quadratic, cubic, bspline; cv/ca prediction)"
DESCRIPTION = (
    "Write the poses of trajectory IN at new times to OUT. Times: --rate HZ (regular, over IN's span) or "
    "--times FILE (first column of each line: seconds with a decimal point, or integer nanoseconds). "
    "Interpolation --method linear|quadratic|cubic|bspline; queries outside IN raise an error unless "
    "--extrapolate. With --latency D each pose is instead predicted forward by D seconds from the fixes "
    "available then (constant-latency compensation, --model cv|ca, --steps i)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN", help="trajectory file (TUM, ASL, KITTI) or run/ASL folder")
    parser.add_argument("output", metavar="OUT", help="output trajectory file")
    when = parser.add_mutually_exclusive_group()
    when.add_argument("--rate", type=positive, metavar="HZ", help="regular output rate over the input's time span")
    when.add_argument("--times", metavar="FILE", help="file of query times (s with a decimal point, or int ns)")
    parser.add_argument("--method", default="cubic", choices=("linear", "quadratic", "cubic", "bspline"),
                        help="interpolation method (default cubic)")
    parser.add_argument("--closing", default="first_linear",
                        choices=("first_linear", "last_linear", "not_a_knot", "min_curvature"),
                        help="closing condition of the quadratic spline (default first_linear, the lecture's)")
    parser.add_argument("--bc", default="not-a-knot", choices=("not-a-knot", "natural"),
                        help="boundary condition of the cubic spline (default not-a-knot)")
    parser.add_argument("--knot-dt", type=positive, default=None, metavar="S",
                        help="bspline knot spacing in seconds (default: the median sample spacing)")
    parser.add_argument("--extrapolate", action="store_true", help="allow query times outside the input")
    parser.add_argument("--latency", type=finite, default=None, metavar="S",
                        help="constant-latency compensation: predict each fix S seconds forward "
                             "(output at t_k + S, or at --times/--rate, from the fixes arrived by then)")
    parser.add_argument("--model", default="cv", choices=("cv", "ca"),
                        help="prediction model for --latency: constant velocity or constant acceleration")
    parser.add_argument("--steps", type=positive_int, default=1, metavar="I",
                        help="velocity averaged over the last I steps for --latency (default 1)")
    parser.add_argument("--rotation", default="constant_rate", choices=("constant_rate", "hold"),
                        help="orientation prediction for --latency")
    parser.add_argument("--in-format", default="auto", choices=("auto", "tum", "asl", "kitti"))
    parser.add_argument("--out-format", default="tum", choices=("tum", "asl", "kitti"))


def read_times(path: str | Path):
    """Query times from a text file: first whitespace/comma-separated field of each non-comment line."""
    import numpy as np

    from vio.errors import InputError
    from vio.files import read_text
    from vio.trajectory import parse_time_seconds_to_ns

    p = Path(path)
    text = read_text(p)
    out = []
    for ln, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s[0] in "#%":
            continue
        fields = s.replace(",", " ").split()
        if not fields:
            raise InputError(f"expected a time, found '{s}'", file=p, line=ln, field="t")
        tok = fields[0]
        try:
            t_ns = parse_time_seconds_to_ns(tok) if any(c in tok for c in ".eE") else int(tok)
        except (ValueError, InputError):
            raise InputError(f"not a time: '{tok}'", file=p, line=ln, field="t") from None
        if abs(t_ns) >= 2**62:
            raise InputError(f"time '{tok}' is out of the int64 nanosecond range", file=p, line=ln, field="t")
        out.append(t_ns)
    if not out:
        raise InputError("no query times", file=p)
    t = np.array(out, dtype=np.int64)
    if np.any(np.diff(t) < 0):
        i = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise InputError(f"query times must not decrease (entry {i + 1})", file=p)
    return t


#: More output poses than this is a mistake, not a request (a TUM line is ~80 bytes: 800 MB of text).
MAX_POSES = 10_000_000


def regular_times(t0_ns: int, t1_ns: int, rate_hz: float):
    """``t0, t0 + 1/rate, ...`` up to ``t1`` (int64 ns); an InputError naming ``--rate`` when the step rounds to
    0 ns or the result would exceed :data:`MAX_POSES`."""
    import numpy as np

    from vio.errors import InputError

    span_s = (t1_ns - t0_ns) * 1e-9
    n = int(span_s * rate_hz) + 1
    step = int(round(1e9 / rate_hz))
    if step < 1 or n > MAX_POSES:
        raise InputError(f"{rate_hz:g} Hz over the input's {span_s:.3f} s would be {n:.3g} poses; expected at most "
                         f"{MAX_POSES:.0e} (a lower rate, or --times FILE)", field="--rate")
    return t0_ns + step * np.arange((t1_ns - t0_ns) // step + 1, dtype=np.int64)


def run(args: argparse.Namespace) -> int:
    from vio.errors import VioError
    from vio.motion.extrapolation import compensate_latency
    from vio.motion.interpolation import interpolate
    from vio.trajectory import read_trajectory, write_trajectory

    check_output_file(args.output, "OUT")
    traj = read_trajectory(args.input, args.in_format)
    traj.check(str(args.input))
    if args.rate is not None:
        t_q = regular_times(int(traj.t_ns[0]), int(traj.t_ns[-1]), args.rate)
    elif args.times is not None:
        t_q = read_times(args.times)
    else:
        t_q = None

    if args.latency is not None:
        out = compensate_latency(traj, args.latency, now_ns=t_q, model=args.model, steps=args.steps,
                                 rotation=args.rotation)
        what = f"predicted {args.latency * 1e3:.1f} ms forward ({args.model}, {args.steps} step(s))"
    else:
        if t_q is None:
            raise VioError("give --rate HZ or --times FILE (or --latency S)")
        opts = {}
        if args.method == "quadratic":
            opts["closing"] = args.closing
        elif args.method == "cubic":
            opts["bc"] = args.bc
        elif args.method == "bspline" and args.knot_dt is not None:
            opts["knot_dt_s"] = args.knot_dt
        out = interpolate(traj, t_q, args.method, extrapolate=args.extrapolate, **opts)
        what = f"{args.method} interpolation" + (" (extrapolating)" if args.extrapolate else "")
    out.name = traj.name
    write_trajectory(out, args.output, args.out_format)
    print(f"{args.output}: {len(out)} poses from {len(traj)} ({what})")
    return 0
