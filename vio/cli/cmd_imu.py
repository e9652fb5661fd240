"""``vio imu allan FILE``: Allan deviation of a static IMU recording (noise density, bias random walk)."""

from __future__ import annotations

import argparse

from vio.cli.common import non_negative, positive, positive_int

COMMAND = "imu"
HELP = "IMU tools: 'allan' estimates white-noise density and bias random walk from a static recording"
DESCRIPTION = (
    "vio imu allan FILE: overlapping Allan deviation of an ASL imu0/data.csv (or its imu0/ or mav0/ folder). "
    "White-noise density N is read from the slope -1/2 line at tau = 1 s, bias random walk K from the +1/2 "
    "line at tau = 3 s (units as in Kalibr/EuRoC sensor.yaml). Use --start/--duration to pick the static part."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="imu_command", metavar="TOOL", required=True)
    p = sub.add_parser("allan", help="Allan deviation and noise densities of a static recording")
    p.add_argument("file", metavar="FILE", help="ASL imu0/data.csv, or the imu0/ or mav0/ folder")
    p.add_argument("--start", type=non_negative, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--duration", type=positive, default=None, metavar="S", help="use S seconds (default: all)")
    p.add_argument("--method", default="fit", choices=("fit", "slope"),
                   help="fit: joint least squares of both lines (default); slope: classic slope reading")
    p.add_argument("--per-octave", type=positive_int, default=2, metavar="K", help="taus per factor 2 (default 2)")
    p.add_argument("--plot", metavar="PNG", default=None, help="save the Allan plot")
    p.add_argument("--yaml", action="store_true", help="print the result as Kalibr-style imu YAML keys")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from vio.allan import AXES, analyse_imu, read_asl_imu_csv
    from vio.errors import VioError
    from vio.imu import ImuNoise

    if args.imu_command != "allan":  # pragma: no cover - argparse restricts the choice
        raise VioError(f"unknown imu tool '{args.imu_command}'")
    t, g, a = read_asl_imu_csv(args.file)
    t0 = t[0] + int(round(args.start * 1e9))
    sel = t >= t0
    if args.duration is not None:
        sel &= t < t0 + int(round(args.duration * 1e9))
    if np.count_nonzero(sel) < 8:
        raise VioError(f"only {np.count_nonzero(sel)} samples in the chosen interval")
    res = analyse_imu(t[sel], g[sel], a[sel], method=args.method, per_octave=args.per_octave)
    dur = (t[sel][-1] - t[sel][0]) * 1e-9
    s = res.summary()
    if args.yaml:
        print(f"rate_hz: {res.rate_hz:.6g}")
        print(f"gyroscope_noise_density: {s['gyro_noise']:.4e}     # [ rad / s / sqrt(Hz) ]")
        print(f"gyroscope_random_walk: {s['gyro_walk']:.4e}       # [ rad / s^2 / sqrt(Hz) ]")
        print(f"accelerometer_noise_density: {s['accel_noise']:.4e}  # [ m / s^2 / sqrt(Hz) ]")
        print(f"accelerometer_random_walk: {s['accel_walk']:.4e}    # [ m / s^3 / sqrt(Hz) ]")
    else:
        ref = ImuNoise()
        print(f"{args.file}: {res.n_samples} samples at {res.rate_hz:.4g} Hz over {dur:.1f} s "
              f"(tau {res.tau[0]:.3g} .. {res.tau[-1]:.3g} s, method {args.method})")
        print("| axis | white noise N (at tau=1) | random walk K (at tau=3) | bias instability | tau at min |")
        print("|---|---|---|---|---|")
        for name, f in zip(AXES, res.fits):
            unit = ("rad/s/√Hz", "rad/s²/√Hz", "rad/s") if name.startswith("gyro") else ("m/s²/√Hz", "m/s³/√Hz",
                                                                                          "m/s²")
            k = f"{f.random_walk:.3e} {unit[1]}" if np.isfinite(f.random_walk) else "not visible"
            print(f"| {name} | {f.white_noise:.3e} {unit[0]} | {k} | {f.bias_instability:.3e} {unit[2]} "
                  f"| {f.tau_min:.3g} s |")
        print(f"mean: gyro N {s['gyro_noise']:.3e} (EuRoC sensor.yaml {ref.gyro_noise:.3e}), "
              f"K {s['gyro_walk']:.3e} ({ref.gyro_walk:.3e}); accel N {s['accel_noise']:.3e} "
              f"({ref.accel_noise:.3e}), K {s['accel_walk']:.3e} ({ref.accel_walk:.3e})")
        if res.tau[-1] < 3.0:
            print(f"note: the longest tau is {res.tau[-1]:.2g} s: a random walk cannot be seen in so short a "
                  "recording (K is extrapolated or not visible)")
    if args.plot:
        from vio.allan import plot_allan

        plot_allan(res, args.plot)
        print(f"plot: {args.plot}")
    return 0
