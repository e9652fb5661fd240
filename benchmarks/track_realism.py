"""Simulated tracks (``TrackOptions``, ideal and realistic) against a real front end's.

Run: ``.venv/bin/python benchmarks/track_realism.py [--seed 0]``.

1. **Drift and white noise from a standing camera.** For tracks of a camera that does not move, the lag-L second
   difference ``x[k+L] - 2 x[k] + x[k-L]`` has variance ``6 σ_w² + 2 L σ_d²`` per axis (white noise ``σ_w``,
   random-walk step ``σ_d``; slow true motion cancels). A line fitted to the robust (MAD) variance over
   L = 1..8 gives both. Measured on the real EuRoC still slice (``V1_01_easy_micro``, 95 frames, the rotors on:
   vio's KLT front end, mono) and on simulated tracks of a standing camera (95 frames, 200 tracks like the
   real slice's).
2. **Errors by track age** of simulated tracks along a moving camera (handheld, 20 s, stereo; clean
   observations, outliers counted apart), next to the figures of vio's KLT on rendered images (docs/backend.md,
   "SLAM with the real front end", measured with benchmarks/slam_real_diag.py).
"""

from __future__ import annotations

import argparse

import numpy as np

from vio.bench.paths import SHARED_DATA
from vio.bench.table import markdown_table

STILL = SHARED_DATA / "euroc" / "V1_01_easy_micro"
AGES = [(1, 4), (5, 9), (10, 19), (20, 39), (40, 10 ** 9)]
#: vio's KLT on the rendered `vio demo` sequence, median / rms |e| [px] by age (docs/backend.md)
KLT_RENDERED = {"median": [0.12, 0.25, 0.40, 0.53, 0.46], "rms": [0.28, 0.62, 0.94, 1.39, 1.48]}


def structure(tracks: dict[int, dict[int, np.ndarray]], min_len: int = 40, lags=range(1, 9)) -> dict:
    """White sigma and drift per frame [px per axis] from the second-difference structure function."""
    v_rob, v_all = [], []
    for lag in lags:
        d = []
        for obs in tracks.values():
            ks = sorted(obs)
            if len(ks) < min_len or np.any(np.diff(ks) != 1):
                continue
            x = np.array([obs[k] for k in ks])
            d.append((x[2 * lag:] - 2 * x[lag:-lag] + x[:-2 * lag]).ravel())
        a = np.concatenate(d)
        mad = 1.4826 * np.median(np.abs(a - np.median(a)))
        v_rob.append(mad ** 2 / 2)
        v_all.append(a.var() / 2)
    A = np.column_stack([np.full(len(v_rob), 3.0), np.array(list(lags), float)])
    out = {"n_tracks": sum(1 for o in tracks.values() if len(o) >= min_len)}
    for name, v in (("robust", v_rob), ("plain", v_all)):
        sw2, sd2 = np.linalg.lstsq(A, np.array(v), rcond=None)[0]
        out[name] = (float(np.sqrt(max(sw2, 0.0))), float(np.sqrt(max(sd2, 0.0))))
    return out


def real_still_tracks() -> tuple[dict, float]:
    from frontend import Tracker, TrackerConfig
    from vio.io.sequence import open_sequence
    from vio.types import ImuData

    seq = open_sequence(STILL, cameras=[0])
    tr = Tracker(seq.calib, TrackerConfig())
    imu = seq.imu
    obs: dict[int, dict[int, np.ndarray]] = {}
    prev, counts = None, []
    for k, fr in enumerate(seq.frames()):
        g = None
        if prev is not None:
            m = (imu.t_ns >= prev - 5_000_000) & (imu.t_ns <= fr.t_ns + 5_000_000)
            g = ImuData(imu.t_ns[m], imu.gyro[m], imu.accel[m])
        ct = tr.track(fr, g).cameras[0]
        counts.append(len(ct.ids))
        for i, fid in enumerate(ct.ids):
            obs.setdefault(int(fid), {})[k] = ct.uv[i]
        prev = fr.t_ns
    return obs, float(np.mean(counts))


def sim_tracks(options, seconds: float, static: bool, seed: int, stereo: bool = False):
    from vio.sim import SimConfig, make_sequence_in_memory

    return make_sequence_in_memory(SimConfig(trajectory="handheld", duration_s=seconds, seed=seed, features_only=True,
                                             static_s=seconds + 1 if static else 2.0, stereo=stereo,
                                             tracks=options))


def as_obs(res) -> dict[int, dict[int, np.ndarray]]:
    obs: dict[int, dict[int, np.ndarray]] = {}
    for k, fr in enumerate(res.tracks):
        ct = fr.cameras[0]
        for i, fid in enumerate(ct.ids):
            obs.setdefault(int(fid), {})[k] = ct.uv[i]
    return obs


def by_age(res) -> tuple[list[float], list[float], dict[str, float], float]:
    """Median / rms |e| of clean observations per age bin (both cameras), outlier shares, tracks per frame."""
    first: dict[int, int] = {}
    errs: list[list[float]] = [[] for _ in AGES]
    kinds_all = []
    for k, (fr, fl) in enumerate(zip(res.tracks, res.track_outliers)):
        for c, ct in fr.cameras.items():
            R, p = res.camera_pose(k, c)
            cam = res.calibration.cameras[c]
            X = res.scene.landmarks[[res.track_landmarks[int(i)] for i in ct.ids]]
            e = np.linalg.norm(ct.uv - cam.project((X - p) @ R), axis=1) if len(ct.ids) else np.zeros(0)
            kinds_all.append(fl[c])
            for i, fid in enumerate(ct.ids):
                age = k - first.setdefault(int(fid), k)
                if fl[c][i] == 0:
                    for j, (lo, hi) in enumerate(AGES):
                        if lo <= age <= hi:
                            errs[j].append(float(e[i]))
    kinds = np.concatenate(kinds_all)
    shares = {name: float(np.mean(kinds == code)) for code, name in ((1, "gross"), (2, "jump"), (3, "bad_track"))}
    per = float(np.mean([len(fr.cameras[0].ids) for fr in res.tracks]))
    return ([float(np.median(e)) for e in errs], [float(np.sqrt(np.mean(np.square(e)))) for e in errs], shares, per)


def main() -> None:
    from vio.sim import TrackOptions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = []
    if STILL.exists():
        obs, per = real_still_tracks()
        rows.append(("EuRoC V1_01 still slice, vio KLT (mono)", structure(obs), per))
    # as many tracks as the real slice's, so that the fits see as many long tracks
    for name, opt in (("simulated, ideal (TrackOptions())", TrackOptions()),
                      ("simulated, realistic, 200 tracks (TrackOptions.realistic(max_features=200, min_features=190))",
                       TrackOptions.realistic(max_features=200, min_features=190))):
        res = sim_tracks(opt, 95 / 20.0, True, args.seed)
        per = float(np.mean([len(fr.cameras[0].ids) for fr in res.tracks]))
        rows.append((name, structure(as_obs(res)), per))
    print("Standing camera, 95 frames: white noise and drift per frame [px per axis] from the second-difference "
          "structure function (robust: MAD; plain: variance)\n")
    print(markdown_table(["tracks", "tracks/frame", "tracks >= 40 frames", "white robust", "drift robust",
                          "white plain", "drift plain"],
                         [[name, f"{per:.0f}", s["n_tracks"], f"{s['robust'][0]:.3f}", f"{s['robust'][1]:.3f}",
                           f"{s['plain'][0]:.3f}", f"{s['plain'][1]:.3f}"] for name, s, per in rows]))
    print("\nMoving camera (handheld, 20 s, stereo): |error| of the clean observations by track age [frames], "
          "median / rms [px]\n")
    head = [f"{lo}-{hi}" if hi < 10 ** 6 else f"{lo}+" for lo, hi in AGES]
    klt = [f"{m:.2f} / {r:.2f}" for m, r in zip(KLT_RENDERED["median"], KLT_RENDERED["rms"])]
    table = [["vio KLT on renders (docs/backend.md; all observations)", *klt, 196, "-", "-", "-"]]
    for name, opt in (("simulated, ideal", TrackOptions()), ("simulated, realistic", TrackOptions.realistic())):
        med, rms, shares, per = by_age(sim_tracks(opt, 20.0, False, args.seed, stereo=True))
        table.append([name, *(f"{m:.2f} / {r:.2f}" for m, r in zip(med, rms)), f"{per:.0f}",
                      f"{100 * shares['gross']:.1f} %", f"{100 * shares['jump']:.1f} %",
                      f"{100 * shares['bad_track']:.1f} %"])
    print(markdown_table(["tracks", *head, "tracks/frame", "gross", "jumped", "bad tracks"], table))


if __name__ == "__main__":
    main()
