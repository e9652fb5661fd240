"""SLAM landmarks with the real front end on a rendered sequence: accuracy, consistency, innovation by age.

Runs the KLT front end once on a rendered sequence (``vio simulate`` / ``vio demo``; exact truth in it), saves
its tracks, and replays them through the pipeline with each ``--variant`` (``NAME:key=value,...`` of backend
options; ``msckf:slam.max_features=0`` is MSCKF only). Prints ATE (pos+yaw aligned), position / orientation
NEES, and for SLAM variants the normalised innovation squared (NIS / dof, 1 when consistent) of the landmark
updates by the number of updates the landmark had before (its age in frames after initialisation), the gate
rejection rate, and the NIS of the initialisations. Replayed tracks are external tracks for the pipeline: the
auto (-1) SLAM track model resolves to none (``slam.track_drift_px=0``, ``slam.max_updates=0``), so give the KLT
values (0.2, 20) explicitly to reproduce ``vio run``. With ``--truth`` also the pixel error of every SLAM
observation against the truth (the track's first left observation ray-cast onto the scene and re-projected).

    PYTHONPATH=. .venv/bin/python benchmarks/slam_real_diag.py SEQ [--mode stereo|mono] [--truth]
        [--variant msckf:slam.max_features=0 slam40:slam.max_features=40]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import backend.slam as slam_mod  # noqa: E402
from vio.config import load_config  # noqa: E402
from vio.eval import evaluate  # noqa: E402
from vio.io.sequence import open_sequence  # noqa: E402
from vio.pipeline import run  # noqa: E402

AGE_BINS = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 80), (80, 10**9))
_MANAGERS: list = []
_orig_init = slam_mod.SlamManager.__init__


def _init_with_diag(self, *a, **k) -> None:  # record every SlamManager the pipeline makes
    _orig_init(self, *a, **k)
    self.diag = []
    _MANAGERS.append(self)


slam_mod.SlamManager.__init__ = _init_with_diag


def parse_value(v: str):
    for f in (int, float):
        try:
            return f(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def parse_variant(s: str) -> tuple[str, dict]:
    name, _, rest = s.partition(":")
    kv = dict(x.split("=", 1) for x in rest.split(",") if x)
    return name, {k: parse_value(v) for k, v in kv.items()}


def truth_errors(seq_dir: Path, tracks_csv: Path, cam_ids: list[int]) -> dict[tuple[int, int, int], np.ndarray]:
    """Pixel error vector of every track observation ``(t_ns, cam, fid)`` against the truth: the first left
    observation ray-cast onto the simulated scene at the true pose, projected into the later frames."""
    import yaml
    from frontend_bench import RayCaster

    from vio.imu import ImuNoise
    from vio.sim.features import TrackOptions
    from vio.sim.simulate import SimConfig, make_sequence_in_memory

    d = yaml.safe_load((seq_dir / "simulation.yaml").read_text())
    d["imu_noise"] = ImuNoise(**d["imu_noise"])
    d["tracks"] = TrackOptions(**d["tracks"])
    d["blank"] = [tuple(b) for b in d.get("blank") or []]
    d.pop("imu_error", None)
    res = make_sequence_in_memory(SimConfig(**{k: v for k, v in d.items() if k in SimConfig.__dataclass_fields__}))
    caster = RayCaster(res.scene)
    cams = res.calibration.cameras
    ints = np.loadtxt(tracks_csv, delimiter=",", comments="#", usecols=(0, 1, 2), dtype=np.int64)
    t, cam, fid = ints[:, 0], ints[:, 1], ints[:, 2]
    uv_all = np.loadtxt(tracks_csv, delimiter=",", comments="#", usecols=(3, 4))
    k_of = {int(x): i for i, x in enumerate(res.camera_times_ns)}
    out: dict[tuple[int, int, int], float] = {}
    X_of: dict[int, np.ndarray] = {}
    order = np.argsort(t, kind="stable")
    t, cam, fid, uv_all = t[order], cam[order], fid[order], uv_all[order]
    bounds = np.flatnonzero(np.diff(t)) + 1
    for sl in np.split(np.arange(t.size), bounds):
        tt = int(t[sl[0]])
        k = k_of[tt]
        for c in cam_ids:
            m = sl[cam[sl] == c]
            if m.size == 0:
                continue
            R_GC, p_GC = res.camera_pose(k, c)
            uv, ids = uv_all[m], fid[m]
            if c == cam_ids[0]:
                new = np.array([i not in X_of for i in ids.tolist()], dtype=bool)
                if new.any():
                    X = caster.cast(p_GC, cams[c].unproject(uv[new]) @ R_GC.T)
                    for i, x in zip(ids[new].tolist(), X):
                        X_of[i] = x
            X = np.array([X_of.get(i, np.full(3, np.nan)) for i in ids.tolist()])
            P_C = (X - p_GC) @ R_GC
            with np.errstate(invalid="ignore"):
                uv_t = cams[c].project(np.where(P_C[:, 2:3] > 0.05, P_C, np.nan))
            for i, ee in zip(ids.tolist(), uv - uv_t):
                out[(tt, c, i)] = ee
    return out


def track_error_table(errs: dict[tuple[int, int, int], np.ndarray]) -> None:
    """Errors of all track observations against the truth by track age (frames since the first left
    observation), per camera: median and rms of ``|e|`` and the signed mean (a bias would show there)."""
    obs: dict[tuple[int, int], list] = {}
    for (t, c, f), e in errs.items():
        obs.setdefault((c, f), []).append((t, e))
    rows = []
    for (c, _), v in obs.items():
        v.sort(key=lambda x: x[0])
        rows.extend((c, a, e[0], e[1]) for a, (_, e) in enumerate(v))
    r = np.array(rows)
    r = r[np.isfinite(r[:, 2])]
    print("| camera | age | observations | median \\|e\\| [px] | rms \\|e\\| [px] | mean e_x, e_y [px] |")
    print("|---|---|---|---|---|---|")
    for c in np.unique(r[:, 0]).astype(int):
        for lo, hi in ((0, 1), (1, 5), (5, 10), (10, 20), (20, 40), (40, 10**9)):
            m = (r[:, 0] == c) & (r[:, 1] >= lo) & (r[:, 1] < hi)
            if m.any():
                n = np.hypot(r[m, 2], r[m, 3])
                age = f"{lo}-{hi - 1}" if hi < 10**9 else f"{lo}+"
                print(f"| {c} | {age} | {int(m.sum())} | {np.median(n):.2f} | {np.sqrt(np.mean(n ** 2)):.2f} | "
                      f"{r[m, 2].mean():+.3f}, {r[m, 3].mean():+.3f} |")
    print()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence")
    ap.add_argument("--mode", default="stereo", choices=["stereo", "mono"])
    ap.add_argument("--tracks", help="tracks.csv of an earlier run with this mode (default: run the front end)")
    ap.add_argument("--variant", nargs="+", default=["msckf:slam.max_features=0", "slam40:slam.max_features=40"])
    ap.add_argument("--truth", action="store_true", help="also the SLAM observations' errors against the truth")
    args = ap.parse_args()
    seq_dir = Path(args.sequence)
    seq = open_sequence(seq_dir, cameras=[0] if args.mode == "mono" else None)
    base = load_config("sim").replace(pipeline={"cameras": args.mode, "progress": False})
    tracks = Path(args.tracks) if args.tracks else None
    tmp = Path(tempfile.mkdtemp(prefix="slamdiag_"))
    if tracks is None:
        t0 = time.perf_counter()
        run(seq, base.replace(backend={"slam.max_features": 0}), tmp / "frontend", force=True)
        tracks = tmp / "frontend" / "tracks.csv"
        print(f"front end: {time.perf_counter() - t0:.1f} s -> {tracks}")
    errs = truth_errors(seq_dir, tracks, [0] if args.mode == "mono" else [0, 1]) if args.truth else None
    print(f"\n{seq_dir.name} {args.mode}\n")
    if errs is not None:
        track_error_table(errs)
    print("| variant | ATE [m] | rot [deg] | NEES pos | NEES rot | updates | rejected | NIS/dof by age "
          + " ".join(f"{a}-{b - 1}" if b < 10**9 else f"{a}+" for a, b in AGE_BINS) + " | init NIS/dof | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for spec in args.variant:
        name, kv = parse_variant(spec)
        cfg = base.replace(backend=kv)
        _MANAGERS.clear()
        t0 = time.perf_counter()
        res = run(open_sequence(seq_dir, cameras=[0] if args.mode == "mono" else None), cfg, None,
                  tracks_file=tracks)
        dt = time.perf_counter() - t0
        ev = evaluate(res.trajectory(), seq.groundtruth, align="posyaw").to_dict()
        row = f"| {name} | {ev['ate_trans_rmse_m']:.4f} | {ev['ate_rot_rmse_deg']:.3f} | {ev['nees_pos']:.1f} | " \
              f"{ev['nees_rot']:.1f} |"
        d = [x for m in _MANAGERS for x in m.diag]
        if d:
            a = np.array([(x[2], x[3], x[4], x[5]) for x in d], dtype=float)
            upd, ini = a[a[:, 0] >= 0], a[a[:, 0] < 0]
            r = upd[:, 1] / upd[:, 2]
            bins = []
            for lo, hi in AGE_BINS:
                m = (upd[:, 0] >= lo) & (upd[:, 0] < hi)
                bins.append(f"{np.mean(r[m]):.2f} ({int(m.sum())})" if m.any() else "-")
            ri = ini[:, 1] / ini[:, 2]
            row += f" {len(upd)} | {1 - upd[:, 3].mean():.1%} | " + " ".join(bins) + \
                   f" | {np.mean(ri):.2f} (rej {1 - ini[:, 3].mean():.0%}) |"
            if errs is not None:
                # error vector of each SLAM observation against the truth, and its change since the landmark's
                # first update (the part a fixed landmark sees as a slowly growing, correlated error)
                first: dict[tuple[int, int], np.ndarray] = {}
                ages: dict[int, list] = {}
                nan2 = np.full(2, np.nan)
                for x in sorted(d, key=lambda x: x[0]):
                    if x[2] < 0:
                        continue
                    for c in ((0,) if args.mode == "mono" else (0, 1)):
                        e = errs.get((x[0], c, x[1]), nan2)
                        e0 = first.setdefault((x[1], c), e)
                        ages.setdefault(min(x[2] // 10, 6), []).append((np.linalg.norm(e), np.linalg.norm(e - e0)))
                print("   SLAM obs vs truth by age (updates): median |e| / median |e - e_first| [px]: " + "  ".join(
                    f"{k * 10}-{k * 10 + 9 if k < 6 else ''}: {np.nanmedian(np.array(v)[:, 0]):.2f} / "
                    f"{np.nanmedian(np.array(v)[:, 1]):.2f}" for k, v in sorted(ages.items())))
        else:
            row += " - | - | - | - |"
        print(row + f" {dt:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
