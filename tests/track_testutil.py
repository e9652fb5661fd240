"""Errors of real feature tracks added to simulated (features-only) tracks, for the back-end tests and benchmarks.

* :func:`drifted`: a random walk per track (a KLT template drifts over the surface: a slowly growing,
  temporally correlated error);
* :func:`jumped`: wrong associations: from some frame of its life on, a track follows another point (every later
  observation shifted by one fixed offset of 5-30 px).

Gross one-frame outliers are the simulator's own ``TrackOptions.outlier_prob``.
"""

from __future__ import annotations

import numpy as np

from vio.calib import Calibration
from vio.types import CameraTracks, FrameTracks


def _focal(calib: Calibration) -> float:
    return float(np.mean([np.mean(calib.cameras[c].intrinsics[:2]) for c in calib.cam_ids]))


def drifted(tracks: list[FrameTracks], calib: Calibration, px: float, seed: int = 0, shared: bool = True
            ) -> list[FrameTracks]:
    """The tracks with a random walk of ``px`` pixels per sqrt(frame) and axis added to every track in the image
    (``uv``; ``xy`` undistorted from it, so the drift is a pixel drift like a KLT template's): one walk per feature
    id for all cameras with ``shared`` (both cameras see the same drifted point, as with a stereo front end that
    matches the right image from the left), else one per camera."""
    rng = np.random.default_rng(seed)
    walk: dict[tuple[int, int], np.ndarray] = {}
    out = []
    for fr in tracks:
        cams = {}
        stepped: dict[int, np.ndarray] = {}
        for c, ct in fr.cameras.items():
            key = 0 if shared else c
            d = np.empty((len(ct.ids), 2))
            for n, i in enumerate(ct.ids.tolist()):
                if not shared or i not in stepped:
                    stepped[i] = walk.get((key, i), np.zeros(2)) + rng.normal(0.0, px, 2)
                    walk[(key, i)] = stepped[i]
                d[n] = stepped[i]
            if not shared:
                stepped = {}
            uv = np.asarray(ct.uv, dtype=float).reshape(-1, 2) + d
            cams[c] = CameraTracks(c, ct.ids, uv, calib.cameras[c].pixel_to_normalized(uv), ct.ages)
        out.append(FrameTracks(fr.t_ns, cams, fr.frame_index))
    return out


def jumped(tracks: list[FrameTracks], calib: Calibration, fraction: float, px: tuple[float, float] = (5.0, 30.0),
           seed: int = 0) -> tuple[list[FrameTracks], set[int]]:
    """A ``fraction`` of the tracks (of at least 4 frames) jump once: from a random frame after their third on, every
    observation in every camera is shifted by one offset of ``px`` pixels in a random direction. Returns the tracks
    and the ids that jumped."""
    rng = np.random.default_rng(seed)
    f = _focal(calib)
    frames_of: dict[int, list[int]] = {}
    for k, fr in enumerate(tracks):
        ids = np.unique(np.concatenate([ct.ids for ct in fr.cameras.values()])) if fr.cameras else []
        for i in np.asarray(ids, dtype=np.int64).tolist():
            frames_of.setdefault(i, []).append(k)
    long = sorted(i for i, ks in frames_of.items() if len(ks) >= 4)
    bad = rng.choice(long, size=int(round(fraction * len(long))), replace=False) if long else []
    jump: dict[int, tuple[int, np.ndarray]] = {}
    for i in np.asarray(bad).tolist():
        ks = frames_of[i]
        a = rng.uniform(0.0, 2.0 * np.pi)
        jump[i] = (ks[int(rng.integers(3, len(ks)))], rng.uniform(*px) / f * np.array([np.cos(a), np.sin(a)]))
    out = []
    for k, fr in enumerate(tracks):
        cams = {}
        for c, ct in fr.cameras.items():
            d = np.array([jump[i][1] if i in jump and k >= jump[i][0] else np.zeros(2)
                          for i in ct.ids.tolist()]).reshape(-1, 2)
            cams[c] = CameraTracks(c, ct.ids, ct.uv, ct.xy + d, ct.ages)
        out.append(FrameTracks(fr.t_ns, cams, fr.frame_index))
    return out, set(jump)


def slid(tracks: list[FrameTracks], calib: Calibration, fraction: float, px: tuple[float, float] = (0.3, 2.0),
         seed: int = 0) -> tuple[list[FrameTracks], set[int]]:
    """A ``fraction`` of the tracks slide over the surface at a constant image velocity of ``px`` pixels per frame in
    a random direction (a feature on an occlusion boundary or a highlight: no static point fits), in every camera.
    Returns the tracks and the ids that slide."""
    rng = np.random.default_rng(seed)
    f = _focal(calib)
    ids = sorted({i for fr in tracks for ct in fr.cameras.values() for i in ct.ids.tolist()})
    bad = rng.choice(ids, size=int(round(fraction * len(ids))), replace=False) if ids else []
    vel = {}
    for i in np.asarray(bad).tolist():
        a = rng.uniform(0.0, 2.0 * np.pi)
        vel[i] = rng.uniform(*px) / f * np.array([np.cos(a), np.sin(a)])
    first: dict[int, int] = {}
    out = []
    for k, fr in enumerate(tracks):
        cams = {}
        for c, ct in fr.cameras.items():
            d = np.zeros((len(ct.ids), 2))
            for n, i in enumerate(ct.ids.tolist()):
                if i in vel:
                    d[n] = vel[i] * (k - first.setdefault(i, k))
            cams[c] = CameraTracks(c, ct.ids, ct.uv, ct.xy + d, ct.ages)
        out.append(FrameTracks(fr.t_ns, cams, fr.frame_index))
    return out, set(vel)
