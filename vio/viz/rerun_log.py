"""Log a VIO run to rerun (https://rerun.io), live or to an ``.rrd`` file.

:class:`RunLogger` is what the pipeline and ``vio play`` call once per camera frame. Everything is logged on
two timelines: ``sensor_time`` (the frame's timestamp: an absolute timestamp for epoch-based clocks such as
EuRoC's, a duration since zero for simulated clocks that start near 0) and ``frame`` (the frame index).

Entity layout (see :data:`ENTITY_PATHS`):

* ``world`` — the global frame G (z up). ``world/trajectory/estimate/seg_NNNN`` the estimated IMU path as
  line strips of at most :data:`SEGMENT_POINTS` points (the last segment is re-logged each frame, finished
  segments stay, so each frame costs O(segment) and the viewer shows the path so far at any time);
  ``world/reference/<name>`` a reference trajectory (static line) and ``.../<name>/pose`` its position over
  time; ``world/reference/points`` the reference point cloud; ``world/landmarks`` SLAM landmarks;
  ``world/covariance`` the 3-sigma position ellipsoid.
* ``world/body`` — the current IMU pose ``T_GI`` (Transform3D + axes); ``world/body/cam<k>`` the extrinsic
  ``T_IC`` (static); ``world/body/cam<k>/image`` the pinhole (real intrinsics and resolution) with the image
  and ``.../image/features`` the tracked features coloured by what the filter did with them
  (:data:`STATUS_COLORS`; class ids with an annotation context, so the viewer shows the status as a label).
* ``plots/...`` — time series: velocity, gyro/accel biases, position sigma, NEES (when truth is known),
  tracks per frame (total and per status) and per-stage timing in milliseconds.

Sizes of lines and markers are given in UI points (negative radii in rerun), so they look the same in a
desk-sized simulation and a building-sized recording.

Logging is cheap when off (``enabled=False`` makes every method return at once and rerun is never imported)
and rate-limited when on: images (and the features drawn on them) every ``image_every`` frames, JPEG-encoded
unless ``jpeg_quality=None``.
"""

from __future__ import annotations

import atexit
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import ConfigError, VioError

if TYPE_CHECKING:
    from vio.calib import Calibration
    from vio.trajectory import Trajectory
    from vio.types import CameraFrame, Estimate, FrameTracks

log = logging.getLogger(__name__)

#: Timelines every time-varying entity is logged on.
TIMELINE_SENSOR = "sensor_time"
TIMELINE_FRAME = "frame"

#: Points per trajectory line-strip segment (the last one is re-logged every frame).
SEGMENT_POINTS = 100

#: Time series are buffered and sent as columns every this many frames (and on flush/close).
SERIES_FLUSH_FRAMES = 10

#: Longest wait for the stream to drain on flush/close (a viewer that went away must not hang the run).
FLUSH_TIMEOUT_S = 30.0

#: rerun's ports: the gRPC data server and the web viewer (a busy default port is replaced by a free one).
GRPC_PORT = 9876
WEB_PORT = 9090
#: The address servers bind unless told otherwise: this machine only.
LOOPBACK = "127.0.0.1"
#: Longest wait for the web viewer process to listen.
WEB_VIEWER_START_S = 20.0

#: Sensor times at or above this many nanoseconds (~11.6 days) are treated as epoch timestamps.
EPOCH_THRESHOLD_NS = 10**15

#: Feature status -> (class id, RGB colour). "tracked" is the default for features without a status.
STATUS_COLORS: dict[str, tuple[int, tuple[int, int, int]]] = {
    "tracked": (1, (255, 220, 0)),
    "msckf": (2, (0, 220, 0)),
    "slam": (3, (0, 160, 255)),
    "rejected_chi2": (4, (255, 0, 0)),
    "rejected_triangulation": (5, (255, 120, 0)),
    "lost": (6, (200, 0, 200)),
}
UNKNOWN_STATUS = (0, (255, 255, 255))
ESTIMATE_COLOR = (255, 80, 80)

ENTITY_PATHS = {
    "world": "world",
    "body": "world/body",
    "estimate": "world/trajectory/estimate",
    "reference": "world/reference",
    "points": "world/reference/points",
    "landmarks": "world/landmarks",
    "covariance": "world/covariance",
    "velocity": "plots/velocity",
    "bias_gyro": "plots/bias_gyro",
    "bias_accel": "plots/bias_accel",
    "sigma_pos": "plots/sigma_pos",
    "nees": "plots/nees",
    "tracks": "plots/tracks",
    "timing": "plots/timing_ms",
    "noise": "plots/noise",
}

#: The noise series (``log_frame(noise=...)``): key, label.
NOISE_SERIES = (("gyro_noise", "gyro [rad/s/√Hz]"), ("accel_noise", "accel [m/s²/√Hz]"),
                ("pixel_noise_px", "pixel [px]"))

_SERIES_NAMES = {
    "velocity": ["vx [m/s]", "vy [m/s]", "vz [m/s]"],
    "bias_gyro": ["bg x [rad/s]", "bg y [rad/s]", "bg z [rad/s]"],
    "bias_accel": ["ba x [m/s²]", "ba y [m/s²]", "ba z [m/s²]"],
    "sigma_pos": ["σx [m]", "σy [m]", "σz [m]"],
    "nees": ["NEES position", "NEES rotation"],
}


_XYZ = [(230, 60, 60), (60, 180, 60), (60, 110, 230)]
_SERIES_COLORS = {"velocity": _XYZ, "bias_gyro": _XYZ, "bias_accel": _XYZ, "sigma_pos": _XYZ,
                  "nees": [(255, 140, 0), (150, 80, 220)]}


def cam_entity(cam_id: int) -> str:
    return f"world/body/cam{cam_id}"


def image_entity(cam_id: int) -> str:
    return f"{cam_entity(cam_id)}/image"


def features_entity(cam_id: int) -> str:
    return f"{image_entity(cam_id)}/features"


def default_blueprint(cam_ids: Sequence[int] = (0, 1)) -> Any:
    """The default layout: 3D view over camera views on the left, time-series panels on the right."""
    import rerun.blueprint as rrb

    cams = [rrb.Spatial2DView(origin=image_entity(k), name=f"cam{k}") for k in cam_ids]
    left = [rrb.Spatial3DView(origin="world", name="3D")]
    if cams:
        left.append(rrb.Horizontal(*cams))
    plots = [
        rrb.TimeSeriesView(origin=ENTITY_PATHS["tracks"], name="tracks per frame"),
        rrb.TimeSeriesView(origin=ENTITY_PATHS["timing"], name="timing [ms]"),
        rrb.TimeSeriesView(origin=ENTITY_PATHS["velocity"], name="velocity"),
        rrb.TimeSeriesView(origin=ENTITY_PATHS["sigma_pos"], name="position σ"),
        rrb.TimeSeriesView(origin=ENTITY_PATHS["nees"], name="NEES"),
        rrb.Tabs(rrb.TimeSeriesView(origin=ENTITY_PATHS["bias_gyro"], name="gyro bias"),
                 rrb.TimeSeriesView(origin=ENTITY_PATHS["bias_accel"], name="accel bias")),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left, row_shares=[3, 2][: len(left)]), rrb.Vertical(*plots),
                       column_shares=[3, 2]),
        rrb.TimePanel(timeline=TIMELINE_SENSOR, state="collapsed"),
        collapse_panels=True,
    )


def ellipsoid_from_covariance(cov: ArrayLike, n_sigma: float = 3.0) -> tuple[NDArray[np.float64],
                                                                              NDArray[np.float64]]:
    """Half sizes and rotation quaternion (xyzw) of the ``n_sigma`` ellipsoid of a 3x3 covariance.

    The ellipsoid's axes are the eigenvectors, its half sizes ``n_sigma * sqrt(eigenvalue)``.
    """
    from vio.geometry import rot_to_quat

    C = np.asarray(cov, dtype=float).reshape(3, 3)
    vals, vecs = np.linalg.eigh(0.5 * (C + C.T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    return n_sigma * np.sqrt(np.clip(vals, 0.0, None)), rot_to_quat(vecs)


# ----------------------------------------------------------------------------------------------
# serving: a gRPC data server in this process and the web viewer (static files) in a rerun process,
# both bound to one address (loopback unless asked)
# ----------------------------------------------------------------------------------------------
def rerun_binary() -> str | None:
    """The rerun viewer/CLI executable of the installed rerun-sdk (the binary itself, not a Python wrapper),
    or one on the PATH; ``None`` when there is none."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def rerun_command() -> str:
    """How a user starts the viewer: the ``rerun`` beside this Python (a venv's ``bin/rerun``, which need not be
    on the PATH), else ``rerun`` from the PATH, else ``python -m rerun_cli``."""
    beside = Path(sys.executable).parent / "rerun"
    if beside.exists():
        return str(beside)
    if shutil.which("rerun"):
        return "rerun"
    return f"{sys.executable} -m rerun_cli"


def _is_unspecified(host: str) -> bool:
    return host in ("0.0.0.0", "::")


def url_host(host: str) -> str:
    """The host part of a URL that reaches a server bound to ``host`` from this machine."""
    if _is_unspecified(host):
        return LOOPBACK
    return f"[{host}]" if ":" in host else host


def free_port(host: str, preferred: int | None = None) -> int:
    """``preferred`` when it can be bound on ``host`` now, else a port the system picks."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    for port in ([preferred] if preferred else []) + [0]:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise VioError(f"cannot listen on {host}: no free port")


def _die_with_parent() -> Any:
    """A ``preexec_fn`` that makes the child get SIGTERM when this process dies (Linux), resolved before fork."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes
        import signal

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.3):
            return True
    except OSError:
        return False


def spawn_viewer(port: int = GRPC_PORT, wait_s: float = 5.0) -> str:
    """A native rerun viewer listening on 127.0.0.1:``port`` (rerun's own ``spawn`` listens on every interface);
    one already listening there is reused. Returns its URL. The viewer outlives this process, as rerun's does."""
    url = f"rerun+http://{LOOPBACK}:{port}/proxy"
    if _accepts(LOOPBACK, port):
        return url
    exe = rerun_binary()
    if exe is None:
        raise VioError("cannot spawn a rerun viewer: no rerun executable (it comes with the rerun-sdk package)")
    subprocess.Popen([exe, "--port", str(port), "--bind", LOOPBACK, "--expect-data-soon"], stdin=subprocess.DEVNULL,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.monotonic()
    while not _accepts(LOOPBACK, port):
        if time.monotonic() - t0 > wait_s:
            log.warning("the rerun viewer did not start within %g s (no display?); logging to %s anyway", wait_s, url)
            break
        time.sleep(0.1)
    return url


class WebViewer:
    """rerun's web viewer (HTML + Wasm, no data) served by a ``rerun --serve-web --bind HOST`` process, pointed
    at a gRPC data server. The SDK's own ``serve_web_viewer`` cannot choose its address (it listens on every
    interface), the rerun executable can."""

    def __init__(self, host: str, port: int, grpc_url: str) -> None:
        exe = rerun_binary()
        if exe is None:
            raise VioError("cannot serve the web viewer: no rerun executable (it comes with the rerun-sdk package)")
        self.host, self.port, self.grpc_url = host, int(port), grpc_url
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 - closed in stop()
        cmd = [exe, "--serve-web", "--bind", host, "--web-viewer-port", str(self.port), grpc_url]
        self.proc: subprocess.Popen | None = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            env={**os.environ, "BROWSER": "true"}, preexec_fn=_die_with_parent())
        atexit.register(self.stop)
        self._wait_listening()

    @property
    def url(self) -> str:
        """The page to open: the viewer, told where the data is."""
        return f"http://{url_host(self.host)}:{self.port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def _output(self) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace").strip()

    def _wait_listening(self) -> None:
        t0 = time.monotonic()
        while True:
            if self.proc.poll() is not None:
                out = self._output().splitlines()
                self.stop()
                raise VioError(f"the rerun web viewer did not start on {self.host}:{self.port}: "
                               f"{out[-1] if out else 'exit code ' + str(self.proc.returncode)}")
            try:
                with socket.create_connection((url_host(self.host).strip("[]"), self.port), timeout=0.5):
                    return
            except OSError:
                if time.monotonic() - t0 > WEB_VIEWER_START_S:
                    self.stop()
                    raise VioError(f"the rerun web viewer did not listen on {self.host}:{self.port} within "
                                   f"{WEB_VIEWER_START_S:g} s") from None
                time.sleep(0.1)

    def stop(self) -> None:
        """Stop the viewer process (safe to call twice)."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc is not None:
            self._log.close()



class RunLogger:
    """Send a VIO run to rerun. See the module docstring for what goes where.

    ``save`` writes an ``.rrd`` file, ``connect`` streams to a running viewer (a ``rerun+http://.../proxy``
    URL, or ``""`` for the default local viewer), ``serve`` hosts a gRPC data server on ``grpc_port`` plus a
    web viewer on ``web_port`` (None: rerun's 9876 and 9090, or a free port when taken; 0: a free port), both
    listening on ``host`` only — this machine (127.0.0.1) unless another address is given; :attr:`viewer_url`
    and :attr:`grpc_url` say where. Several may be combined. With none of them, a native viewer is spawned
    (as rerun's own scripts do, but listening on 127.0.0.1 only: :func:`spawn_viewer`). ``calib`` gives the
    camera frusta and extrinsics; with ``None`` images are still logged, just not placed in 3D.
    """

    def __init__(self, calib: Calibration | None, *, save: str | Path | None = None, connect: str | None = None,
                 serve: bool = False, image_every: int = 1, app_id: str = "vio", enabled: bool = True,
                 jpeg_quality: int | None = 80, host: str = LOOPBACK, grpc_port: int | None = None,
                 web_port: int | None = None, recording_id: str | None = None,
                 image_plane_distance: float = 0.15) -> None:
        self.enabled = bool(enabled)
        if image_every < 1:
            raise ConfigError(f"image_every must be >= 1, got {image_every}")
        self.calib = calib
        self.image_every = int(image_every)
        self.jpeg_quality = jpeg_quality
        self.image_plane_distance = float(image_plane_distance)
        self.frames_logged = 0
        self._rec = None
        self._web: WebViewer | None = None
        self.grpc_url: str | None = None
        self.viewer_url: str | None = None
        if not self.enabled:
            return
        import rerun as rr

        self._rr = rr
        self._rec = rr.RecordingStream(app_id, recording_id=recording_id)
        self._time_kind: str | None = None
        self._traj_pts: list[NDArray[np.float64]] = []
        self._traj_seg = 0
        self._last_uv: dict[int, dict[int, NDArray[np.float64]]] = {}
        self._cams_set_up: set[int] = set()
        self._series_set_up: set[str] = set()
        self._series_buf: dict[str, tuple[list[int], list[int], list[NDArray[np.float64]]]] = {}
        self._t_now = 0
        self._frame_now = 0
        self._first_estimate: Estimate | None = None
        self._truth: Trajectory | None = None
        self._explicit_nees = False
        self._pending_nees: tuple[tuple[int, int], list[float]] | None = None
        self._pending_refs: list[tuple[Trajectory, str, tuple[int, int, int]]] = []
        self._frame_counter = 0
        cam_ids = calib.cam_ids if calib is not None else [0, 1]
        blueprint = default_blueprint(cam_ids)
        sinks = []
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect or None))
        web = None
        if serve:
            server, web = self._grpc_server(host, grpc_port, web_port)
            sinks.append(server)
        if sinks:
            try:
                self._rec.set_sinks(*sinks, default_blueprint=blueprint)
            except RuntimeError as e:  # e.g. the gRPC port is taken
                raise VioError(f"rerun: {e}") from None
        else:
            self._rec.set_sinks(self._rr.GrpcSink(spawn_viewer()), default_blueprint=blueprint)
        if web is not None:
            self._web = WebViewer(host, web, self.grpc_url)
            self.viewer_url = self._web.url
            log.info("rerun web viewer on %s (data at %s)", self.viewer_url, self.grpc_url)
        self._log_static()
        for k in cam_ids if calib is not None else []:
            self._setup_camera(k)

    def _grpc_server(self, host: str, grpc_port: int | None, web_port: int | None) -> tuple[Any, int]:
        """The gRPC server sink on ``host`` and the port the web viewer will use (its page fetches the data
        from the server: that origin is allowed)."""
        g = free_port(host, GRPC_PORT) if grpc_port is None else (grpc_port or free_port(host))
        w = free_port(host, WEB_PORT) if web_port is None else (web_port or free_port(host))
        self.grpc_url = f"rerun+http://{url_host(host)}:{g}/proxy"
        origins = [f"http://*:{w}"] if _is_unspecified(host) else [f"http://{url_host(host)}:{w}"]
        try:
            return self._rr.GrpcServerSink(bind_ip=host, port=g, cors_allow_origin=origins), w
        except RuntimeError as e:
            raise VioError(f"rerun: cannot serve on {host}:{g}: {e}") from None

    # ------------------------------------------------------------------------------------------
    # helpers
    # ------------------------------------------------------------------------------------------
    @property
    def recording(self) -> Any:
        """The underlying ``rerun.RecordingStream`` (``None`` when disabled)."""
        return self._rec

    def _log(self, path: str, *archetypes: Any, static: bool = False) -> None:
        self._rec.log(path, *archetypes, static=static)

    def _log_static(self) -> None:
        rr = self._rr
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        infos = [rr.AnnotationInfo(id=cid, label=name, color=col) for name, (cid, col) in STATUS_COLORS.items()]
        infos.append(rr.AnnotationInfo(id=UNKNOWN_STATUS[0], label="unknown", color=UNKNOWN_STATUS[1]))
        self._log("/", rr.AnnotationContext(infos), static=True)
        self._log(ENTITY_PATHS["body"], rr.TransformAxes3D(0.15), static=True)

    def _setup_camera(self, cam_id: int) -> None:
        if cam_id in self._cams_set_up:
            return
        self._cams_set_up.add(cam_id)
        if self.calib is None or cam_id not in self.calib.cameras:
            return
        rr = self._rr
        cam = self.calib.cameras[cam_id]
        T = np.asarray(self.calib.T_IC[cam_id], dtype=float)
        self._log(cam_entity(cam_id), rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        self._log(image_entity(cam_id),
                  rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=self.image_plane_distance),
                  static=True)

    def _series(self, key: str, path: str, values: ArrayLike, names: list[str] | None = None,
                colors: list[tuple[int, int, int]] | None = None, at: tuple[int, int] | None = None) -> None:
        rr = self._rr
        if path not in self._series_set_up:
            self._series_set_up.add(path)
            names = names if names is not None else _SERIES_NAMES.get(key)
            colors = colors if colors is not None else _SERIES_COLORS.get(key)
            if names is not None:
                self._log(path, rr.SeriesLines(names=names, colors=colors), static=True)
        # buffered: sent as columns every SERIES_FLUSH_FRAMES frames (a few times cheaper than one log per value)
        buf = self._series_buf.setdefault(path, ([], [], []))
        t_ns, frame = at if at is not None else (self._t_now, self._frame_now)
        buf[0].append(t_ns)
        buf[1].append(frame)
        buf[2].append(np.atleast_1d(np.asarray(values, dtype=float)))

    def _emit_pending_nees(self) -> None:
        if self._pending_nees is not None:
            at, vals = self._pending_nees
            self._pending_nees = None
            self._series("nees", ENTITY_PATHS["nees"], vals, at=at)

    def _flush_series(self) -> None:
        rr = self._rr
        for path, (ts, fs, vals) in self._series_buf.items():
            if not ts:
                continue
            self._rec.send_columns(path, indexes=[self._time_column(np.array(ts, dtype=np.int64)),
                                                  rr.TimeColumn(TIMELINE_FRAME, sequence=np.array(fs, dtype=np.int64))],
                                   columns=rr.Scalars.columns(scalars=np.array(vals)))
            ts.clear()
            fs.clear()
            vals.clear()

    def _time_kwargs(self, t_ns: int) -> dict[str, Any]:
        if self._time_kind is None:
            self._time_kind = "timestamp" if t_ns >= EPOCH_THRESHOLD_NS else "duration"
        if self._time_kind == "timestamp":
            return {"timestamp": np.datetime64(int(t_ns), "ns")}
        return {"duration": np.timedelta64(int(t_ns), "ns")}

    def _time_column(self, t_ns: NDArray[np.int64]) -> Any:
        t_ns = np.asarray(t_ns, dtype=np.int64)
        if self._time_kind is None:
            self._time_kind = "timestamp" if t_ns.size and t_ns[0] >= EPOCH_THRESHOLD_NS else "duration"
        if self._time_kind == "timestamp":
            return self._rr.TimeColumn(TIMELINE_SENSOR, timestamp=t_ns.astype("datetime64[ns]"))
        return self._rr.TimeColumn(TIMELINE_SENSOR, duration=t_ns.astype("timedelta64[ns]"))

    def set_time(self, t_ns: int, frame_index: int | None = None) -> None:
        """Set the current time on both timelines (``frame`` only when ``frame_index`` is given)."""
        if not self.enabled:
            return
        self._rec.set_time(TIMELINE_SENSOR, **self._time_kwargs(int(t_ns)))
        self._t_now = int(t_ns)
        if frame_index is not None:
            self._rec.set_time(TIMELINE_FRAME, sequence=int(frame_index))
            self._frame_now = int(frame_index)

    # ------------------------------------------------------------------------------------------
    # per frame
    # ------------------------------------------------------------------------------------------
    def log_frame(self, frame: CameraFrame | None, tracks: FrameTracks | None, estimate: Estimate | None,
                  feature_status: Mapping[int, str] | None = None, timing: Mapping[str, float] | None = None,
                  *, t_ns: int | None = None, frame_index: int | None = None, num_tracks: int | None = None,
                  noise: Mapping[str, float] | None = None) -> None:
        """Log one camera frame: images + features (every ``image_every`` frames), pose, trajectory,
        covariance, velocity/biases and the per-frame counters.

        ``frame`` may be ``None`` (replaying a run without images); the time is then taken from ``tracks``,
        ``estimate`` or ``t_ns``. ``feature_status`` maps feature id to one of :data:`STATUS_COLORS`;
        ``timing`` maps stage name to seconds. ``num_tracks`` is logged as the track count when ``tracks``
        is not given (a replayed run with timing.csv but no tracks.csv). ``noise``: the noise the filter uses
        (``Estimator.noise_estimate``: identified at the stand-still, adapted from the innovations).
        """
        if not self.enabled:
            return
        if t_ns is None:
            for src in (frame, tracks, estimate):
                if src is not None:
                    t_ns = src.t_ns
                    break
            else:
                raise VioError("log_frame needs a frame, tracks, an estimate or t_ns")
        if frame_index is None:
            frame_index = frame.index if frame is not None else (
                tracks.frame_index if tracks is not None else self._frame_counter)
        self._frame_counter += 1
        self._emit_pending_nees()  # the previous frame's (no log_truth_at came for it)
        self.set_time(int(t_ns), frame_index)
        status = dict(feature_status or {})
        draw = (self.frames_logged % self.image_every) == 0
        self.frames_logged += 1

        if draw and frame is not None:
            for k in frame.cam_ids:
                self._log_image(k, frame.image(k))
        if tracks is not None:
            for k, ct in tracks.cameras.items():
                self._setup_camera(k)
                uv = np.asarray(ct.uv, dtype=float).reshape(-1, 2)
                ids = np.asarray(ct.ids, dtype=np.int64).reshape(-1)
                if draw:
                    self._log_features(k, ids, uv, status)
                self._last_uv[k] = dict(zip(ids.tolist(), uv))
            counts: dict[str, int] = {"total": tracks.num_features}
        else:
            counts = {} if num_tracks is None else {"total": int(num_tracks)}
        if feature_status is not None:  # every status every frame (zeros too), so the series have no gaps
            for s in STATUS_COLORS:
                counts.setdefault(s, 0)
        for s in status.values():
            counts[s] = counts.get(s, 0) + 1
        for name, n in counts.items():
            col = (200, 200, 200) if name == "total" else STATUS_COLORS.get(name, UNKNOWN_STATUS)[1]
            self._series("tracks", f"{ENTITY_PATHS['tracks']}/{name}", [n], names=[name], colors=[col])
        if timing:
            for name, sec in timing.items():
                label = name[:-2] if name.endswith("_s") else name
                self._series("timing", f"{ENTITY_PATHS['timing']}/{label}", [1e3 * float(sec)], names=[label])
        for key, label in NOISE_SERIES if noise else ():
            if key in noise:
                self._series("noise", f"{ENTITY_PATHS['noise']}/{key}", [float(noise[key])], names=[label])
        if estimate is not None:
            self._log_estimate(estimate)
        if self._frame_counter % SERIES_FLUSH_FRAMES == 0:
            self._flush_series()

    def _log_image(self, cam_id: int, img: NDArray) -> None:
        rr = self._rr
        self._setup_camera(cam_id)
        if self.jpeg_quality is not None:
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY,
                                                                        int(self.jpeg_quality)])
            if ok:
                self._log(image_entity(cam_id), rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
                return
        self._log(image_entity(cam_id), rr.Image(img))

    def _log_features(self, cam_id: int, ids: NDArray[np.int64], uv: NDArray[np.float64],
                      status: Mapping[int, str]) -> None:
        rr = self._rr
        # features the filter used or dropped this frame but that are no longer tracked: last known position
        prev = self._last_uv.get(cam_id, {})
        current = set(ids.tolist())
        extra = [i for i in status if i not in current and i in prev]
        if extra:
            ids = np.concatenate([ids, np.asarray(extra, dtype=np.int64)])
            uv = np.vstack([uv, np.array([prev[i] for i in extra])])
        cls = np.array([STATUS_COLORS.get(status.get(int(i), "tracked"), UNKNOWN_STATUS)[0] for i in ids],
                       dtype=np.uint16)
        self._log(features_entity(cam_id), rr.Points2D(uv, class_ids=cls, radii=[3.0] if len(uv) else None))

    def _log_estimate(self, est: Estimate) -> None:
        rr = self._rr
        if self._first_estimate is None:
            self._first_estimate = est
            for traj, name, color in self._pending_refs:
                self._send_reference(self._align_to_first_estimate(traj, name), name, color)
            self._pending_refs.clear()
        p = np.asarray(est.p_IinG, dtype=float).reshape(3)
        if self._truth is not None and not self._explicit_nees and est.cov_pose is not None:
            self._log_auto_nees(est)
        q = np.asarray(est.quat_xyzw, dtype=float).reshape(4)
        self._log(ENTITY_PATHS["body"], rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q)))
        self._append_trajectory(p)
        for key, val in (("velocity", est.v_IinG), ("bias_gyro", est.bg), ("bias_accel", est.ba)):
            if val is not None and np.any(np.isfinite(val)):  # replayed runs may not know them (NaN)
                self._series(key, ENTITY_PATHS[key], val)
        if est.cov_pose is not None:
            P = np.asarray(est.cov_pose, dtype=float)[:3, :3]
            if np.all(np.isfinite(P)):
                half, quat = ellipsoid_from_covariance(P)
                self._log(ENTITY_PATHS["covariance"],
                          rr.Ellipsoids3D(centers=[p], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)],
                                          colors=[(*ESTIMATE_COLOR, 140)], line_radii=[-1.0]))
                self._series("sigma_pos", ENTITY_PATHS["sigma_pos"], np.sqrt(np.clip(np.diag(P), 0.0, None)))

    def _append_trajectory(self, p: NDArray[np.float64]) -> None:
        rr = self._rr
        self._traj_pts.append(p)
        path = f"{ENTITY_PATHS['estimate']}/seg_{self._traj_seg:04d}"
        self._log(path, rr.LineStrips3D([np.array(self._traj_pts)], colors=[ESTIMATE_COLOR], radii=[-2.0]))
        if len(self._traj_pts) >= SEGMENT_POINTS:
            # start the next segment at the last point so the strips join up
            self._traj_seg += 1
            self._traj_pts = [p]

    # ------------------------------------------------------------------------------------------
    # occasional
    # ------------------------------------------------------------------------------------------
    def log_landmarks(self, ids: ArrayLike, points_G: ArrayLike) -> None:
        """SLAM landmarks (positions in G) at the current time."""
        if not self.enabled:
            return
        pts = np.asarray(points_G, dtype=float).reshape(-1, 3)
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        self._log(ENTITY_PATHS["landmarks"],
                  self._rr.Points3D(pts, colors=[STATUS_COLORS["slam"][1]], radii=[-3.0],
                                    labels=None if len(ids) > 50 else [str(i) for i in ids]))

    def log_reference(self, traj: Trajectory, name: str = "groundtruth", color: tuple[int, int, int] = (80, 200, 80),
                      *, align: str = "first_pose") -> None:
        """A reference trajectory: the whole path (static) and its position over time (a moving marker).

        ``align="first_pose"`` (default, for live runs, whose world frame G is not the reference's) expresses
        the reference in G by the yaw + translation that puts its pose at the first estimate onto that
        estimate; logged before any estimate, the reference waits for the first one. ``align="none"`` logs it
        as given (``vio play`` aligns the estimate to the reference instead).

        The first reference aligned by ``first_pose`` is taken as the truth: every estimate with a covariance
        then gets its position and rotation NEES logged against it, unless :meth:`log_truth_at` is called
        (the caller computes the NEES itself).
        """
        if not self.enabled or len(traj) == 0:
            return
        if align not in ("first_pose", "none"):
            raise ConfigError(f"log_reference: align must be 'first_pose' or 'none', got '{align}'")
        if align == "first_pose":
            if self._first_estimate is None:
                self._pending_refs.append((traj, name, color))
                return
            traj = self._align_to_first_estimate(traj, name)
        self._send_reference(traj, name, color)

    def _send_reference(self, traj: Trajectory, name: str, color: tuple[int, int, int]) -> None:
        rr = self._rr
        base = f"{ENTITY_PATHS['reference']}/{name}"
        pos = np.asarray(traj.positions_xyz, dtype=float)
        self._log(base, rr.LineStrips3D([pos], colors=[color], radii=[-1.5]), static=True)
        self._rec.send_columns(f"{base}/pose", indexes=[self._time_column(traj.t_ns)],
                               columns=rr.Points3D.columns(positions=pos))
        self._log(f"{base}/pose", rr.Points3D.from_fields(colors=[color], radii=[-6.0]), static=True)

    def _align_to_first_estimate(self, traj: Trajectory, name: str) -> Trajectory:
        from vio.geometry import make_transform, quat_to_rot, yaw_of, yaw_transform
        from vio.motion.interpolation import interpolate

        est = self._first_estimate
        if not (traj.t_ns[0] <= est.t_ns <= traj.t_ns[-1]) or len(traj) < 2:
            log.warning("reference '%s' does not cover the first estimate: shown unaligned", name)
            return traj
        at = interpolate(traj, np.array([est.t_ns], dtype=np.int64))
        # the yaw of the rotation between the two (gravity-aligned) world frames is well defined whatever the
        # body's attitude (a body x axis pointing up would make a per-pose yaw meaningless)
        Rz, t = yaw_transform(quat_to_rot(np.asarray(est.quat_xyzw, dtype=float)), est.p_IinG,
                              at.rotations[0], at.positions_xyz[0])
        self._log("log", self._rr.TextLog(f"reference '{name}' aligned to the first estimate (yaw "
                                          f"{np.degrees(yaw_of(Rz)):+.1f}°, translation {np.round(t, 3).tolist()} m)",
                                          level="INFO"))
        aligned = traj.transformed(make_transform(Rz, t))
        if self._truth is None:
            self._truth = aligned  # the NEES is taken against the first reference aligned this way
        return aligned

    def _log_auto_nees(self, est: Estimate) -> None:
        """NEES of the estimate against the first-pose-aligned reference (when the caller gives none)."""
        from vio.geometry import quat_to_rot, so3_log
        from vio.motion.interpolation import interpolate

        truth = self._truth
        t = int(est.t_ns)
        P = np.asarray(est.cov_pose, dtype=float)
        if not (truth.t_ns[0] <= t <= truth.t_ns[-1]) or not np.all(np.isfinite(P)):
            return
        at = interpolate(truth, np.array([t], dtype=np.int64))
        dp = at.positions_xyz[0] - np.asarray(est.p_IinG, dtype=float)
        dth = so3_log(quat_to_rot(np.asarray(est.quat_xyzw, dtype=float)).T @ at.rotations[0])
        vals = []
        for e, B in ((dp, P[:3, :3]), (dth, P[3:, 3:])):
            try:
                vals.append(float(e @ np.linalg.solve(B, e)))
            except np.linalg.LinAlgError:
                vals.append(np.nan)
        self._pending_nees = ((t, self._frame_now), vals)  # sent unless log_truth_at comes for this frame

    def log_point_cloud(self, points: ArrayLike, colors: ArrayLike | None = None) -> None:
        """The reference point cloud (static), optionally with per-point RGB colours (0..255 or 0..1)."""
        if not self.enabled:
            return
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        cols = None
        if colors is not None:
            c = np.asarray(colors)
            if c.dtype.kind == "f" and c.size and c.max() <= 1.0:
                c = np.round(255 * c)
            cols = c.astype(np.uint8).reshape(len(pts), -1)
        self._log(ENTITY_PATHS["points"], self._rr.Points3D(pts, colors=cols, radii=[-1.5]), static=True)

    def log_truth_at(self, t_ns: int, nees_pos: float | None = None, nees_rot: float | None = None) -> None:
        """NEES of position and rotation against the truth at ``t_ns`` (3-DoF each)."""
        if not self.enabled:
            return
        self._explicit_nees = True  # the caller knows the truth: no NEES against the reference from here on
        self._pending_nees = None
        self._rec.set_time(TIMELINE_SENSOR, **self._time_kwargs(int(t_ns)))
        self._t_now = int(t_ns)
        vals = [np.nan if v is None else float(v) for v in (nees_pos, nees_rot)]
        self._series("nees", ENTITY_PATHS["nees"], vals)

    def log_text(self, text: str, level: str = "INFO") -> None:
        """A line in the viewer's text log (initialisation, resets, warnings)."""
        if not self.enabled:
            return
        self._log("log", self._rr.TextLog(text, level=level))

    def flush(self) -> None:
        """Send buffered time series and flush the stream (a warning, not an error, if a viewer is gone)."""
        if self.enabled and self._rec is not None:
            self._emit_pending_nees()
            self._flush_series()
            try:
                self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except RuntimeError as e:
                log.warning("rerun: flush failed: %s", e)

    def close(self) -> None:
        """Flush and disconnect (closes the ``.rrd`` file). Safe to call twice."""
        if not self.enabled or self._rec is None:
            return
        try:
            for traj, name, color in self._pending_refs:  # no estimate ever came: show as given
                self._send_reference(traj, name, color)
            self._pending_refs.clear()
            self._emit_pending_nees()
            self._flush_series()
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as e:  # e.g. the viewer we stream to went away: the run itself is fine
            log.warning("rerun: could not deliver the whole recording: %s", e)
        finally:
            try:
                self._rec.disconnect()
            except RuntimeError as e:
                log.warning("rerun: disconnect failed: %s", e)
            self._rec = None
            self.enabled = False
            if self._web is not None:
                self._web.stop()
                self._web = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
