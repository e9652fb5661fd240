"""``build_reference``: a sequence in, a reference directory out (trajectory, cloud, report, model).

``REF_DIR`` layout::

    trajectory.txt   TUM body (IMU) poses T_GI at the frames' timestamps
    points.ply       sparse cloud after open3d statistical outlier removal + voxel down-sampling
    report.json      images given / registered, reprojection error, track length, points, times,
                     metric_scale, models found, cache use, motion extent, gravity alignment
    sparse/          the chosen COLMAP model (binary: cameras, images, points3D, rigs, frames)
    database.db      pycolmap features and matches (the cache), cache.json its keys
    images/          only when the input's file names cannot be grouped by frame: symbolic links

The world G of the trajectory is the model's world, rotated so that z points up (gravity measured by
the accelerometer at the registered frames) when the sequence has IMU data (``report.json``
``gravity.aligned``). With a stereo rig the model is metric; with one camera it is not
(``metric_scale: false``) and evaluation must align with Sim(3).
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError
from vio.geometry import rotation_to_z
from vio.io.jsonio import json_default
from vio.reference.colmap import (
    CacheState,
    ColmapOptions,
    ImageSet,
    colmap_logging,
    configure_rig,
    consecutive_flow,
    image_set,
    match_pairs,
    prepare_database,
    run_mapping,
)
from vio.reference.errors import (
    DegenerateMotionError,
    DisconnectedModelsError,
    ReferenceError,
    TooFewRegisteredError,
)
from vio.reference.keyframes import KeyframeOptions, select_keyframes
from vio.reference.localize import LocalizeOptions, localize_frames
from vio.reference.pairs import PairOptions, make_pairs
from vio.reference.poses import (
    body_from_camera_pose,
    motion_extent,
    rigid_to_matrix,
    scale_from_baseline,
    stereo_from_extrinsics,
)
from vio.trajectory import Trajectory, write_tum

log = logging.getLogger(__name__)

SCHEMA = "vio.reference/1"
#: below this ratio of translation extent to median scene depth the motion is called degenerate
DEGENERATE_PARALLAX = 0.02
#: median feature displacement [px] between consecutive frames below which a camera is "still"
STILL_FLOW_PX = 2.0


@dataclass
class ReferenceOptions:
    """What to reconstruct and how; defaults suit 752x480 stereo at 20 Hz on 2 cores."""

    every: int = 1                       #: keep every K-th frame
    cameras: list[int] | None = None     #: camera ids (None: every camera of the sequence)
    max_frames: int | None = None        #: at most N frames (after ``every``)
    use_rig: bool = True                 #: stereo as a rig with fixed calibrated baseline (else Sim(3) from baseline)
    keyframes: KeyframeOptions = field(default_factory=KeyframeOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    colmap: ColmapOptions = field(default_factory=ColmapOptions)
    localize: LocalizeOptions = field(default_factory=LocalizeOptions)
    min_registered_ratio: float = 0.5    #: below: TooFewRegisteredError / DisconnectedModelsError
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    voxel_size: float | None = None      #: None: 0.5 % of the cloud's extent; 0: keep every point
    gravity_align: bool = True
    force: bool = False                  #: ignore the feature/match cache
    keep_models: bool = False            #: keep every model mapping found under models/
    progress: bool = True                #: progress with an ETA for every long stage (vio.progress)


@dataclass
class ReferenceResult:
    out_dir: Path
    trajectory: Trajectory
    report: dict
    reconstruction: object               #: the chosen pycolmap.Reconstruction (in G)


@dataclass
class _Input:
    path: Path
    calib: Calibration
    cam_ids: list[int]
    t_ns: NDArray[np.int64]
    paths: dict[int, list[str]]
    imu_t_ns: NDArray[np.int64] | None
    imu_accel: NDArray[np.float64] | None
    frames_total: int
    skipped: int


def select_frames(n: int, every: int = 1, max_frames: int | None = None) -> NDArray[np.int64]:
    """Indices of the frames kept: ``0, K, 2K, ...`` then the first ``max_frames`` of them."""
    if every < 1:
        raise InputError(f"--every must be >= 1, got {every}", field="every")
    if max_frames is not None and max_frames < 2:
        raise InputError(f"--max-frames must be >= 2, got {max_frames}", field="max_frames")
    idx = np.arange(0, n, every, dtype=np.int64)
    return idx[:max_frames] if max_frames is not None else idx


def _read_input(seq_path: Path, opts: ReferenceOptions) -> _Input:
    from vio.io.sequence import open_sequence

    seq = open_sequence(seq_path, cameras=opts.cameras, missing_images="skip")
    cams = list(seq.cam_ids)
    frames = list(seq.frames())
    t_all = np.array([f.t_ns for f in frames], dtype=np.int64)
    sel = select_frames(len(frames), opts.every, opts.max_frames)
    if len(sel) < 2:
        raise InputError(f"a reference needs at least 2 frames, the sequence gives {len(frames)} "
                         f"({len(sel)} after --every {opts.every})", file=seq_path)
    paths = {k: [str(frames[i].paths[k]) for i in sel] for k in cams}
    imu = seq.imu
    has_imu = imu is not None and len(imu) > 0
    return _Input(Path(seq_path), seq.calib, cams, t_all[sel], paths,
                  imu.t_ns if has_imu else None, imu.accel if has_imu else None, len(frames),
                  int(seq.skipped.count) if hasattr(seq, "skipped") else 0)


# ----------------------------------------------------------------------------------------------
# poses of a model
# ----------------------------------------------------------------------------------------------
def _name_index(images: ImageSet) -> dict[str, tuple[int, int]]:
    return {n: (i, k) for k in images.cam_ids for i, n in enumerate(images.names[k])}


def model_frames(rec, images: ImageSet) -> dict[int, dict[int, NDArray[np.float64]]]:
    """``{frame_index: {cam_id: T_CW}}`` of the images registered in ``rec``."""
    where = _name_index(images)
    out: dict[int, dict[int, NDArray[np.float64]]] = {}
    for img in rec.images.values():
        if not img.has_pose or img.name not in where:
            continue
        i, k = where[img.name]
        out.setdefault(i, {})[k] = rigid_to_matrix(img.cam_from_world())
    return out


def body_poses(frames: dict[int, dict[int, NDArray[np.float64]]], T_IC: dict[int, NDArray[np.float64]]
               ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Frame indices and body poses ``T_GI``; each frame uses its lowest-id registered camera."""
    idx = np.array(sorted(frames), dtype=np.int64)
    T = np.empty((len(idx), 4, 4))
    for n, i in enumerate(idx):
        k = min(frames[int(i)])
        T[n] = body_from_camera_pose(frames[int(i)][k], T_IC[k])
    return idx, T


def _median_depth(rec, max_images: int = 30) -> float:
    depths = []
    ids = list(rec.reg_image_ids())
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}   # indexing rec.points3D from Python is slow
    for iid in ids[:: max(1, len(ids) // max_images)]:
        img = rec.images[iid]
        T = rigid_to_matrix(img.cam_from_world())
        pts = [xyz[p.point3D_id] for p in img.points2D if p.has_point3D()]
        if pts:
            P = np.asarray(pts) @ T[:3, :3].T + T[:3, 3]
            depths.append(float(np.median(P[:, 2])))
    return float(np.median(depths)) if depths else float("nan")


def frame_accelerations(t_ns: NDArray[np.int64], positions: NDArray[np.float64], max_gap_s: float = 0.5
                        ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Accelerations ``a_G`` at the frames from second differences of the positions (non-uniform times);
    the mask is False at the ends and where a neighbour is more than ``max_gap_s`` away."""
    t = np.asarray(t_ns, dtype=np.int64)
    p = np.asarray(positions, dtype=float)
    acc = np.zeros_like(p)
    ok = np.zeros(len(t), dtype=bool)
    if len(t) >= 3:
        h0 = (t[1:-1] - t[:-2]) * 1e-9
        h1 = (t[2:] - t[1:-1]) * 1e-9
        v0 = (p[1:-1] - p[:-2]) / h0[:, None]
        v1 = (p[2:] - p[1:-1]) / h1[:, None]
        acc[1:-1] = 2.0 * (v1 - v0) / (h0 + h1)[:, None]
        ok[1:-1] = (h0 > 0) & (h1 > 0) & (h0 <= max_gap_s) & (h1 <= max_gap_s)
    return acc, ok


def gravity_up(T_GI: NDArray[np.float64], t_ns: NDArray[np.int64], imu_t_ns: NDArray[np.int64],
               imu_accel: NDArray[np.float64], time_offset_s: float = 0.0, window_s: float = 0.05,
               metric: bool = False) -> tuple[NDArray[np.float64], float, int]:
    """The up direction in G from the accelerometer.

    ``a_m = R_IG (a_G - g_G)``, so ``R_GI a_m - a_G = -g_G`` points up. ``a_m`` is the mean specific force
    within ``±window_s/2`` of each frame (``t_imu = t_cam + offset``). With a ``metric`` model ``a_G`` comes
    from the positions (:func:`frame_accelerations`, interior frames only); otherwise it is taken as zero
    (motion averages out over the frames, gravity does not). Returns ``(up_G, spread_deg, frames)`` with
    ``spread_deg`` the median angle between single frames' estimates and the mean.
    """
    half = int(window_s * 0.5e9)
    off = int(round(time_offset_s * 1e9))
    acc, ok = frame_accelerations(t_ns, T_GI[:, :3, 3])
    use_acc = metric and np.count_nonzero(ok) >= 1
    vs = []
    for k, (T, t) in enumerate(zip(T_GI, t_ns)):
        if use_acc and not ok[k]:
            continue
        a, b = np.searchsorted(imu_t_ns, [t + off - half, t + off + half])
        if b > a:
            vs.append(T[:3, :3] @ imu_accel[a:b].mean(axis=0) - (acc[k] if use_acc else 0.0))
    if not vs:
        return np.array([np.nan] * 3), float("nan"), 0
    V = np.asarray(vs)
    m = V.mean(axis=0)
    up = m / np.linalg.norm(m)
    ang = np.degrees(np.arccos(np.clip((V / np.linalg.norm(V, axis=1, keepdims=True)) @ up, -1, 1)))
    return up, float(np.median(ang)), len(vs)


# ----------------------------------------------------------------------------------------------
def _write_report(out_dir: Path, report: dict) -> None:
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=json_default) + "\n")


def _fail(out_dir: Path, report: dict, err: ReferenceError, t_start: float) -> ReferenceError:
    report["status"] = "failed"
    report["error"] = str(err)
    report["time_s"]["total"] = time.perf_counter() - t_start
    err.report = report
    _write_report(out_dir, report)
    return err


def build_reference(seq_path: str | Path, out_dir: str | Path, options: ReferenceOptions | None = None
                    ) -> ReferenceResult:
    """Reconstruct ``seq_path`` with pycolmap and write the reference directory ``out_dir``.

    Raises :class:`~vio.reference.errors.TooFewRegisteredError`, :class:`DisconnectedModelsError` or
    :class:`DegenerateMotionError` (after writing ``report.json`` with what was built), or
    :class:`vio.errors.InputError` for unreadable input. COLMAP's own log follows the level of the
    ``vio.reference.colmap`` logger (:func:`vio.reference.colmap.colmap_logging`).
    """
    with colmap_logging():
        return _build(seq_path, out_dir, options)


def _build(seq_path: str | Path, out_dir: str | Path, options: ReferenceOptions | None) -> ReferenceResult:
    import pycolmap

    opts = options or ReferenceOptions()
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    inp = _read_input(Path(seq_path), opts)
    cams = inp.cam_ids
    n = len(inp.t_ns)
    stereo = len(cams) > 1
    rig = stereo and opts.use_rig
    report: dict = {
        "schema": SCHEMA, "status": "running", "error": None, "sequence": str(inp.path),
        "cameras": [f"cam{k}" for k in cams], "every": opts.every, "max_frames": opts.max_frames,
        "frames_in_sequence": inp.frames_total, "frames_skipped_by_reader": inp.skipped,
        "frames_given": n, "images_given": n * len(cams),
        "rig": "stereo rig, fixed calibrated sensor_from_rig" if rig else (
            "independent cameras, scale from the stereo baseline" if stereo else "monocular"),
        "metric_scale": False, "time_s": {}, "pycolmap": pycolmap.__version__,
        "options": {"use_rig": opts.use_rig, "keyframes": asdict(opts.keyframes), "pairs": asdict(opts.pairs),
                    "colmap": asdict(opts.colmap), "localize": asdict(opts.localize),
                    "min_registered_ratio": opts.min_registered_ratio, "voxel_size": opts.voxel_size},
    }
    log.info("reference of %s: %d frames x %d cameras (every %d of %d)", inp.path, n, len(cams), opts.every,
             inp.frames_total)

    # -- keyframes, features, pairs, matches -----------------------------------------------------
    with _stage(report, "keyframes"):
        kf = select_keyframes(inp.paths[cams[0]], opts.keyframes, progress=opts.progress)
    report["keyframes"] = {"count": len(kf), "of_frames": n}
    images = image_set({k: [inp.paths[k][i] for i in kf] for k in cams}, inp.t_ns[kf], out / "images")
    with _stage(report, "extraction"):
        db_path, cache = prepare_database(out, images, inp.calib.cameras, opts.colmap, force=opts.force,
                                          progress=opts.progress)
    configure_rig(db_path, images, inp.calib.cameras, inp.calib.T_IC, rig)
    with _stage(report, "retrieval"):
        loops = loop_candidates(db_path, images.names[cams[0]], opts.pairs)
    idx_pairs = make_pairs(len(kf), cams, opts.pairs, loops)
    name_pairs = [(images.names[ka][ia], images.names[kb][ib]) for (ia, ka), (ib, kb) in idx_pairs]
    with _stage(report, "matching"):
        match_pairs(db_path, out, name_pairs, opts.colmap, cache, progress=opts.progress)
    report["pairs"] = len(name_pairs)
    report["loop_pairs"] = len(loops)

    # -- mapping of the keyframes ------------------------------------------------------------------
    work = out / "models"
    if work.exists():
        shutil.rmtree(work)
    with _stage(report, "mapping"):
        recs = run_mapping(db_path, images, work, opts.colmap, stereo_rig=rig, progress=opts.progress)
    report["cache"] = _cache_dict(cache)
    if not keep_dir(opts) and work.exists():
        shutil.rmtree(work)
    rec, frames = _choose_model(recs, images, kf, db_path, cams, rig, opts, report, out, t_start)

    # -- scale ---------------------------------------------------------------------------------
    frames = _scale(rec, frames, images, kf, inp, rig, report)

    # -- the frames between keyframes ------------------------------------------------------------
    with _stage(report, "localization"):
        frames = _localize(rec, frames, images, kf, inp, opts, report)
    report["frames_registered"] = len(frames)
    report["images_registered"] = int(sum(len(v) for v in frames.values()))
    report["registered_ratio"] = len(frames) / n
    if len(frames) < opts.min_registered_ratio * n:
        raise _fail(out, report, TooFewRegisteredError(len(frames), n, opts.min_registered_ratio), t_start)

    # -- gravity ---------------------------------------------------------------------------------
    idx, T_GI = body_poses(frames, inp.calib.T_IC)
    gravity: dict = {"aligned": False}
    if opts.gravity_align and inp.imu_t_ns is not None:
        up, spread_deg, used = gravity_up(T_GI, inp.t_ns[idx], inp.imu_t_ns, inp.imu_accel,
                                          inp.calib.time_offset_s, metric=bool(report["metric_scale"]))
        if used >= 1 and np.all(np.isfinite(up)):
            R = rotation_to_z(up)
            rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R), np.zeros(3)))
            frames = rotate_world(frames, R)
            idx, T_GI = body_poses(frames, inp.calib.T_IC)
            gravity = {"aligned": True, "tilt_corrected_deg": float(np.degrees(np.arccos(np.clip(up[2], -1, 1)))),
                       "spread_deg": spread_deg, "frames": used,
                       "motion_compensated": bool(report["metric_scale"]) and used > 0}
    report["gravity"] = gravity

    # -- motion --------------------------------------------------------------------------------
    dist, rot_deg = motion_extent(T_GI)
    depth = _median_depth(rec)
    ratio = dist / depth if depth > 0 else float("nan")
    degenerate = bool(np.isfinite(ratio) and ratio < DEGENERATE_PARALLAX)
    report["motion"] = {"translation_extent": dist, "rotation_extent_deg": rot_deg, "median_depth": depth,
                        "parallax_ratio": ratio, "degenerate": degenerate,
                        "units": "m" if report["metric_scale"] else "model units"}
    if degenerate:
        log.warning("degenerate motion: the body moves %.4f %s against a median scene depth of %.3f (%.2f %%)%s",
                    dist, report["motion"]["units"], depth, 100 * ratio,
                    "; the stereo rig still fixes the poses" if stereo else "; a monocular model is unreliable")

    with _stage(report, "output"):
        traj = _write_outputs(out, rec, inp.t_ns[idx], T_GI, opts, report)
    total = time.perf_counter() - t_start
    report["time_s"]["total"] = total
    report["time_s"]["per_image"] = total / max(1, n * len(cams))
    # CPU time of every thread: on a busy machine this, not the wall time, says what a run costs
    report["time_s"]["cpu_total"] = time.process_time() - cpu_start
    report["time_s"]["cpu_per_image"] = report["time_s"]["cpu_total"] / max(1, n * len(cams))
    report.setdefault("cpu_s", {})["total"] = report["time_s"]["cpu_total"]
    report["status"] = "ok"
    _write_report(out, report)
    log.info("reference: %d/%d frames registered (%d keyframes), %.3f px reprojection error, %d points, %.1f s",
             len(frames), n, len(kf), report["mean_reprojection_error_px"], report["points"], total)
    return ReferenceResult(out, traj, report, rec)


@contextlib.contextmanager
def _stage(report: dict, name: str):
    """Wall time into ``report["time_s"][name]`` and process CPU time (every thread) into ``report["cpu_s"]``."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        report["time_s"][name] = time.perf_counter() - t0
        report.setdefault("cpu_s", {})[name] = time.process_time() - c0


def _choose_model(recs: dict, images: ImageSet, kf: NDArray[np.int64], db_path: Path, cams: list[int], rig: bool,
                  opts: ReferenceOptions, report: dict, out: Path, t_start: float):
    """The largest model and its registered keyframes ``{frame_index: {cam: T_CW}}``, or a failure."""
    nk = len(kf)
    per_model = {i: keyframe_poses(r, images, kf) for i, r in recs.items()}
    sizes = sorted(((len(f), i) for i, f in per_model.items()), reverse=True)
    report["models_found"] = len(recs)
    report["model_sizes_frames"] = [s for s, _ in sizes]
    flow, flow_pairs, configs = consecutive_flow(db_path, images.names[cams[0]])
    report["consecutive_flow_px"] = {"median": flow, "pairs": flow_pairs, "configurations": configs}
    if not sizes or sizes[0][0] == 0:
        report.update(frames_registered=0, images_registered=0, registered_ratio=0.0)
        homography = configs.get("PLANAR_OR_PANORAMIC", 0) + configs.get("PANORAMIC", 0)
        if flow_pairs > 0 and not rig and (flow < STILL_FLOW_PX or homography > flow_pairs / 2):
            why = ("the camera is (almost) still" if flow < STILL_FLOW_PX else
                   f"{homography} of {flow_pairs} consecutive pairs are related by a homography (nearly pure "
                   f"rotation, or too little translation for the scene depth)")
            raise _fail(out, report, DegenerateMotionError(
                flow, flow_pairs, f"no model could be initialised: {why}"), t_start)
        raise _fail(out, report, TooFewRegisteredError(0, report["frames_given"], opts.min_registered_ratio,
                                                        hint="no model could be built"), t_start)
    best = sizes[0][1]
    rec = recs[best]
    frames = per_model[best]
    report["model_chosen"] = int(best)
    report["keyframes"]["registered"] = len(frames)
    report["frames_registered"] = len(frames)
    report["images_registered"] = int(sum(len(v) for v in frames.values()))
    report["registered_ratio"] = len(frames) / nk
    report["mean_reprojection_error_px"] = float(rec.compute_mean_reprojection_error())
    report["mean_track_length"] = float(rec.compute_mean_track_length())
    report["points"] = int(rec.num_points3D())
    if len(frames) < opts.min_registered_ratio * nk:
        err: ReferenceError
        if len(sizes) > 1:
            err = DisconnectedModelsError([s for s, _ in sizes], nk, opts.min_registered_ratio)
        else:
            err = TooFewRegisteredError(len(frames), nk, opts.min_registered_ratio,
                                        hint="counted over the keyframes, against which the other frames would "
                                             "be localised" if nk < report["frames_given"] else "")
        raise _fail(out, report, err, t_start)
    if len(sizes) > 1:
        log.warning("%d models found (keyframes: %s); keeping the largest", len(sizes), report["model_sizes_frames"])
    return rec, frames


def _scale(rec, frames: dict, images: ImageSet, kf: NDArray[np.int64], inp: _Input, rig: bool, report: dict
           ) -> dict:
    """Metric scale: fixed by the rig, or measured from the stereo baseline and applied to ``rec``."""
    import pycolmap

    cams = inp.cam_ids
    stereo = len(cams) > 1
    both = sorted(i for i, f in frames.items() if all(k in f for k in cams[:2])) if stereo else []
    baseline: dict = {}
    if stereo:
        b = float(np.linalg.norm(stereo_from_extrinsics(inp.calib.T_IC[cams[0]], inp.calib.T_IC[cams[1]])[:3, 3]))
        baseline = {"calibrated_m": b, "pairs": len(both)}
        if both:
            s, spread, _ = scale_from_baseline([frames[i][cams[0]] for i in both],
                                               [frames[i][cams[1]] for i in both], b)
            baseline.update(model_scale=s, spread=spread)
            if not rig:
                rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(), np.zeros(3)))
                frames = keyframe_poses(rec, images, kf)
                baseline["scale_applied"] = s
            report["metric_scale"] = True
        report["scale_source"] = ("rig" if rig else "stereo baseline (Sim(3) applied)") if both else "none"
    else:
        report["scale_source"] = "none (monocular)"
    report["baseline"] = baseline
    return frames


def _localize(rec, frames: dict, images: ImageSet, kf: NDArray[np.int64], inp: _Input, opts: ReferenceOptions,
              report: dict) -> dict:
    """Add the frames between keyframes, localised against ``rec`` (:mod:`vio.reference.localize`)."""
    cams = inp.cam_ids
    T_IC = inp.calib.T_IC
    rigs = {k: stereo_from_extrinsics(T_IC[cams[0]], T_IC[k]) for k in cams}
    if len(kf) == len(inp.t_ns):
        report["localized"] = {"frames": 0, "failed": 0}
        return frames
    loc = localize_frames(rec, images.names, kf, inp.paths, rigs, opts.localize, progress=opts.progress)
    out = dict(frames)
    for f, T_RW in loc.poses.items():
        out[f] = {k: rigs[k] @ T_RW for k in cams}
    inl = np.array(list(loc.inliers.values()), dtype=float)
    err = np.array(list(loc.reproj_px.values()), dtype=float)
    report["localized"] = {
        "frames": len(loc.poses), "failed": len(loc.failed),
        "median_inliers": float(np.median(inl)) if len(inl) else None,
        "mean_reprojection_error_px": float(np.mean(err)) if len(err) else None,
        "max_reprojection_error_px": float(np.max(err)) if len(err) else None}
    return dict(sorted(out.items()))


def keyframe_poses(rec, images: ImageSet, kf: NDArray[np.int64]) -> dict[int, dict[int, NDArray[np.float64]]]:
    """:func:`model_frames` keyed by frame index (``kf[j]`` for keyframe ``j``)."""
    return {int(kf[j]): v for j, v in model_frames(rec, images).items()}


def rotate_world(frames: dict[int, dict[int, NDArray[np.float64]]], R: NDArray[np.float64]
                 ) -> dict[int, dict[int, NDArray[np.float64]]]:
    """``T_CW`` of every camera after the world is rotated by ``R`` (``p_W' = R p_W``)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float).T
    return {i: {k: T_CW @ T for k, T_CW in v.items()} for i, v in frames.items()}


def loop_candidates(db_path: Path, names: list[str], opts: PairOptions) -> list[tuple[int, int]]:
    """Loop-closing image pairs (indices into ``names``) by bag-of-words retrieval on their descriptors."""
    if opts.retrieval <= 0 or len(names) < 3:
        return []
    import pycolmap

    from vio.reference.retrieval import bow_vectors, retrieval_pairs

    with pycolmap.Database.open(db_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        desc = [np.asarray(db.read_descriptors(ids[nm]).data) for nm in names]
    V = bow_vectors(desc, seed=0)
    return retrieval_pairs(V, opts.retrieval, opts.loop_min_gap or opts.overlap + 1)


def _write_outputs(out: Path, rec, t_ns: NDArray[np.int64], T_GI: NDArray[np.float64], opts: ReferenceOptions,
                   report: dict) -> Trajectory:
    traj = Trajectory.from_transforms(t_ns, T_GI, name="reference")
    write_tum(traj, out / "trajectory.txt")
    sparse = out / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir()
    rec.write(sparse)
    from vio.reference.cloud import clean_cloud, reconstruction_points, write_cloud

    xyz, rgb, _ = reconstruction_points(rec)
    pcd, cloud = clean_cloud(xyz, rgb, nb_neighbors=opts.outlier_neighbors, std_ratio=opts.outlier_std_ratio,
                             voxel_size=opts.voxel_size)
    write_cloud(pcd, out / "points.ply")
    report["cloud"] = cloud
    return traj


def keep_dir(opts: ReferenceOptions) -> bool:
    return opts.keep_models


def _cache_dict(c: CacheState) -> dict:
    return {"extraction": c.extraction, "extracted_images": c.extracted_images, "reused_images": c.reused_images,
            "matching": c.matching, "matched_pairs": c.matched_pairs, "reused_pairs": c.reused_pairs}
