"""Features-only simulation: pixel tracks of the scene's landmarks, with ids, finite lengths and the errors
of a real front end.

Tracks follow what a KLT front end produces: features are "detected" in cam0 among the visible landmarks when
the frame has fewer than ``min_features`` tracks (default: ``max_features``), up to ``max_features``; a
track keeps its id while its landmark stays visible in cam0, up to a random maximum length (geometric, mean
``mean_track_length`` frames), after which it ends (the landmark may be re-detected later under a new id).
A cam1 observation shares the cam0 id when the landmark is visible there too.

Errors, each off by default (``TrackOptions.realistic()`` has the measured ones):

* white pixel noise ``pixel_sigma`` per observation and axis;
* **drift**: the tracked point is not the landmark but a point that random-walks on the landmark's surface,
  as a KLT template drifts: each frame it moves by an image step ``N(0, r²)`` per axis in cam0 (``r`` per
  track: ``drift_px`` times a log-normal factor of spread ``drift_spread``), mapped onto the surface
  plane, so both cameras see the same drifted 3D point;
* **jumps** (wrong associations): with probability ``jump_prob`` per track and frame the point jumps 3-30 px
  (in cam0) to another point of the surface and the track follows that point from then on;
* **bad tracks**: a fraction ``bad_track_prob`` of the new tracks slide over the surface at a constant image
  velocity of 0.3-2 px per frame (a feature on an occlusion boundary or a highlight): no static point fits;
* **gross outliers**: a fraction ``outlier_prob`` of the observations are moved 5-30 px for one frame.

The outlier observations (jumped, bad-track and gross ones) are flagged per observation in
:attr:`SimTracks.outliers`.

File format (external track file, also read by the back end): ``#timestamp [ns],cam_id,feature_id,u,v``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError
from vio.types import CameraTracks, FrameTracks

log = logging.getLogger(__name__)

TRACKS_HEADER = "#timestamp [ns],cam_id,feature_id,u,v"
#: Outlier kinds in :attr:`SimTracks.outliers` and ``track_outliers.csv``.
OUTLIER_KINDS = {0: "none", 1: "gross", 2: "jump", 3: "bad_track"}


@dataclass
class TrackOptions:
    """Features-only track generation (see the module docstring for the error model)."""

    pixel_sigma: float = 0.5
    max_features: int = 200
    #: new features are detected when a frame has fewer tracks than this (None: ``max_features``)
    min_features: int | None = None
    mean_track_length: float = 25.0
    max_range_m: float = 15.0
    border_px: float = 3.0
    #: probability that an observation is an outlier (moved 5-30 px in a random direction, id kept)
    outlier_prob: float = 0.0
    #: random-walk step of the tracked point [px per frame and axis, cam0] of the median track
    drift_px: float = 0.0
    #: spread (std of the natural log) of the per-track drift rate around ``drift_px``
    drift_spread: float = 0.0
    #: probability per track and frame of a jump (3-30 px) to a wrong point that the track then follows
    jump_prob: float = 0.0
    #: fraction of new tracks that slide over the surface (0.3-2 px per frame)
    bad_track_prob: float = 0.0
    jump_px: tuple[float, float] = (3.0, 30.0)
    outlier_px: tuple[float, float] = (5.0, 30.0)
    bad_track_px: tuple[float, float] = (0.3, 2.0)

    @classmethod
    def realistic(cls, **overrides) -> TrackOptions:
        """The errors of a real KLT front end (``vio simulate --realism real``): 20-30 tracks per frame (a sparse
        mono front end), white noise 0.05 px, drift 0.085 px per frame and axis for the median track with a
        log-normal spread of 0.7 (the project's KLT: median error ~0.1 px·√age, rms ~2.5x the median; the real
        EuRoC still slice: 0.09 px per frame, white part <= 0.05 px), jumps 0.05 % per track and frame, 2 % bad
        tracks and 1 % gross outliers (about 4 % outlier observations in all)."""
        base = dict(pixel_sigma=0.05, max_features=30, min_features=20, mean_track_length=25.0, outlier_prob=0.01,
                    drift_px=0.085, drift_spread=0.7, jump_prob=0.0005, bad_track_prob=0.02)
        base.update(overrides)
        return cls(**base)

    def check(self) -> None:
        if self.max_features < 1:
            raise ConfigError("max_features must be at least 1")
        if self.min_features is not None and not 0 <= self.min_features <= self.max_features:
            raise ConfigError("min_features must be in [0, max_features]")
        for name in ("pixel_sigma", "drift_px", "drift_spread", "mean_track_length"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must not be negative")
        for name in ("outlier_prob", "jump_prob", "bad_track_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1]")


class SimTracks(NamedTuple):
    """Simulated tracks: per-frame observations, ``feature_id -> landmark index`` and, per frame and camera,
    the outlier kind of each observation (aligned with ``CameraTracks.ids``; see :data:`OUTLIER_KINDS`)."""

    tracks: list[FrameTracks]
    truth: dict[int, int]
    outliers: list[dict[int, NDArray[np.int8]]]


@dataclass
class _Track:
    fid: int
    left: int
    X: NDArray[np.float64]                  # the tracked 3D point (the landmark, or a drifted point on its surface)
    rate: float = 0.0                       # drift step [px per frame and axis]
    velocity: NDArray[np.float64] | None = None   # bad track: image velocity [px per frame]
    jumped: bool = False
    age: int = 0


def _camera_pose(calibration, R_GI, p_GI, c):
    T = calibration.T_IC[c]
    return R_GI @ T[:3, :3], R_GI @ T[:3, 3] + p_GI


def _move_on_surface(camera, R_GC, p_GC, X, n, duv):
    """Move the points ``X`` (n, 3), each on the plane through it with normal ``n`` (n, 3), so that their cam0
    image moves by ``duv`` (n, 2). Returns the new points and a validity mask."""
    uv = camera.project((X - p_GC) @ R_GC)
    b = camera.unproject(uv + duv)                       # bearings in C (NaN outside the lens' field)
    d = b @ R_GC.T
    den = np.einsum("ij,ij->i", n, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.einsum("ij,ij->i", n, X - p_GC) / den
    ok = np.isfinite(s) & (s > 0.05) & np.all(np.isfinite(d), axis=1) & (np.abs(den) > 1e-3)
    Xn = np.where(ok[:, None], p_GC + s[:, None] * d, X)
    return Xn, ok


def _ring(rng: np.random.Generator, n: int, lo_hi: tuple[float, float]) -> NDArray[np.float64]:
    ang = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(lo_hi[0], lo_hi[1], n)
    return np.column_stack([r * np.cos(ang), r * np.sin(ang)])


def simulate_tracks(scene, calibration, t_cam_ns: NDArray[np.int64], poses: tuple[NDArray, NDArray],
                    options: TrackOptions, rng: np.random.Generator) -> SimTracks:
    """Tracks at the camera times. ``poses = (R_GI (N,3,3), p_IinG (N,3))`` at the (true) exposure times."""
    options.check()
    cams = calibration.cam_ids
    c0 = cams[0]
    cam0 = calibration.cameras[c0]
    R_GI, p_GI = poses
    active: dict[int, _Track] = {}     # landmark -> track
    next_id = 0
    truth: dict[int, int] = {}
    out: list[FrameTracks] = []
    flags_out: list[dict[int, NDArray[np.int8]]] = []
    p_geo = 1.0 / max(options.mean_track_length, 1.0)
    refill = options.max_features if options.min_features is None else options.min_features
    moving = options.drift_px > 0 or options.jump_prob > 0 or options.bad_track_prob > 0
    for k, t in enumerate(t_cam_ns):
        vis: dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        poses_k = {c: _camera_pose(calibration, R_GI[k], p_GI[k], c) for c in cams}
        for c in cams:
            R_GC, p_GC = poses_k[c]
            vis[c] = scene.visible_landmarks(R_GC, p_GC, calibration.cameras[c], options.max_range_m,
                                             options.border_px)
        idx0, _ = vis[c0]
        visible0 = set(int(i) for i in idx0)
        # continue / end tracks
        new_active = {lm: tr for lm, tr in active.items() if lm in visible0 and tr.left > 0}
        for tr in new_active.values():
            tr.left -= 1
            tr.age += 1
        if moving and new_active:
            _step_tracks(scene, cam0, poses_k[c0], new_active, options, rng)
        # detect new features
        free = [int(i) for i in idx0 if int(i) not in new_active and int(i) not in active]
        n_new = max(0, options.max_features - len(new_active)) if len(new_active) < refill else 0
        if free and n_new:
            pick = rng.permutation(len(free))[:n_new]
            for j in sorted(pick):
                lm = free[j]
                length = int(rng.geometric(p_geo))
                tr = _Track(next_id, max(length, 2) - 1, scene.landmarks[lm].copy())
                if options.drift_px > 0:
                    tr.rate = options.drift_px * (float(np.exp(rng.normal(0.0, options.drift_spread)))
                                                  if options.drift_spread > 0 else 1.0)
                if options.bad_track_prob > 0 and rng.random() < options.bad_track_prob:
                    tr.velocity = _ring(rng, 1, options.bad_track_px)[0]
                new_active[lm] = tr
                truth[next_id] = lm
                next_id += 1
        active = new_active
        cams_out: dict[int, CameraTracks] = {}
        flags_k: dict[int, NDArray[np.int8]] = {}
        for c in cams:
            cams_out[c], flags_k[c] = _observe(calibration.cameras[c], poses_k[c], vis[c][0], active, options, rng, c)
        out.append(FrameTracks(int(t), cams_out, k))
        flags_out.append(flags_k)
    log.info("features-only: %d frames, %d tracks", len(out), next_id)
    return SimTracks(out, truth, flags_out)


def _step_tracks(scene, cam0, pose0, tracks: dict[int, _Track], options: TrackOptions, rng) -> None:
    """One frame of drift, jumps and sliding for the continuing tracks (in place; failed moves end the track)."""
    lms = list(tracks)
    n = len(lms)
    duv = np.zeros((n, 2))
    rates = np.array([tracks[lm].rate for lm in lms])
    if options.drift_px > 0:
        duv += rng.normal(0.0, 1.0, (n, 2)) * rates[:, None]
    for i, lm in enumerate(lms):
        if tracks[lm].velocity is not None:
            duv[i] += tracks[lm].velocity
    if options.jump_prob > 0:
        jump = rng.random(n) < options.jump_prob
        if jump.any():
            duv[jump] += _ring(rng, int(jump.sum()), options.jump_px)
            for i in np.flatnonzero(jump):
                tracks[lms[i]].jumped = True
    X = np.array([tracks[lm].X for lm in lms])
    nrm = scene.landmark_normals[np.array(lms)]
    R_GC, p_GC = pose0
    Xn, ok = _move_on_surface(cam0, R_GC, p_GC, X, nrm, duv)
    for i, lm in enumerate(lms):
        if ok[i]:
            tracks[lm].X = Xn[i]
        else:
            del tracks[lm]


def _observe(camera, pose, visible_idx, active: dict[int, _Track], options: TrackOptions, rng, c: int
             ) -> tuple[CameraTracks, NDArray[np.int8]]:
    """The observations of the active tracks in one camera (landmark visible, tracked point inside the image)."""
    R_GC, p_GC = pose
    lms = [int(i) for i in visible_idx if int(i) in active]
    ids = np.array([active[lm].fid for lm in lms], dtype=np.int64)
    kinds = np.zeros(len(lms), dtype=np.int8)
    if lms:
        X = np.array([active[lm].X for lm in lms])
        P = (X - p_GC) @ R_GC
        front = P[:, 2] > 0.05
        uvs = np.full((len(lms), 2), np.nan)
        uvs[front] = camera.project(P[front])
        for i, lm in enumerate(lms):
            if active[lm].velocity is not None:
                kinds[i] = 3
            elif active[lm].jumped:
                kinds[i] = 2
    else:
        uvs = np.zeros((0, 2))
    if options.pixel_sigma > 0:
        uvs = uvs + rng.normal(0.0, options.pixel_sigma, (len(ids), 2))
    if options.outlier_prob > 0 and len(ids):
        bad = rng.random(len(ids)) < options.outlier_prob
        uvs = uvs.copy()
        uvs[bad] += _ring(rng, int(bad.sum()), options.outlier_px)
        kinds[bad & (kinds == 0)] = 1
    xy = np.zeros((0, 2))
    if len(ids):
        keep = np.all(np.isfinite(uvs), axis=1) & camera.in_image(uvs)
        ids, uvs, kinds = ids[keep], uvs[keep], kinds[keep]
        xy = camera.pixel_to_normalized(uvs) if len(ids) else xy
        # a front end drops what its camera model cannot undistort (a fisheye beyond 90°)
        ok = np.all(np.isfinite(xy), axis=1)
        ids, uvs, kinds, xy = ids[ok], uvs[ok], kinds[ok], xy[ok]
    order = np.argsort(ids)
    return CameraTracks(c, ids[order], uvs[order].reshape(-1, 2), xy[order].reshape(-1, 2)), kinds[order]


def write_tracks_csv(path: str | Path, frames: list[FrameTracks]) -> int:
    """Write tracks in the external format (``#timestamp [ns],cam_id,feature_id,u,v``, :mod:`vio.io.tracks`)."""
    from vio.io.tracks import write_tracks

    return write_tracks(path, frames)


def write_outliers_csv(path: str | Path, sim: SimTracks) -> int:
    """``#timestamp [ns],cam_id,feature_id,kind`` for every outlier observation (kind: gross, jump, bad_track)."""
    rows = ["#timestamp [ns],cam_id,feature_id,kind"]
    for fr, flags in zip(sim.tracks, sim.outliers):
        for c, ct in fr.cameras.items():
            f = flags[c]
            for i in np.flatnonzero(f):
                rows.append(f"{fr.t_ns},{c},{int(ct.ids[i])},{OUTLIER_KINDS[int(f[i])]}")
    Path(path).write_text("\n".join(rows) + "\n")
    return len(rows) - 1
