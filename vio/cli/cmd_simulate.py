"""``vio simulate``: write a simulated EuRoC-style sequence (images, IMU, exact ground truth)."""

from __future__ import annotations

import argparse

from vio.cli.common import check_output_dir, finite, non_negative, positive, positive_int, probability

COMMAND = "simulate"
HELP = "simulate a stereo camera + IMU sequence (ASL folder with exact ground truth)"
DESCRIPTION = (
    "Render grayscale stereo images of a textured room and synthesise IMU readings (white noise, bias random "
    "walk, scale/misalignment, g-sensitivity) along a built-in trajectory (figure8, handheld, drone) or a "
    "recorded one (TUM or ASL file, fitted with a smooth SE(3) spline). Writes DIR/mav0 (cam0, cam1, imu0, "
    "state_groundtruth_estimate0), DIR/groundtruth.txt (TUM) and DIR/landmarks.csv.")


def _blank(text: str) -> tuple[float, float]:
    try:
        a, b = text.split(":")
        s, d = float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:DURATION in seconds, got '{text}'") from None
    if not (d > 0 and s >= 0 and d < float("inf") and s < float("inf")):
        raise argparse.ArgumentTypeError("START must be >= 0 and DURATION > 0")
    return s, d


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectory", "-t", default="figure8",
                   help="figure8, handheld, drone or a TUM/ASL trajectory file (default figure8)")
    p.add_argument("--start", type=non_negative, default=0.0, help="start in seconds after the file's first pose")
    p.add_argument("--duration", type=positive, default=None,
                   help="duration in seconds (default: 30 for built-in shapes, the whole file otherwise)")
    p.add_argument("--seed", type=int, default=0, help="random seed (scene, noise); same seed, same output")
    p.add_argument("--out", "-o", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace an existing sequence in --out")
    p.add_argument("--overwrite", action="store_true", dest="force", help=argparse.SUPPRESS)  # a synonym of --force
    p.add_argument("--mono", action="store_true", help="cam0 only")
    p.add_argument("--imu-rate", type=positive, default=200.0, help="IMU rate in Hz (default 200)")
    p.add_argument("--camera-rate", type=positive, default=20.0, help="camera rate in Hz (default 20)")
    p.add_argument("--imu-model", choices=["ideal", "biased", "full"], default=None,
                   help="deterministic IMU errors: ideal (none), biased (random initial biases; default), "
                        "full (+ scale, misalignment, g-sensitivity; default with --realism real)")
    p.add_argument("--noise-scale", type=non_negative, default=1.0,
                   help="multiply the IMU noise densities (0 = noise-free IMU; default 1 = ADIS16448)")
    p.add_argument("--real-imu", metavar="FILE", help="replay this recorded imu0/data.csv instead of synthesising")
    p.add_argument("--time-offset", type=finite, default=0.0,
                   help="camera-IMU time offset in seconds (t_imu = t_cam + offset)")
    p.add_argument("--features-only", action="store_true",
                   help="no images: write noisy feature tracks (tracks.csv) of the scene's landmarks")
    p.add_argument("--pixel-noise", type=non_negative, default=None,
                   help="features-only pixel noise sigma (default 0.5; --realism real: 0.05)")
    p.add_argument("--max-features", type=positive_int, default=None,
                   help="features-only: tracks per frame (default 200; --realism real: 30)")
    p.add_argument("--track-length", type=positive, default=None,
                   help="features-only: mean track length in frames (default 25)")
    p.add_argument("--outliers", type=probability, default=None, metavar="P",
                   help="features-only: probability of a gross outlier observation (default 0; --realism real: 0.01)")
    p.add_argument("--blank", type=_blank, action="append", default=[], metavar="START:DUR",
                   help="feature-poor images from START for DUR seconds (relative; repeatable)")
    p.add_argument("--image-noise", type=non_negative, default=2.0, help="image noise sigma in gray levels (default 2)")
    p.add_argument("--exposure-variation", type=non_negative, default=0.0,
                   help="relative amplitude of slow exposure (gain) changes, e.g. 0.2")
    p.add_argument("--motion-blur", type=non_negative, default=0.0, metavar="EXPOSURE_S",
                   help="motion blur over this exposure time (4 sub-renders per image; slower)")
    p.add_argument("--static", type=non_negative, default=2.0,
                   help="built-in shapes: stand still for this many seconds at the start, for static "
                        "initialisation (default 2; 0 = moving from the first sample)")
    p.add_argument("--knot-dt", type=positive, default=0.1, help="spline knot spacing for recorded trajectories [s]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_realism_arguments(p)
    g = p.add_argument_group("aiding (written beside imu0: mav0/gnss0, mav0/uwb0; see docs/aiding.md)")
    g.add_argument("--gnss", action="store_true", help="GNSS-like position fixes of the IMU (mav0/gnss0)")
    g.add_argument("--gnss-sigma", type=positive, default=0.5, metavar="S",
                   help="horizontal fix noise sigma [m] (vertical: twice; default 0.5)")
    g.add_argument("--gnss-rate", type=positive, default=1.0, metavar="HZ", help="fix rate [Hz] (default 1)")
    g.add_argument("--gnss-latency", type=non_negative, default=0.0, metavar="S",
                   help="fix latency [s] (arrival = measurement time + this; default 0)")
    g.add_argument("--gnss-outliers", type=probability, default=0.0, metavar="P",
                   help="probability of a gross fix outlier (a 20 m jump; default 0)")
    g.add_argument("--uwb", action="store_true", help="UWB ranges to anchors around the trajectory (mav0/uwb0)")
    g.add_argument("--anchors", type=positive_int, default=6, metavar="N", help="number of UWB anchors (default 6)")
    g.add_argument("--uwb-sigma", type=positive, default=0.1, metavar="S", help="range noise sigma [m] (default 0.1)")
    g.add_argument("--uwb-rate", type=positive, default=10.0, metavar="HZ",
                   help="ranges per second over all anchors, round robin (default 10)")
    g.add_argument("--uwb-latency", type=non_negative, default=0.0, metavar="S", help="range latency [s] (default 0)")


def _add_realism_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("realism and rig (see docs/simulator.md)")
    g.add_argument("--realism", choices=["ideal", "real"], default="ideal",
                   help="ideal: datasheet IMU, white track noise (default); real: + the full IMU error model, "
                        "IMU vibration measured on EuRoC V1_01, and (features-only) 20-30 drifting tracks per "
                        "frame with outliers")
    g.add_argument("--rig", default="euroc", metavar="NAME|FILE",
                   help="euroc (pinhole radtan 752x480 stereo; default), tumvi (equidistant fisheye 512x512 "
                        "stereo), or a Kalibr camchain.yaml / ASL folder")
    g.add_argument("--vibration", type=non_negative, default=None, metavar="SCALE",
                   help="IMU vibration amplitude factor (default: 0 = none; --realism real: 1)")
    g.add_argument("--vibration-regime", choices=["auto", "ground", "flying"], default="auto",
                   help="auto: ground (rotors on, standing) before the first and after the last motion, flying "
                        "in between (default)")
    g.add_argument("--min-features", type=int, default=None, metavar="N",
                   help="features-only: detect new tracks when fewer than N remain (default: --max-features; "
                        "--realism real: 20)")
    g.add_argument("--track-drift", type=non_negative, default=None, metavar="PX",
                   help="features-only: random walk of the tracked point, px per frame and axis (default 0; "
                        "--realism real: 0.085)")
    g.add_argument("--jumps", type=float, default=None, metavar="P",
                   help="features-only: probability per track and frame of a jump to a wrong point (default 0; "
                        "--realism real: 0.0005)")
    g.add_argument("--bad-tracks", type=float, default=None, metavar="P",
                   help="features-only: fraction of tracks sliding over the surface (default 0; --realism real: "
                        "0.02)")


def _tracks(args: argparse.Namespace):
    from dataclasses import replace

    from vio.sim import TrackOptions

    base = TrackOptions.realistic() if args.realism == "real" else TrackOptions()
    given = {"pixel_sigma": args.pixel_noise, "max_features": args.max_features,
             "mean_track_length": args.track_length, "outlier_prob": args.outliers,
             "min_features": args.min_features, "drift_px": args.track_drift, "jump_prob": args.jumps,
             "bad_track_prob": args.bad_tracks}
    opts = replace(base, **{k: v for k, v in given.items() if v is not None})
    if opts.min_features is not None and opts.min_features > opts.max_features:
        opts = replace(opts, min_features=opts.max_features)
    return opts


def _vibration(args: argparse.Namespace):
    from vio.sim.realism import VibrationOptions

    if args.vibration is None and args.realism == "ideal":
        return None
    scale = 1.0 if args.vibration is None else args.vibration
    return VibrationOptions(scale=scale, regime=args.vibration_regime)


def run(args: argparse.Namespace) -> int:
    from vio.errors import InputError
    from vio.sim import SimConfig, simulate
    from vio.sim.trajectories import SHAPES

    check_output_dir(args.out)
    if args.uwb and args.anchors < 3:
        raise InputError(f"expected at least 3 UWB anchors, got {args.anchors}", field="--anchors")

    duration = args.duration
    if duration is None and args.trajectory in SHAPES:
        duration = 30.0
    cfg = SimConfig(trajectory=args.trajectory, start_s=args.start, duration_s=duration, seed=args.seed,
                    stereo=not args.mono, imu_rate_hz=args.imu_rate, camera_rate_hz=args.camera_rate,
                    imu_model=args.imu_model, noise_scale=args.noise_scale, real_imu=args.real_imu,
                    realism=args.realism, rig=args.rig, vibration=_vibration(args),
                    time_offset_s=args.time_offset, features_only=args.features_only, blank=list(args.blank),
                    image_noise=args.image_noise, exposure_variation=args.exposure_variation,
                    motion_blur_s=args.motion_blur, static_s=args.static, knot_dt_s=args.knot_dt,
                    tracks=_tracks(args),
                    overwrite=args.force)
    res = simulate(cfg, args.out, progress=not args.no_progress and not args.features_only)
    s = res.stats
    aiding_msg = ""
    if args.gnss or args.uwb:
        from vio.io.aiding import write_aiding
        from vio.sim.aiding import GnssSimOptions, UwbSimOptions, default_anchors, simulate_aiding

        gnss = GnssSimOptions(rate_hz=args.gnss_rate, sigma_xy=args.gnss_sigma, sigma_z=2.0 * args.gnss_sigma,
                              latency_s=args.gnss_latency, outlier_prob=args.gnss_outliers) if args.gnss else None
        uwb = UwbSimOptions(rate_hz=args.uwb_rate, sigma=args.uwb_sigma, latency_s=args.uwb_latency) \
            if args.uwb else None
        anchors = default_anchors(res.groundtruth.positions_xyz, n=args.anchors) if args.uwb else None
        data = simulate_aiding(res.groundtruth, gnss, uwb, anchors=anchors, seed=args.seed)
        write_aiding(args.out, data)
        parts = []
        if args.gnss:
            parts.append(f"{len(data.fixes)} GNSS fixes")
        if args.uwb:
            parts.append(f"{len(data.ranges)} UWB ranges to {len(data.anchors)} anchors")
        aiding_msg = "; aiding: " + ", ".join(parts)
    print(f"wrote {args.out}: {s['duration_s']:.1f} s, {s['imu_samples']} IMU samples, "
          f"{s['frames']} frames x {s['cameras']} camera(s), {s['landmarks']} landmarks, "
          f"room {' x '.join(f'{v:.1f}' for v in s['room_size_m'])} m with {s['boxes']} boxes"
          + (f"; rendering {s['render_fps_per_camera']:.1f} frames/s per camera" if "render_fps_per_camera" in s
             else "") + f"; total {s['total_s']:.1f} s" + aiding_msg)
    return 0
