"""``vio play RUN_DIR``: replay a finished run into rerun (a file, a running viewer or a web viewer)."""

from __future__ import annotations

import argparse

from vio.cli.common import (
    LOOPBACK,
    add_serve_options,
    check_output_file,
    check_serve_options,
    positive_int,
    print_serving,
    serve_until_interrupted,
)

COMMAND = "play"
HELP = "replay a finished run directory in rerun (images, tracks, trajectory, covariance, timing)"
DESCRIPTION = (HELP + ". Without --save/--connect/--serve the recording is written to RUN_DIR/play.rrd "
               "(the command to open it is printed). --serve listens on this machine only (127.0.0.1) unless "
               "--rerun-host says otherwise.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="run directory written by `vio run` (trajectory.txt, timing.csv, ...)")
    p.add_argument("--reference", default=None,
                   help="reference trajectory (TUM/ASL/KITTI file or folder); default: the sequence's ground truth")
    p.add_argument("--align", default="posyaw", choices=["posyaw", "se3", "sim3", "none"],
                   help="how to align the estimate to the reference (default posyaw)")
    p.add_argument("--sequence", default=None,
                   help="input sequence for the images and calibration (default: summary.json's 'sequence')")
    p.add_argument("--points", default=None, help="reference point cloud (.ply/.pcd/.npy/.xyz) in the reference frame")
    p.add_argument("--image-every", type=positive_int, default=1, metavar="K", help="log the images every K frames")
    p.add_argument("--max-frames", type=positive_int, default=None, help="stop after this many frames")
    p.add_argument("--plot", metavar="OUT.png", default=None,
                   help="also draw the matplotlib report (top view, error/σ, NEES, tracks, timing)")
    p.add_argument("--save", metavar="OUT.rrd", default=None, help="write the recording to this .rrd file")
    p.add_argument("--connect", metavar="URL", nargs="?", const="", default=None,
                   help="stream to a running rerun viewer (default rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--serve", action="store_true",
                   help="serve the recording (gRPC) and a web viewer on 127.0.0.1 (ports 9876, 9090 unless taken) "
                        "and keep serving until Ctrl-C; the URL is printed")
    add_serve_options(p, "--serve", ("--host",))


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from vio.viz.play import play_run
    from vio.viz.rerun_log import RunLogger, rerun_command
    from vio.viz.run_dir import load_run

    check_serve_options(args, args.serve, "--serve")
    save = args.save
    if save is None and args.connect is None and not args.serve:
        save = str(Path(args.run_dir) / "play.rrd")
    load_run(args.run_dir)  # fail early on a bad directory, before opening a viewer
    if save:
        check_output_file(save, "--save")
    if args.plot:
        check_output_file(args.plot, "--plot")
    logger = None
    if args.serve:
        logger = _serving_logger(args, RunLogger, save)
        print_serving(logger, "serving the replay")
    try:
        res = play_run(args.run_dir, reference=args.reference, sequence=args.sequence, points=args.points,
                       align=args.align, save=save, connect=args.connect, serve=False, image_every=args.image_every,
                       max_frames=args.max_frames, logger=logger)
    except BaseException:
        if logger is not None:
            logger.close()
        raise
    print(f"played {res.frames} frames ({res.estimates} poses, {res.images} with images, "
          f"{res.with_tracks} with tracks)"
          + (f"; reference '{res.reference}' aligned by {res.alignment}" if res.alignment else "")
          + (f"; images from {res.sequence}" if res.sequence else ""))
    for note in res.notes:
        print(f"  note: {note}")
    if save:
        print(f"recording in {save} (open it with: {rerun_command()} {save})")
    if args.plot:
        from vio.viz.plots import plot_run

        plot_run(args.run_dir, reference=res.reference_trajectory, out_png=args.plot, align=args.align)
        print(f"report figure in {args.plot}")
    if logger is not None:
        try:
            serve_until_interrupted(logger, "replay done")
        finally:
            logger.close()
    return 0


def _serving_logger(args: argparse.Namespace, cls, save):
    """A serving logger needs the calibration before the first frame: take it from the sequence if any."""
    from vio.viz.play import _open_sequence
    from vio.viz.run_dir import load_run

    seq_path = args.sequence or load_run(args.run_dir).summary.get("sequence")
    seq = _open_sequence(seq_path, [])
    return cls(getattr(seq, "calib", None), save=save, connect=args.connect, serve=True,
               image_every=args.image_every, host=args.rerun_host or LOOPBACK, grpc_port=args.rerun_grpc_port,
               web_port=args.rerun_web_port)
