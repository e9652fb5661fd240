"""Poses of the frames between keyframes: KLT tracks of the keyframes' 3D points, then rig PnP.

For the frames between two consecutive keyframes ``a < b``, the image points of every registered
keyframe image that have a 3D point in the model are tracked frame by frame (pyramidal Lucas-Kanade
with a forward-backward check, :func:`vio.reference.keyframes.klt_track`) forward from ``a`` and
backward from ``b``, in each camera. Each frame then has 2D-3D correspondences in every camera, and
its rig pose (``cam_from_world`` of the first camera) comes from pycolmap's generalized absolute pose
(LO-RANSAC + non-linear refinement) with the calibrated ``cam_from_rig`` of the other cameras. The
model's points stay fixed: this is motion-only bundle adjustment of one frame at a time.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.progress import Progress
from vio.reference.keyframes import klt_track, read_gray
from vio.reference.poses import rigid_to_matrix

log = logging.getLogger(__name__)

#: correspondences per frame given to the RANSAC and refinement (a random subsample of the tracks)
RANSAC_SAMPLE = 600
#: 3D points of each keyframe image tracked into the frames around it (a random subsample: tracking all
#: ~1000 costs about 4x as much and adds nothing the RANSAC sample would use)
TRACK_POINTS = 300


@dataclass(frozen=True)
class LocalizeOptions:
    ransac_max_error_px: float = 2.0   #: inlier threshold of the RANSAC
    min_inliers: int = 30              #: a frame with fewer inliers is not registered
    min_inlier_ratio: float = 0.5      #: ... nor one with a smaller share of inliers


@dataclass
class Localized:
    """Poses ``T_C0W`` (first camera's ``cam_from_world``) of the frames localised, with their quality."""

    poses: dict[int, NDArray[np.float64]]
    inliers: dict[int, int]
    reproj_px: dict[int, float]       #: mean reprojection error of each frame's inliers
    failed: list[int]


def model_observations(rec, max_points: int | None = None) -> dict[str, tuple[NDArray, NDArray]]:
    """``{image name: (xy (N, 2), xyz (N, 3))}``: the image points of every registered image that have a 3D
    point, with that point (read once: pycolmap's containers are slow to index from Python); at most
    ``max_points`` per image (a random subsample, seeded by the image id)."""
    max_points = max_points or 1 << 62
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    out = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        idx = img.get_observation_point2D_idxs()   # fast; converting all of points2D is not
        if len(idx) > max_points:
            idx = [idx[i] for i in np.sort(np.random.default_rng(img.image_id).choice(len(idx), max_points,
                                                                                     replace=False))]
        seen = [img.point2D(i) for i in idx]
        if seen:
            out[img.name] = (np.array([q.xy for q in seen], dtype=float),
                             np.array([xyz[q.point3D_id] for q in seen], dtype=float))
    return out


def _chain(images: list[NDArray[np.uint8]], obs: tuple[NDArray, NDArray] | None
           ) -> list[tuple[NDArray, NDArray]]:
    """Track ``obs`` from ``images[0]`` through ``images[1:]``; per later image its surviving (xy, xyz)."""
    out: list[tuple[NDArray, NDArray]] = []
    if obs is None:
        return [(np.empty((0, 2)), np.empty((0, 3)))] * (len(images) - 1)
    xy, xyz = obs
    for prev, img in zip(images[:-1], images[1:]):
        q, ok = klt_track(prev, img, xy)
        xy, xyz = q[ok], xyz[ok]
        out.append((xy, xyz))
    return out


def localize_frames(rec, keyframe_names: dict[int, list[str]], keyframe_idx: Sequence[int],
                    paths: dict[int, list[str]], cams_from_rig: dict[int, NDArray[np.float64]],
                    opts: LocalizeOptions = LocalizeOptions(), *, progress: bool = True) -> Localized:
    """Localise every frame that is not a keyframe against the model ``rec``.

    ``keyframe_names[cam][j]``: the model's image name of keyframe ``j`` (frame ``keyframe_idx[j]``);
    ``paths[cam][i]``: the image file of frame ``i``; ``cams_from_rig[cam]``: ``T_CkC0`` (identity for the
    first camera). Frames before the first or after the last keyframe are not localised.
    """
    import pycolmap

    cams = sorted(paths)
    kf = [int(i) for i in keyframe_idx]
    name_to_image = {im.name: im for im in rec.images.values()}
    obs = model_observations(rec, TRACK_POINTS)
    cameras, rigs = [], []
    for k in cams:
        im = next((name_to_image[n] for n in keyframe_names[k] if n in name_to_image), None)
        cameras.append(None if im is None else rec.cameras[im.camera_id])
        T = cams_from_rig[k]
        rigs.append(pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    valid = next((c for c in cameras if c is not None), None)
    if valid is None:
        return Localized({}, {}, {}, [])
    usable = [c is not None for c in cameras]
    cameras = [c if c is not None else valid for c in cameras]   # placeholders are never indexed
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = opts.ransac_max_error_px
    ransac.random_seed = 0
    ransac.min_num_trials = 30      # KLT tracks with a forward-backward check have few outliers
    ransac.max_num_trials = 1000
    refine = pycolmap.AbsolutePoseRefinementOptions()
    res = Localized({}, {}, {}, [])
    todo = sum(max(0, b - a - 1) for a, b in zip(kf[:-1], kf[1:]))
    with Progress(todo, "localising", unit="frame", enabled=progress) as bar:
        for j, (a, b) in enumerate(zip(kf[:-1], kf[1:])):
            if b - a < 2:
                continue
            per_frame: dict[int, list[tuple[int, NDArray, NDArray]]] = {f: [] for f in range(a + 1, b)}
            for c, k in enumerate(cams):
                if not usable[c]:
                    continue
                src_a, src_b = obs.get(keyframe_names[k][j]), obs.get(keyframe_names[k][j + 1])
                # each frame from its nearer keyframe (shorter tracks), the other one when that is missing
                mid = (a + b) // 2 if src_a is not None and src_b is not None else (b - 1 if src_a is not None
                                                                                   else a)
                imgs = {f: read_gray(paths[k][f]) for f in range(a, b + 1)}
                if mid > a:
                    for f, tr in zip(range(a + 1, mid + 1), _chain([imgs[f] for f in range(a, mid + 1)], src_a)):
                        per_frame[f].append((c, *tr))
                if mid < b - 1:
                    for f, tr in zip(range(b - 1, mid, -1), _chain([imgs[f] for f in range(b, mid, -1)], src_b)):
                        per_frame[f].append((c, *tr))
            for f, corr in per_frame.items():
                _solve(f, corr, cameras, rigs, ransac, refine, opts, res)
                bar.update(1, status=f"{len(res.failed)} failed")
    if res.failed:
        log.warning("%d of %d frames between keyframes could not be localised", len(res.failed), todo)
    return res


def _solve(f: int, corr: list[tuple[int, NDArray, NDArray]], cameras: list, rigs: list, ransac, refine,
           opts: LocalizeOptions, res: Localized) -> None:
    corr = [c for c in corr if len(c[1])]
    if sum(len(c[1]) for c in corr) < opts.min_inliers:
        res.failed.append(f)
        return
    xy = np.concatenate([c[1] for c in corr])
    xyz = np.concatenate([c[2] for c in corr])
    cam_idx = np.concatenate([np.full(len(c[1]), c[0]) for c in corr])
    got = estimate_rig_pose(xy, xyz, cam_idx, rigs, cameras, opts, ransac=ransac, refine=refine, seed=f)
    if got is None:
        res.failed.append(f)
        return
    res.poses[f], res.inliers[f], res.reproj_px[f] = got


def estimate_rig_pose(xy: NDArray, xyz: NDArray, cam_idx: NDArray, rigs: list, cameras: list,
                      opts: LocalizeOptions = LocalizeOptions(), *, ransac=None, refine=None, seed: int = 0
                      ) -> tuple[NDArray[np.float64], int, float] | None:
    """``(T_RW, inliers, mean inlier reprojection error [px])`` of a rig from 2D-3D correspondences.

    ``xy[i]`` [px] is seen by camera ``cam_idx[i]`` (an index into ``rigs`` = ``pycolmap.Rigid3d``
    ``cam_from_rig`` and ``cameras`` = ``pycolmap.Camera``) and is the image of world point ``xyz[i]``.
    ``T_RW`` is ``rig_from_world`` (the first camera's ``cam_from_world`` when ``rigs[0]`` is the identity).
    None when fewer than ``opts.min_inliers`` (or a share below ``opts.min_inlier_ratio``) fit.
    """
    import pycolmap

    if ransac is None:
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = opts.ransac_max_error_px
        ransac.random_seed = 0
    if refine is None:
        refine = pycolmap.AbsolutePoseRefinementOptions()
    xy = np.asarray(xy, dtype=float)
    xyz = np.asarray(xyz, dtype=float)
    cam_idx = np.asarray(cam_idx, dtype=np.int64)
    n = len(xy)
    if n < max(4, opts.min_inliers):
        return None
    # pycolmap's RANSAC and refinement cost about 0.1 ms per correspondence: both run on a fixed random
    # subsample (a few hundred well-measured points fix six degrees of freedom); inliers are counted on all
    sub = np.arange(n)
    if n > RANSAC_SAMPLE:
        sub = np.sort(np.random.default_rng(seed).choice(n, RANSAC_SAMPLE, replace=False))
    out = pycolmap.estimate_and_refine_generalized_absolute_pose(
        xy[sub], xyz[sub], cam_idx[sub].tolist(), rigs, cameras, estimation_options=ransac,
        refinement_options=refine)
    if out is None:
        return None
    T_RW = rigid_to_matrix(out["rig_from_world"])
    err = _reprojection_errors(T_RW, xy, xyz, cam_idx, rigs, cameras)
    mask = err < opts.ransac_max_error_px
    ni = int(mask.sum())
    if ni < opts.min_inliers or ni < opts.min_inlier_ratio * n:
        return None
    return T_RW, ni, float(np.mean(err[mask]))


def _reprojection_errors(T_RW: NDArray[np.float64], xy: NDArray, xyz: NDArray, cam_idx: NDArray, rigs: list,
                         cameras: list) -> NDArray[np.float64]:
    """Pixel distance between ``xy`` and the projection of ``xyz`` (``inf`` behind the camera)."""
    err = np.full(len(xy), np.inf)
    for c in np.unique(cam_idx):
        sel = cam_idx == c
        T_CW = rigid_to_matrix(rigs[c]) @ T_RW
        P = xyz[sel] @ T_CW[:3, :3].T + T_CW[:3, 3]
        proj = cameras[c].img_from_cam(P, check_cheirality=False)
        e = np.linalg.norm(proj - xy[sel], axis=1)
        err[np.flatnonzero(sel)] = np.where(P[:, 2] > 0, e, np.inf)
    return err
