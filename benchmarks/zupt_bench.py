"""Zero-velocity updates on a simulated stop-and-go run: drift over a 10 s standstill, detection, ATE, NEES.

The analytic world of :mod:`vio.sim.analytic` with a :class:`~vio.sim.analytic.StopAndGoTrajectory`:
2 s still (static initialisation), 2 s smooth start, moving, a 1.5 s smooth stop ending at 12 s, exactly
still for 10 s, a 1.5 s smooth restart, moving until 30 s. EuRoC rig (stereo or cam0 only), exact IMU with
ADIS16448 noise and random-walk biases, 150 features per frame, 1 px track noise.

Cases:

* ``ideal``: datasheet IMU noise, default configuration;
* ``vibration``: rotor vibration as on the EuRoC MAV at rest — the IMU white noise ×10 (accelerometer
  std 0.28 m/s², gyroscope 0.024 rad/s per 200 Hz sample; the bias random walks unchanged), the filter
  started from the ``euroc-stereo`` preset (its stillness thresholds 0.5 m/s² / 0.05 rad/s) with
  ``imu_noise_inflation`` 10.

Variants: ``on`` (the default ZUPT of ``backend/zupt.py``), ``on+imu`` (plus the IMU-residual update),
``legacy`` (the earlier velocity-only ZUPT:
``imu_still_statistic`` and disparity, ``v = 0``, no gate, no hold), ``off``; on request also ``anchor``
(``zupt.hold_to: anchor``) and ``skip`` (``zupt.skip_msckf: true``).

``.venv/bin/python benchmarks/zupt_bench.py [--seeds 0 1 2] [--modes stereo mono] [--cases ideal vibration]
[--variants on on+imu legacy off anchor skip] [--plot docs/img/zupt.png]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from backend.estimator import EstimatorConfig  # noqa: E402
from vio.bench.table import markdown_table  # noqa: E402
from vio.bench.zupt import StopRunResult, run_stop_and_go  # noqa: E402
from vio.calib import euroc_calibration  # noqa: E402
from vio.config import load_config  # noqa: E402
from vio.sim.analytic import StopAndGoTrajectory, generate  # noqa: E402

TRAJ = StopAndGoTrajectory(still_s=2.0, ramp_s=2.0, stop_at_s=12.0, stop_s=10.0, stop_ramp_s=1.5)
DURATION_S = 30.0
VIBRATION = 10.0

VARIANTS = {
    "on": {},
    "on+imu": {"zupt.imu_update": True},
    "legacy": {"zupt.imu_test": "statistic", "zupt.imu_update": False, "zupt.hold": False,
               "zupt.release_multiplier": 1.0, "zupt.chi2_multiplier": 1e9},
    "off": {"zupt.enabled": False},
    "anchor": {"zupt.hold_to": "anchor"},
    "skip": {"zupt.skip_msckf": True},
}
DEFAULT_VARIANTS = ["on", "on+imu", "legacy", "off"]


def case_setup(case: str, stereo: bool):
    calib = euroc_calibration(stereo)
    n = calib.imu
    if case == "ideal":
        return calib, n, EstimatorConfig()
    if case == "vibration":
        noise = replace(n, gyro_noise=n.gyro_noise * VIBRATION, accel_noise=n.accel_noise * VIBRATION)
        base = load_config("euroc-stereo").backend
        return calib, noise, replace(base, imu_noise_inflation=VIBRATION)
    raise SystemExit(f"unknown case {case}")


def run_one(case: str, mode: str, variant: str, seed: int) -> StopRunResult:
    calib, noise, cfg = case_setup(case, mode == "stereo")
    seq = generate(calib, DURATION_S, TRAJ, noise=noise, seed=seed)
    return run_stop_and_go(seq, TRAJ, calib, cfg.with_changes(VARIANTS[variant]))


def fmt_row(case: str, mode: str, variant: str, rs: list[StopRunResult]) -> list[str]:
    cm = 100.0
    drift = np.array([r.drift_m for r in rs]) * cm
    dmax = np.array([r.drift_max_m for r in rs]) * cm
    dset = np.array([r.drift_settled_m for r in rs]) * cm
    e0 = np.mean([r.err_start_m for r in rs]) * cm
    e1 = np.mean([r.err_end_m for r in rs]) * cm
    fp = sum(r.false_pos for r in rs)
    fpf = sum(r.false_pos_fast for r in rs)
    vmax = max(r.max_speed_flagged for r in rs)
    missed = sum(r.missed for r in rs)
    n_still = sum(r.n_still for r in rs)
    lon = [r.latency_on_s for r in rs]
    loff = [r.latency_off_s for r in rs]

    def lat(v: list[float]) -> str:
        return "never" if not np.all(np.isfinite(v)) else f"{np.mean(v):.2f}"

    return [case, mode, variant, f"{drift.mean():.2f} / {drift.max():.2f}", f"{dmax.max():.2f}",
            f"{dset.mean():.2f} / {dset.max():.2f}", f"{e0:.2f} → {e1:.2f}", f"{fp} / {fpf}", f"{vmax * 100:.1f}",
            f"{missed} / {n_still}", f"{lat(lon)} / {lat(loff)}", f"{np.mean([r.ate_m for r in rs]):.4f}",
            f"{np.mean([r.nees_p_stop for r in rs]):.2f} / {np.mean([r.nees_th_stop for r in rs]):.2f}",
            f"{np.mean([r.ms_per_frame for r in rs]):.1f}", str(all(r.spd for r in rs))]


HEADER = ["case", "mode", "ZUPT", "drift over the stop [cm] mean / max", "max excursion [cm]",
          "drift after 2 s [cm] mean / max", "error start → end [cm]", "false pos. (all / >1 cm/s)",
          "max speed flagged [cm/s]", "missed / still frames", "latency on / off [s]", "ATE [m]",
          "NEES p / θ (stop)", "ms/frame cpu", "P SPD"]


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(c, m) for c, m, _ in results})
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False, sharey=True)
    t1, t2 = TRAJ.stop_interval_s
    for ax, (c, m) in zip(axes[0], keys):
        for v, style in (("on", "-"), ("on+imu", "-."), ("legacy", "--"), ("off", ":")):
            rs = results.get((c, m, v))
            if not rs:
                continue
            r = rs[0]
            k = (r.t_s >= t1 - 1e-6) & (r.t_s <= t2 + 1e-6)
            d = np.linalg.norm(r.p[k] - r.p[k][0], axis=1) * 100
            ax.plot(r.t_s[k] - t1, d, style, label=v)
        ax.axhline(1.0, color="k", lw=0.5)
        ax.set_title(f"{c}, {m} (seed {0})")
        ax.set_xlabel("time in the standstill [s]")
        ax.set_yscale("log")
    axes[0][0].set_ylabel("|p̂(t) − p̂(t_stop)| [cm]")
    axes[0][0].legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"\nplot: {path}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--modes", nargs="+", default=["stereo", "mono"], choices=["stereo", "mono"])
    ap.add_argument("--cases", nargs="+", default=["ideal", "vibration"], choices=["ideal", "vibration"])
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS))
    ap.add_argument("--plot", default="", help="save the drift-during-the-stop plot here (e.g. docs/img/zupt.png)")
    args = ap.parse_args(argv)
    t0 = time.time()
    results: dict = {}
    table = []
    for case in args.cases:
        for mode in args.modes:
            for variant in args.variants:
                rs = [run_one(case, mode, variant, s) for s in args.seeds]
                results[(case, mode, variant)] = rs
                table.append(fmt_row(case, mode, variant, rs))
    print(markdown_table(HEADER, table))
    print(f"\n{len(args.seeds)} seeds ({', '.join(map(str, args.seeds))}); standstill {TRAJ.stop_interval_s[0]:.0f}–"
          f"{TRAJ.stop_interval_s[1]:.0f} s of a {DURATION_S:.0f} s run; wall time {time.time() - t0:.0f} s")
    if args.plot:
        plot(results, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
