"""Online-calibration benchmark: convergence of the camera-IMU extrinsics, time offset and intrinsics.

For each sequence (EuRoC ground truths V1_01, V1_02, V2_01, MH_01, features-only simulation with the EuRoC
rig and ADIS16448 noise, as ``backend_bench.py``; a true camera-IMU time offset of ``--td-ms``) the filter
starts from a perturbed calibration: every camera's extrinsic rotation off by ``--rot-deg`` and its
translation by ``--pos-mm`` (random directions), time offset 0, and (``--intrinsics``) focal lengths off by
1 % and the principal point by 3 px. Variants per sequence and mode:

* ``truth``: the true calibration, no online calibration (the reference ATE);
* ``perturbed``: the perturbed calibration, no online calibration (with ``--intrinsics`` the tracks'
  normalised coordinates are undistorted with the perturbed intrinsics, as a front end using them would);
* ``online``: the perturbed calibration with ``calib.extrinsics``, ``calib.time_offset`` (and
  ``calib.intrinsics``) on.

Printed: the calibration errors at 10 s, 20 s and at the end (``--duration``, default 30 s) — worst
camera's rotation [deg] and translation [mm] error, |t_d error| [ms], focal/centre error [px] —, the
NEES of the extrinsic (6 dof per camera) and time-offset (1 dof) blocks averaged over the last half
(expected 6 and 1), ATE and the pose NEES, CPU ms per frame.

    .venv/bin/python benchmarks/calib_bench.py [--duration 30] [--sequences V1_01 ...] [--modes stereo mono]
        [--intrinsics] [--plot docs/img/calib_convergence.png]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from backend.estimator import Estimator, EstimatorConfig  # noqa: E402
from vio.bench.runs import Step, record, truth_trajectory  # noqa: E402
from vio.bench.scenarios import EUROC_SEQUENCES, REPO, euroc_features  # noqa: E402
from vio.bench.score import score  # noqa: E402
from vio.bench.table import markdown_table  # noqa: E402
from vio.geometry import so3_exp, so3_log  # noqa: E402


def perturb(calib, rot_deg: float, pos_m: float, intrinsics: bool, seed: int):
    """The calibration the filter starts from: extrinsics rotated/translated in random directions,
    time offset 0, optionally focal lengths +1 % / −1 % and principal point +3 / −3 px."""
    pert = copy.deepcopy(calib)
    rng = np.random.default_rng(1000 + seed)
    for c in pert.cam_ids:
        T = np.array(pert.T_IC[c], dtype=float)
        ax = rng.normal(size=3)
        T[:3, :3] = T[:3, :3] @ so3_exp(np.deg2rad(rot_deg) * ax / np.linalg.norm(ax))
        d = rng.normal(size=3)
        T[:3, 3] = T[:3, 3] + pos_m * d / np.linalg.norm(d)
        pert.T_IC[c] = T
        if intrinsics:
            cam = pert.cameras[c]
            cam.intrinsics = cam.intrinsics * np.array([1.01, 0.99, 1.0, 1.0]) + np.array([0.0, 0.0, 3.0, -3.0])
    pert.time_offset_s = 0.0
    return pert


def as_seen_with(tracks: list, calib) -> list:
    """The tracks a front end working with ``calib`` would give: normalised coordinates undistorted from the
    pixels with ``calib``'s intrinsics (the simulator's are computed with the true ones)."""
    from vio.types import CameraTracks, FrameTracks

    out = []
    for fr in tracks:
        cams = {k: CameraTracks(k, ct.ids, ct.uv, calib.cameras[k].pixel_to_normalized(ct.uv) if len(ct) else ct.xy,
                                ct.ages) for k, ct in fr.cameras.items()}
        out.append(FrameTracks(fr.t_ns, cams, fr.frame_index))
    return out


def calib_errors(est: Estimator, truth) -> dict:
    """Errors of the current calibration estimate w.r.t. ``truth`` and the NEES of its blocks."""
    oc = est.online_calib
    out = {"rot_deg": 0.0, "pos_mm": 0.0, "focal_px": 0.0, "center_px": 0.0, "nees_ext": [], "td_ms": None,
           "nees_td": None}
    for i, c in enumerate(est.cam_ids):
        T_true = np.asarray(truth.T_IC[c], dtype=float)
        R_CI_t, p_IinC_t = T_true[:3, :3].T, -T_true[:3, :3].T @ T_true[:3, 3]
        R_CI, p_IinC = est.ext.R_CI[i], est.ext.p_IinC[i]
        d_th = so3_log(R_CI.T @ R_CI_t)
        R_IC = R_CI.T
        p_CinI = -R_IC @ p_IinC
        out["rot_deg"] = max(out["rot_deg"], float(np.rad2deg(np.linalg.norm(d_th))))
        out["pos_mm"] = max(out["pos_mm"], float(np.linalg.norm(p_CinI - T_true[:3, 3]) * 1e3))
        b = oc.ext_blocks[i] if oc is not None else None
        if b is not None:
            e = np.concatenate([d_th, p_IinC_t - p_IinC])
            out["nees_ext"].append(float(e @ np.linalg.solve(est.sm.cov([b]), e)))
        cam, cam_t = (oc.cameras[i] if oc is not None else est.calib.cameras[c]), truth.cameras[c]
        out["focal_px"] = max(out["focal_px"], float(np.max(np.abs(cam.intrinsics[:2] - cam_t.intrinsics[:2]))))
        out["center_px"] = max(out["center_px"], float(np.max(np.abs(cam.intrinsics[2:] - cam_t.intrinsics[2:]))))
    td = oc.time_offset_s if oc is not None else est.calib.time_offset_s
    out["td_ms"] = abs(td - truth.time_offset_s) * 1e3
    if oc is not None and oc.td is not None:
        s2 = float(est.sm.cov([oc.td])[0, 0])
        out["nees_td"] = (td - truth.time_offset_s) ** 2 / s2
    return out


def run_one(res, calib, truth, config: EstimatorConfig, tracks: list | None = None) -> dict:
    est = Estimator(calib, config)
    hist = []
    t_first = res.camera_times_ns[0]

    def calibration(step: Step) -> None:
        if step.estimate is not None:
            h = calib_errors(est, truth)
            h["t"] = (step.frame.t_ns - t_first) * 1e-9
            hist.append(h)

    # the IMU arrives on its own clock: the image instants are t_cam + t_d there
    rec = record(est, res.imu, res.tracks if tracks is None else tracks,
                 imu_offset_ns=int(round(truth.time_offset_s * 1e9)), on_step=calibration)
    t = rec.estimate.t_ns
    sc = score(rec.estimate, truth_trajectory(t, *res.spline.pose(t)))
    return {"ate": sc.ate_m, "rot": sc.rot_deg, "nees_p": sc.nees_pos, "nees_t": sc.nees_rot,
            "cpu_ms": 1e3 * float(np.median(rec.cpu_s)), "hist": hist}


def at(hist: list[dict], t_s: float) -> dict:
    for h in hist:
        if h["t"] >= t_s:
            return h
    return hist[-1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sequences", nargs="*", default=list(EUROC_SEQUENCES))
    ap.add_argument("--modes", nargs="*", default=["stereo", "mono"])
    ap.add_argument("--rot-deg", type=float, default=2.0)
    ap.add_argument("--pos-mm", type=float, default=20.0)
    ap.add_argument("--td-ms", type=float, default=10.0, help="true camera-IMU time offset (the filter starts at 0)")
    ap.add_argument("--intrinsics", action="store_true", help="also perturb and estimate the intrinsics")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=str(REPO / "docs" / "img" / "calib_convergence.png"))
    args = ap.parse_args(argv)

    base = EstimatorConfig()
    online = EstimatorConfig().with_changes({"calib.extrinsics": True,
                                             "calib.time_offset": True,
                                             "calib.intrinsics": args.intrinsics})
    rows = []
    for name in args.sequences:
        for mode in args.modes:
            res = euroc_features(name, stereo=mode == "stereo", duration_s=args.duration, seed=args.seed,
                                 time_offset_s=args.td_ms * 1e-3)
            truth = res.calibration
            pert = perturb(truth, args.rot_deg, args.pos_mm * 1e-3, args.intrinsics, args.seed)
            out = {}
            seen = as_seen_with(res.tracks, pert) if args.intrinsics else None
            for variant, calib, config in (("truth", truth, base), ("perturbed", pert, base),
                                           ("online", pert, online)):
                try:
                    out[variant] = run_one(res, calib, truth, config, None if variant == "truth" else seen)
                except Exception as e:  # noqa: BLE001 - a diverging variant is a result, not a crash
                    out[variant] = {"error": f"{type(e).__name__}: {e}"}
                r = out[variant]
                msg = r.get("error") or (f"ATE {r['ate']:.4f} m, NEES {r['nees_p']:.2f}/{r['nees_t']:.2f}, "
                                         f"{r['cpu_ms']:.1f} ms cpu/frame")
                print(f"  {name} {mode} {variant}: {msg}", file=sys.stderr)
            rows.append((name, mode, out))

    print(f"\nOnline calibration, {args.duration:g} s features-only simulations (EuRoC rig/noise, seed {args.seed}); "
          f"start: extrinsics off by {args.rot_deg:g}° / {args.pos_mm:g} mm, time offset off by {args.td_ms:g} ms"
          + (", focal ±1 %, centre ±3 px" if args.intrinsics else "") + "\n")
    header = ["sequence", "mode", "rot err [deg] 10 s / 20 s / end", "pos err [mm] 10 s / 20 s / end",
              "t_d err [ms] 10 s / end"] + (["focal / centre err [px] end"] if args.intrinsics else []) + \
             ["NEES ext / t_d (2nd half)", "ATE truth / perturbed / online [m]", "NEES pos/rot online",
              "ms/frame cpu base / online"]
    table = []
    for name, mode, out in rows:
        o = out["online"]
        if "error" in o:
            table.append([name, mode, f"failed: {o['error']}"])
            continue
        hs = o["hist"]
        a, b, e = at(hs, 10), at(hs, 20), hs[-1]
        half = [h for h in hs if h["t"] >= hs[-1]["t"] / 2]
        ne = np.mean([np.mean(h["nees_ext"]) for h in half])
        nt = np.mean([h["nees_td"] for h in half])

        def ate_of(v, out=out):
            return f"{out[v]['ate']:.4f}" if "error" not in out[v] else "diverged"

        line = [name, mode, f"{a['rot_deg']:.3f} / {b['rot_deg']:.3f} / {e['rot_deg']:.3f}",
                f"{a['pos_mm']:.1f} / {b['pos_mm']:.1f} / {e['pos_mm']:.1f}", f"{a['td_ms']:.2f} / {e['td_ms']:.3f}"]
        if args.intrinsics:
            line.append(f"{e['focal_px']:.2f} / {e['center_px']:.2f}")
        base_ms = out["truth"].get("cpu_ms", float("nan"))
        line += [f"{ne:.2f} / {nt:.2f}", f"{ate_of('truth')} / {ate_of('perturbed')} / {ate_of('online')}",
                 f"{o['nees_p']:.2f} / {o['nees_t']:.2f}", f"{base_ms:.1f} / {o['cpu_ms']:.1f}"]
        table.append(line)
    print(markdown_table(header, table))

    if args.plot and rows:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
            for name, mode, out in rows:
                o = out["online"]
                if "error" in o:
                    continue
                t = [h["t"] for h in o["hist"]]
                ls = "-" if mode == "stereo" else "--"
                axs[0].plot(t, [h["rot_deg"] for h in o["hist"]], ls, lw=1, label=f"{name} {mode}")
                axs[1].plot(t, [h["pos_mm"] for h in o["hist"]], ls, lw=1)
                axs[2].plot(t, [h["td_ms"] for h in o["hist"]], ls, lw=1)
            for ax, lab, target in zip(axs, ("extrinsic rotation error [deg]", "extrinsic translation error [mm]",
                                             "time offset error [ms]"), (0.1, 5.0, 1.0)):
                ax.axhline(target, color="k", lw=0.8, ls=":")
                ax.set_yscale("log")
                ax.set_xlabel("time [s]")
                ax.set_title(lab, fontsize=9)
            axs[0].legend(fontsize=6)
            fig.tight_layout()
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(args.plot, dpi=110)
            print(f"\nplot: {args.plot}")
        except ImportError:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
