"""The run directory that ``vio run --out DIR`` (:func:`vio.pipeline.run`) writes, frame by frame.

Files::

    trajectory.txt            TUM, estimated IMU pose per camera frame
    trajectory_imu_rate.txt   TUM, IMU-rate poses propagated from the latest estimate
    covariance.csv            per-frame 6x6 pose covariance (vio.trajectory.read_covariance_csv)
    timing.csv                per-frame seconds: tracking, propagation, update, total; number of tracks
    tracks.csv                the front end's tracks (external track format), if save_tracks
    feature_status.csv        what the filter did with each feature per frame, if save_tracks
    events.csv                initialisation, resets, IMU gaps, tracking loss, divergence, alignments
    calibration.csv           online calibration per frame (only when estimated)
    calibration_estimated.yaml, calibration_estimated_imu.yaml   the estimated calibration (Kalibr camchain)
    summary.json              status (and why it stopped), frames, durations, real-time factor, config, versions

Every file is written with one system call per frame (the frame's rows formatted together, no buffer that
could be lost), so an interrupted run keeps every complete frame. A write that fails (no space left, ...)
cuts that file back to its last complete write and raises :class:`vio.errors.OutputError`: what is in the
directory stays valid. ``summary.json`` is replaced atomically; a small reserve file (``.summary_reserve``,
removed at the end) keeps room to write it even when the disk fills up during the run.

A :class:`vio.types.FrameChange` from the back end (the automatic alignment to an aiding frame) moves the poses
already written: :meth:`RunWriter.apply_frame_change` rewrites ``trajectory.txt``, ``trajectory_imu_rate.txt``
and ``covariance.csv`` (``keep_poses=True`` keeps what it needs).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError, OutputError, VioError
from vio.io.jsonio import json_default
from vio.trajectory import COVARIANCE_HEADER, Trajectory, format_ns_as_seconds
from vio.types import Estimate, Event, FrameChange, FrameTracks

log = logging.getLogger(__name__)

TIMING_HEADER = "t_ns,frame,tracking_s,propagation_s,update_s,total_s,num_tracks"
TRAJECTORY_HEADER = "# timestamp(s) tx ty tz qx qy qz qw  (IMU/body pose in the world frame)"
IMU_RATE_HEADER = "# timestamp(s) tx ty tz qx qy qz qw  (IMU-rate poses)"
TRACKS_HEADER = "#timestamp [ns],cam_id,feature_id,u,v"
STATUS_HEADER = "t_ns,feature_id,status"
EVENTS_HEADER = "t_ns,kind,message"
#: Bytes kept free for the last ``summary.json`` (a summary is a few kB; its config and events make the rest).
SUMMARY_RESERVE = 64 * 1024

_IU = np.triu_indices(6)


# ----------------------------------------------------------------------------------------------
# rows of many poses / features at once (the same text as vio.trajectory.tum_line and
# vio.trajectory.covariance_line, formatted in one operation)
def tum_rows(t_ns: NDArray[np.int64], p: NDArray[np.float64], q_xyzw: NDArray[np.float64]) -> str:
    """TUM lines (time exact to the ns, numbers in round-trip precision) of ``N`` poses."""
    n = len(t_ns)
    if n == 0:
        return ""
    vals = np.empty((n, 8), dtype=object)
    vals[:, 0] = [format_ns_as_seconds(t) for t in np.asarray(t_ns).tolist()]
    vals[:, 1:4] = np.asarray(p, dtype=float).reshape(n, 3).tolist()
    vals[:, 4:8] = np.asarray(q_xyzw, dtype=float).reshape(n, 4).tolist()
    return ("%s %r %r %r %r %r %r %r\n" * n) % tuple(vals.ravel().tolist())


def covariance_rows(t_ns: NDArray[np.int64], cov: NDArray[np.float64]) -> str:
    """``covariance.csv`` lines: ``t_ns`` and the 21 upper-triangle entries of each 6x6 matrix."""
    n = len(t_ns)
    if n == 0:
        return ""
    vals = np.empty((n, 22), dtype=object)
    vals[:, 0] = np.asarray(t_ns, dtype=np.int64).tolist()
    vals[:, 1:] = np.asarray(cov, dtype=float).reshape(n, 6, 6)[:, _IU[0], _IU[1]].tolist()
    return (("%d" + ",%r" * 21 + "\n") * n) % tuple(vals.ravel().tolist())


def track_rows(tracks: FrameTracks) -> str:
    """``tracks.csv`` lines of one frame (pixels with 3 decimals)."""
    out = []
    for cam_id, ct in tracks.cameras.items():
        n = len(ct)
        if n:
            uv = np.asarray(ct.uv, dtype=float).reshape(n, 2)
            vals = chain.from_iterable(zip(np.asarray(ct.ids, dtype=np.int64).tolist(), uv[:, 0].tolist(),
                                           uv[:, 1].tolist()))
            out.append(((f"{int(tracks.t_ns)},{int(cam_id)},%d,%.3f,%.3f\n") * n) % tuple(vals))
    return "".join(out)


def status_rows(t_ns: int, status: dict[int, str]) -> str:
    """``feature_status.csv`` lines of one frame."""
    return ((f"{int(t_ns)},%d,%s\n") * len(status)) % tuple(chain.from_iterable(status.items()))


# ----------------------------------------------------------------------------------------------
class _File:
    """One output file, unbuffered: :meth:`append` is one write; a failed write cuts the file back to its last
    complete write and raises :class:`OutputError` naming the run directory, the file and the reason."""

    def __init__(self, run_dir: Path, name: str, header: str) -> None:
        self.run_dir, self.name, self.header = run_dir, name, header
        self.fh = open(run_dir / name, "wb", buffering=0)  # noqa: SIM115  (closed by RunWriter.close)
        self.size = 0
        self.append(header + "\n")

    def append(self, text: str) -> None:
        if not text:
            return
        raw = text.encode()
        data = memoryview(raw)
        try:
            while data:
                n = self.fh.write(data)
                data = data[n:]
        except OSError as e:
            self._restore()
            raise OutputError(f"cannot write {self.name}: {e.strerror or e}", path=self.run_dir) from e
        self.size += len(raw)

    def rewrite(self, text: str) -> None:
        """Replace the rows after the header by ``text``: written beside the file, then renamed over it (on a
        failure the file keeps its rows)."""
        path = self.run_dir / self.name
        tmp = path.with_name(path.name + ".tmp")
        raw = (self.header + "\n" + text).encode()
        try:
            tmp.write_bytes(raw)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise OutputError(f"cannot rewrite {self.name}: {e.strerror or e}", path=self.run_dir) from e
        self.fh.close()
        os.replace(tmp, path)
        self.fh = open(path, "ab", buffering=0)  # noqa: SIM115
        self.size = len(raw)

    def cut(self, size: int) -> None:
        """Drop what was written after ``size`` bytes."""
        self.size = size
        self._restore()

    def _restore(self) -> None:
        try:
            self.fh.truncate(self.size)
            self.fh.seek(self.size)
        except OSError:
            log.error("%s: could not cut %s back to its last complete row", self.run_dir, self.name)

    def close(self) -> None:
        self.fh.close()


class RunWriter:
    """Writes a run directory (see the module docstring).

    ``force`` replaces an earlier run directory (one with a ``summary.json``), never another directory;
    ``save_tracks`` writes tracks.csv and feature_status.csv; ``keep_poses`` keeps the written poses so that
    :meth:`apply_frame_change` can rewrite them (runs whose back end may change its world frame).
    """

    def __init__(self, out_dir: str | Path, force: bool = False, save_tracks: bool = True,
                 keep_poses: bool = False) -> None:
        self.dir = Path(out_dir)
        _prepare(self.dir, force)
        self._reserve = self.dir / ".summary_reserve"
        self._files: list[_File] = []
        try:
            self._reserve.write_bytes(b"\0" * SUMMARY_RESERVE)
        except OSError as e:
            self._reserve.unlink(missing_ok=True)
            log.warning("%s: no room to keep %d kB for the summary (%s)", self.dir, SUMMARY_RESERVE // 1024,
                        e.strerror or e)
        try:
            self.traj = self._open("trajectory.txt", TRAJECTORY_HEADER)
            self.imu_rate = self._open("trajectory_imu_rate.txt", IMU_RATE_HEADER)
            self.cov = self._open("covariance.csv", COVARIANCE_HEADER)
            self.timing = self._open("timing.csv", TIMING_HEADER)
            self.events = self._open("events.csv", EVENTS_HEADER)
            self.tracks = self._open("tracks.csv", TRACKS_HEADER) if save_tracks else None
            self.status = self._open("feature_status.csv", STATUS_HEADER) if save_tracks else None
        except OSError as e:
            self.close()
            raise OutputError(f"cannot create the run files: {e.strerror or e}", path=self.dir) from e
        self.calib_csv: _File | None = None
        self._n_events = 0
        self.keep_poses = keep_poses
        self._frames: list[tuple[int, NDArray, NDArray, NDArray | None]] = []     # t_ns, p, q, cov
        self._imu: list[tuple[int, NDArray, NDArray]] = []                       # t_ns, p, q

    def _open(self, name: str, header: str) -> _File:
        f = _File(self.dir, name, header)
        self._files.append(f)
        return f

    # -- per frame ------------------------------------------------------------------------------------
    def write_frame(self, t_ns: int, frame_index: int, tracks: FrameTracks, estimate: Estimate | None,
                    feature_status: dict[int, str], timing: dict[str, float]) -> None:
        """One camera frame: its timing row, its pose and covariance (when estimated), its tracks and statuses.
        All or nothing: when a write fails, the rows of this frame already written are removed again."""
        tm = timing
        rows = [(self.timing, f"{t_ns},{frame_index},{tm['tracking_s']:.6f},{tm['propagation_s']:.6f},"
                              f"{tm['update_s']:.6f},{tm['total_s']:.6f},{tracks.num_features}\n")]
        e = estimate
        if e is not None:
            t = np.array([int(t_ns)], dtype=np.int64)
            rows.append((self.traj, tum_rows(t, e.p_IinG, e.quat_xyzw)))
            if e.cov_pose is not None:
                rows.append((self.cov, covariance_rows(t, e.cov_pose)))
        if self.tracks is not None:
            rows += [(self.tracks, track_rows(tracks)), (self.status, status_rows(t_ns, feature_status))]
        done: list[tuple[_File, int]] = []
        try:
            for f, text in rows:
                done.append((f, f.size))
                f.append(text)
        except OutputError:
            for f, size in done:
                f.cut(size)
            raise
        if e is not None and self.keep_poses:
            self._frames.append((int(t_ns), np.array(e.p_IinG, dtype=float), np.array(e.quat_xyzw, dtype=float),
                                 None if e.cov_pose is None else np.array(e.cov_pose, dtype=float)))

    def write_imu_rate(self, estimates: list[Estimate]) -> None:
        """IMU-rate poses (predicted between frames), all in one write."""
        if not estimates:
            return
        t = np.array([e.t_ns for e in estimates], dtype=np.int64)
        p = np.array([e.p_IinG for e in estimates], dtype=float)
        q = np.array([e.quat_xyzw for e in estimates], dtype=float)
        self.imu_rate.append(tum_rows(t, p, q))
        if self.keep_poses:
            self._imu.extend(zip(t.tolist(), p, q))

    def write_events(self, events: list[Event]) -> None:
        """The events of ``events`` not written yet (the list grows over the run)."""
        new = events[self._n_events:]
        if new:
            self.events.append("".join(f'{ev.t_ns},{ev.kind},"{ev.message.replace(chr(34), chr(39))}"\n'
                                       for ev in new))
        self._n_events = len(events)

    def write_calibration(self, t_ns: int, cal: dict[str, Any]) -> None:
        """One row of ``calibration.csv`` (online calibration): time offset, then per camera ``T_IC`` as
        ``p_CinI`` + ``q_IC`` (xyzw) and the intrinsics; the file is opened at the first row."""
        if self.calib_csv is None:
            cols = ["t_ns", "time_offset_s", "sigma_time_offset_s"]
            for k, c in enumerate(cal["cameras"]):
                cols += [f"cam{k}_{n}" for n in ("px", "py", "pz", "qx", "qy", "qz", "qw")]
                cols += [f"cam{k}_{n}" for n in ("fx", "fy", "cx", "cy")]
                cols += [f"cam{k}_d{i}" for i in range(len(c["distortion"]))]
            self.calib_csv = self._open("calibration.csv", ",".join(cols))
        vals = [cal["time_offset_s"], cal.get("sigma_time_offset_s", float("nan"))]
        for c in cal["cameras"]:
            vals += list(c["p_CinI"]) + list(c["q_IC_xyzw"]) + list(c["intrinsics"]) + list(c["distortion"])
        self.calib_csv.append(f"{int(t_ns)}," + ",".join(f"{v:.9g}" for v in vals) + "\n")

    # -- the back end moved its world frame -----------------------------------------------------------------
    def apply_frame_change(self, change: FrameChange) -> int:
        """Move the poses written that ``change`` applies to (:meth:`FrameChange.apply`) and rewrite
        trajectory.txt, trajectory_imu_rate.txt and covariance.csv. Returns the number of frames moved."""
        if not self.keep_poses:
            raise VioError("apply_frame_change() needs a RunWriter with keep_poses=True")
        n = 0
        if self._frames:
            t, p, q, cov = zip(*self._frames)
            has_cov = np.array([c is not None for c in cov])
            C = np.array([np.full((6, 6), np.nan) if c is None else c for c in cov])
            moved = change.apply(Trajectory(np.array(t), np.array(p), np.array(q), covariances=C))
            n = int(change.applies_to(moved.t_ns).sum())
            self._frames = [(int(ti), pi, qi, ci if h else None) for ti, pi, qi, ci, h in
                            zip(moved.t_ns, moved.positions_xyz, moved.quat_xyzw, moved.covariances, has_cov)]
            self.traj.rewrite(tum_rows(moved.t_ns, moved.positions_xyz, moved.quat_xyzw))
            self.cov.rewrite(covariance_rows(moved.t_ns[has_cov], moved.covariances[has_cov]))
        if self._imu:
            t, p, q = zip(*self._imu)
            moved = change.apply(Trajectory(np.array(t), np.array(p), np.array(q)))
            self._imu = list(zip(moved.t_ns.tolist(), moved.positions_xyz, moved.quat_xyzw))
            self.imu_rate.rewrite(tum_rows(moved.t_ns, moved.positions_xyz, moved.quat_xyzw))
        return n

    # -- end of run -------------------------------------------------------------------------------------
    def write_calibration_yaml(self, calib: Calibration, cal: dict[str, Any]) -> Path:
        """The estimated calibration as a Kalibr camchain (``calibration_estimated.yaml``) with the run's IMU
        noise beside it (``calibration_estimated_imu.yaml``), readable by ``vio.io.calib.read_calibration``."""
        from vio.camera import make_camera
        from vio.io.calib import write_kalibr_camchain

        cams, T_IC = {}, {}
        for cam_id, c in zip(calib.cam_ids, cal["cameras"]):
            cam = calib.cameras[cam_id]
            cams[cam_id] = make_camera(cam.model_name, c["intrinsics"], cam.width, cam.height, cam.distortion_name,
                                       c["distortion"])
            T_IC[cam_id] = np.asarray(c["T_IC"], dtype=float)
        est = Calibration(cams, T_IC, calib.imu, float(cal["time_offset_s"]), calib.camera_rate_hz)
        try:
            return write_kalibr_camchain(self.dir / "calibration_estimated.yaml", est,
                                         self.dir / "calibration_estimated_imu.yaml",
                                         comment="estimated online by vio (backend.calib options)",
                                         imu_comment="the IMU noise the run used (not estimated)")
        except OSError as e:
            raise OutputError(f"cannot write calibration_estimated.yaml: {e.strerror or e}", path=self.dir) from e

    def write_summary(self, summary: dict[str, Any], final: bool = False) -> None:
        """Replace ``summary.json`` atomically; ``final``: the last one (the reserve file is given up for it).
        On failure no ``summary.json.tmp`` is left behind."""
        if final:
            self._reserve.unlink(missing_ok=True)
        tmp = self.dir / "summary.json.tmp"
        try:
            tmp.write_text(json.dumps(summary, indent=2, default=json_default))
            tmp.replace(self.dir / "summary.json")
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise OutputError(f"cannot write summary.json: {e.strerror or e}", path=self.dir) from e

    def close(self) -> None:
        """Close every file and remove the reserve (also after a failed write; never raises)."""
        for f in self._files:
            try:
                f.close()
            except OSError as e:
                log.error("%s: closing %s: %s", self.dir, f.name, e.strerror or e)
        self._files = []
        try:
            self._reserve.unlink(missing_ok=True)
        except OSError:
            pass


def _prepare(run_dir: Path, force: bool) -> None:
    """Make ``run_dir`` an empty directory: a new one, an empty one, or (``force``) an earlier run replaced."""
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError("the run directory must be a directory (new, or an earlier run with --force), but "
                         "this is a file", file=run_dir)
    if run_dir.exists() and any(run_dir.iterdir()):
        if not force:
            raise InputError("run directory exists and is not empty; choose another or pass --force "
                             "(force=True) to replace it", file=run_dir)
        if not (run_dir / "summary.json").exists():
            raise InputError("refusing to replace a non-empty directory that is not a vio run "
                             "(no summary.json)", file=run_dir)
        shutil.rmtree(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if e.errno in (errno.ENOTDIR, errno.EEXIST):
            raise InputError("cannot create the run directory: a file stands in its path", file=run_dir) from None
        raise OutputError(f"cannot create the run directory: {e.strerror or e}", path=run_dir) from e
