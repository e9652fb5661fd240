"""What the sequence readers share: the :class:`Sequence` base class, IMU checks, stereo matching, skip reports.

The readers, :class:`vio.io.asl.AslSequence` and :class:`vio.io.bag.BagSequence`, derive from :class:`Sequence`;
:func:`vio.io.sequence.open_sequence` picks one. Every sequence holds all IMU samples in memory (they are small)
and streams camera frames: a :class:`vio.types.CameraFrame` carries ``loaders`` that decode its images on first
use, so memory stays flat.

Policies (see docs/io.md):

* frames hold every requested camera; stereo images are matched on equal timestamps (or within
  ``stereo_tolerance_ns``); the unmatched ones are counted in ``unmatched`` and :meth:`Sequence.info`;
* a listed image that is missing raises :class:`InputError` at open (``missing_images="skip"``, the CLI's
  ``--missing-images skip``, skips the frame);
* a truncated or undecodable image, or one whose size is not the calibration's (the first image of each camera
  must match, or the sequence does not open): the frame is skipped, counted in ``skipped`` and logged (a
  warning for each of the first :data:`SKIP_WARNINGS`, then one line saying the rest are only counted);
  with lazy loading (the default) the cheap integrity check (file header and trailer) runs while streaming,
  and a decoder failure found later by a loader raises :class:`vio.io.images.CorruptImageError`
  (an :class:`InputError`) and is counted too; ``frames(decode=True)`` decodes while streaming and skips those;
* IMU gaps longer than ``GAP_FACTOR`` x the nominal (median) period are logged and listed in ``info()``;
  ``max_imu_gap_s`` turns a longer gap into an :class:`InputError`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError
from vio.io.images import CorruptImageError
from vio.trajectory import Trajectory
from vio.types import CameraFrame, ImuData, ImuSample

log = logging.getLogger(__name__)

#: An IMU gap longer than this many nominal periods is reported.
GAP_FACTOR = 5.0

#: Skipped frames logged one by one; later ones are counted (``skipped``, ``info()``, the run summary).
SKIP_WARNINGS = 10


@dataclass
class SkippedFrame:
    t_ns: int
    cam_id: int
    path: str
    reason: str


@dataclass
class SkipReport:
    """Frames skipped while streaming (corrupt or missing images), in the order they were met."""

    frames: list[SkippedFrame] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def add(self, t_ns: int, cam_id: int, path: str, reason: str) -> None:
        if any(f.t_ns == t_ns and f.cam_id == cam_id for f in self.frames[-4:]):
            return
        self.frames.append(SkippedFrame(int(t_ns), int(cam_id), str(path), reason))
        if self.count <= SKIP_WARNINGS:
            log.warning("skipping frame t=%d ns (cam%d): %s: %s", t_ns, cam_id, path, reason)
        if self.count == SKIP_WARNINGS:
            log.warning("%d frames skipped; further skipped frames are counted, not logged one by one",
                        SKIP_WARNINGS)

    def summary(self) -> str:
        if not self.frames:
            return "no frames skipped"
        first = self.frames[0]
        return f"{self.count} frame(s) skipped; first: t={first.t_ns} ns cam{first.cam_id} {first.path}: {first.reason}"

    def as_dict(self) -> dict[str, Any]:
        return {"count": self.count, "frames": [vars(f).copy() for f in self.frames]}


def imu_gaps(t_ns: NDArray[np.int64], factor: float = GAP_FACTOR) -> tuple[float, list[tuple[int, float]]]:
    """Nominal period [s] (median) and the gaps ``(t_ns before the gap, gap_s)`` longer than ``factor`` periods."""
    if len(t_ns) < 2:
        return float("nan"), []
    dt = np.diff(t_ns)
    period = float(np.median(dt))
    idx = np.flatnonzero(dt > factor * period)
    return period * 1e-9, [(int(t_ns[i]), float(dt[i]) * 1e-9) for i in idx]


def drop_duplicate_times(imu: ImuData, source: str, lines: NDArray[np.int64] | None = None
                         ) -> tuple[ImuData, NDArray[np.int64] | None]:
    """Drop IMU samples whose timestamp repeats the previous one (the first is kept; a warning counts them)."""
    dup = np.concatenate([[False], np.diff(imu.t_ns) == 0])
    if not dup.any():
        return imu, lines
    first = int(np.flatnonzero(dup)[0])
    log.warning("%s: dropped %d IMU sample(s) with a repeated timestamp (first %s)", source, int(dup.sum()),
                f"line {int(lines[first])}" if lines is not None else f"sample {first}")
    keep = ~dup
    return ImuData(imu.t_ns[keep], imu.gyro[keep], imu.accel[keep]), None if lines is None else lines[keep]


def check_imu(imu: ImuData, source: str, lines: NDArray[np.int64] | None = None,
              max_gap_s: float | None = None) -> list[tuple[int, float]]:
    """Validate IMU arrays (finite, strictly increasing time); return the gaps. Raises :class:`InputError`."""
    def line(i: int) -> int | None:
        return None if lines is None else int(lines[i])

    if len(imu) == 0:
        raise InputError("no IMU samples", file=source)
    for name, a in (("gyro", imu.gyro), ("accel", imu.accel)):
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = (int(x) for x in np.argwhere(bad)[0])
            raise InputError(f"expected a finite number, found {a[i, j]}", file=source, line=line(i),
                             field=f"{name}_{'xyz'[j]}")
    d = np.diff(imu.t_ns)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate" if d[i - 1] == 0 else "non-monotonic"
        raise InputError(f"{kind} timestamp: {imu.t_ns[i]} ns does not come after {imu.t_ns[i - 1]} ns "
                         "(expected strictly increasing times)", file=source, line=line(i), field="timestamp")
    period, gaps = imu_gaps(imu.t_ns)
    if gaps:
        worst = max(gaps, key=lambda g: g[1])
        msg = (f"{len(gaps)} IMU gap(s) longer than {GAP_FACTOR:g}x the nominal period {period * 1e3:.3f} ms; "
               f"longest {worst[1]:.4f} s after t={worst[0]} ns")
        if max_gap_s is not None and worst[1] > max_gap_s:
            i = int(np.searchsorted(imu.t_ns, worst[0])) + 1
            raise InputError(msg + f" (max_imu_gap_s={max_gap_s:g})", file=source, line=line(i), field="timestamp")
        log.warning("%s: %s", source, msg)
    return gaps


def report_unmatched(unmatched: dict[int, NDArray[np.int64]], listed: dict[int, int], frames: int) -> None:
    """Warn about images without a partner: what the stereo stream drops, and, when the first camera loses
    images, how to keep them (mono)."""
    cams = sorted(listed)
    if len(cams) < 2:
        return
    for k in cams:
        u = unmatched.get(k, np.zeros(0, dtype=np.int64))
        if not len(u):
            continue
        others = "+".join(f"cam{c}" for c in cams if c != k)
        msg = (f"cam{k}: {len(u)} of its {listed[k]} images have no {others} partner (first t={int(u[0])} ns) and "
               f"are dropped: the stereo stream has {frames} frames")
        if k == cams[0]:
            msg += f"; to use all {listed[k]} images of cam{k}, run mono (vio run --mono; cameras=[{k}])"
        log.warning("%s", msg)


def match_stereo(times: dict[int, NDArray[np.int64]], tolerance_ns: int = 0
                 ) -> tuple[NDArray[np.int64], dict[int, NDArray[np.int64]], dict[int, NDArray[np.int64]]]:
    """Frames seen by every camera: ``(frame_times, index_per_cam, unmatched_times_per_cam)``.

    Frame time is the first camera's time; another camera matches when its time is within ``tolerance_ns``
    (0: exactly equal, as in EuRoC / TUM-VI).
    """
    cams = sorted(times)
    ref = cams[0]
    t_ref = times[ref]
    keep = np.ones(len(t_ref), dtype=bool)
    idx: dict[int, NDArray[np.int64]] = {ref: np.arange(len(t_ref))}
    for k in cams[1:]:
        t = times[k]
        if len(t) == 0:
            keep[:] = False
            idx[k] = np.zeros(len(t_ref), dtype=np.int64)
            continue
        j = np.clip(np.searchsorted(t, t_ref), 0, len(t) - 1)
        jm = np.clip(j - 1, 0, len(t) - 1)
        best = np.where(np.abs(t[jm] - t_ref) < np.abs(t[j] - t_ref), jm, j)
        ok = np.abs(t[best] - t_ref) <= tolerance_ns
        keep &= ok
        idx[k] = best
    out_idx = {k: v[keep].astype(np.int64) for k, v in idx.items()}
    unmatched = {}
    for k in cams:
        used = np.zeros(len(times[k]), dtype=bool)
        used[out_idx[k]] = True
        unmatched[k] = times[k][~used]
    return t_ref[keep].astype(np.int64), out_idx, unmatched


class Sequence:
    """A recorded sequence. Subclasses fill the attributes and implement :meth:`_frame`.

    Attributes: ``path``, ``calib`` (:class:`vio.calib.Calibration` of the requested cameras), ``cam_ids``,
    ``imu`` (all samples), ``groundtruth`` (or None), ``frame_times_ns`` (frames holding every requested
    camera), ``unmatched`` (``{cam_id: times}`` of images without partner), ``skipped`` (:class:`SkipReport`),
    ``imu_gaps`` (``[(t_ns, gap_s)]``), ``format``.
    """

    format: str = "?"

    def __init__(self, path: Path, calib: Calibration, cam_ids: list[int], imu: ImuData,
                 frame_times_ns: NDArray[np.int64], groundtruth: Trajectory | None = None,
                 unmatched: dict[int, NDArray[np.int64]] | None = None,
                 gaps: list[tuple[int, float]] | None = None) -> None:
        self.path = Path(path)
        self.calib = calib
        self.cam_ids = list(cam_ids)
        self.imu = imu
        self.frame_times_ns = np.asarray(frame_times_ns, dtype=np.int64)
        self.groundtruth = groundtruth
        self.unmatched = unmatched or {k: np.zeros(0, dtype=np.int64) for k in cam_ids}
        self.skipped = SkipReport()
        self.imu_gaps = gaps if gaps is not None else imu_gaps(imu.t_ns)[1]

    # ------------------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.frame_times_ns.shape[0])

    @property
    def is_stereo(self) -> bool:
        return len(self.cam_ids) >= 2

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, cams={self.cam_ids}, frames={self.num_frames}, "
                f"imu={len(self.imu)})")

    def frames(self, start: int = 0, stop: int | None = None, *, decode: bool = False) -> Iterator[CameraFrame]:
        """Frames ``start:stop`` in time order. Images load lazily (``frame.image(k)``) unless ``decode``;
        frames with a corrupt image are skipped and counted in ``skipped`` (see the module policy)."""
        n = self.num_frames
        start, stop, _ = slice(start, stop).indices(n)
        before = self.skipped.count
        yield from self._iter_frames(start, stop, decode)
        if self.skipped.count > before:  # the end-of-stream report of the skip policy
            log.warning("%s: %d frame(s) skipped in this pass (%s)", self.path, self.skipped.count - before,
                        self.skipped.summary())

    def _iter_frames(self, start: int, stop: int, decode: bool) -> Iterator[CameraFrame]:
        for i in range(start, stop):
            f = self._frame(i)
            if f is None:
                continue
            if decode and not self._decode(f):
                continue
            yield f

    def _decode(self, f: CameraFrame) -> bool:
        for k in list(f.loaders):
            try:
                f.image(k)
            except CorruptImageError:
                return False  # the loader counted it
        return True

    def _frame(self, i: int) -> CameraFrame | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def events(self, *, decode: bool = False, lead_ns: int = 0) -> Iterator[ImuSample | CameraFrame]:
        """IMU samples and frames merged by timestamp (IMU first when times are equal).

        Raw timestamps are used; the calibration's ``time_offset_s`` is not applied. ``lead_ns > 0``
        delays each frame until the IMU samples up to ``t_frame + lead_ns`` have been given — what a filter
        needs when the image instant on the IMU clock is ``t_cam + t_d`` with ``t_d > 0``."""
        imu = self.imu
        t = imu.t_ns.tolist()
        gyro, accel = imu.gyro, imu.accel
        n, i = len(t), 0
        lead = max(int(lead_ns), 0)
        for f in self.frames(decode=decode):
            while i < n and t[i] <= f.t_ns + lead:
                yield ImuSample(t[i], gyro[i], accel[i])
                i += 1
            yield f
        while i < n:
            yield ImuSample(t[i], gyro[i], accel[i])
            i += 1

    # ------------------------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """What the sequence holds: sensors, rates, durations, gaps, calibration summary."""
        t = self.frame_times_ns
        cams: dict[str, Any] = {}
        for k in self.cam_ids:
            c = self.calib.cameras[k]
            cams[f"cam{k}"] = {"model": f"{c.model_name}/{c.distortion_name}", "resolution": [c.width, c.height],
                               "unmatched": int(len(self.unmatched.get(k, ()))),
                               "summary": c.summary()}
        imu = self.imu
        period, _ = imu_gaps(imu.t_ns)
        out: dict[str, Any] = {
            "path": str(self.path),
            "format": self.format,
            "cameras": cams,
            "stereo": self.is_stereo,
            "frames": self.num_frames,
            "frame_rate_hz": _rate(t),
            "frames_t0_ns": int(t[0]) if len(t) else None,
            "frames_t1_ns": int(t[-1]) if len(t) else None,
            "frames_duration_s": float((t[-1] - t[0]) * 1e-9) if len(t) > 1 else 0.0,
            "frame_gaps": [(int(t0), g) for t0, g in imu_gaps(t)[1]],
            "imu": {"samples": len(imu), "rate_hz": (1.0 / period) if period == period and period > 0 else None,
                    "t0_ns": int(imu.t_ns[0]) if len(imu) else None,
                    "t1_ns": int(imu.t_ns[-1]) if len(imu) else None,
                    "duration_s": float((imu.t_ns[-1] - imu.t_ns[0]) * 1e-9) if len(imu) > 1 else 0.0,
                    "gaps": [(int(t0), g) for t0, g in self.imu_gaps]},
            "groundtruth": None,
            "calibration": self.calib.summary(),
            "time_offset_s": self.calib.time_offset_s,
            "skipped": self.skipped.as_dict(),
        }
        gt = self.groundtruth
        if gt is not None and len(gt):
            out["groundtruth"] = {"poses": len(gt), "rate_hz": _rate(gt.t_ns), "t0_ns": int(gt.t_ns[0]),
                                  "t1_ns": int(gt.t_ns[-1]), "duration_s": gt.duration_s,
                                  "path_length_m": gt.path_length(),
                                  "velocities": gt.velocities is not None}
        return out


def _rate(t: NDArray[np.int64]) -> float | None:
    if len(t) < 2:
        return None
    return 1e9 / float(np.median(np.diff(t)))
