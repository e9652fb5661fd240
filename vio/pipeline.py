"""The end-to-end pipeline: sequence -> front end -> back end -> outputs.

Two forms with the same power:

* :func:`run` processes a whole sequence (a path or an opened :class:`vio.io.sequence.Sequence`) and
  writes a run directory incrementally (an interrupted run keeps what it did);
* :class:`Pipeline` is the streaming form: feed IMU samples and camera frames one by one, get
  :class:`vio.types.Estimate` s back.

Run directory::

    trajectory.txt            TUM, estimated IMU pose per camera frame
    trajectory_imu_rate.txt   TUM, IMU-rate poses propagated from the latest estimate
    covariance.csv            per-frame 6x6 pose covariance (vio.io.covariance)
    timing.csv                per-frame seconds: tracking, propagation, update, total; number of tracks
    tracks.csv                the front end's tracks (external track format), if save_tracks
    feature_status.csv        what the filter did with each feature per frame, if save_tracks
    events.csv                initialisation, resets, tracking loss, divergence (time and message)
    summary.json              frames, durations, real-time factor, frame-time statistics, config, versions;
                              with aiding data: "aiding" (used/rejected/too_old per kind), "aiding_alignment"

Aiding: when the sequence folder holds ``mav0/gnss0`` and/or ``mav0/uwb0`` (``vio.io.aiding``) and
``pipeline.use_aiding`` is on, the back end is a :class:`backend.aiding.AidedEstimator` and the fixes and
ranges are fed in arrival order, each once the stream time passes its arrival time. The filter starts in its
own gauge; until :class:`backend.aiding.FrameAligner` has fitted yaw + translation to the aiding frame from the
first measurements and the filter's own poses (``aiding.auto_align``), measurements are only buffered for
that fit. At the alignment the filter is moved into the aiding frame, and the poses already written are
rewritten in it, so the whole trajectory is in the aiding frame (docs/aiding.md, "From the command line").
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
import shutil
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from dataclasses import replace as _replace
from pathlib import Path
from typing import Any

import numpy as np

from vio.calib import Calibration
from vio.config import VioConfig, load_config
from vio.errors import EstimationError, InputError, VioError
from vio.io.covariance import covariance_line, write_covariance_header
from vio.trajectory import tum_line
from vio.types import CameraFrame, Estimate, FrameTracks, ImuData, ImuSample

log = logging.getLogger(__name__)

TIMING_HEADER = "t_ns,frame,tracking_s,propagation_s,update_s,total_s,num_tracks"


@dataclass
class FrameResult:
    """What the pipeline produced for one camera frame."""

    t_ns: int
    frame_index: int
    tracks: FrameTracks
    estimate: Estimate | None
    feature_status: dict[int, str]
    timing: dict[str, float]
    #: the automatic aiding alignment, when it happened at this frame (``estimate`` is already in G)
    alignment: Any = None


@dataclass
class RunEvent:
    t_ns: int
    kind: str  # "initialised", "reset", "tracking_lost", "diverged", "not_initialised", "aligned"
    message: str


class Pipeline:
    """Streaming pipeline: ``feed(ImuSample | CameraFrame)``; frames return a :class:`FrameResult`.

    ``calib`` must hold the cameras to use (``Calibration.mono()`` for a mono run). ``aiding``: the
    sequence's :class:`vio.io.aiding.AidingData`; with fixes or ranges (and ``pipeline.use_aiding``) the back
    end is an :class:`backend.aiding.AidedEstimator` and :meth:`feed_aiding` takes the measurements.
    """

    def __init__(self, calib: Calibration, config: VioConfig | None = None,
                 tracks_source: Iterable[FrameTracks] | None = None, aiding: Any = None) -> None:
        from backend.estimator import Estimator
        from frontend import Tracker

        self.calib = calib
        self.config = config or load_config(None)
        if tracks_source is None and hasattr(self.config.backend, "for_klt_front_end"):
            # our KLT front end: resolve the auto (-1) SLAM track-model options for its drifting tracks
            self.config = _replace(self.config, backend=self.config.backend.for_klt_front_end())
        self._Estimator = Estimator
        self.tracker = None if tracks_source is not None else Tracker(calib, self.config.frontend)
        self._external = iter(tracks_source) if tracks_source is not None else None
        self._pending_external: FrameTracks | None = None
        has_aiding = aiding is not None and bool(aiding.fixes or aiding.ranges)
        self.aiding_data = aiding if has_aiding and self.config.pipeline.use_aiding else None
        self.aiding_config = self._aiding_config() if self.aiding_data is not None else None
        #: the automatic alignment of the current filter (None: not aligned yet); all of them in ``alignments``
        self.alignment: Any = None
        self.alignments: list[Any] = []
        self.aiding_buffered = 0
        self._aiding_prev: dict[str, dict[str, int]] = {}
        self._segment_start_ns: int | None = None
        self.estimator = self._new_estimator()
        self._gyro_t: list[int] = []
        self._gyro: list[np.ndarray] = []
        self._imu_history: deque[ImuSample] = deque(maxlen=4000)
        self.events: list[RunEvent] = []
        self.initialised_at_ns: int | None = None
        self._first_frame_ns: int | None = None
        self._low_tracks_since: int | None = None
        self.resets = 0

    # -- aiding ------------------------------------------------------------------------------------
    def _aiding_config(self):
        """The configured AidingConfig with the lever arms of the sequence's sensor.yaml files (the
        sequence's calibration wins, as for the cameras)."""
        from dataclasses import replace

        a, d = self.config.aiding, self.aiding_data
        over = {}
        if d.fixes:
            over["gnss_lever_arm"] = tuple(float(v) for v in d.gnss_lever_arm)
        if d.ranges:
            over["uwb_lever_arm"] = tuple(float(v) for v in d.uwb_lever_arm)
        return replace(a, **over)

    def _new_estimator(self):
        if self.aiding_data is None:
            return self._Estimator(self.calib, self.config.backend)
        from backend.aiding import AidedEstimator, FrameAligner

        est = AidedEstimator(self.calib, self.config.backend, self.aiding_config, anchors=self.aiding_data.anchors)
        self.aligner = FrameAligner(self.aiding_config, self.aiding_data.anchors,
                                    offset_ns=int(getattr(est, "offset_ns", 0) or 0))
        self.alignment = None
        self._frames_since_try = 0
        return est

    @property
    def aiding_active(self) -> bool:
        return self.aiding_data is not None

    def feed_aiding(self, m: Any) -> str:
        """A :class:`vio.io.aiding.PositionFix` or ``RangeMeasurement`` (in arrival order). Before the
        automatic alignment it is buffered for the fit (``"buffered"``); afterwards the estimator's status."""
        if self.aiding_data is None:
            return "ignored"
        from vio.io.aiding import PositionFix

        if self.alignment is None and self.aiding_config.auto_align:
            self.aligner.add(m)
            self.aiding_buffered += 1
            return "buffered"
        try:
            if isinstance(m, PositionFix):
                return self.estimator.feed_position_fix(m)
            return self.estimator.feed_range(m)
        except EstimationError as e:
            log.warning("aiding measurement at t=%.3f s not used: %s", m.t_ns * 1e-9, e)
            return "error"

    def _aiding_after_frame(self, t_ns: int, estimate: Estimate | None) -> Any:
        """Feed the aligner; align the filter when the fit is ready. Returns the fit when it happened now."""
        if (self.aiding_data is None or not self.aiding_config.auto_align or self.alignment is not None
                or estimate is None):
            return None
        self.aligner.add_estimate(estimate)
        self._frames_since_try += 1
        if self._frames_since_try < 5 or self.aligner.buffered < self.aiding_config.align_min_points:
            return None
        self._frames_since_try = 0
        fit = self.aligner.try_fit()
        if fit is None:
            return None
        from dataclasses import replace

        self.estimator.apply_frame_alignment(fit.R_z, fit.t, fit.sigma_yaw_rad, fit.sigma_p, pivot=fit.pivot)
        fit = replace(fit, t_ns=int(t_ns))
        self.alignment = fit
        self.alignments.append(fit)
        self._event(t_ns, "aligned", f"aiding frame: yaw {fit.yaw_deg:.2f} deg ± {np.degrees(fit.sigma_yaw_rad):.2f}, "
                    f"t [{fit.t[0]:.2f}, {fit.t[1]:.2f}, {fit.t[2]:.2f}] m ± {fit.sigma_p:.2f} "
                    f"from {fit.points} points ({fit.ranges} ranges), rms {fit.rms_m:.2f} m")
        return fit

    def slam_landmarks(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(ids, p_FinG (L, 3))`` of the SLAM landmarks now in the state (the filter's world frame), or
        None when SLAM features are off (``backend.slam.max_features: 0``)."""
        slam = getattr(self.estimator, "slam", None)
        if slam is None:
            return None
        return slam.ids, slam.positions()

    def aiding_stats(self) -> dict[str, dict[str, int]]:
        """Per kind (fix, range, ...) counts of used / rejected / too_old (over resets); the measurements
        buffered for the automatic alignment are counted under ``"alignment": {"buffered": n}``."""
        out: dict[str, dict[str, int]] = {k: dict(v) for k, v in self._aiding_prev.items()}
        if self.aiding_data is not None:
            for k, v in self.estimator.stats_summary().items():
                d = out.setdefault(k, {})
                for s, n in v.items():
                    d[s] = d.get(s, 0) + int(n)
            out["alignment"] = {"buffered": self.aiding_buffered, "alignments": len(self.alignments)}
        return out

    # -- input -------------------------------------------------------------------------------------
    def feed(self, item: Any) -> FrameResult | None:
        """An ``ImuSample``, a ``CameraFrame``, or an aiding ``PositionFix`` / ``RangeMeasurement`` (give
        those once the stream time passes their arrival time)."""
        if isinstance(item, ImuSample):
            self.feed_imu(item)
            return None
        from vio.io.aiding import PositionFix, RangeMeasurement

        if isinstance(item, (PositionFix, RangeMeasurement)):
            self.feed_aiding(item)
            return None
        return self.feed_frame(item)

    def feed_imu(self, sample: ImuSample) -> None:
        self.estimator.feed_imu(sample)
        self._imu_history.append(sample)
        self._gyro_t.append(sample.t_ns)
        self._gyro.append(sample.gyro)

    def _take_gyro(self) -> ImuData | None:
        if not self._gyro_t:
            return None
        d = ImuData(np.array(self._gyro_t, dtype=np.int64), np.array(self._gyro),
                    np.zeros((len(self._gyro), 3)))
        # keep the last sample: the next interval starts from it
        self._gyro_t, self._gyro = self._gyro_t[-1:], self._gyro[-1:]
        return d

    def _next_external(self, t_ns: int) -> FrameTracks:
        """The external tracks of frame time ``t_ns`` (empty when the file has none for it)."""
        while True:
            if self._pending_external is None:
                self._pending_external = next(self._external, None)
            ft = self._pending_external
            if ft is None or ft.t_ns > t_ns:
                return FrameTracks(t_ns, {})
            self._pending_external = None
            if ft.t_ns == t_ns:
                return ft

    def feed_frame(self, frame: CameraFrame) -> FrameResult:
        t0 = time.perf_counter()
        if self._first_frame_ns is None:
            self._first_frame_ns = frame.t_ns
        gyro = self._take_gyro()
        if self.tracker is not None:
            tracks = self.tracker.track(frame, gyro)
        else:
            tracks = self._next_external(frame.t_ns)
        t1 = time.perf_counter()
        estimate = self._update_backend(tracks)
        fit = self._aiding_after_frame(frame.t_ns, estimate)
        if fit is not None and estimate is not None:
            estimate = transform_estimate(estimate, fit.R_z, fit.t)
        t2 = time.perf_counter()
        btiming = dict(getattr(self.estimator, "timing", {}) or {})
        timing = {"tracking_s": t1 - t0, "propagation_s": float(btiming.get("propagation", 0.0)),
                  "update_s": float(btiming.get("update", (t2 - t1))), "total_s": t2 - t0}
        status = {}
        try:
            status = dict(self.estimator.last_feature_status())
        except (AttributeError, EstimationError):
            status = {}
        self._watch(frame.t_ns, tracks, estimate)
        return FrameResult(frame.t_ns, frame.index, tracks, estimate, status, timing, fit)

    # -- back end, failure policy ------------------------------------------------------------------
    def _update_backend(self, tracks: FrameTracks) -> Estimate | None:
        try:
            est = self.estimator.feed_tracks(tracks)
        except EstimationError as e:
            self._event(tracks.t_ns, "diverged", str(e))
            if self.config.pipeline.on_failure == "stop":
                raise
            self.reset(tracks.t_ns, f"filter diverged: {e}")
            return None
        if est is not None and not np.all(np.isfinite(est.p_IinG)):
            msg = "non-finite position estimate"
            self._event(tracks.t_ns, "diverged", msg)
            if self.config.pipeline.on_failure == "stop":
                raise EstimationError(msg, t_ns=tracks.t_ns)
            self.reset(tracks.t_ns, msg)
            return None
        if est is not None and self.initialised_at_ns is None:
            self.initialised_at_ns = tracks.t_ns
            self._event(tracks.t_ns, "initialised", "filter initialised")
        return est

    def _watch(self, t_ns: int, tracks: FrameTracks, estimate: Estimate | None) -> None:
        opts = self.config.pipeline
        if estimate is None and self.initialised_at_ns is None and opts.max_init_s > 0:
            if (t_ns - (self._first_frame_ns or t_ns)) * 1e-9 > opts.max_init_s:
                msg = (f"the filter could not initialise within {opts.max_init_s:g} s "
                       "(static initialisation needs the device to stand still for a moment)")
                self._event(t_ns, "not_initialised", msg)
                raise EstimationError(msg, t_ns=t_ns)
        n = tracks.num_features
        if n < opts.min_tracks:
            if self._low_tracks_since is None:
                self._low_tracks_since = t_ns
            elif (t_ns - self._low_tracks_since) * 1e-9 > opts.max_lost_s:
                msg = f"tracking lost: fewer than {opts.min_tracks} features for {opts.max_lost_s:g} s"
                self._event(t_ns, "tracking_lost", msg)
                self._low_tracks_since = None
                if opts.on_failure == "stop":
                    raise EstimationError(msg, t_ns=t_ns)
                # The filter keeps propagating on the IMU; it is reset only if it diverges.
        else:
            self._low_tracks_since = None

    def reset(self, t_ns: int, why: str) -> None:
        """Start a new filter (it re-initialises from the following IMU data)."""
        self.resets += 1
        self._event(t_ns, "reset", why)
        if self.aiding_data is not None:
            for k, v in self.estimator.stats_summary().items():
                d = self._aiding_prev.setdefault(k, {})
                for s, n in v.items():
                    d[s] = d.get(s, 0) + int(n)
        self._segment_start_ns = int(t_ns)
        self.estimator = self._new_estimator()
        for s in self._imu_history:
            if s.t_ns <= t_ns:
                self.estimator.feed_imu(s)
        self.initialised_at_ns = None
        self._first_frame_ns = t_ns

    def _event(self, t_ns: int, kind: str, message: str) -> None:
        self.events.append(RunEvent(int(t_ns), kind, message))
        level = logging.INFO if kind in ("initialised", "aligned") else logging.WARNING
        log.log(level, "t=%.3f s: %s", t_ns * 1e-9, message)

    def predict(self, t_ns: int) -> Estimate | None:
        if self.initialised_at_ns is None:
            return None
        try:
            return self.estimator.predict(t_ns)
        except EstimationError:
            return None


def transform_estimate(e: Estimate, R_z: np.ndarray, t: np.ndarray) -> Estimate:
    """``e`` mapped by ``p' = R_z p + t``, ``R' = R_z R`` (velocity rotated; the pose covariance's position
    block rotated, the body-frame orientation block unchanged)."""
    from dataclasses import replace

    from vio.geometry import quat_to_rot, rot_to_quat

    R_z = np.asarray(R_z, dtype=float)
    cov = None
    if e.cov_pose is not None:
        T = np.eye(6)
        T[:3, :3] = R_z
        cov = T @ e.cov_pose @ T.T
    return replace(e, quat_xyzw=rot_to_quat(R_z @ quat_to_rot(e.quat_xyzw)), p_IinG=R_z @ e.p_IinG + t,
                   v_IinG=R_z @ e.v_IinG, cov_pose=cov)


# ----------------------------------------------------------------------------------------------
# run directory writer
# ----------------------------------------------------------------------------------------------
class RunWriter:
    """Writes the run directory line by line (flushed), so an interrupted run keeps its results."""

    def __init__(self, out_dir: str | Path, force: bool = False, save_tracks: bool = True) -> None:
        self.dir = Path(out_dir)
        if self.dir.exists() and any(self.dir.iterdir()):
            if not force:
                raise InputError("run directory exists and is not empty; choose another or pass --force "
                                 "(force=True) to replace it", file=self.dir)
            marker = self.dir / "summary.json"
            if not marker.exists():
                raise InputError("refusing to replace a non-empty directory that is not a vio run "
                                 "(no summary.json)", file=self.dir)
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.traj = open(self.dir / "trajectory.txt", "w", buffering=1)  # noqa: SIM115
        self.traj.write("# timestamp(s) tx ty tz qx qy qz qw  (IMU/body pose in the world frame)\n")
        self.imu_rate = open(self.dir / "trajectory_imu_rate.txt", "w", buffering=1)  # noqa: SIM115
        self.imu_rate.write("# timestamp(s) tx ty tz qx qy qz qw  (IMU-rate poses)\n")
        self.cov = open(self.dir / "covariance.csv", "w", buffering=1)  # noqa: SIM115
        write_covariance_header(self.cov)
        self.timing = open(self.dir / "timing.csv", "w", buffering=1)  # noqa: SIM115
        self.timing.write(TIMING_HEADER + "\n")
        self.events = open(self.dir / "events.csv", "w", buffering=1)  # noqa: SIM115
        self.events.write("t_ns,kind,message\n")
        self.tracks = self.status = None
        if save_tracks:
            self.tracks = open(self.dir / "tracks.csv", "w")  # noqa: SIM115
            self.tracks.write("#timestamp [ns],cam_id,feature_id,u,v\n")
            self.status = open(self.dir / "feature_status.csv", "w")  # noqa: SIM115
            self.status.write("t_ns,feature_id,status\n")
        self._n_events = 0
        #: keep the written poses so that :meth:`realign` can rewrite them (runs with aiding)
        self.keep_records = False
        self._frames: list[list] = []        # [t_ns, p, q, cov]
        self._imu: list[list] = []           # [t_ns, p, q]

    def realign(self, R_z: np.ndarray, t: np.ndarray, since_ns: int | None = None) -> int:
        """Map the poses written at or after ``since_ns`` (all when None) by ``p' = R_z p + t`` and rewrite
        trajectory.txt, trajectory_imu_rate.txt and covariance.csv. Returns the number of frames moved."""
        if not self.keep_records:
            raise VioError("realign() needs keep_records")
        from vio.geometry import quat_to_rot, rot_to_quat

        T = np.eye(6)
        T[:3, :3] = R_z
        n = 0
        for rec in self._frames:
            if since_ns is None or rec[0] >= since_ns:
                rec[1] = R_z @ rec[1] + t
                rec[2] = rot_to_quat(R_z @ quat_to_rot(rec[2]))
                if rec[3] is not None:
                    rec[3] = T @ rec[3] @ T.T
                n += 1
        for rec in self._imu:
            if since_ns is None or rec[0] >= since_ns:
                rec[1] = R_z @ rec[1] + t
                rec[2] = rot_to_quat(R_z @ quat_to_rot(rec[2]))
        for fh in (self.traj, self.imu_rate, self.cov):
            fh.seek(0)
            fh.truncate()
        self.traj.write("# timestamp(s) tx ty tz qx qy qz qw  (IMU/body pose in the world frame)\n")
        self.imu_rate.write("# timestamp(s) tx ty tz qx qy qz qw  (IMU-rate poses)\n")
        write_covariance_header(self.cov)
        self.traj.writelines(tum_line(r[0], r[1], r[2]) + "\n" for r in self._frames)
        self.cov.writelines(covariance_line(r[0], r[3]) + "\n" for r in self._frames if r[3] is not None)
        self.imu_rate.writelines(tum_line(r[0], r[1], r[2]) + "\n" for r in self._imu)
        for fh in (self.traj, self.imu_rate, self.cov):
            fh.flush()
        return n

    def write_frame(self, r: FrameResult) -> None:
        self.timing.write(f"{r.t_ns},{r.frame_index},{r.timing['tracking_s']:.6f},{r.timing['propagation_s']:.6f},"
                          f"{r.timing['update_s']:.6f},{r.timing['total_s']:.6f},{r.tracks.num_features}\n")
        if r.estimate is not None:
            e = r.estimate
            self.traj.write(tum_line(r.t_ns, e.p_IinG, e.quat_xyzw) + "\n")
            if e.cov_pose is not None:
                self.cov.write(covariance_line(r.t_ns, e.cov_pose) + "\n")
            if self.keep_records:
                self._frames.append([int(r.t_ns), np.asarray(e.p_IinG, dtype=float), np.asarray(e.quat_xyzw),
                                     None if e.cov_pose is None else np.asarray(e.cov_pose)])
        if self.tracks is not None:
            rows = []
            for cam_id, ct in r.tracks.cameras.items():
                for fid, (u, v) in zip(ct.ids, ct.uv):
                    rows.append(f"{r.t_ns},{cam_id},{int(fid)},{u:.3f},{v:.3f}\n")
            self.tracks.writelines(rows)
            self.status.writelines(f"{r.t_ns},{int(fid)},{s}\n" for fid, s in r.feature_status.items())

    def write_calibration(self, t_ns: int, cal: dict[str, Any]) -> None:
        """One row of ``calibration.csv`` (online calibration): time offset, then per camera ``T_IC`` as
        ``p_CinI`` + ``q_IC`` (xyzw) and the intrinsics; the file is opened at the first row."""
        if getattr(self, "calib_csv", None) is None:
            self.calib_csv = open(self.dir / "calibration.csv", "w", buffering=1)  # noqa: SIM115
            cols = ["t_ns", "time_offset_s", "sigma_time_offset_s"]
            for k, c in enumerate(cal["cameras"]):
                cols += [f"cam{k}_{n}" for n in ("px", "py", "pz", "qx", "qy", "qz", "qw")]
                cols += [f"cam{k}_{n}" for n in ("fx", "fy", "cx", "cy")]
                cols += [f"cam{k}_d{i}" for i in range(len(c["distortion"]))]
            self.calib_csv.write(",".join(cols) + "\n")
        vals = [cal["time_offset_s"], cal.get("sigma_time_offset_s", float("nan"))]
        for c in cal["cameras"]:
            vals += list(c["p_CinI"]) + list(c["q_IC_xyzw"]) + list(c["intrinsics"]) + list(c["distortion"])
        self.calib_csv.write(f"{int(t_ns)}," + ",".join(f"{v:.9g}" for v in vals) + "\n")

    def write_calibration_yaml(self, calib: Calibration, cal: dict[str, Any]) -> Path:
        """The estimated calibration as a Kalibr camchain (``calibration_estimated.yaml``; ``T_cam_imu`` =
        ``T_CI``, ``timeshift_cam_imu`` = ``t_d``) with the run's IMU noise beside it
        (``calibration_estimated_imu.yaml``), readable by ``vio.io.calib.read_calibration``."""
        import yaml

        out: dict[str, Any] = {}
        for k, (cam_id, c) in enumerate(zip(calib.cam_ids, cal["cameras"])):
            cam = calib.cameras[cam_id]
            T_CI = np.linalg.inv(np.asarray(c["T_IC"], dtype=float))
            out[f"cam{k}"] = {"camera_model": cam.model_name, "intrinsics": [float(v) for v in c["intrinsics"]],
                              "distortion_model": cam.distortion_name,
                              "distortion_coeffs": [float(v) for v in c["distortion"]],
                              "resolution": [int(cam.width), int(cam.height)],
                              "T_cam_imu": [[float(v) for v in row] for row in T_CI],
                              "timeshift_cam_imu": float(cal["time_offset_s"])}
        path = self.dir / "calibration_estimated.yaml"
        path.write_text("# estimated online by vio (backend calib_* options)\n" + yaml.safe_dump(out, sort_keys=False))
        n = calib.imu   # the IMU noise beside it (Kalibr imu.yaml), so that the camchain is complete
        imu = {"imu0": {"accelerometer_noise_density": n.accel_noise, "accelerometer_random_walk": n.accel_walk,
                        "gyroscope_noise_density": n.gyro_noise, "gyroscope_random_walk": n.gyro_walk,
                        "update_rate": n.rate_hz}}
        (self.dir / "calibration_estimated_imu.yaml").write_text(
            "# the IMU noise the run used (not estimated)\n" + yaml.safe_dump(imu, sort_keys=False))
        return path

    def write_imu_rate(self, e: Estimate) -> None:
        self.imu_rate.write(tum_line(e.t_ns, e.p_IinG, e.quat_xyzw) + "\n")
        if self.keep_records:
            self._imu.append([int(e.t_ns), np.asarray(e.p_IinG, dtype=float), np.asarray(e.quat_xyzw)])

    def write_events(self, events: list[RunEvent]) -> None:
        for ev in events[self._n_events:]:
            msg = ev.message.replace('"', "'")
            self.events.write(f'{ev.t_ns},{ev.kind},"{msg}"\n')
        self._n_events = len(events)

    def write_summary(self, summary: dict[str, Any]) -> None:
        tmp = self.dir / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2, default=_json_default))
        tmp.replace(self.dir / "summary.json")

    def close(self) -> None:
        for fh in (self.traj, self.imu_rate, self.cov, self.timing, self.events, self.tracks, self.status,
                   getattr(self, "calib_csv", None)):
            if fh is not None:
                fh.close()


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


# ----------------------------------------------------------------------------------------------
# whole-sequence runs
# ----------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    out_dir: Path | None
    summary: dict[str, Any]
    estimates: list[Estimate] = field(default_factory=list)

    def trajectory(self):
        """The per-frame estimates as a :class:`vio.trajectory.Trajectory`."""
        from vio.trajectory import Trajectory

        es = self.estimates
        traj = Trajectory(np.array([e.t_ns for e in es], dtype=np.int64),
                          np.array([e.p_IinG for e in es]).reshape(-1, 3),
                          np.array([e.quat_xyzw for e in es]).reshape(-1, 4))
        covs = [e.cov_pose for e in es]
        if es and all(c is not None for c in covs):
            traj.covariances = np.array(covs)
        return traj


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


def select_calibration(seq, mode: str) -> Calibration:
    """The cameras to use: ``mode`` is a PipelineOptions.cameras value (auto, mono, stereo)."""
    calib: Calibration = seq.calib
    if mode == "mono" or (mode == "auto" and not calib.is_stereo):
        return calib.mono(calib.cam_ids[0])
    if mode == "stereo" and not calib.is_stereo:
        raise InputError("stereo requested, but the sequence has only one camera", file=seq.path)
    return calib


def run(sequence: Any, config: VioConfig | str | Path | None = None, out_dir: str | Path | None = None, *,
        force: bool = False, tracks_file: str | Path | None = None, tracks_normalized: bool = False,
        rerun: Any = None, keep_estimates: bool = True) -> RunResult:
    """Run vio on a sequence (path or opened Sequence); write ``out_dir`` if given.

    ``rerun``: a :class:`vio.viz.rerun_log.RunLogger` (or None). ``tracks_file``: use these tracks
    (external track format) instead of the front end.
    """
    from threadpoolctl import threadpool_limits

    # The filter's matrices are small (<= ~100x100): a BLAS thread pool only adds overhead, and on a
    # busy machine a lot of it (a 3000x67 QR took 1.5 s instead of 20 ms with the default pool).
    with threadpool_limits(limits=1, user_api="blas"):
        return _run(sequence, config, out_dir, force=force, tracks_file=tracks_file,
                    tracks_normalized=tracks_normalized, rerun=rerun, keep_estimates=keep_estimates)


def _run(sequence: Any, config: VioConfig | str | Path | None, out_dir: str | Path | None, *, force: bool,
         tracks_file: str | Path | None, tracks_normalized: bool, rerun: Any, keep_estimates: bool) -> RunResult:
    from vio.io.sequence import open_sequence

    cfg = config if isinstance(config, VioConfig) else load_config(config)
    opts = cfg.pipeline
    seq = sequence if hasattr(sequence, "events") else None
    if seq is None:
        cams = [0] if opts.cameras == "mono" else None
        seq = open_sequence(sequence, cameras=cams)
    calib = select_calibration(seq, opts.cameras)
    tracks_source = None
    if tracks_file is not None:
        from vio.io.tracks import read_tracks

        tracks_source = read_tracks(tracks_file, calib, normalized=tracks_normalized)
    aiding = None
    seq_path = Path(getattr(seq, "path", sequence))
    if opts.use_aiding and seq_path.is_dir():
        from vio.io.aiding import read_aiding

        aiding = read_aiding(seq_path)
        if not (aiding.fixes or aiding.ranges):
            aiding = None
    pipe = Pipeline(calib, cfg, tracks_source=tracks_source, aiding=aiding)
    writer = RunWriter(out_dir, force=force, save_tracks=opts.save_tracks) if out_dir is not None else None
    aid_queue: list = []
    if pipe.aiding_active:
        from vio.sim.aiding import by_arrival

        aid_queue = by_arrival(pipe.aiding_data.fixes, pipe.aiding_data.ranges)
        log.info("aiding: %d position fixes, %d ranges (%d anchors)", len(pipe.aiding_data.fixes),
                 len(pipe.aiding_data.ranges), len(pipe.aiding_data.anchors))
        if writer:
            writer.keep_records = True
    aid_next = 0

    t_first = int(seq.frame_times_ns[0]) if len(seq.frame_times_ns) else 0
    t_start = t_first + int(opts.start_s * 1e9)
    t_stop = t_start + int(opts.duration_s * 1e9) if opts.duration_s > 0 else None
    frames_total = int(np.sum((seq.frame_times_ns >= t_start) & ((seq.frame_times_ns <= t_stop)
                                                                 if t_stop is not None else True)))
    summary: dict[str, Any] = {
        "status": "running", "sequence": str(getattr(seq, "path", sequence)), "cameras": calib.cam_ids,
        "config": pipe.config.to_dict(), "versions": package_versions(),
        "input_fingerprint": input_fingerprint(Path(getattr(seq, "path", sequence))),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if writer:
        writer.write_summary(summary)
    frame_times: list[float] = []
    tracks_per_frame: list[int] = []
    estimates: list[Estimate] = []
    n_frames = 0
    t_seq0 = t_seq1 = None
    wall0 = time.perf_counter()
    bar = _progress(frames_total, opts.progress)
    last_frame_ns = None
    imu_rate_pending: list[int] = []
    status = "finished"
    error: str | None = None
    try:
        for item in _events_window(seq, calib.cam_ids, t_start, t_stop, imu_lead_ns(calib, cfg.backend)):
            # aiding measurements reach the filter once the stream time passes their arrival time
            while aid_next < len(aid_queue) and aid_queue[aid_next].arrival <= item.t_ns:
                pipe.feed_aiding(aid_queue[aid_next])
                aid_next += 1
            if isinstance(item, ImuSample):
                pipe.feed_imu(item)
                if writer and opts.imu_rate_output and last_frame_ns is not None:
                    imu_rate_pending.append(item.t_ns)
                continue
            if writer and imu_rate_pending:
                for t in imu_rate_pending:
                    e = pipe.predict(t)
                    if e is not None:
                        writer.write_imu_rate(e)
                imu_rate_pending.clear()
            r = pipe.feed_frame(item)
            if r.alignment is not None:
                since = pipe._segment_start_ns
                if writer:
                    writer.realign(r.alignment.R_z, r.alignment.t, since)
                estimates = [transform_estimate(e, r.alignment.R_z, r.alignment.t)
                             if since is None or e.t_ns >= since else e for e in estimates]
            last_frame_ns = r.t_ns
            n_frames += 1
            t_seq0 = r.t_ns if t_seq0 is None else t_seq0
            t_seq1 = r.t_ns
            frame_times.append(r.timing["total_s"])
            tracks_per_frame.append(r.tracks.num_features)
            if r.estimate is not None and keep_estimates:
                estimates.append(r.estimate)
            if writer:
                writer.write_frame(r)
                writer.write_events(pipe.events)
                cal_fn = getattr(pipe.estimator, "calibration_estimate", None)
                if r.estimate is not None and cal_fn is not None and getattr(pipe.estimator, "online_calib", None):
                    writer.write_calibration(r.t_ns, cal_fn())
            if rerun is not None:
                rerun.log_frame(item, r.tracks, r.estimate, r.feature_status, r.timing)
                lms = pipe.slam_landmarks()
                if lms is not None and r.estimate is not None:
                    rerun.log_landmarks(*lms)
            if bar is not None:
                wall = time.perf_counter() - wall0
                seq_s = (t_seq1 - t_seq0) * 1e-9
                bar.update(1)
                if n_frames % 10 == 0:
                    bar.set_postfix_str(f"{n_frames / wall:.1f} frames/s, {seq_s / wall:.2f}x real time")
    except KeyboardInterrupt:
        status = "interrupted"
        error = "interrupted by the user"
        log.warning("interrupted after %d frames; the run directory keeps what was done", n_frames)
    except VioError as e:
        status = "failed"
        error = str(e)
        if writer is None:
            raise
        log.error("%s", e)
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        duration = (t_seq1 - t_seq0) * 1e-9 if t_seq0 is not None else 0.0
        ft = np.array(frame_times) if frame_times else np.zeros(1)
        summary.update({
            "status": status, "error": error, "frames": n_frames, "frames_with_estimate": len(estimates),
            "duration_s": duration, "wall_time_s": wall,
            "real_time_factor": duration / wall if wall > 0 else None,
            "frame_time_median_ms": float(np.median(ft) * 1e3),
            "frame_time_p95_ms": float(np.percentile(ft, 95) * 1e3),
            "tracks_per_frame_mean": float(np.mean(tracks_per_frame)) if tracks_per_frame else 0.0,
            "initialised_at_s": (pipe.initialised_at_ns - t_seq0) * 1e-9
            if pipe.initialised_at_ns is not None and t_seq0 is not None else None,
            "resets": pipe.resets,
            "events": [{"t_ns": e.t_ns, "kind": e.kind, "message": e.message} for e in pipe.events],
            "skipped_frames": getattr(seq, "skipped", None),
            **({"slam_landmarks_initialised": int(pipe.estimator.slam.total_initialized),
                "slam_landmarks_at_end": len(pipe.estimator.slam.landmarks)}
               if getattr(pipe.estimator, "slam", None) is not None else {}),
            **({"aiding": pipe.aiding_stats(),
                "aiding_alignment": [a.to_dict() for a in pipe.alignments]} if pipe.aiding_active else {}),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        })
        cal_est = None
        if getattr(pipe.estimator, "online_calib", None) is not None and pipe.estimator.initialized:
            cal_est = pipe.estimator.calibration_estimate()
            summary["calibration_estimate"] = cal_est
        if writer:
            if cal_est is not None:
                writer.write_calibration_yaml(calib, cal_est)
            writer.write_events(pipe.events)
            writer.write_summary(summary)
            writer.close()
    if status == "interrupted":
        raise KeyboardInterrupt
    return RunResult(Path(out_dir) if out_dir is not None else None, summary, estimates)


def imu_lead_ns(calib: Calibration, backend: Any) -> int:
    """How far past a frame's stamp the IMU must be given before the frame: the camera-IMU time offset
    when positive (``t_imu = t_cam + t_d``), plus 3σ of its prior when the filter estimates it."""
    lead = max(float(calib.time_offset_s), 0.0)
    if backend.calib.time_offset:
        lead = max(float(calib.time_offset_s), 0.0) + 3.0 * float(backend.calib.sigma_time_offset)
    return int(round(lead * 1e9))


def _events_window(seq, cam_ids: list[int], t_start: int, t_stop: int | None, lead_ns: int = 0
                   ) -> Iterator[ImuSample | CameraFrame]:
    """The sequence's time-ordered stream limited to [t_start - 1 s of IMU, t_stop]; frames are delayed until
    the IMU reaches ``t_frame + lead_ns`` (see :func:`imu_lead_ns`)."""
    imu_from = t_start - 1_000_000_000
    events = seq.events(lead_ns=lead_ns) if lead_ns > 0 else seq.events()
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


def _progress(total: int, enabled: bool):
    if not enabled or not sys.stderr.isatty() and not _force_progress():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True, mininterval=0.5)


def _force_progress() -> bool:
    import os

    return os.environ.get("VIO_PROGRESS", "") == "1"


def run_and_evaluate(sequence: str | Path, config: VioConfig | str | Path | None, seed: int | None,
                     out_dir: str | Path, reference: str | Path | None = None, align: str = "se3"
                     ) -> dict[str, Any]:
    """One batch task: run vio on ``sequence`` into ``out_dir`` and evaluate against ``reference``
    (default: the sequence's own ground truth). Returns a flat dict of figures (for ``vio bench``)."""
    from vio.eval import evaluate
    from vio.io.sequence import open_sequence

    seq = open_sequence(sequence)
    res = run(seq, config, out_dir, force=True)
    # A reference path goes to evaluate() as is, so a non-metric `vio reference` switches to Sim(3).
    ref = reference if reference is not None else seq.groundtruth
    out = {"sequence": str(sequence), "seed": seed, "frames": res.summary["frames"],
           "real_time_factor": res.summary["real_time_factor"],
           "frame_time_median_ms": res.summary["frame_time_median_ms"], "status": res.summary["status"]}
    if ref is None or not res.estimates:
        return out
    ev = evaluate(res.trajectory(), ref, align=align)
    d = ev.to_dict() if hasattr(ev, "to_dict") else dict(ev)
    for k in ("ate_trans_rmse_m", "ate_rot_rmse_deg", "nees_pos", "nees_rot"):
        out[k] = d.get(k)
    return out
