"""IMU-intrinsics benchmark: online calibration of T_ω, T_a (scale + misalignment) and T_s in the MSCKF.

The analytic synthetic world of :mod:`vio.sim.analytic` (EuRoC rig and ADIS16448 noise from
``vio.calib.euroc_calibration``, 150 features, 20 Hz) generates ``--duration`` s with the lecture's IMU
errors applied to the readings (``ImuErrorModel``); the filter starts from identity (``D = I``, ``T_s = 0``).
Cases:

* ``scale``: 1 % scale error on every gyroscope and accelerometer axis (signs alternate) plus a few mrad of
  lower-triangular misalignment; filter with ``calib.imu_intrinsics``;
* ``g_sens``: g-sensitivity only (``T_s`` entries ~ 1e-3 rad/s per m/s²); filter with ``calib.g_sensitivity``;
* ``full``: both; filter with both options.

Trajectories: ``default`` (``AnalyticTrajectory`` with a 2 s still start: ±0.35 rad about the vertical,
±0.12 rad tilt) and ``excited`` (±0.8 / ±0.5 / ±0.5 rad, faster rotation) to show how excitation drives the
observability; and the EuRoC ground truths ``V1_01``, ``V1_02``, ``V2_01``, ``MH_01`` (``vio.sim``
features-only, 200 features, from 3 s before take-off, as ``backend_bench.py`` and ``calib_bench.py``; random
initial biases), the benchmark sequences of the other back-end targets.
Printed per case: final scale error (max over axes) [%] for gyro and accel, misalignment error
(max) [mrad], T_s error (RMS) [1e-4 rad/s/(m/s²)], ATE with / without calibration [m], NEES of the intrinsic
block (per dof, averaged over the runs), position NEES, back-end time per frame.

    .venv/bin/python benchmarks/imu_intrinsics_bench.py [--runs 2] [--duration 30] [--modes stereo mono]
        [--trajectories default excited V1_01 V1_02 V2_01 MH_01] [--cases scale g_sens full]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from backend.estimator import Estimator, EstimatorConfig  # noqa: E402
from backend.imu_intrinsics import intrinsics_from_lecture  # noqa: E402
from vio.bench.runs import Step, record, truth_trajectory  # noqa: E402
from vio.bench.scenarios import EUROC_SEQUENCES, REPO, euroc_features  # noqa: E402
from vio.bench.score import score  # noqa: E402
from vio.bench.table import markdown_table  # noqa: E402
from vio.calib import euroc_calibration  # noqa: E402
from vio.imu import ImuErrorModel  # noqa: E402
from vio.sim.analytic import AnalyticTrajectory, generate  # noqa: E402

TRAJECTORIES = {
    "default": AnalyticTrajectory(still_s=2.0, ramp_s=2.0),
    "excited": AnalyticTrajectory(still_s=2.0, ramp_s=2.0, rot_amp=np.array([0.8, 0.5, 0.5]),
                                  rot_freq=np.array([0.19, 0.27, 0.23])),
}
T_G = np.array([[1.01, 0.0, 0.0], [0.003, 0.99, 0.0], [-0.002, 0.004, 1.01]])
T_A = np.array([[0.99, 0.0, 0.0], [-0.003, 1.01, 0.0], [0.002, 0.003, 0.99]])
T_S = np.array([[1.0, -0.5, 0.8], [0.6, -1.2, 0.3], [-0.4, 0.9, 1.1]]) * 1e-3
CASES = {  # truth, filter options
    "scale": (ImuErrorModel(T_a=T_A, T_g=T_G), {"calib.imu_intrinsics": True}),
    "g_sens": (ImuErrorModel(T_s=T_S), {"calib.g_sensitivity": True}),
    "full": (ImuErrorModel(T_a=T_A, T_g=T_G, T_s=T_S), {"calib.imu_intrinsics": True, "calib.g_sensitivity": True}),
}
LOWER = (np.array([1, 2, 2]), np.array([0, 0, 1]))


@dataclass
class SimSeq:
    """A ``vio.sim`` features-only sequence in the shape ``run`` reads (the names of
    :class:`vio.sim.analytic.SyntheticSequence`)."""

    imu: object
    frames: list
    truth_t_ns: np.ndarray
    truth_R: np.ndarray
    truth_p: np.ndarray


def make_sequence(traj_name: str, stereo: bool, duration: float, seed: int, truth: ImuErrorModel):
    """(sequence, calibration) for one trajectory: the analytic world or a simulated EuRoC ground truth."""
    if traj_name in TRAJECTORIES:
        calib = euroc_calibration(stereo)
        return generate(calib, duration, TRAJECTORIES[traj_name], seed=seed, imu_error=truth), calib
    biases = ImuErrorModel.random(np.random.default_rng([seed, 3]))
    model = ImuErrorModel(truth.T_a, truth.T_g, truth.T_s, biases.bg0, biases.ba0)
    res = euroc_features(traj_name, stereo=stereo, duration_s=duration, seed=seed, imu_error=model)
    R, p = res.spline.pose(res.camera_times_ns)
    return SimSeq(res.imu, res.tracks, res.camera_times_ns, R, p), res.calibration


def run(seq, calib, cfg: EstimatorConfig, truth: ImuErrorModel) -> dict:
    est = Estimator(calib, cfg)
    hist = []
    x_true = None

    def intrinsics(step: Step) -> None:
        nonlocal x_true
        ie = est.imu_intrinsics_estimate() if step.estimate is not None else None
        if ie is not None:
            if x_true is None:
                x_true = intrinsics_from_lecture(ie.layout, truth.T_g, truth.T_a, truth.T_s).value
            hist.append((seq.truth_t_ns[step.index], ie.T_g.copy(), ie.T_a.copy(), ie.T_s.copy(), ie.value - x_true,
                         ie.cov.copy()))

    rec = record(est, seq.imu, seq.frames, on_step=intrinsics)
    k = rec.frames
    sc = score(rec.estimate, truth_trajectory(rec.estimate.t_ns, seq.truth_R[k], seq.truth_p[k]))
    a_m, n_p, ms = sc.ate_m, sc.nees.pos, rec.wall_s * 1e3
    out = {"ate": a_m, "nees_p": float(n_p.mean()), "ms": float(np.median(ms)), "hist": hist}
    if hist:
        _, Tg, Ta, Ts, err, P = hist[-1]
        out["scale_g"] = 100 * float(np.max(np.abs(np.diag(Tg) - np.diag(truth.T_g))))
        out["scale_a"] = 100 * float(np.max(np.abs(np.diag(Ta) - np.diag(truth.T_a))))
        out["mis"] = 1e3 * float(max(np.max(np.abs((Tg - truth.T_g)[LOWER])), np.max(np.abs((Ta - truth.T_a)[LOWER]))))
        out["ts"] = 1e4 * float(np.sqrt(np.mean((Ts - truth.T_s) ** 2)))
        out["nees_x"] = float(err @ np.linalg.solve(P, err)) / err.size
    return out


def fmt(v, f="{:.3f}"):
    return "–" if v is None else f.format(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=2, help="Monte Carlo seeds per row")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    ap.add_argument("--trajectories", nargs="*", default=list(TRAJECTORIES),
                    choices=list(TRAJECTORIES) + list(EUROC_SEQUENCES))
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "imu_intrinsics.png"))
    args = ap.parse_args(argv)

    rows = []
    plots = {}
    t_start = time.time()
    for traj_name in args.trajectories:
        for case in args.cases:
            truth, opts = CASES[case]
            for mode in args.modes:
                ons, offs = [], []
                for seed in range(args.runs):
                    seq, calib = make_sequence(traj_name, mode == "stereo", args.duration, 100 + seed, truth)
                    offs.append(run(seq, calib, EstimatorConfig(), truth))
                    ons.append(run(seq, calib, EstimatorConfig().with_changes(opts), truth))
                    o = ons[-1]
                    print(f"  {traj_name} {case} {mode} seed {seed}: scale g/a {o.get('scale_g', 0):.3f}/"
                          f"{o.get('scale_a', 0):.3f} %, ATE {o['ate']:.4f} vs {offs[-1]['ate']:.4f} m, "
                          f"NEES_x {o['nees_x']:.2f}", file=sys.stderr)
                    if seed == 0 and mode == "stereo" and case in ("scale", "full"):
                        plots[(traj_name, case)] = o["hist"]
                rows.append((traj_name, case, mode, ons, offs))
    elapsed = time.time() - t_start

    def mean(rs, k):
        return float(np.mean([r[k] for r in rs])) if k in rs[0] else None

    print(f"\nIMU intrinsics online (MSCKF, EuRoC rig/noise; analytic world or vio.sim), {args.duration:g} s, "
          f"filter from identity, {args.runs} run(s) per row (mean), {elapsed:.0f} s total\n")
    table = []
    for traj_name, case, mode, ons, offs in rows:
        sm = CASES[case][1].get("calib.imu_intrinsics", False)
        ts = CASES[case][1].get("calib.g_sensitivity", False)
        table.append([traj_name, case, mode, fmt(mean(ons, "scale_g") if sm else None),
                      fmt(mean(ons, "scale_a") if sm else None), fmt(mean(ons, "mis") if sm else None, "{:.2f}"),
                      fmt(mean(ons, "ts") if ts else None, "{:.2f}"), f"{mean(ons, 'ate'):.4f}",
                      f"{mean(offs, 'ate'):.4f}", f"{mean(ons, 'nees_x'):.2f}", f"{mean(ons, 'nees_p'):.2f}",
                      f"{mean(ons, 'ms'):.1f}"])
    print(markdown_table(["trajectory", "case", "mode", "gyro scale err [%]", "accel scale err [%]",
                          "misalign. err [mrad]", "T_s err RMS [1e-4]", "ATE calib [m]", "ATE no calib [m]",
                          "NEES_x / dof", "NEES pos", "ms/frame"], table))
    print("\nInitial errors: scale 1 % (gyro and accel, every axis), misalignment up to 4 mrad, "
          f"T_s RMS {1e4 * np.sqrt(np.mean(T_S ** 2)):.2f}e-4 rad/s/(m/s²).")
    print("ms/frame (no calib) for comparison: " + ", ".join(
        f"{t}/{c}/{m} {mean(offs, 'ms'):.1f}" for t, c, m, _, offs in rows))

    if plots and args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(len(plots), 2, figsize=(11, 3.2 * len(plots)), squeeze=False)
        for row, ((traj_name, case), hist) in enumerate(plots.items()):
            t = np.array([h[0] for h in hist], dtype=float)
            t = (t - t[0]) * 1e-9
            truth = CASES[case][0]
            for col, (name, idx, T_true) in enumerate((("gyro T_ω", 1, truth.T_g), ("accel T_a", 2, truth.T_a))):
                ax = axes[row, col]
                d = np.array([np.diag(h[idx]) - np.diag(T_true) for h in hist]) * 100
                # σ of the diagonal of T ≈ σ of the diagonal of D (first order, D ≈ I)
                off = 0 if idx == 1 else 6
                sig = np.array([np.sqrt(np.diag(h[5])[off + np.array([0, 3, 5])]) for h in hist]) * 100
                for ax_i, c in enumerate("rgb"):
                    ax.plot(t, d[:, ax_i], c + "-", lw=1, label=f"axis {'xyz'[ax_i]}")
                    ax.plot(t, 3 * sig[:, ax_i], c + ":", lw=0.8)
                    ax.plot(t, -3 * sig[:, ax_i], c + ":", lw=0.8)
                ax.axhline(0.1, color="k", lw=0.5, ls="--")
                ax.axhline(-0.1, color="k", lw=0.5, ls="--")
                ax.set_ylim(-1.2, 1.2)
                ax.set_title(f"{name} scale error [%]: {traj_name}, {case}, stereo (dotted ±3σ)", fontsize=9)
                ax.set_xlabel("t [s]")
                if col == 0:
                    ax.legend(fontsize=7)
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=90)
        print(f"\nplot: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
