"""``vio run SEQ --out RUN_DIR``: the pipeline on a recording."""

from __future__ import annotations

import argparse

from vio.cli.common import (
    LOOPBACK,
    add_serve_options,
    check_output_dir,
    check_serve_options,
    non_negative,
    non_negative_int,
    positive,
    print_serving,
    serve_until_interrupted,
)

COMMAND = "run"
HELP = "run visual-inertial odometry on a sequence (ASL folder or ROS bag)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", help="ASL folder (EuRoC/TUM-VI layout, or one written by `vio simulate`) or bag")
    p.add_argument("--out", required=True, help="run directory to write (must not exist unless --force)")
    p.add_argument("--config", default=None, help="preset name (see `vio config list`) or YAML file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--mono", action="store_true", help="use cam0 only")
    g.add_argument("--stereo", action="store_true", help="use cam0 and cam1")
    p.add_argument("--tracks", default=None, metavar="FILE",
                   help="external track file instead of the front end: header #timestamp [ns],cam_id,feature_id,u,v "
                        "with pixels u,v (with --tracks-normalized: ...,x,y)")
    p.add_argument("--tracks-normalized", action="store_true",
                   help="the track file holds undistorted normalised coordinates x,y (header "
                        "#timestamp [ns],cam_id,feature_id,x,y), not pixels")
    p.add_argument("--missing-images", choices=("error", "skip"), default="error",
                   help="listed images that do not exist: error (default) or skip the frame (counted, with a warning)")
    p.add_argument("--calib", default=None, metavar="FILE",
                   help="calibration to use instead of the sequence's own: a Kalibr camchain (e.g. the "
                        "calibration_estimated.yaml of an earlier run) or an ASL folder")
    p.add_argument("--calibrate", default=None, metavar="PARTS",
                   help="estimate the calibration online, comma-separated: extrinsics, time-offset, intrinsics, "
                        "imu (IMU scale/misalignment), g-sensitivity, or all (sets the backend.calib options)")
    p.add_argument("--slam", type=non_negative_int, default=None, metavar="N",
                   help="keep up to N SLAM landmarks in the state next to the MSCKF features "
                        "(backend.slam.max_features; 0 = MSCKF only; default: 40 with --tracks, 0 with vio's own "
                        "front end)")
    p.add_argument("--start", type=non_negative, default=None, help="skip this many seconds at the start")
    p.add_argument("--duration", type=positive, default=None, help="process only this many seconds")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--rerun", metavar="OUT.rrd", default=None, help="write a rerun recording")
    p.add_argument("--rerun-connect", metavar="ADDR", nargs="?", const="", default=None,
                   help="stream to a running rerun viewer (optionally its address)")
    p.add_argument("--rerun-serve", action="store_true",
                   help="serve the recording live (gRPC) with a web viewer, on this machine only (127.0.0.1) "
                        "unless --rerun-host says otherwise; keeps serving after the run until Ctrl-C")
    add_serve_options(p, "--rerun-serve")


_CALIB_PARTS = {"extrinsics": ["calib.extrinsics"], "time-offset": ["calib.time_offset"],
                "intrinsics": ["calib.intrinsics"], "imu": ["calib.imu_intrinsics"],
                "g-sensitivity": ["calib.g_sensitivity"]}


def calibrate_options(parts: str) -> dict[str, bool]:
    """``--calibrate`` -> backend options, e.g. ``"extrinsics,time-offset"``."""
    from vio.errors import ConfigError

    names = [p.strip().replace("_", "-") for p in parts.split(",") if p.strip()]
    if "all" in names:
        names = list(_CALIB_PARTS)
    bad = [n for n in names if n not in _CALIB_PARTS]
    if bad:
        raise ConfigError(f"--calibrate: unknown part(s) {bad} (choose from {', '.join(_CALIB_PARTS)}, all)")
    return {k: True for n in names for k in _CALIB_PARTS[n]}


def make_rerun_logger(args, calib, image_every: int):
    if not (args.rerun or args.rerun_connect is not None or args.rerun_serve):
        return None
    from vio.viz.rerun_log import RunLogger

    return RunLogger(calib, save=args.rerun, connect=args.rerun_connect, serve=args.rerun_serve,
                     image_every=image_every, host=args.rerun_host or LOOPBACK, grpc_port=args.rerun_grpc_port,
                     web_port=args.rerun_web_port)


def run(args: argparse.Namespace) -> int:
    import sys

    from vio.config import load_config
    from vio.io.sequence import open_sequence
    from vio.pipeline import run as run_pipeline
    from vio.pipeline import select_calibration

    check_output_dir(args.out)
    check_serve_options(args, args.rerun_serve, "--rerun-serve")
    cfg = load_config(args.config)
    over = {}
    if args.mono:
        over["cameras"] = "mono"
    elif args.stereo:
        over["cameras"] = "stereo"
    if args.start is not None:
        over["start_s"] = args.start
    if args.duration is not None:
        over["duration_s"] = args.duration
    if args.no_progress:
        over["progress"] = False
    if over:
        cfg = cfg.replace(pipeline=over)
    backend = calibrate_options(args.calibrate) if args.calibrate else {}
    if args.slam is not None:
        backend["slam.max_features"] = args.slam
    if backend:
        cfg = cfg.replace(backend=backend)
    seq = open_sequence(args.sequence, cameras=[0] if cfg.pipeline.cameras == "mono" else None,
                        missing_images=args.missing_images, **({"calib": args.calib} if args.calib else {}))
    if args.tracks:
        from vio.io.tracks import check_track_times

        check_track_times(args.tracks, seq.frame_times_ns)
    logger = make_rerun_logger(args, select_calibration(seq, cfg.pipeline.cameras), cfg.pipeline.rerun_image_every)
    if logger is not None and seq.groundtruth is not None:
        logger.log_reference(seq.groundtruth)
    if logger is not None and args.rerun_serve:
        print_serving(logger, "serving the run live")
    try:
        res = run_pipeline(seq, cfg, args.out, force=args.force, tracks_file=args.tracks,
                           tracks_normalized=args.tracks_normalized, rerun=logger)
        if logger is not None and args.rerun_serve:
            serve_until_interrupted(logger, "run finished")
    finally:
        if logger is not None:
            logger.close()
    s = res.summary
    print(f"{s['frames']} frames, {s['duration_s']:.1f} s of data in {s['wall_time_s']:.1f} s "
          f"({s['real_time_factor'] or 0:.2f}x real time; median frame {s['frame_time_median_ms']:.1f} ms, "
          f"p95 {s['frame_time_p95_ms']:.1f} ms); status: {s['status']}")
    if seq.skipped.count:
        print(f"  {seq.skipped.summary()}", file=sys.stderr)
    for ev in s["events"]:
        if ev["kind"] != "initialised":
            print(f"  t={ev['t_ns'] * 1e-9:.3f} s {ev['kind']}: {ev['message']}", file=sys.stderr)
    cal = s.get("calibration_estimate")
    if cal:
        print(f"estimated calibration (also in {args.out}/calibration_estimated.yaml): "
              f"time offset {cal['time_offset_s'] * 1e3:.3f} ms")
        for k, c in enumerate(cal["cameras"]):
            p_ = c["p_CinI"]
            print(f"  cam{k}: p_CinI = [{p_[0]:.4f}, {p_[1]:.4f}, {p_[2]:.4f}] m, q_IC = "
                  f"[{', '.join(f'{v:.5f}' for v in c['q_IC_xyzw'])}], intrinsics "
                  f"[{', '.join(f'{v:.2f}' for v in c['intrinsics'])}]")
    print(f"results in {args.out}")
    return 0 if s["status"] == "finished" else 1
