"""Aiding benchmark: VIO alone vs VIO + UWB ranges vs VIO + GNSS-like position fixes on a long simulated run.

    .venv/bin/python benchmarks/aiding_bench.py [--duration 600] [--variants vio,vio+ranges,vio+fixes]

A simulated sequence in features-only mode (the simulator's tracks, no image rendering; mono, 10 Hz
camera, at most 60 tracks per frame, for speed), run through :class:`backend.aiding.AidedEstimator`
once per variant. All variants start from the same initial pose (the true one, prior σ_yaw = 1°,
σ_p = 0.1 m), so the error is measured in the world frame without any after-the-fact alignment:
VIO alone drifts in position and yaw (unobservable), the aided runs stay bounded.

The measurement streams carry latency, jitter, outliers and dropouts (see ``GNSS``/``UWB`` below), and a
60 s GNSS outage from minute 4 (when the run is long enough).

Prints a Markdown table (ATE RMSE, mean error per time bin, final error, rejected outliers, run time)
and saves ``docs/img/aiding_ate.png`` (error over time). ``--json`` writes the raw numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from backend.aiding import AidedEstimator, AidingConfig
from backend.estimator import EstimatorConfig
from vio.bench.paths import REPO
from vio.bench.runs import replay
from vio.bench.table import markdown_table
from vio.geometry import quat_to_rot
from vio.io.aiding import by_arrival
from vio.motion.interpolation import interpolate
from vio.sim import SimConfig, TrackOptions, make_sequence_in_memory
from vio.sim.aiding import GnssSimOptions, UwbSimOptions, default_anchors, simulate_gnss, simulate_ranges
from vio.types import CameraTracks, FrameTracks

GNSS = GnssSimOptions(rate_hz=1.0, sigma_xy=0.5, sigma_z=1.0, latency_s=0.2, latency_jitter_s=0.05,
                      outlier_prob=0.02, outlier_sigma=20.0, dropout_prob=0.02, start_s=3.0)
UWB = UwbSimOptions(rate_hz=10.0, sigma=0.1, latency_s=0.05, latency_jitter_s=0.01, outlier_prob=0.03,
                    outlier_bias_m=(1.0, 5.0), dropout_prob=0.05, start_s=3.0)
VARIANTS = ("vio", "vio+ranges", "vio+fixes")


def make_data(duration_s: float, seed: int):
    cfg = SimConfig(trajectory="figure8", duration_s=duration_s, static_s=2.0, stereo=False, camera_rate_hz=10.0,
                    features_only=True, seed=seed,
                    tracks=TrackOptions(max_features=60, mean_track_length=15.0))
    res = make_sequence_in_memory(cfg)
    gt = res.groundtruth
    gnss = replace(GNSS, dropouts=[(240.0, 60.0)] if duration_s > 300 else [])
    fixes, fix_out = simulate_gnss(gt, gnss, seed)
    anchors = default_anchors(gt.positions_xyz)
    ranges, rng_out = simulate_ranges(gt, anchors, UWB, seed)
    return res, fixes, fix_out, ranges, rng_out, anchors


def _result(name: str, gt, t_out, p_out, sig_out, wall: float, est, frames: int) -> dict:
    t = np.array(t_out, dtype=np.int64)
    p = np.array(p_out).reshape(-1, 3)
    g = interpolate(gt, t).positions_xyz if t.size else np.zeros((0, 3))
    err = np.linalg.norm(p - g, axis=1)
    return {"name": name, "t_s": ((t - gt.t_ns[0]) * 1e-9).tolist(), "err": err.tolist(),
            "sigma": list(sig_out), "wall_s": wall, "stats": est.stats_summary(), "frames": frames}


def run_variant(name: str, res, fixes, ranges, anchors, checkpoint: Path | None = None) -> dict:
    gt = res.groundtruth
    econf = EstimatorConfig().with_changes({"window_size": 8, "msckf.max_features": 40})
    est = AidedEstimator(res.calibration, econf, AidingConfig(), anchors=anchors)
    est.set_initial_pose(quat_to_rot(gt.quat_xyzw[0]), gt.positions_xyz[0], np.radians(1.0), 0.1)
    meas = by_arrival(fixes if name == "vio+fixes" else [], ranges if name == "vio+ranges" else [])
    t_out, p_out, sig_out = [], [], []
    t0 = time.perf_counter()
    for step in replay(est, res.imu, res.tracks, aiding=meas):
        e = step.estimate
        if e is not None:
            t_out.append(e.t_ns)
            p_out.append(e.p_IinG)
            sig_out.append(float(np.sqrt(np.trace(e.cov_pose[:3, :3]))))
            if checkpoint is not None and len(t_out) % 500 == 0:
                r = _result(name, gt, t_out, p_out, sig_out, time.perf_counter() - t0, est, len(res.tracks))
                checkpoint.write_text(json.dumps([r]))
    return _result(name, gt, t_out, p_out, sig_out, time.perf_counter() - t0, est, len(res.tracks))


# ----------------------------------------------------------------------------------------------
# cheap parts: IMU-only propagation (no visual updates) + aiding, to isolate one effect each
def run_imu_only(res, meas, aiding: AidingConfig, anchors=None, path=None, frame_dt_ns: int = 100_000_000,
                 sigma_yaw_deg: float = 0.5, sigma_p: float = 0.05):
    empty = {0: CameraTracks(0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))}
    gt = res.groundtruth
    est = AidedEstimator(res.calibration, EstimatorConfig().with_changes(
        {"zupt.enabled": False}), aiding, anchors=anchors, path=path)
    est.set_initial_pose(quat_to_rot(gt.quat_xyzw[0]), gt.positions_xyz[0], np.radians(sigma_yaw_deg), sigma_p)
    frames = [FrameTracks(t, empty) for t in range(int(gt.t_ns[0]), int(gt.t_ns[-1]), frame_dt_ns)]
    t_out, p_out = [], []
    for step in replay(est, res.imu, frames, aiding=by_arrival(meas)):
        if step.estimate is not None:
            t_out.append(step.frame.t_ns)
            p_out.append(step.estimate.p_IinG)
    t_out = np.array(t_out, dtype=np.int64)
    p = np.array(p_out)
    return (t_out - gt.t_ns[0]) * 1e-9, p, interpolate(gt, t_out).positions_xyz, est


def constraints_part(duration_s: float, plot_path: Path | None, seed: int = 0) -> str:
    """A simulated car (planar, non-holonomic) with IMU only: the constraints' effect on the drift."""
    import tempfile

    from vio.sim.aiding import ground_vehicle_trajectory
    from vio.trajectory import write_tum

    truth = ground_vehicle_trajectory(duration_s + 2.0, still_s=2.5, height_m=0.4)
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "car.txt"
        write_tum(truth, f)
        res = make_sequence_in_memory(SimConfig(trajectory=str(f), duration_s=duration_s, stereo=False, seed=seed))
    path = truth.positions_xyz[::20]
    cases = [("IMU only", AidingConfig(), None),
             ("+ non-holonomic", AidingConfig(nonholonomic=True), None),
             ("+ planar", AidingConfig(planar=True), None),
             ("+ non-holonomic + planar", AidingConfig(nonholonomic=True, planar=True), None),
             ("+ non-holonomic + path (1 DoF)", AidingConfig(nonholonomic=True), path)]
    rows, curves = [], []
    for name, cfg, pth in cases:
        t0 = time.perf_counter()
        t, p, g, _ = run_imu_only(res, [], cfg, path=pth)
        wall = time.perf_counter() - t0
        e = np.linalg.norm(p - g, axis=1)
        curves.append((name, p, g))
        rows.append([name, f"{e[-1]:.3f}", f"{np.sqrt(np.mean(e ** 2)):.3f}", f"{np.abs(p[:, 2] - g[:, 2]).max():.3f}",
                     f"{wall:.1f}"])
    if plot_path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 5))
        ax.plot(curves[0][2][:, 0], curves[0][2][:, 1], "k-", lw=2.5, alpha=0.4, label="truth / path")
        for name, p, _ in curves:
            ax.plot(p[:, 0], p[:, 1], lw=1.0, label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"Ground vehicle, IMU only, {duration_s:.0f} s: motion constraints")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(plot_path, dpi=110)
        plt.close(fig)
    return markdown_table([f"{duration_s:.0f} s car, IMU only + constraint", "final err [m]", "RMSE [m]",
                           "max height err [m]", "run time [s]"], rows)


def latency_part(seed: int = 0) -> str:
    """Late fixes (5 Hz, σ = 5 cm) applied at their own time vs at arrival, IMU only, 30 s figure eight."""
    res = make_sequence_in_memory(SimConfig(trajectory="figure8", duration_s=30.0, static_s=2.0, stereo=False,
                                            seed=seed))
    rows = []
    for lat in (0.0, 0.1, 0.2, 0.5, 0.9, 1.5):
        o = GnssSimOptions(rate_hz=5.0, sigma_xy=0.05, sigma_z=0.05, latency_s=lat, latency_jitter_s=0.02 if lat else 0,
                           start_s=2.5)
        fixes, _ = simulate_gnss(res.groundtruth, o, seed)
        row = [f"{lat:g}"]
        for timing in ("measurement", "arrival"):
            t, p, g, est = run_imu_only(res, fixes, AidingConfig(timing=timing, gating=timing == "measurement"),
                                        sigma_yaw_deg=2.0, sigma_p=0.5)
            e = np.linalg.norm(p - g, axis=1)[t > 8]
            row.append(f"{np.sqrt(np.mean(e ** 2)):.3f}")
            if timing == "measurement":
                st = est.aiding_stats["fix"]
                counts = f"{st.get('used', 0)} / {st.get('rejected', 0)} / {st.get('too_old', 0)}"
        rows.append(row + [counts])
    return markdown_table(["latency [s]", "RMSE at own time [m]", "RMSE at arrival [m]",
                           "used / rejected / too old (own time)"], rows)


def _bins(duration_s: float) -> list[tuple[float, float]]:
    if duration_s >= 300:
        edges = [0, 60, 120, 240, 300, 420, duration_s]
    else:
        edges = list(np.linspace(0, duration_s, 5))
    return [(edges[i], edges[i + 1]) for i in range(len(edges) - 1)]


def table(results: list[dict], duration_s: float, n_fix_out: int | None = None, n_rng_out: int | None = None) -> str:
    bins = _bins(duration_s)
    head = ["variant", "ATE RMSE [m]"] + [f"mean err {a / 60:.0f}-{b / 60:.0f} min [m]" if duration_s >= 300
                                           else f"mean err {a:.0f}-{b:.0f} s [m]" for a, b in bins]
    head += ["final err [m]", "max err [m]", "aiding used / rejected", "run time [s]"]
    rows = []
    for r in results:
        t, e = np.array(r["t_s"]), np.array(r["err"])
        cells = [r["name"], f"{np.sqrt(np.mean(e ** 2)):.3f}"]
        for a, b in bins:
            m = (t >= a) & (t < b)
            cells.append(f"{e[m].mean():.3f}" if m.any() else "-")
        st = r["stats"].get("fix") or r["stats"].get("range") or {}
        cells += [f"{e[-1]:.3f}", f"{e.max():.3f}",
                  f"{st.get('used', 0)} / {st.get('rejected', 0)}" if st else "-", f"{r['wall_s']:.0f}"]
        rows.append(cells)
    out = markdown_table(head, rows)
    if n_fix_out is not None:
        out += f"\n\nInjected outliers: {n_fix_out} fixes, {n_rng_out} ranges."
    return out


def plot(results: list[dict], path: Path, duration_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.2))
    for r in results:
        t = np.array(r["t_s"]) / 60.0
        ax.plot(t, r["err"], lw=1.0, label=r["name"])
    if duration_s > 300:
        ax.axvspan(4.0, 5.0, color="0.85", label="GNSS outage")
    ax.set_yscale("log")
    ax.set_ylim(bottom=5e-3)
    ax.set_xlabel("time [min]")
    ax.set_ylabel("position error [m]")
    ax.set_title("Position error over time (world frame, no alignment)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="sequence length [s]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "aiding_ate.png"))
    ap.add_argument("--json", default=None, help="write the raw results here (also checkpoints while running)")
    ap.add_argument("--combine", nargs="+", default=None, metavar="JSON",
                    help="only print the table and plot from earlier --json outputs (e.g. one per variant)")
    ap.add_argument("--part", choices=("long", "constraints", "latency"), default="long",
                    help="long: the VIO comparison; constraints / latency: the quick IMU-only studies")
    args = ap.parse_args(argv)
    if args.part == "constraints":
        print(constraints_part(60.0 if args.duration == 600.0 else args.duration,
                               Path(str(args.plot).replace("aiding_ate", "aiding_constraints")) if args.plot else None,
                               args.seed))
        return 0
    if args.part == "latency":
        print(latency_part(args.seed))
        return 0
    if args.combine:
        results = [r for f in args.combine for r in json.loads(Path(f).read_text())]
        dur = max(r["t_s"][-1] for r in results)
        print(table(results, args.duration))
        print(f"\n(covered {dur:.0f} s of the {args.duration:.0f} s sequence)")
        if args.plot:
            plot(results, Path(args.plot), args.duration)
        return 0
    t0 = time.perf_counter()
    res, fixes, fix_out, ranges, rng_out, anchors = make_data(args.duration, args.seed)
    print(f"simulated {args.duration:.0f} s ({len(res.tracks)} frames, {len(fixes)} fixes, {len(ranges)} ranges) "
          f"in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    results = []
    for name in args.variants.split(","):
        r = run_variant(name, res, fixes, ranges, anchors, Path(args.json) if args.json else None)
        print(f"{name}: {r['wall_s']:.0f} s", file=sys.stderr)
        results.append(r)
        if args.json:
            Path(args.json).write_text(json.dumps(results))
    print(f"fix outliers injected: {int(fix_out.sum())}, range outliers injected: {int(rng_out.sum())}",
          file=sys.stderr)
    print(table(results, args.duration, int(fix_out.sum()), int(rng_out.sum())))
    if args.plot:
        plot(results, Path(args.plot), args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
