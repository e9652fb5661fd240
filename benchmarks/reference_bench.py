"""Benchmark of ``vio reference``: time per stage, frames registered and ATE against the truth.

Cases: the real EuRoC slices in ../shared/data (when present: ``V1_01_easy_moving``, all 10 frames, and
``V1_01_easy_micro`` with ``--every 3``, against Vicon) and a 20 s stereo render along the recorded
V1_02_medium trajectory (``vio simulate --trajectory .../V1_02_medium.txt --start 0 --duration 20``,
400 frames at 20 Hz, written once under ``--work``; against the exact truth). Every case starts from an
empty reference directory (no feature cache), so the stage times are what a first run costs. Prints a
Markdown table (wall and CPU seconds per stage, the machine's load average) and the command.

    .venv/bin/python benchmarks/reference_bench.py [--work DIR] [--quick] [--no-real] [--max-features N]
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from pathlib import Path

from vio.bench.paths import EUROC_GT, SHARED_DATA
from vio.bench.table import markdown_table
from vio.reference import ColmapOptions, ReferenceError, ReferenceOptions, build_reference

STAGES = ("keyframes", "extraction", "matching", "mapping", "localization")
SIM_TRAJECTORY = EUROC_GT / "V1_02_medium.txt"


def _ate(ref_dir: Path, gt) -> tuple[float, float, float]:
    from vio.eval import evaluate

    se3 = evaluate(ref_dir / "trajectory.txt", gt, align="se3")
    sim3 = evaluate(ref_dir / "trajectory.txt", gt, align="sim3")
    return se3.ate_trans_rmse_m, sim3.ate_trans_rmse_m, sim3.alignment.scale


def _case(name: str, seq: Path, out: Path, opts: ReferenceOptions, gt) -> dict:
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    try:
        rep = build_reference(seq, out, opts).report
    except ReferenceError as e:
        return {"case": name, "error": str(e), "wall_s": time.perf_counter() - t0}
    row = {"case": name, "rep": rep, "load": (load0 + os.getloadavg()[0]) / 2}
    if gt is not None:
        row["ate_se3"], row["ate_sim3"], row["scale"] = _ate(out, gt)
    return row


def _render(work: Path) -> Path | None:
    sim = work / "sim_v102_20s"
    if (sim / "mav0").exists():
        return sim
    if not SIM_TRAJECTORY.exists():
        return None
    from vio.sim.simulate import SimConfig, simulate

    simulate(SimConfig(trajectory=str(SIM_TRAJECTORY), start_s=0.0, duration_s=20.0), sim)
    return sim


def _table(rows: list[dict]) -> str:
    header = ["case", "frames", "keyframes", "registered", "reproj. [px] (localised)", "ATE SE(3) [mm]",
              "ATE Sim(3) [mm] (scale)", *STAGES, "total wall / CPU [s]", "load"]
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["case"], f"failed: {r['error']}"] + [""] * (len(header) - 2))
            continue
        rep = r["rep"]
        t, c = rep["time_s"], rep.get("cpu_s", {})
        loc = rep.get("localized", {})
        loc_err = loc.get("mean_reprojection_error_px")
        reproj = f"{rep['mean_reprojection_error_px']:.3f}" + (f" ({loc_err:.3f})" if loc_err is not None else "")
        ate = ([f"{1000 * r['ate_se3']:.2f}", f"{1000 * r['ate_sim3']:.2f} ({r['scale']:.4f})"] if "ate_se3" in r
               else ["-", "-"])
        deg = " (degenerate motion)" if rep["motion"]["degenerate"] else ""
        n = rep["frames_given"]
        out.append([f"{r['case']}{deg}", n, rep["keyframes"]["count"],
                    f"{rep['frames_registered']} ({100 * rep['frames_registered'] / n:.0f} %)", reproj, *ate,
                    *(f"{t.get(s, 0):.0f} / {c.get(s, 0):.0f}" for s in STAGES),
                    f"{t['total']:.0f} / {c.get('total', 0):.0f}", f"{r['load']:.1f}"])
    return markdown_table(header, out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/vio_reference_bench", help="folder for the render and the references")
    ap.add_argument("--quick", action="store_true", help="real slices only")
    ap.add_argument("--no-real", action="store_true", help="skip the real EuRoC slices")
    ap.add_argument("--max-features", type=int, default=ColmapOptions().max_features, help="SIFT features per image")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("vio.reference.colmap").setLevel(logging.WARNING)   # COLMAP's own log
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    shared = SHARED_DATA / "euroc"
    from vio.io.sequence import open_sequence

    colmap = ColmapOptions(max_features=args.max_features)
    rows = []
    for name, every in (("V1_01_easy_moving", 1), ("V1_01_easy_micro", 3)):
        seq = shared / name
        if args.no_real or not seq.exists():
            continue
        rows.append(_case(f"EuRoC {name}, every {every}", seq, work / f"ref_{name}_e{every}",
                          ReferenceOptions(every=every, colmap=colmap), open_sequence(seq).groundtruth))
    if not args.quick:
        sim = _render(work)
        if sim is not None:
            rows.append(_case("render V1_02_medium 0-20 s, stereo 20 Hz", sim, work / "ref_sim_v102_20s",
                              ReferenceOptions(colmap=colmap), open_sequence(sim).groundtruth))
    print()
    print(_table(rows))
    print()
    print(f"Stage cells: wall / CPU seconds (CPU of every thread). Machine: {os.cpu_count()} cores. Command: "
          f"`python benchmarks/reference_bench.py {' '.join(sys.argv[1:])}`".rstrip() + ".")
    return 0


if __name__ == "__main__":
    sys.exit(main())
