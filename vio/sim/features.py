"""Features-only simulation: noisy pixel tracks of the scene's landmarks, with ids and finite lengths.

Tracks follow what a KLT front end produces: a feature is "detected" in cam0 when its landmark is visible
and the frame has fewer than ``max_features`` tracks; it keeps its id while it stays visible in cam0, up
to a random maximum length (geometric, mean ``mean_track_length`` frames), after which the track ends (the
landmark may be re-detected later under a new id). A cam1 observation shares the cam0 id when the
landmark is visible there too. Pixel noise is white Gaussian (``pixel_sigma``); optionally a fraction
``outlier_prob`` of the observations are gross outliers (moved 5-30 px, same id), for robustness tests.

File format (external track file, also read by the back end): ``#timestamp [ns],cam_id,feature_id,u,v``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.types import CameraTracks, FrameTracks

log = logging.getLogger(__name__)

TRACKS_HEADER = "#timestamp [ns],cam_id,feature_id,u,v"


@dataclass
class TrackOptions:
    pixel_sigma: float = 0.5
    max_features: int = 200
    mean_track_length: float = 25.0
    max_range_m: float = 15.0
    border_px: float = 3.0
    #: probability that an observation is an outlier (moved 5-30 px in a random direction, id kept)
    outlier_prob: float = 0.0


def simulate_tracks(scene, calibration, t_cam_ns: NDArray[np.int64], poses: tuple[NDArray, NDArray],
                    options: TrackOptions, rng: np.random.Generator) -> tuple[list[FrameTracks], dict[int, int]]:
    """Tracks at the camera times. ``poses = (R_GI (N,3,3), p_IinG (N,3))`` at the (true) exposure times.

    Returns the per-frame tracks and ``feature_id -> landmark index`` (the truth association).
    """
    cams = calibration.cam_ids
    c0 = cams[0]
    R_GI, p_GI = poses
    active: dict[int, tuple[int, int]] = {}     # landmark -> (feature id, frames left)
    next_id = 0
    truth: dict[int, int] = {}
    out: list[FrameTracks] = []
    p_geo = 1.0 / max(options.mean_track_length, 1.0)
    for k, t in enumerate(t_cam_ns):
        vis: dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        for c in cams:
            T = calibration.T_IC[c]
            R_GC = R_GI[k] @ T[:3, :3]
            p_GC = R_GI[k] @ T[:3, 3] + p_GI[k]
            vis[c] = scene.visible_landmarks(R_GC, p_GC, calibration.cameras[c], options.max_range_m,
                                             options.border_px)
        idx0, uv0 = vis[c0]
        visible0 = set(int(i) for i in idx0)
        # continue / end tracks
        new_active: dict[int, tuple[int, int]] = {}
        for lm, (fid, left) in active.items():
            if lm in visible0 and left > 0:
                new_active[lm] = (fid, left - 1)
        # detect new features up to the cap
        free = [int(i) for i in idx0 if int(i) not in new_active and int(i) not in active]
        n_new = max(0, options.max_features - len(new_active))
        if free and n_new:
            pick = rng.permutation(len(free))[:n_new]
            for j in sorted(pick):
                lm = free[j]
                length = int(rng.geometric(p_geo))
                new_active[lm] = (next_id, max(length, 2) - 1)
                truth[next_id] = lm
                next_id += 1
        active = new_active
        cams_out: dict[int, CameraTracks] = {}
        for c in cams:
            idx, uv = vis[c]
            sel = np.array([int(i) in active for i in idx], dtype=bool) if idx.size else np.zeros(0, bool)
            ids = np.array([active[int(i)][0] for i in idx[sel]], dtype=np.int64)
            uvs = uv[sel] + (rng.normal(0.0, options.pixel_sigma, (int(sel.sum()), 2))
                             if options.pixel_sigma > 0 else 0.0)
            if options.outlier_prob > 0 and len(ids):
                bad = rng.random(len(ids)) < options.outlier_prob
                ang = rng.uniform(0, 2 * np.pi, int(bad.sum()))
                r = rng.uniform(5.0, 30.0, int(bad.sum()))
                uvs = uvs.copy()
                uvs[bad] += np.column_stack([r * np.cos(ang), r * np.sin(ang)])
                cam_c = calibration.cameras[c]
                keep = cam_c.in_image(uvs)
                ids, uvs = ids[keep], uvs[keep]
            order = np.argsort(ids)
            ids, uvs = ids[order], uvs[order].reshape(-1, 2)
            cam = calibration.cameras[c]
            xy = cam.pixel_to_normalized(uvs) if len(ids) else np.zeros((0, 2))
            cams_out[c] = CameraTracks(c, ids, uvs, xy)
        out.append(FrameTracks(int(t), cams_out, k))
    log.info("features-only: %d frames, %d tracks", len(out), next_id)
    return out, truth


def write_tracks_csv(path: str | Path, frames: list[FrameTracks]) -> int:
    """Write tracks in the external format (``#timestamp [ns],cam_id,feature_id,u,v``, :mod:`vio.io.tracks`)."""
    from vio.io.tracks import write_tracks

    return write_tracks(path, frames)
