"""A whole sequence through the pipeline: the sequence's stream -> :class:`Pipeline` -> :class:`RunWriter`.

:func:`run` opens the sequence (a path or an opened :class:`vio.io.sequence.Sequence`), picks the cameras,
reads external tracks and aiding data when given, feeds the stream (IMU, frames and, in arrival order, the
aiding measurements) to the pipeline, and writes the run directory frame by frame (``vio.io.run_writer``).
``summary.json`` says how the run ended: ``finished``, ``interrupted`` (Ctrl-C), ``failed`` (an error, a full
disk: ``error`` says which) or ``not_initialised`` (the filter never started: ``error`` says why).
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import time
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vio.calib import Calibration
from vio.config import VioConfig, load_config
from vio.errors import InputError, OutputError, VioError
from vio.io.run_writer import RunWriter
from vio.progress import Progress
from vio.types import CameraFrame, Estimate, FrameChange, FrameTracks, ImuSample, estimates_trajectory

from .stream import FrameResult, Pipeline

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    out_dir: Path | None
    summary: dict[str, Any]
    estimates: list[Estimate] = field(default_factory=list)

    def trajectory(self):
        """The per-frame estimates as a :class:`vio.trajectory.Trajectory`."""
        return estimates_trajectory(self.estimates)


def run(sequence: Any, config: VioConfig | str | Path | None = None, out_dir: str | Path | None = None, *,
        force: bool = False, tracks_file: str | Path | None = None, tracks_normalized: bool = False,
        rerun: Any = None, keep_estimates: bool = True) -> RunResult:
    """Run vio on a sequence (path or opened Sequence); write ``out_dir`` if given.

    ``rerun``: a :class:`vio.viz.rerun_log.RunLogger` (or None). ``tracks_file``: use these tracks
    (external track format) instead of the front end. Without ``out_dir`` an error raises; with it the run
    ends with ``summary.json`` saying why (``RunResult.summary["status"]``, ``["error"]``).
    """
    from threadpoolctl import threadpool_limits

    # The filter's matrices are small (<= ~100x100): a BLAS thread pool only adds overhead, and on a
    # busy machine a lot of it (a 3000x67 QR took 1.5 s instead of 20 ms with the default pool).
    with threadpool_limits(limits=1, user_api="blas"):
        cfg = config if isinstance(config, VioConfig) else load_config(config)
        seq = _open(sequence, cfg)
        return _SequenceRun(seq, cfg, out_dir, force=force, tracks_file=tracks_file,
                            tracks_normalized=tracks_normalized, rerun=rerun, keep_estimates=keep_estimates).execute()


def _open(sequence: Any, cfg: VioConfig):
    if hasattr(sequence, "events"):
        return sequence
    from vio.io.sequence import open_sequence

    return open_sequence(sequence, cameras=[0] if cfg.pipeline.cameras == "mono" else None)


class _SequenceRun:
    """One run: the stream, the pipeline, the writer and the figures of ``summary.json``."""

    def __init__(self, seq: Any, cfg: VioConfig, out_dir: str | Path | None, *, force: bool,
                 tracks_file: str | Path | None, tracks_normalized: bool, rerun: Any, keep_estimates: bool) -> None:
        self.seq, self.opts = seq, cfg.pipeline
        self.calib = select_calibration(seq, cfg.pipeline.cameras)
        tracks = None
        if tracks_file is not None:
            from vio.io.tracks import read_tracks

            tracks = read_tracks(tracks_file, self.calib, normalized=tracks_normalized)
        self.pipe = Pipeline(self.calib, cfg, tracks_source=tracks, aiding=_read_aiding(seq, cfg))
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.writer = RunWriter(out_dir, force=force, save_tracks=self.opts.save_tracks,
                                keep_poses=self.pipe.aiding is not None) if out_dir is not None else None
        self.rerun, self.keep_estimates = rerun, keep_estimates
        self.estimates: list[Estimate] = []
        self.with_estimate = 0
        self.frame_times: list[float] = []
        self.tracks_per_frame: list[int] = []
        self.t_first: int | None = None
        self.t_last: int | None = None
        self._imu_rate_pending: list[int] = []
        t = seq.frame_times_ns
        self.t_start = (int(t[0]) if len(t) else 0) + int(self.opts.start_s * 1e9)
        self.t_stop = self.t_start + int(self.opts.duration_s * 1e9) if self.opts.duration_s > 0 else None
        self.frames_total = int(np.sum((t >= self.t_start) & ((t <= self.t_stop) if self.t_stop is not None else True)))

    # ------------------------------------------------------------------------------------------
    def execute(self) -> RunResult:
        summary = self._start_summary()
        status, error = "finished", None
        wall0 = time.perf_counter()
        progress = Progress(self.frames_total, "vio run", "frame", enabled=self.opts.progress)
        stream = self._stream()
        try:
            if self.writer:
                self.writer.write_summary(summary)
            for item in stream:
                self._feed(item, progress, wall0)
            ev = self.pipe.finish()
            if ev is not None:
                status, error = "not_initialised", ev.message
        except KeyboardInterrupt:
            status, error = "interrupted", "interrupted by the user"
            log.warning("interrupted after %d frames; the run directory keeps what was done", len(self.frame_times))
        except OutputError as e:
            status, error = "failed", str(e)
            log.error("%s; the run stops (the run directory keeps the %d frames written before)", e,
                      len(self.frame_times))
        except VioError as e:
            status, error = "failed", str(e)
            if self.writer is None:
                raise
            log.error("%s", e)
        finally:
            stream.close()
            progress.close()
            summary.update(self._end_summary(status, error, time.perf_counter() - wall0))
            if self.writer:
                self._close_writer(summary)
        if status == "interrupted":
            raise KeyboardInterrupt
        return RunResult(self.out_dir, summary, self.estimates)

    def _stream(self) -> Iterator[tuple[Any, FrameTracks | None, float]]:
        """The sequence's events in the run's window, with the aiding measurements in arrival order, as
        ``(item, tracks, tracking_s)`` (tracks None: the pipeline makes them). When the front end runs, the images
        are read and decoded ``pipeline.prefetch`` frames ahead in a thread (:class:`vio.io.prefetch.Prefetcher`:
        decoding releases the GIL; frames with a corrupt image are skipped there, by the reader's policy) and,
        with two cores or more, the frames are tracked in another thread, two frames ahead
        (:meth:`Pipeline.track_ahead`: the same tracks)."""
        lead = imu_lead_ns(self.calib, self.pipe.config.backend)
        decode = self.pipe.uses_images and self.opts.prefetch > 0
        events = _events_window(self.seq, self.t_start, self.t_stop, lead, decode=decode)
        if decode:
            from vio.io.prefetch import Prefetcher

            events = Prefetcher(events, depth=self.opts.prefetch, batch_until=_is_frame)
        with closing(events):
            if decode and _cores() >= 2:
                with closing(self.pipe.track_ahead(self._with_aiding(events))) as tracked:
                    yield from tracked
            else:
                for item in self._with_aiding(events):
                    yield item, None, 0.0

    def _with_aiding(self, events: Iterator[Any]) -> Iterator[Any]:
        if self.pipe.aiding is None:
            yield from events
            return
        from vio.io.aiding import by_arrival

        d = self.pipe.aiding
        queue = by_arrival(d.fixes, d.ranges)
        log.info("aiding: %d position fixes, %d ranges (%d anchors)", len(d.fixes), len(d.ranges), len(d.anchors))
        k = 0
        for item in events:
            # aiding measurements reach the filter once the stream time passes their arrival time
            while k < len(queue) and queue[k].arrival <= item.t_ns:
                yield queue[k]
                k += 1
            yield item

    def _feed(self, entry: tuple[Any, FrameTracks | None, float], progress: Progress, wall0: float) -> None:
        item, tracks, tracking_s = entry
        if isinstance(item, ImuSample):
            self.pipe.feed_imu(item)
            if self.writer and self.opts.imu_rate_output and self.t_last is not None:
                self._imu_rate_pending.append(item.t_ns)
            return
        if not isinstance(item, CameraFrame):
            self.pipe.feed_aiding(item)
            return
        if self._imu_rate_pending:
            self.writer.write_imu_rate(self.pipe.predict_many(self._imu_rate_pending))
            self._imu_rate_pending.clear()
        r = self.pipe.feed_frame(item, tracks, tracking_s)
        self._record(item, r)
        if self.frame_times and len(self.frame_times) % 10 == 0:
            seq_s = (self.t_last - self.t_first) * 1e-9
            progress.update(1, f"{seq_s / (time.perf_counter() - wall0):.2f}x real time")
        else:
            progress.update(1)

    def _record(self, frame: CameraFrame, r: FrameResult) -> None:
        """Write, keep and show one frame's result (the poses given before it first moved by its frame changes);
        a frame the writer could not write is not counted."""
        for change in r.frame_changes:
            if self.writer:
                self.writer.apply_frame_change(change)
            self.estimates = moved_estimates(self.estimates, change)
        if self.writer:
            self.writer.write_frame(r.t_ns, r.frame_index, r.tracks, r.estimate, r.feature_status, r.timing)
            self.writer.write_events(self.pipe.events)
            cal = self.pipe.calibration_estimate() if r.estimate is not None else None
            if cal is not None:
                self.writer.write_calibration(r.t_ns, cal)
        self.t_first = r.t_ns if self.t_first is None else self.t_first
        self.t_last = r.t_ns
        self.frame_times.append(r.timing["total_s"])
        self.tracks_per_frame.append(r.tracks.num_features)
        if r.estimate is not None:
            self.with_estimate += 1
            if self.keep_estimates:
                self.estimates.append(r.estimate)
        if self.rerun is not None and self.rerun.enabled:
            self.rerun.log_frame(frame, r.tracks, r.estimate, r.feature_status, r.timing,
                                 noise=self.pipe.noise_estimate() if r.estimate is not None else None)
            lms = self.pipe.landmarks() if r.estimate is not None else None
            if lms is not None:
                self.rerun.log_landmarks(*lms)

    # -- summary.json ---------------------------------------------------------------------------
    def _start_summary(self) -> dict[str, Any]:
        path = Path(self.seq.path)
        return {"status": "running", "sequence": str(path), "cameras": self.calib.cam_ids,
                "config": self.pipe.config.to_dict(), "versions": package_versions(),
                "input_fingerprint": input_fingerprint(path), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}

    def _end_summary(self, status: str, error: str | None, wall: float) -> dict[str, Any]:
        pipe = self.pipe
        duration = (self.t_last - self.t_first) * 1e-9 if self.t_first is not None else 0.0
        ft = np.array(self.frame_times) if self.frame_times else np.zeros(1)
        skipped = getattr(self.seq, "skipped", None)
        out = {
            "status": status, "error": error, "frames": len(self.frame_times),
            "frames_with_estimate": self.with_estimate,
            "duration_s": duration, "wall_time_s": wall, "real_time_factor": duration / wall if wall > 0 else None,
            "frame_time_median_ms": float(np.median(ft) * 1e3), "frame_time_p95_ms": float(np.percentile(ft, 95) * 1e3),
            "tracks_per_frame_mean": float(np.mean(self.tracks_per_frame)) if self.tracks_per_frame else 0.0,
            "initialised_at_s": (pipe.initialised_at_ns - self.t_first) * 1e-9
            if pipe.initialised_at_ns is not None and self.t_first is not None else None,
            "resets": pipe.resets,
            "events": [{"t_ns": e.t_ns, "kind": e.kind, "message": e.message} for e in pipe.events],
            "skipped_frames": skipped.as_dict() if hasattr(skipped, "as_dict") else skipped,
            **pipe.summary(),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        cal = pipe.calibration_estimate()
        if cal is not None:
            out["calibration_estimate"] = cal
        return out

    def _close_writer(self, summary: dict[str, Any]) -> None:
        """The end of the run directory: the estimated calibration, the last events, the final summary. A write
        that fails now still leaves a summary that says so, when there is room for it."""
        w = self.writer
        try:
            if summary.get("calibration_estimate") is not None:
                w.write_calibration_yaml(self.calib, summary["calibration_estimate"])
            w.write_events(self.pipe.events)
        except OutputError as e:
            log.error("%s", e)
            if summary["status"] != "failed":
                summary.update(status="failed", error=str(e))
        try:
            w.write_summary(summary, final=True)
        except OutputError as e:
            log.error("%s", e)
        finally:
            w.close()


def moved_estimates(estimates: list[Estimate], change: FrameChange) -> list[Estimate]:
    """``estimates`` with those ``change`` applies to moved into its new frame (:meth:`FrameChange.apply`)."""
    if not estimates:
        return estimates
    moved = change.apply(estimates_trajectory(estimates, velocities=True, nan_covariances=True))
    out = []
    for k, e in enumerate(estimates):
        cov = None if e.cov_pose is None else moved.covariances[k]
        out.append(replace(e, p_IinG=moved.positions_xyz[k], quat_xyzw=moved.quat_xyzw[k],
                           v_IinG=moved.velocities[k], cov_pose=cov))
    return out


# ----------------------------------------------------------------------------------------------
def _read_aiding(seq: Any, cfg: VioConfig):
    """The sequence folder's aiding data (``mav0/gnss0``, ``mav0/uwb0``) when it has any and aiding is on."""
    path = Path(seq.path)
    if not cfg.pipeline.use_aiding or not path.is_dir():
        return None
    from vio.io.aiding import read_aiding

    aiding = read_aiding(path)
    return aiding if aiding.fixes or aiding.ranges else None


def select_calibration(seq, mode: str) -> Calibration:
    """The cameras to use: ``mode`` is a PipelineOptions.cameras value (auto, mono, stereo)."""
    calib: Calibration = seq.calib
    if mode == "mono" or (mode == "auto" and not calib.is_stereo):
        return calib.mono(calib.cam_ids[0])
    if mode == "stereo" and not calib.is_stereo:
        raise InputError("stereo requested, but the sequence has only one camera", file=seq.path)
    return calib


def imu_lead_ns(calib: Calibration, backend: Any) -> int:
    """How far past a frame's stamp the IMU must be given before the frame: the camera-IMU time offset
    when positive (``t_imu = t_cam + t_d``), plus 3σ of its prior when the filter estimates it."""
    lead = max(float(calib.time_offset_s), 0.0)
    if backend.calib.time_offset:
        lead = max(float(calib.time_offset_s), 0.0) + 3.0 * float(backend.calib.sigma_time_offset)
    return int(round(lead * 1e9))


def _is_frame(item: Any) -> bool:
    return isinstance(item, CameraFrame)


def _cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _events_window(seq, t_start: int, t_stop: int | None, lead_ns: int = 0, decode: bool = False
                   ) -> Iterator[ImuSample | CameraFrame]:
    """The sequence's time-ordered stream limited to [t_start - 1 s of IMU, t_stop]; frames are delayed until
    the IMU reaches ``t_frame + lead_ns`` (see :func:`imu_lead_ns`); ``decode``: frames come with their images."""
    imu_from = t_start - 1_000_000_000
    events = seq.events(decode=decode, lead_ns=lead_ns)
    for item in events:
        t = item.t_ns
        if t_stop is not None and t > t_stop and not isinstance(item, ImuSample):
            break
        if t_stop is not None and t > t_stop + lead_ns:
            break
        if isinstance(item, ImuSample):
            if t >= imu_from:
                yield item
        elif t >= t_start:
            yield item


def package_versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("vio", "numpy", "scipy", "opencv-python-headless", "pycolmap", "open3d", "rerun-sdk"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "not installed"
    return out


def input_fingerprint(path: Path) -> dict[str, Any]:
    """SHA-256 over the sequence's index and calibration files (not the images: they are listed by
    name and time in the index), or over the first 16 MiB and size of a bag."""
    h = hashlib.sha256()
    files: list[Path] = []
    if path.is_dir():
        root = path / "mav0" if (path / "mav0").is_dir() else path
        files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in (".csv", ".yaml", ".txt"))
        for p in files:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    elif path.is_file():
        files = [path]
        with open(path, "rb") as fh:
            h.update(fh.read(16 << 20))
        h.update(str(path.stat().st_size).encode())
    return {"sha256": h.hexdigest(), "files": len(files), "path": str(path)}
