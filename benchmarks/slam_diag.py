"""SLAM diagnosis on one simulated sequence: pose and landmark consistency, landmark lifetime.

Simulates one features-only sequence of ``benchmarks/backend_bench.py`` and runs each ``--variant`` on it
(``NAME:key=value,...`` over the default configuration with ``slam.max_features=40``; ``slam.max_features=0`` is
MSCKF only).
Prints, per variant: ATE, position/orientation NEES (mean and per sixth of the run), the gauge-aligned position
error per sixth and, for global landmarks, the NEES of every landmark against its simulated world point —
absolute, and relative to the current IMU position (covariance ``P_ff + P_pp − P_fp − P_pf``, free of the
pose's global drift) — at initialisation and over its life, its lifetime [frames], its range at
initialisation and how often the slots are full.

    .venv/bin/python benchmarks/slam_diag.py [--sequence V2_01] [--mode stereo] [--seed 0] [--duration 60]
        [--variant msckf:slam.max_features=0 hybrid:]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from backend_bench import GT_DIR, SEQUENCES, motion_start_s, score  # noqa: E402
from slam_bench import parse_variant  # noqa: E402

from backend.estimator import Estimator, EstimatorConfig  # noqa: E402
from backend.state import ImuState  # noqa: E402
from vio.geometry import quat_to_rot  # noqa: E402


def _sixths(x: np.ndarray, fmt: str = "{:.2f}") -> str:
    q = max(len(x) // 6, 1)
    return " ".join(fmt.format(float(np.mean(x[i * q:(i + 1) * q]))) for i in range(6))


def run_variant(res, cfg: EstimatorConfig) -> None:
    est = Estimator(res.calibration, cfg)
    imu, j = res.imu, 0
    ts, Rs, ps, covs, cpu, n_lm = [], [], [], [], [], []
    rec = []  # (frame, fid, p_FinG, P_ff, p_IinG, P_pp, P_fp)
    for fr in res.tracks:
        t_imu = fr.t_ns + int(round(res.calibration.time_offset_s * 1e9))
        while j < len(imu) and imu.t_ns[j] <= t_imu:
            est.feed_imu(imu[j])
            j += 1
        c0 = time.process_time()
        e = est.feed_tracks(fr)
        c1 = time.process_time()
        if e is None:
            continue
        k = len(ts)
        ts.append(t_imu)
        Rs.append(quat_to_rot(e.quat_xyzw))
        ps.append(e.p_IinG)
        covs.append(e.cov_pose)
        cpu.append(c1 - c0)
        if est.slam is not None:
            sm = est.sm
            n_lm.append(len(est.slam.landmarks))
            if cfg.slam.parametrization == "global":
                for fid, lm in est.slam.landmarks.items():
                    C = sm.cov([lm.block, sm.imu])         # [p_FinG (3) | IMU (15)]
                    ip = slice(3 + ImuState.P.start, 3 + ImuState.P.stop)
                    rec.append((k, fid, lm.block.value.copy(), C[:3, :3], sm.imu.p.copy(), C[ip, ip], C[:3, ip]))
    sc = score(res.spline, ts, Rs, ps, covs)
    a_m, a_d, n_p, n_t, t, R, p, Rt, pt, pg = (sc[k] for k in ("ate", "rot", "n_p", "n_t", "t", "R", "p", "Rt", "pt",
                                                              "pg"))
    print(f"  ATE {a_m:.4f} m, rot {a_d:.3f} deg, NEES pos/rot {n_p.mean():.2f}/{n_t.mean():.2f}, "
          f"cpu {1e3 * np.median(cpu):.1f} ms/frame")
    print(f"  position NEES per sixth: {_sixths(n_p)}; gauge-aligned position error [cm] per sixth: "
          f"{_sixths(100 * np.linalg.norm(p - pg, axis=1))}")
    if not rec:
        return
    M = R[0] @ Rt[0].T                                   # the yaw of gauge_align, for the world points
    psi = np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
    Rz = np.array([[np.cos(psi), -np.sin(psi), 0.0], [np.sin(psi), np.cos(psi), 0.0], [0.0, 0.0, 1.0]])
    world = res.scene.landmarks
    n_abs, n_rel, first_abs, first_rel, rng0 = [], [], [], [], {}
    for k, fid, pf, Pff, pI, Ppp, Pfp in rec:
        d = Rz @ (world[res.track_landmarks[fid]] - pt[0]) + p[0] - pf
        dr = d - (pg[k] - pI)
        a = float(d @ np.linalg.solve(Pff, d))
        r = float(dr @ np.linalg.solve(Pff + Ppp - Pfp - Pfp.T, dr))
        n_abs.append(a)
        n_rel.append(r)
        if fid not in rng0:
            rng0[fid] = float(np.linalg.norm(pf - pI))
            first_abs.append(a)
            first_rel.append(r)
    n_rel_a = np.asarray(n_rel)
    life = np.array(list(Counter(r[1] for r in rec).values()))
    dd = np.array(list(rng0.values()))
    ks = np.array([r[0] for r in rec])
    q = max(len(t) // 6, 1)
    full = 100 * np.mean(np.array(n_lm) >= cfg.slam.max_features - 1)
    print(f"  landmarks in the state: mean {np.mean(n_lm):.1f}, slots full {full:.0f} % of the frames; "
          f"initialised {est.slam.total_initialized}")
    print(f"  landmark NEES (3 dof) absolute: mean {np.mean(n_abs):.2f}, at initialisation {np.mean(first_abs):.2f}; "
          f"relative to the IMU: mean {n_rel_a.mean():.2f} (median {np.median(n_rel_a):.2f}), at initialisation "
          f"{np.mean(first_rel):.2f}; per sixth "
          + " ".join(f"{n_rel_a[(ks >= i * q) & (ks < (i + 1) * q)].mean():.2f}" for i in range(6)))
    print(f"  lifetime after initialisation [frames]: mean {life.mean():.1f}, median {np.median(life):.0f}; "
          f"range at initialisation 10/50/90 %: {np.percentile(dd, 10):.1f} / {np.median(dd):.1f} / "
          f"{np.percentile(dd, 90):.1f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", default="V2_01", choices=list(SEQUENCES))
    ap.add_argument("--mode", default="stereo", choices=["stereo", "mono"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--variant", nargs="*", default=["msckf:slam.max_features=0", "hybrid:"])
    args = ap.parse_args(argv)

    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    path = GT_DIR / SEQUENCES[args.sequence]
    res = make_sequence_in_memory(SimConfig(trajectory=str(path), start_s=motion_start_s(path),
                                            duration_s=args.duration, features_only=True,
                                            stereo=(args.mode == "stereo"), seed=args.seed))
    base = EstimatorConfig().with_changes({"slam.max_features": 40})
    for v in args.variant:
        name, cfg = parse_variant(v, base)
        print(f"{args.sequence} {args.mode} seed {args.seed} {name} (slam.max_features={cfg.slam.max_features})")
        run_variant(res, cfg)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
