"""Benchmark of ``vio reference``: registration, reprojection error, time per image and ATE against truth.

Runs on the real EuRoC slices in ../shared/data (when present) and on a simulated 30 s figure-8 stereo
sequence (written once under the work folder). Prints a Markdown table; plots under docs/img/.

    .venv/bin/python benchmarks/reference_bench.py [--work DIR] [--every K] [--quick]

Reference directories are kept under ``--work`` so that a second run reuses the feature cache.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vio.reference import ReferenceError, ReferenceOptions, build_reference  # noqa: E402


def _ate(ref_dir: Path, gt) -> tuple[float, float, float]:
    from vio.eval import evaluate

    out = []
    for method in ("se3", "sim3"):
        r = evaluate(ref_dir / "trajectory.txt", gt, align=method)
        out.append(r)
    return out[0].ate_trans_rmse_m, out[1].ate_trans_rmse_m, out[1].alignment.scale


def _case(name: str, seq: Path, out: Path, opts: ReferenceOptions, gt, cache_from: Path | None = None) -> dict:
    t0 = time.perf_counter()
    if cache_from is not None and (cache_from / "database.db").exists() and not (out / "database.db").exists():
        out.mkdir(parents=True, exist_ok=True)  # start from another case's features and matches
        for f in ("database.db", "cache.json"):
            shutil.copy(cache_from / f, out / f)
    try:
        res = build_reference(seq, out, opts)
        rep = res.report
    except ReferenceError as e:
        return {"case": name, "error": str(e), "wall_s": time.perf_counter() - t0}
    row = {"case": name, "frames": rep["frames_given"], "registered": rep["frames_registered"],
           "reproj": rep["mean_reprojection_error_px"], "track": rep["mean_track_length"], "points": rep["points"],
           "ply": rep["cloud"]["points_final"], "metric": rep["metric_scale"], "per_image": rep["time_s"]["per_image"],
           "total": rep["time_s"]["total"], "cache": rep["cache"]["extraction"],
           "degenerate": rep["motion"]["degenerate"], "traj": res.trajectory}
    if gt is not None:
        row["ate_se3"], row["ate_sim3"], row["scale"] = _ate(out, gt)
    return row


def _plot(rows: list[dict], gts: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vio.eval import evaluate

    cases = [r for r in rows if "traj" in r and gts.get(r["case"]) is not None]
    if not cases:
        return
    fig, axes = plt.subplots(1, len(cases), figsize=(5 * len(cases), 4.5), squeeze=False)
    for ax, r in zip(axes[0], cases):
        res = evaluate(r["traj"], gts[r["case"]], align="se3")
        ref, est = res.ref_matched, res.est_aligned
        ax.plot(ref.positions_xyz[:, 0], ref.positions_xyz[:, 1], "k-", lw=1, label="truth")
        ax.plot(est.positions_xyz[:, 0], est.positions_xyz[:, 1], "r.", ms=3, label="reference (SE(3)-aligned)")
        ax.set_title(f"{r['case']}: ATE {100 * r['ate_se3']:.2f} cm")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/vio_reference_bench", help="folder for sequences and references")
    ap.add_argument("--every", type=int, default=4, help="--every for the simulated 30 s sequence (default 4)")
    ap.add_argument("--quick", action="store_true", help="real slices only")
    ap.add_argument("--rig-only", action="store_true", help="simulation: only the stereo-rig case")
    ap.add_argument("--no-real", action="store_true", help="skip the real EuRoC slices")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "img" / "reference_bench.png"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    shared = ROOT.parent / "shared" / "data" / "euroc"
    rows, gts = [], {}
    from vio.io.sequence import open_sequence

    for name, every in (("V1_01_easy_moving", 1), ("V1_01_easy_micro", 3)):
        seq = shared / name
        if args.no_real or not seq.exists():
            continue
        gt = open_sequence(seq).groundtruth
        case = f"{name} (every {every})"
        gts[case] = gt
        rows.append(_case(case, seq, work / f"ref_{name}_e{every}", ReferenceOptions(every=every), gt))
    if not args.quick:
        from vio.sim.simulate import SimConfig, simulate

        sim = work / "sim_figure8_30s_seed1"
        if not (sim / "mav0").exists():
            simulate(SimConfig(trajectory="figure8", duration_s=30.0, seed=1), sim)
        gt = open_sequence(sim).groundtruth
        k = args.every
        first = work / f"ref_sim_e{k}"
        variants = [("", first, ReferenceOptions(every=k)),
                    (", no rig", work / f"ref_sim_e{k}_norig", ReferenceOptions(every=k, use_rig=False)),
                    (", cam0 only", work / f"ref_sim_e{k}_mono", ReferenceOptions(every=k, cameras=[0]))]
        for label, out, opts in variants[: 1 if args.rig_only else 3]:
            case = f"sim figure8 30 s (every {args.every}{label})"
            gts[case] = gt
            rows.append(_case(case, sim, out, opts, gt, cache_from=None if out == first else first))

    print("| case | frames | registered | reproj. err. [px] | track length | points (ply) | metric | "
          "ATE SE(3) [cm] | ATE Sim(3) [cm] | Sim(3) scale | s/image | total [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['case']} | failed: {r['error']} |||||||||||")
            continue
        ate = (f"{100 * r['ate_se3']:.2f} | {100 * r['ate_sim3']:.2f} | {r['scale']:.4f}" if "ate_se3" in r
               else "- | - | -")
        deg = " (degenerate motion)" if r["degenerate"] else ""
        print(f"| {r['case']}{deg} | {r['frames']} | {r['registered']} ({100 * r['registered'] / r['frames']:.0f} %) | "
              f"{r['reproj']:.3f} | {r['track']:.2f} | {r['points']} ({r['ply']}) | {'yes' if r['metric'] else 'no'} | "
              f"{ate} | {r['per_image']:.2f} | {r['total']:.0f} (cache: {r['cache']}) |")
    _plot(rows, gts, Path(args.plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
