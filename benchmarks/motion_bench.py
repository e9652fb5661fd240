"""Motion-model benchmark on real high-rate ground truth (lecture sections 2-3).

Interpolation: each trajectory (EuRoC 200 Hz, UZH-FPV 500 Hz) is subsampled to 20, 10 and 5 Hz and
interpolated back to the dropped samples with every method; position RMSE [mm] and rotation RMSE [deg]
against the dropped samples.

Extrapolation: fixes at 20 Hz; from each fix ``n`` (using only fixes up to ``n``) the pose is predicted
``h`` = 10, 50, 100, 200, 500 ms ahead (``extrapolate(..., latency_s=h)``, i.e. constant-latency
compensation) and compared with the full-rate ground truth at ``t_n + h``.

Allan deviation (``--no-allan`` skips it): a synthetic 2-hour static recording at 200 Hz with the EuRoC
ADIS16448 densities (white noise + bias random walk, ``ImuNoise.discrete``) and the densities recovered by
``vio.allan`` (``fit`` and ``slope`` readings), plus the white-noise level of the static start of EuRoC
V1_01_easy (first 4.5 s, before take-off) beside ``sensor.yaml``.

    .venv/bin/python benchmarks/motion_bench.py [--max-queries N] [--plot docs/img/motion_bench.png]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

from vio.bench.paths import REPO, SHARED_DATA
from vio.bench.table import markdown_table
from vio.geometry import quat_to_rot, so3_log
from vio.motion.extrapolation import extrapolate, min_samples
from vio.motion.interpolation import interpolate
from vio.trajectory import Trajectory, read_tum

DATA = SHARED_DATA / "groundtruth"
FILES = [
    ("EuRoC V1_02_medium", DATA / "euroc_mav" / "V1_02_medium.txt"),
    ("EuRoC V1_01_easy (orig. 200 Hz)", DATA / "euroc_mav" / "V1_01_easy_original.txt"),
    ("UZH-FPV indoor_forward_3 (500 Hz)", DATA / "uzhfpv_indoor" / "indoor_forward_3_snapdragon_with_gt.txt"),
]
RATES = (20, 10, 5)
HORIZONS_MS = (10, 50, 100, 200, 500)
EXTRAP_RATE = 20
NOISY_FIX = (0.005, 0.2)            # m, deg: the extra noisy-fix extrapolation table (first file only)

INTERP = [
    ("linear + slerp", "linear", {}),
    ("quadratic, first_linear (lecture)", "quadratic", {"closing": "first_linear"}),
    ("quadratic, not_a_knot", "quadratic", {"closing": "not_a_knot"}),
    ("quadratic, min_curvature", "quadratic", {"closing": "min_curvature"}),
    ("cubic, natural", "cubic", {"bc": "natural"}),
    ("cubic, not-a-knot", "cubic", {"bc": "not-a-knot"}),
    ("SE(3) B-spline", "bspline", {}),
]
EXTRAP = [
    ("hold (zero order)", None, 1, "hold"),
    ("cv, 1 step", "cv", 1, "constant_rate"),
    ("cv, averaged 2 steps", "cv", 2, "constant_rate"),
    ("cv, averaged 4 steps", "cv", 4, "constant_rate"),
    ("ca, 1 step", "ca", 1, "constant_rate"),
    ("ca, 2 steps", "ca", 2, "constant_rate"),
]


def errors(est: Trajectory, truth_p: np.ndarray, truth_q: np.ndarray) -> tuple[float, float]:
    """Position RMSE [mm] and rotation RMSE [deg]."""
    dp = np.linalg.norm(est.positions_xyz - truth_p, axis=1)
    R_e, R_t = quat_to_rot(est.quat_xyzw), quat_to_rot(truth_q)
    dr = np.linalg.norm(so3_log(np.swapaxes(R_t, -1, -2) @ R_e), axis=1)
    return float(np.sqrt(np.mean(dp**2)) * 1e3), float(np.degrees(np.sqrt(np.mean(dr**2))))


def subsample(traj: Trajectory, rate: float) -> tuple[Trajectory, np.ndarray]:
    """Every k-th sample (k = native rate / rate) and the mask of the kept samples."""
    native = 1e9 / np.median(np.diff(traj.t_ns))
    k = max(1, int(round(native / rate)))
    keep = np.zeros(len(traj), dtype=bool)
    keep[::k] = True
    return traj.select(keep), keep


def bench_interpolation(traj: Trajectory, max_queries: int, methods) -> dict[tuple[str, int], tuple[float, float]]:
    out = {}
    for rate in RATES:
        sub, keep = subsample(traj, rate)
        drop = np.flatnonzero(~keep & (traj.t_ns > sub.t_ns[0]) & (traj.t_ns < sub.t_ns[-1]))
        if drop.size > max_queries:
            drop = drop[np.linspace(0, drop.size - 1, max_queries).astype(int)]
        for label, method, opts in methods:
            est = interpolate(sub, traj.t_ns[drop], method, **opts)
            out[(label, rate)] = errors(est, traj.positions_xyz[drop], traj.quat_xyzw[drop])
    return out


def bench_extrapolation(traj: Trajectory, fix_noise_m: float = 0.0, fix_noise_rad: float = 0.0, seed: int = 0
                        ) -> dict[tuple[str, int], tuple[float, float]]:
    sub, _ = subsample(traj, EXTRAP_RATE)
    if fix_noise_m > 0 or fix_noise_rad > 0:                # noisy fixes (e.g. radio positioning)
        from vio.geometry import quat_from_rotvec, quat_multiply

        rng = np.random.default_rng(seed)
        sub = Trajectory(sub.t_ns, sub.positions_xyz + fix_noise_m * rng.normal(size=(len(sub), 3)),
                         quat_multiply(sub.quat_xyzw, quat_from_rotvec(fix_noise_rad * rng.normal(size=(len(sub), 3)))))
    out = {}
    need = max(min_samples(m or "cv", s) for _, m, s, _ in EXTRAP)
    for h_ms in HORIZONS_MS:
        h_ns = h_ms * 1_000_000
        anchors = np.arange(need - 1, len(sub))
        t_q = sub.t_ns[anchors] + h_ns
        ok = t_q <= traj.t_ns[-1]
        anchors, t_q = anchors[ok], t_q[ok]
        truth = interpolate(traj, t_q, "linear")          # full-rate truth (5 ms / 2 ms spacing) at t_n + h
        for label, model, steps, rot in EXTRAP:
            if model is None:
                est = Trajectory(t_q, sub.positions_xyz[anchors], sub.quat_xyzw[anchors])
            else:
                est = extrapolate(sub, t_q, model, steps, rotation=rot, latency_s=h_ms * 1e-3)
            out[(label, h_ms)] = errors(est, truth.positions_xyz, truth.quat_xyzw)
    return out


def bench_allan() -> None:
    from vio.allan import analyse_imu, fit_allan, read_asl_imu_csv
    from vio.imu import ImuNoise

    noise = ImuNoise()
    d = noise.discrete()
    n = int(2 * 3600 * noise.rate_hz)
    rng = np.random.default_rng(2026)
    gyro = d["gyro_noise"] * rng.normal(size=(n, 3)) + np.cumsum(d["gyro_walk"] * rng.normal(size=(n, 3)), axis=0)
    accel = d["accel_noise"] * rng.normal(size=(n, 3)) + np.cumsum(d["accel_walk"] * rng.normal(size=(n, 3)), axis=0)
    t_ns = np.arange(n, dtype=np.int64) * int(round(1e9 / noise.rate_hz))
    t0 = time.time()
    res = analyse_imu(t_ns, gyro, accel)
    dt = time.time() - t0
    fit = res.summary()
    sl = [fit_allan(res.tau, res.adev[:, k], method="slope") for k in range(6)]
    slope = {"gyro_noise": np.mean([f.white_noise for f in sl[:3]]),
             "gyro_walk": np.mean([f.random_walk for f in sl[:3]]),
             "accel_noise": np.mean([f.white_noise for f in sl[3:]]),
             "accel_walk": np.mean([f.random_walk for f in sl[3:]])}
    print(f"\n### Allan deviation: synthetic 2 h static recording at 200 Hz ({n} samples/axis, analysis {dt:.1f} s)\n")
    rows = []
    for key, unit in (("gyro_noise", "rad/s/√Hz"), ("gyro_walk", "rad/s²/√Hz"), ("accel_noise", "m/s²/√Hz"),
                      ("accel_walk", "m/s³/√Hz")):
        true = getattr(noise, key)
        rows.append([f"{key} [{unit}]", f"{true:.4e}", f"{fit[key]:.4e}", f"{100 * (fit[key] / true - 1):+.1f} %",
                     f"{slope[key]:.4e}", f"{100 * (slope[key] / true - 1):+.1f} %"])
    print(markdown_table(["density", "true", "fit (mean of 3 axes)", "error", "slope reading", "error"], rows))
    path = SHARED_DATA / "euroc" / "V1_01_easy_micro" / "mav0" / "imu0" / "data.csv"
    if path.exists():
        t, g, a = read_asl_imu_csv(path)
        sel = t < t[0] + 4_500_000_000
        r = analyse_imu(t[sel], g[sel], a[sel])
        s = r.summary()
        print("\n### White-noise level of the static start of EuRoC V1_01_easy (first 4.5 s, rotors running)\n")
        rows = []
        for k, name in enumerate(("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")):
            ref = noise.gyro_noise if k < 3 else noise.accel_noise
            rows.append([name, f"{r.fits[k].white_noise:.3e}", f"{ref:.3e}", f"{r.fits[k].white_noise / ref:.1f}"])
        rows.append(["gyro mean", f"{s['gyro_noise']:.3e} rad/s/√Hz", f"{noise.gyro_noise:.3e}",
                     f"{s['gyro_noise'] / noise.gyro_noise:.1f}"])
        rows.append(["accel mean", f"{s['accel_noise']:.3e} m/s²/√Hz", f"{noise.accel_noise:.3e}",
                     f"{s['accel_noise'] / noise.accel_noise:.1f}"])
        print(markdown_table(["axis", "N (fit)", "sensor.yaml", "ratio"], rows))


def table(results, rows, cols, col_name, col_unit) -> str:
    return markdown_table(["method"] + [f"{c} {col_unit}" for c in cols],
                          [[r] + [f"{results[(r, c)][0]:.3g} mm / {results[(r, c)][1]:.3g}°" for c in cols]
                           for r in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-queries", type=int, default=20000, help="dropped samples evaluated per case")
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "motion_bench.png"))
    ap.add_argument("--no-allan", action="store_true", help="skip the Allan-deviation part")
    args = ap.parse_args(argv)

    methods = list(INTERP)
    if importlib.util.find_spec("vio.motion.bspline") is None:
        print("note: vio.motion.bspline not available, the SE(3) B-spline is left out")
        methods = [m for m in methods if m[1] != "bspline"]
    all_interp, all_extrap, names = [], [], []
    t_start = time.time()
    for name, path in FILES:
        if not path.exists():
            print(f"skipping {name}: {path} not found")
            continue
        traj = read_tum(path)
        rate = 1e9 / np.median(np.diff(traj.t_ns))
        t0 = time.time()
        ri = bench_interpolation(traj, args.max_queries, methods)
        re = bench_extrapolation(traj)
        print(f"\n### {name}: {len(traj)} poses at {rate:.0f} Hz over {traj.duration_s:.1f} s, "
              f"path {traj.path_length():.1f} m ({time.time() - t0:.1f} s)\n")
        print("Interpolation back to the dropped samples, position RMSE / rotation RMSE:\n")
        print(table(ri, [m[0] for m in methods], RATES, "rate", "Hz"))
        print(f"\nExtrapolation from {EXTRAP_RATE} Hz fixes over the horizon, position RMSE / rotation RMSE:\n")
        print(table(re, [e[0] for e in EXTRAP], HORIZONS_MS, "horizon", "ms"))
        if name == FILES[0][0]:
            rn = bench_extrapolation(traj, NOISY_FIX[0], np.radians(NOISY_FIX[1]))
            print(f"\nThe same with noisy fixes (white noise {NOISY_FIX[0] * 1e3:.0f} mm per axis, "
                  f"{NOISY_FIX[1]}° per axis):\n")
            print(table(rn, [e[0] for e in EXTRAP], HORIZONS_MS, "horizon", "ms"))
        all_interp.append(ri)
        all_extrap.append(re)
        names.append(name)
    if not args.no_allan:
        bench_allan()
    print(f"\n(total {time.time() - t_start:.1f} s)")
    if names and args.plot:
        plot(names, all_interp, all_extrap, methods, args.plot)
        print(f"plot: {args.plot}")
    return 0


def plot(names, all_interp, all_extrap, methods, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(len(names), 4, figsize=(18, 4.0 * len(names)), squeeze=False)
    for i, (name, ri, re) in enumerate(zip(names, all_interp, all_extrap)):
        for label, _, _ in methods:
            ax[i, 0].semilogy(RATES, [ri[(label, r)][0] for r in RATES], "o-", label=label)
            ax[i, 1].semilogy(RATES, [ri[(label, r)][1] for r in RATES], "o-", label=label)
        for label, *_ in EXTRAP:
            ax[i, 2].loglog(HORIZONS_MS, [re[(label, h)][0] for h in HORIZONS_MS], "o-", label=label)
            ax[i, 3].loglog(HORIZONS_MS, [re[(label, h)][1] for h in HORIZONS_MS], "o-", label=label)
        ax[i, 0].set_ylabel(f"{name}\nposition RMSE [mm]")
        ax[i, 1].set_ylabel("rotation RMSE [deg]")
        ax[i, 2].set_ylabel("position RMSE [mm]")
        ax[i, 3].set_ylabel("rotation RMSE [deg]")
        for j in (0, 1):
            ax[i, j].set_xlabel("sample rate kept [Hz]")
            ax[i, j].invert_xaxis()
        for j in (2, 3):
            ax[i, j].set_xlabel(f"horizon [ms] (fixes at {EXTRAP_RATE} Hz)")
        for a in ax[i]:
            a.grid(True, which="both", alpha=0.3)
    ax[0, 0].set_title("interpolation: position")
    ax[0, 1].set_title("interpolation: rotation")
    ax[0, 2].set_title("extrapolation: position")
    ax[0, 3].set_title("extrapolation: rotation")
    ax[0, 1].legend(fontsize=7)
    ax[0, 3].legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
