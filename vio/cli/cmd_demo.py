"""``vio demo``: simulate a sequence, run vio on it, evaluate, write a rerun recording and plots."""

from __future__ import annotations

import argparse
import time

from vio.cli.common import check_output_dir, positive

COMMAND = "demo"
HELP = "the whole pipeline on a simulated sequence: simulate, run, evaluate, plot, rerun recording"
DESCRIPTION = (
    "Simulates ~30 s of stereo images and IMU along a bundled EuRoC ground-truth trajectory (or a built-in "
    "shape), runs vio on it, evaluates the estimate against the exact truth and writes everything (sequence, "
    "run directory, evaluation JSON/Markdown, plots, a rerun recording) into one fresh folder.")

BUNDLED = "euroc-v1-02"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="output folder (default: runs/demo-<date>-<time>; never reused)")
    p.add_argument("--trajectory", default=BUNDLED,
                   help=f"'{BUNDLED}' (bundled EuRoC V1_02 ground truth), figure8, handheld, drone, or a TUM/ASL file")
    p.add_argument("--duration", type=positive, default=30.0, help="seconds to simulate (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mono", action="store_true", help="mono instead of stereo")
    p.add_argument("--config", default="sim", help="preset or YAML file for the run (default: sim)")
    p.add_argument("--no-rerun", action="store_true", help="do not write the rerun recording")


def bundled_trajectory() -> str:
    from importlib import resources

    return str(resources.files("vio.data") / "trajectories" / "euroc_V1_02_medium_40s.txt")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from vio.errors import InputError

    out = Path(args.out) if args.out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    check_output_dir(out)
    if out.exists() and any(out.iterdir()):
        raise InputError("output folder exists and is not empty; the demo never overwrites: choose another",
                         file=out)
    out.mkdir(parents=True, exist_ok=True)
    traj = bundled_trajectory() if args.trajectory == BUNDLED else args.trajectory
    results = demo(out, traj, args.duration, args.seed, stereo=not args.mono, config=args.config,
                   rerun=not args.no_rerun)
    ev, summary = results["eval"], results["summary"]
    print()
    print(f"vio demo: {'mono' if args.mono else 'stereo'}, {summary['frames']} frames, "
          f"{summary['duration_s']:.1f} s of data along {Path(traj).name if Path(traj).exists() else traj}")
    print(f"  ATE (position+yaw aligned): {ev['ate_trans_rmse_m'] * 100:.2f} cm RMSE, "
          f"rotation {ev['ate_rot_rmse_deg']:.3f} deg RMSE")
    if ev.get("nees_pos") is not None:
        print(f"  NEES position {ev['nees_pos']:.2f}, orientation {ev['nees_rot']:.2f} (expected 3)")
    print(f"  speed: {summary['real_time_factor']:.2f}x real time, median frame {summary['frame_time_median_ms']:.1f}"
          f" ms (front end + back end), p95 {summary['frame_time_p95_ms']:.1f} ms")
    print(f"  simulation {results['sim_s']:.1f} s, run {summary['wall_time_s']:.1f} s")
    print(f"  outputs in {out}/: sequence/, run/, eval.json, eval.md, plots/*.png"
          + (", demo.rrd" if not args.no_rerun else ""))
    if not args.no_rerun:
        from vio.viz.rerun_log import rerun_command

        print(f"  open the recording with:  {rerun_command()} {out / 'demo.rrd'}   (or vio play {out / 'run'})")
    return 0 if summary["status"] == "finished" else 1


def demo(out, trajectory: str, duration: float, seed: int, stereo: bool = True, config: str = "sim",
         rerun: bool = True) -> dict:
    """The demo as a function (tests call it): returns the evaluation dict, the run summary and timings."""
    import json
    from pathlib import Path

    from vio.config import load_config
    from vio.eval import evaluate
    from vio.eval.plots import write_plots
    from vio.eval.report import markdown
    from vio.io.sequence import open_sequence
    from vio.pipeline import run as run_pipeline
    from vio.pipeline import select_calibration
    from vio.sim import SimConfig, simulate

    out = Path(out)
    t0 = time.perf_counter()
    print(f"[1/4] simulating {duration:g} s of {'stereo' if stereo else 'mono'} images + IMU -> {out / 'sequence'}")
    # Built-in shapes stand still for 2 s, then move off smoothly (static initialisation); the bundled
    # EuRoC trajectory starts with the drone still on the ground and a gentle take-off.
    simulate(SimConfig(trajectory=trajectory, duration_s=duration, seed=seed, stereo=stereo, static_s=2.0),
             out / "sequence",
             progress=True)
    sim_s = time.perf_counter() - t0

    print(f"[2/4] running vio -> {out / 'run'}")
    cfg = load_config(config).replace(pipeline={"cameras": "stereo" if stereo else "mono"})
    seq = open_sequence(out / "sequence")
    logger = None
    if rerun:
        from vio.viz.rerun_log import RunLogger

        logger = RunLogger(select_calibration(seq, cfg.pipeline.cameras), save=out / "demo.rrd",
                           image_every=cfg.pipeline.rerun_image_every)
        if seq.groundtruth is not None:
            logger.log_reference(seq.groundtruth)
    try:
        res = run_pipeline(seq, cfg, out / "run", rerun=logger)
    finally:
        if logger is not None:
            logger.close()

    print("[3/4] evaluating against the simulated truth")
    ev = evaluate(out / "run", out / "sequence" / "groundtruth.txt", align="posyaw")
    d = ev.to_dict()
    (out / "eval.json").write_text(json.dumps(d, indent=2))
    (out / "eval.md").write_text(markdown(ev))
    print("[4/4] plots")
    write_plots(ev, out / "plots")
    try:
        from vio.viz.plots import plot_run

        plot_run(out / "run", reference=out / "sequence" / "groundtruth.txt", out_png=out / "plots" / "run.png")
    except ImportError:
        pass
    return {"eval": d, "summary": res.summary, "sim_s": sim_s}
