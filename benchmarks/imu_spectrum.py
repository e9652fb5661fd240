"""IMU vibration spectrum: the recorded EuRoC V1_01 stream (ADIS16448) against the realistic simulator.

Run: ``.venv/bin/python benchmarks/imu_spectrum.py [--write data/imu/euroc_v101_vibration.csv] [--seed 0]``.

Measures the noise density (Welch, 1 Hz bins, :func:`vio.imu.measure_noise_density`) of the recorded readings
minus the ideal readings derived from the ground truth (``V1_01_easy.csv``: an ``SE3BSpline`` with 0.1 s knots,
the file's biases), per axis, while the MAV stands with its rotors on (``ground``: until 0.2 s before it first
moves faster than 5 cm/s) and while it flies (from 1 s after take-off to 1 s before landing). Above the motion
band (5 Hz) the flying residual is the vibration; below it the residual is dominated by the ground truth's own
errors (a 1 mm position error at 1 Hz is 0.04 m/s²), so the flying model repeats the ground rows there.
``--write`` stores that model (the file ``vio simulate --realism real`` uses).

Then the simulator (``realism="real"`` and ``"ideal"``) flies the same ground truth and its IMU goes through
the same measurement. Prints band RMS tables (recorded / real simulator / ideal simulator) and saves
docs/img/imu_spectrum.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vio.bench.paths import REPO, SHARED_DATA
from vio.bench.table import markdown_table
from vio.imu import (
    G_VEC,
    VibrationSpectrum,
    measure_noise_density,
    write_vibration_spectrum,
)
from vio.io.asl import read_imu_csv
from vio.motion.bspline import SE3BSpline
from vio.sim.realism import VibrationOptions
from vio.trajectory import Trajectory, read_trajectory
from vio.types import ImuData

IMU_CSV = SHARED_DATA / "euroc" / "V1_01_easy_micro" / "mav0" / "imu0" / "data.csv"
GT_CSV = SHARED_DATA / "groundtruth" / "euroc_mav" / "V1_01_easy.csv"
MOTION_BAND_HZ = 5.0
NPERSEG = 200
BANDS = [(0.5, 5), (5, 10), (10, 20), (20, 40), (40, 60), (60, 80), (80, 100), (0.5, 100)]


def imu_residual(imu: ImuData, gt: Trajectory, knot_dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """``(t_ns, residual (M, 6))``: readings minus ``[ω_I + b_g, R_IG (a_G - g_G) + b_a]`` of a spline fit of
    ``gt`` (biases interpolated from ``gt``, zeros when it has none), at the IMU samples inside the fit."""
    sp = SE3BSpline.fit(gt, knot_dt_s=knot_dt_s)
    m = (imu.t_ns >= sp.t_min_ns) & (imu.t_ns <= sp.t_max_ns)
    t = imu.t_ns[m]
    k = sp.kinematics(t)
    a_I = np.einsum("nji,nj->ni", k["R_GI"], k["a_G"] - G_VEC)
    if gt.biases is not None:
        b = np.column_stack([np.interp(t, gt.t_ns, gt.biases[:, j]) for j in range(6)])
    else:
        b = np.zeros((t.size, 6))
    res = np.hstack([imu.gyro[m] - k["omega_I"] - b[:, :3], imu.accel[m] - a_I - b[:, 3:]])
    return t, res


def segments(gt: Trajectory, t_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Masks over ``t_ns``: ``ground`` before take-off, ``flying`` between take-off and landing (1 s margins)."""
    speed = np.linalg.norm(gt.velocities, axis=1)
    moving = np.flatnonzero(speed > VibrationOptions().moving_speed_mps)
    t_on, t_off = int(gt.t_ns[moving[0]]), int(gt.t_ns[moving[-1]])
    return {"ground": t_ns < t_on - int(0.2e9),
            "flying": (t_ns > t_on + int(1e9)) & (t_ns < t_off - int(1e9))}


def measure(res: np.ndarray, masks: dict[str, np.ndarray], rate_hz: float) -> VibrationSpectrum:
    dens = {}
    f = None
    for name, m in masks.items():
        f, d = measure_noise_density(res[m], rate_hz, NPERSEG)
        dens[name] = d
    return VibrationSpectrum(f, dens, rate_hz, "measured")


def model_from(measured: VibrationSpectrum) -> VibrationSpectrum:
    """The bundled model: measured densities, flying rows below the motion band taken from ground."""
    low = measured.freq_hz < MOTION_BAND_HZ
    fly = measured.density["flying"].copy()
    fly[low] = measured.density["ground"][low]
    return VibrationSpectrum(measured.freq_hz, {"ground": measured.density["ground"], "flying": fly},
                             measured.rate_hz, "EuRoC V1_01_easy")


def rate_of(t_ns: np.ndarray) -> float:
    return 1e9 * (len(t_ns) - 1) / float(t_ns[-1] - t_ns[0])


def simulated(realism: str, seed: int) -> VibrationSpectrum:
    from vio.sim.simulate import SimConfig, simulate_imu

    imu, gt, _ = simulate_imu(SimConfig(trajectory=str(GT_CSV), duration_s=None, seed=seed, realism=realism))
    t, res = imu_residual(imu, gt)
    return measure(res, segments(gt, t), rate_of(t))


def table(rec: VibrationSpectrum, real: VibrationSpectrum, ideal: VibrationSpectrum, regime: str) -> list[str]:
    rows = []
    for lo, hi in BANDS:
        r, s, i = (x.band_rms(regime, lo, hi) for x in (rec, real, ideal))
        cells = []
        for j in range(6):
            k = 1e3 if j < 3 else 1.0
            fmt = "{:.2f}" if j < 3 else "{:.3f}"
            cells.append(" / ".join(fmt.format(v[j] * k) for v in (r, s, i)))
        name = f"{lo:g}-{hi:g}" if (lo, hi) != BANDS[-1] else f"**all ({lo:g}-{hi:g})**"
        rows.append([name, *cells])
    return [f"**{regime}** — band RMS, recorded / realistic simulator / ideal simulator "
            "(gyro in mrad/s, accel in m/s²)", "",
            markdown_table(["band [Hz]", "gyro x", "gyro y", "gyro z", "accel x", "accel y", "accel z"], rows)]


def plot(rec: VibrationSpectrum, real: VibrationSpectrum, ideal: VibrationSpectrum, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    names = ["gyro x", "gyro y", "gyro z", "accel x", "accel y", "accel z"]
    for j in range(6):
        a = ax[j // 3, j % 3]
        for regime, col in (("ground", "tab:blue"), ("flying", "tab:red")):
            a.semilogy(rec.freq_hz, rec.density[regime][:, j], color=col, lw=1.2, label=f"recorded {regime}")
            a.semilogy(real.freq_hz, real.density[regime][:, j], color=col, lw=1.0, ls="--",
                       label=f"real sim {regime}")
        a.semilogy(ideal.freq_hz, ideal.density["flying"][:, j], color="0.5", lw=1.0, ls=":", label="ideal sim")
        a.set_title(names[j])
        a.grid(True, which="both", alpha=0.3)
        if j % 3 == 0:
            a.set_ylabel("noise density [rad/s/√Hz]" if j < 3 else "noise density [m/s²/√Hz]")
        if j >= 3:
            a.set_xlabel("frequency [Hz]")
    ax[0, 0].legend(fontsize=7)
    fig.suptitle("EuRoC V1_01 IMU minus ground-truth readings: recorded vs simulated (Welch, 1 Hz bins)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--write", metavar="CSV", help="write the measured vibration model to this file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "imu_spectrum.png"))
    args = ap.parse_args()
    imu, _ = read_imu_csv(IMU_CSV)
    gt = read_trajectory(GT_CSV)
    t, res = imu_residual(imu, gt)
    masks = segments(gt, t)
    rate = rate_of(t)
    rec = measure(res, masks, rate)
    t0 = imu.t_ns[0]
    span = {k: f"{(t[m][0] - t0) * 1e-9:.1f}-{(t[m][-1] - t0) * 1e-9:.1f} s" for k, m in masks.items()}
    if args.write:
        write_vibration_spectrum(args.write, model_from(rec), [
            "IMU vibration of the EuRoC MAV (ADIS16448 at 200 Hz), measured on V1_01_easy (ETH ASL EuRoC dataset):",
            "imu0/data.csv minus the readings of the ground truth V1_01_easy.csv (SE3BSpline, 0.1 s knots, its",
            "biases).",
            f"ground: rotors on, standing ({span['ground']} after the first IMU sample); "
            f"flying: {span['flying']}.",
            f"Welch, {NPERSEG}-sample segments, linear detrend. Below {MOTION_BAND_HZ:g} Hz the flying columns repeat "
            "the ground ones (the ground truth's errors dominate there).",
            "Noise density in the datasheet (Kalibr) convention: white noise of density s has the value s everywhere;",
            "band variance = integral of 2 s(f)^2 df. Units: gyro rad/s/sqrt(Hz), accel m/s^2/sqrt(Hz).",
            "Made by: python benchmarks/imu_spectrum.py --write data/imu/euroc_v101_vibration.csv",
        ])
        print(f"wrote {args.write}\n")
    real = simulated("real", args.seed)
    ideal = simulated("ideal", args.seed)
    print(f"IMU residual spectrum, EuRoC V1_01 (ground {span['ground']}, flying {span['flying']}), "
          f"simulator seed {args.seed}\n")
    for regime in ("ground", "flying"):
        print("\n".join(table(rec, real, ideal, regime)) + "\n")
    plot(rec, real, ideal, Path(args.plot))
    print(f"saved {args.plot}")


if __name__ == "__main__":
    main()
