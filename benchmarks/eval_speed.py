"""Evaluation speed and agreement: vio.eval against evo on evo's test trajectories.

Run: ``.venv/bin/python benchmarks/eval_speed.py`` (needs ../shared/data/eval/evo and evo).
Prints a Markdown table and writes example plots (V1_02 with SE(3) alignment) to docs/img/.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np

from vio.bench.paths import REPO, SHARED_DATA
from vio.bench.table import markdown_table
from vio.eval import evaluate, load_estimate, load_reference
from vio.eval.plots import write_plots

DATA = SHARED_DATA / "eval" / "evo"
CASES = {"V1_02 (EuRoC)": ("V102.txt", "V102_groundtruth.csv"),
         "fr2_desk (TUM RGB-D)": ("fr2_desk_ORB.txt", "fr2_desk_groundtruth.txt"),
         "KITTI 00": ("KITTI_00_ORB.txt", "KITTI_00_gt.txt")}


def best_of(fn, *args, repeat: int = 3, **kw) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        best = min(best, time.perf_counter() - t0)
    return best, out


def evo_metrics_only(e, r, method):
    from evo.core import metrics

    e_al = copy.deepcopy(e)
    e_al.align(r, correct_scale=method == "sim3")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e_al))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, 1, metrics.Unit.frames)
    rpe.process_data((r, e_al))
    return ape.get_statistic(metrics.StatisticsType.rmse), rpe.get_statistic(metrics.StatisticsType.rmse)


def main() -> None:
    argparse.ArgumentParser(description=__doc__.split("\n")[0]).parse_args()
    from evo.core import sync
    from evo.tools import file_interface as fi

    rows = []
    for label, (ef, rf) in CASES.items():
        est, ref = load_estimate(DATA / ef), load_reference(DATA / rf)[0]
        kitti = ef.startswith("KITTI")
        if kitti:
            e, r = fi.read_kitti_poses_file(DATA / ef), fi.read_kitti_poses_file(DATA / rf)
        else:
            e = fi.read_tum_trajectory_file(DATA / ef)
            read_ref = fi.read_euroc_csv_trajectory if rf.endswith(".csv") else fi.read_tum_trajectory_file
            r = read_ref(DATA / rf)
            r, e = sync.associate_trajectories(r, e, max_diff=0.01)
        for method in ("se3", "sim3"):
            # same work on both sides: association (vio), alignment, APE translation, RPE by 1 frame
            t_vio, res = best_of(evaluate, est, ref, align=method, rpe_fractions=None, rpe_time_deltas_s=(),
                                 rpe_frame_deltas=(1,))
            t_full, _ = best_of(evaluate, est, ref, align=method)
            t_evo, (ape, rpe) = best_of(evo_metrics_only, e, r, method, repeat=1)
            fr = [s for s in res.rpe if s.kind == "frames"][0]
            rpe_vio = float(np.sqrt(np.mean(fr.trans_m ** 2)))
            rows.append([label, method, str(len(res.est_aligned)), f"{res.ate_trans_rmse_m:.6f}",
                         f"{abs(res.ate_trans_rmse_m - ape) / ape:.1e}", f"{abs(rpe_vio - rpe) / rpe:.1e}",
                         f"{1e3 * t_vio:.1f}", f"{1e3 * t_evo:.0f}", f"{t_evo / t_vio:.0f}x", f"{1e3 * t_full:.1f}"])
        if label.startswith("V1_02"):
            write_plots(evaluate(est, ref, align="se3"), REPO / "docs" / "img", prefix="eval_v102_")
    head = ["trajectory", "align", "poses", "ATE RMSE (m)", "rel. diff APE vs evo", "rel. diff RPE(1 fr) vs evo",
            "vio (ms)", "evo (ms)", "speed-up", "vio all metrics (ms)"]
    print(markdown_table(head, rows))
    print("\nvio (ms): evaluate() with association, alignment, ATE and RPE by 1 frame, on loaded trajectories;"
          "\nevo (ms): alignment, APE and RPE by 1 frame on evo's associated trajectories (association not timed);"
          "\nvio all metrics: plus RPE over 5 distance segments and 1 s, rotation ATE and yaw.")

    scaling()


def scaling() -> None:
    """evaluate() on long synthetic trajectories with per-pose covariances (NEES included)."""
    from vio.geometry import quat_from_rotvec, quat_multiply
    from vio.trajectory import Trajectory

    rows = []
    rng = np.random.default_rng(0)
    for n in (10_000, 100_000):
        t = np.arange(n, dtype=np.int64) * 5_000_000
        pos = np.cumsum(rng.normal(size=(n, 3)) * 0.1, axis=0)
        q = quat_from_rotvec(np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0))
        A = rng.normal(size=(n, 6, 6)) * 0.02
        P = A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(6)
        e = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, 6)))
        truth = Trajectory(t, pos, q)
        est = Trajectory(t, pos - e[:, :3], quat_multiply(q, quat_from_rotvec(-e[:, 3:])), covariances=P)
        for method in ("se3", "posyaw"):
            dt, res = best_of(evaluate, est, truth, align=method, repeat=1)
            rows.append([n, method, f"{dt:.2f}", f"{1e6 * dt / n:.0f}", f"{res.to_dict()['nees_pos']:.3f}"])
    print()
    print(markdown_table(["poses", "align", "evaluate() incl. NEES and 7 RPE sets (s)", "µs per pose", "NEES pos"],
                         rows))


if __name__ == "__main__":
    main()
