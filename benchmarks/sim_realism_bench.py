"""The ideal and the realistic simulated world, on both rigs, through ``vio run``: ATE, NEES, start time.

Run: ``.venv/bin/python benchmarks/sim_realism_bench.py [--trajectory handheld] [--duration 12] [--seed 1]
[--rigs euroc,tumvi] [--modes images,tracks] [--keep DIR]``.

For each rig (``euroc``: default config; ``tumvi``: ``--config tumvi-stereo``) and realism (``ideal``,
``real``) it simulates one sequence (``images``: rendered, vio's own KLT front end; ``tracks``: features-only,
the simulated tracks through ``vio run --tracks``), runs the pipeline (the back end is not tuned here) and
evaluates against the simulated truth (``vio.eval``, posyaw alignment). Prints a Markdown table. A rendered
12 s stereo sequence costs ~10 s of CPU to simulate and ~10 s to run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from vio.bench.table import markdown_table

PRESET = {"euroc": None, "tumvi": "tumvi-stereo"}


def one(rig: str, realism: str, mode: str, args, work: Path) -> dict:
    from vio.eval import evaluate
    from vio.io.sequence import open_sequence
    from vio.pipeline import run
    from vio.sim import SimConfig, simulate

    seq_dir = work / f"{rig}_{realism}_{mode}"
    cfg = SimConfig(trajectory=args.trajectory, duration_s=args.duration, seed=args.seed, static_s=args.static,
                    rig=rig, realism=realism, features_only=mode == "tracks", overwrite=True)
    c0 = time.process_time()
    res = simulate(cfg, seq_dir)
    sim_cpu = time.process_time() - c0
    seq = open_sequence(seq_dir)
    c0 = time.process_time()
    out = run(seq, PRESET[rig], seq_dir / "run", force=True,
              tracks_file=seq_dir / "tracks.csv" if mode == "tracks" else None)
    run_cpu = time.process_time() - c0
    row = {"rig": rig, "realism": realism, "mode": mode, "preset": PRESET[rig] or "default",
           "status": out.summary["status"], "init_s": out.summary.get("initialised_at_s"),
           "tracks": out.summary.get("tracks_per_frame_mean"), "sim_cpu": sim_cpu, "run_cpu": run_cpu,
           "frames": len(res.camera_times_ns)}
    if out.estimates:
        ev = evaluate(out.trajectory(), seq.groundtruth, align="posyaw").to_dict()
        row.update({k: ev.get(k) for k in ("ate_trans_rmse_m", "ate_rot_rmse_deg", "nees_pos", "nees_rot")})
    return row


def fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trajectory", default="handheld")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--static", type=float, default=2.0, help="built-in shapes stand still this long first")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rigs", default="euroc,tumvi")
    ap.add_argument("--modes", default="images,tracks")
    ap.add_argument("--keep", help="write the sequences and runs here (default: a temporary folder)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep or tmp)
        for mode in args.modes.split(","):
            for rig in args.rigs.split(","):
                for realism in ("ideal", "real"):
                    rows.append(one(rig, realism, mode, args, work))
    print(f"vio run on simulated worlds: {args.trajectory}, {args.duration:g} s ({args.static:g} s standing first), "
          f"seed {args.seed}, stereo\n")
    print(markdown_table(["rig", "world", "input", "config", "status", "started at [s]", "tracks/frame", "ATE [m]",
                          "ATE rot [deg]", "NEES pos", "NEES rot", "CPU sim / run [s]"],
                         [[r["rig"], r["realism"], r["mode"], r["preset"], r["status"], fmt(r["init_s"], ".2f"),
                           fmt(r["tracks"], ".0f"), fmt(r.get("ate_trans_rmse_m"), ".4f"),
                           fmt(r.get("ate_rot_rmse_deg"), ".3f"), fmt(r.get("nees_pos"), ".1f"),
                           fmt(r.get("nees_rot"), ".1f"), f"{r['sim_cpu']:.0f} / {r['run_cpu']:.0f}"] for r in rows]))


if __name__ == "__main__":
    main()
