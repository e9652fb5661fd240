"""Replay a finished run directory into rerun (what ``vio play`` does).

Plays whatever the run directory holds (see :mod:`vio.viz.run_dir`): the estimated poses with their
covariance, per-stage timing and track counts, the feature tracks and what the filter did with them, and,
when the input sequence is available (``sequence=`` or ``summary.json``'s ``"sequence"``), its images and
calibration (camera frusta). With a reference the estimate is aligned into the reference frame (so the
reference point cloud, which lives there too, lines up) and the NEES is logged.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import VioError
from vio.progress import Progress
from vio.trajectory import Trajectory
from vio.viz.rerun_log import RunLogger
from vio.viz.run_dir import Comparison, RunData, compare_to_reference, load_run, nearest_index

log = logging.getLogger(__name__)

#: Two timestamps closer than this are the same frame (camera vs IMU clocks, rounding in TUM files).
MATCH_TOL_NS = 1_000_000
#: The reference is shown over the run's time span plus this margin.
REFERENCE_MARGIN_NS = 1_000_000_000


@dataclass
class PlayResult:
    frames: int = 0
    images: int = 0
    estimates: int = 0
    with_tracks: int = 0
    reference: str | None = None
    alignment: str | None = None
    sequence: str | None = None
    notes: list[str] = field(default_factory=list)
    #: the reference that was used (given or the sequence's ground truth), for reports
    reference_trajectory: Trajectory | None = field(default=None, repr=False)


def _open_sequence(path: str | Path | None, notes: list[str]) -> Any:
    if not path:
        return None
    p = Path(path)
    if not p.exists():
        notes.append(f"sequence {p} not found: images not logged")
        return None
    try:
        from vio.io.sequence import open_sequence

        return open_sequence(p)
    except (ImportError, VioError) as e:
        notes.append(f"sequence {p} not opened ({e}): images not logged")
        return None


def _load_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    from vio.errors import InputError
    from vio.files import load_numbers, read_text

    p = Path(path)
    if not p.is_file():
        raise InputError("point cloud file not found", file=p)
    if p.suffix.lower() == ".npy":
        a = np.load(p)
        return a[:, :3], (a[:, 3:6] if a.shape[1] >= 6 else None)
    if p.suffix.lower() in (".txt", ".xyz", ".csv"):
        try:
            a = load_numbers(read_text(p, "point cloud file"), delimiter="," if p.suffix.lower() == ".csv" else None,
                             comments="#", ndmin=2)
        except ValueError as e:
            raise InputError(f"cannot parse the point cloud: {e}", file=p) from None
        return a[:, :3], (a[:, 3:6] if a.shape[1] >= 6 else None)
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(p))
    pts = np.asarray(pc.points)
    if pts.size == 0:
        raise InputError("no points read (expected .ply/.pcd/.npy/.xyz)", file=p)
    cols = np.asarray(pc.colors) if pc.has_colors() else None
    return pts, cols


def _frames_by_time(seq: Any, t0: int, t1: int) -> Iterator[Any]:
    for f in seq.frames():
        if f.t_ns < t0 - MATCH_TOL_NS:
            continue
        if f.t_ns > t1 + MATCH_TOL_NS:
            break
        yield f


def play_run(run_dir: str | Path, *, reference: str | Path | Trajectory | None = None,
             sequence: str | Path | None = None, points: str | Path | None = None, align: str = "posyaw",
             save: str | Path | None = None,
             connect: str | None = None, serve: bool = False, image_every: int = 1, max_frames: int | None = None,
             logger: RunLogger | None = None, progress: bool = True) -> PlayResult:
    """Replay ``run_dir`` into a :class:`RunLogger` (made from ``save``/``connect``/``serve`` unless given;
    a logger passed in is not closed). ``progress``: report it (:class:`vio.progress.Progress`)."""
    from vio.trajectory import attach_covariances, read_trajectory
    from vio.types import CameraTracks, Estimate, FrameTracks

    data: RunData = load_run(run_dir)
    res = PlayResult()
    seq_path = sequence if sequence is not None else data.summary.get("sequence")
    seq = _open_sequence(seq_path, res.notes)
    if seq is not None:
        res.sequence = str(seq_path)
    calib = getattr(seq, "calib", None)

    ref: Trajectory | None = None
    if isinstance(reference, Trajectory):
        ref = reference
    elif reference is not None:
        ref = read_trajectory(reference, duplicates="drop")
    elif seq is not None and getattr(seq, "groundtruth", None) is not None:
        ref = seq.groundtruth
    est = data.trajectory
    if est is not None and data.covariance is not None:
        est = attach_covariances(est, *data.covariance)
    comp: Comparison | None = None
    if ref is not None:
        res.reference = ref.name or "reference"
        res.reference_trajectory = ref
        if est is not None:
            comp = compare_to_reference(est, ref, align)
            if comp is not None:
                est = comp.estimate
                res.alignment = comp.method
            else:
                res.notes.append("estimate and reference could not be associated: shown unaligned")

    if ref is not None:
        # show the reference over the run's span only (a sequence's ground truth may cover much more)
        span = data.frame_times()
        if span.size:
            cut = ref.time_slice(int(span[0]) - REFERENCE_MARGIN_NS, int(span[-1]) + REFERENCE_MARGIN_NS)
            if len(cut) >= 2:
                ref = cut

    own = logger is None
    if logger is None:
        logger = RunLogger(calib, save=save, connect=connect, serve=serve, image_every=image_every)
    try:
        if ref is not None:
            logger.log_reference(ref, name="groundtruth" if reference is None else (ref.name or "reference"),
                                 align="none")
        if points is not None:
            logger.log_point_cloud(*_load_points(points))
        if data.summary:
            cfg = data.summary.get("config")
            preset = cfg.get("preset") if isinstance(cfg, dict) else cfg
            logger.log_text(f"run {data.path} ({', '.join(data.files)})"
                            + (f"; config: {preset}" if isinstance(preset, str) else "")
                            + (f"; status: {data.summary['status']}" if "status" in data.summary else ""))

        times = data.frame_times()
        if times.size == 0:
            res.notes.append("no frames in the run directory")
            return res
        t0, t1 = int(times[0]), int(times[-1])
        frames = _frames_by_time(seq, t0, t1) if seq is not None else iter(())
        pending = next(frames, None)
        seq_times = (np.asarray(seq.frame_times_ns, dtype=np.int64) if seq is not None
                     else np.zeros(0, dtype=np.int64))
        seq_times = seq_times[(seq_times >= t0 - MATCH_TOL_NS) & (seq_times <= t1 + MATCH_TOL_NS)]
        # one entry per frame: run times, plus sequence frames the run has no record of (before initialising)
        extra = [t for t in seq_times.tolist() if nearest_index(times, t, MATCH_TOL_NS) is None]
        all_times = np.unique(np.concatenate([times, np.asarray(extra, dtype=np.int64)]))

        tr_times = np.array(sorted(data.tracks), dtype=np.int64) if data.tracks else np.zeros(0, np.int64)
        st_times = (np.array(sorted(data.feature_status), dtype=np.int64) if data.feature_status
                    else np.zeros(0, np.int64))
        tim = data.timing
        stage_cols = [c for c in (tim or {}) if c.endswith("_s")]
        nees_t = comp.t_ns if comp is not None and comp.nees_pos is not None else np.zeros(0, np.int64)

        total = len(all_times) if max_frames is None else min(len(all_times), max_frames)
        bar = Progress(total, "replaying", "frame", enabled=progress)
        for n, t in enumerate(all_times.tolist()):
            if max_frames is not None and n >= max_frames:
                break
            bar.update(1)
            frame = None
            while pending is not None and pending.t_ns < t - MATCH_TOL_NS:
                pending = next(frames, None)
            if pending is not None and abs(pending.t_ns - t) <= MATCH_TOL_NS:
                frame, pending = pending, next(frames, None)
            tracks = None
            if (i := nearest_index(tr_times, t, MATCH_TOL_NS)) is not None:
                cams = {}
                for k, (ids, uv) in data.tracks[int(tr_times[i])].items():
                    cams[k] = CameraTracks(k, ids, uv, np.full_like(uv, np.nan))
                tracks = FrameTracks(t, cams, n)
                res.with_tracks += 1
            status = None
            if (i := nearest_index(st_times, t, MATCH_TOL_NS)) is not None:
                status = data.feature_status[int(st_times[i])]
            timing = None
            num_tracks = None
            frame_index = n
            if tim is not None and (i := nearest_index(tim["t_ns"], t, MATCH_TOL_NS)) is not None:
                timing = {c: float(tim[c][i]) for c in stage_cols}
                if "num_tracks" in tim:
                    num_tracks = int(tim["num_tracks"][i])
                if "frame" in tim:
                    frame_index = int(tim["frame"][i])
            estimate = None
            if est is not None and (i := nearest_index(est.t_ns, t, MATCH_TOL_NS)) is not None:
                nan3 = np.full(3, np.nan)
                v = est.velocities[i] if est.velocities is not None else nan3
                b = est.biases[i] if est.biases is not None else np.full(6, np.nan)
                cov = est.covariances[i] if est.covariances is not None else None
                estimate = Estimate(t, est.quat_xyzw[i], est.positions_xyz[i], v, b[:3], b[3:], cov)
                res.estimates += 1
            if frame is not None:
                res.images += 1
            logger.log_frame(frame, tracks, estimate, status, timing, t_ns=t, frame_index=frame_index,
                             num_tracks=num_tracks)
            if (i := nearest_index(nees_t, t, MATCH_TOL_NS)) is not None:
                logger.log_truth_at(t, float(comp.nees_pos[i]), float(comp.nees_rot[i]))
            res.frames += 1
        bar.close()
    finally:
        if own:
            logger.close()
    return res
