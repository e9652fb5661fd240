"""The simulator's orchestration: trajectory -> scene -> IMU + images (or tracks) -> ASL folder.

``simulate(SimConfig(...), out_dir)`` writes::

    out_dir/mav0/cam0, cam1 (data.csv, data/<t_ns>.png, sensor.yaml), imu0 (data.csv, sensor.yaml),
    out_dir/mav0/state_groundtruth_estimate0/data.csv   (p, q, v, bg, ba at IMU rate)
    out_dir/groundtruth.txt                              (TUM, IMU rate)
    out_dir/landmarks.csv                                (the scene's corner landmarks)
    out_dir/simulation.yaml                              (the configuration and the seed)
    out_dir/camchain-imucam.yaml, imu.yaml               (Kalibr form of the calibration, with the time offset)
    out_dir/tracks.csv, track_landmarks.csv              (features-only mode; the images are then uniform
                                                          placeholders, so the folder stays a valid sequence)
    out_dir/track_outliers.csv                           (features-only: every outlier observation and its kind)

``SimConfig.realism`` (``ideal`` or ``real``) and ``SimConfig.rig`` (``euroc``, ``tumvi`` or a calibration
file) choose the world and the sensors (:mod:`vio.sim.realism`).

Clocks: ground truth and IMU are on the IMU clock; an image stamped ``t`` was exposed at the true time
``t + time_offset_s`` (``t_imu = t_cam + time_offset_s``, Kalibr's convention, as in :mod:`vio.calib`).
Everything is deterministic for a seed (separate random streams for the scene, the IMU, the images and
the tracks).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import ConfigError, InputError
from vio.geometry import rot_to_quat
from vio.imu import (
    ImuErrorModel,
    ImuNoise,
    load_vibration_spectrum,
    synthesize_imu,
    synthesize_vibration,
)
from vio.io.calib import write_kalibr_camchain
from vio.motion.bspline import SE3BSpline
from vio.sim.features import SimTracks, TrackOptions, simulate_tracks, write_outliers_csv, write_tracks_csv
from vio.sim.realism import VibrationOptions, check_realism, regime_weights, rig_calibration
from vio.sim.render import RenderOptions, StereoRenderer
from vio.sim.scene import Scene, build_scene
from vio.sim.trajectories import make_trajectory
from vio.trajectory import Trajectory, write_tum
from vio.types import CameraFrame, FrameTracks, ImuData

log = logging.getLogger(__name__)


@dataclass
class SimConfig:
    """Everything that defines a simulated sequence (all times in seconds).

    ``trajectory``: a built-in shape (``figure8``, ``handheld``, ``drone``) or a TUM/ASL file;
    ``start_s``/``duration_s``: the window (for files: seconds after the first pose; ``None`` = all);
    ``realism``: ``ideal`` (the datasheet world, default) or ``real`` (recorded-sensor errors: full IMU error
    model + measured vibration, realistic tracks; see :mod:`vio.sim.realism`), which sets the defaults of the
    fields left ``None``: ``imu_model`` (``ideal``, ``biased``: random initial biases, ``full``: + T_a, T_ω,
    T_s; default ``biased``, real ``full``), ``vibration`` (:class:`VibrationOptions`; default off, real
    the EuRoC V1_01 spectrum) and ``tracks`` (:class:`TrackOptions`; real ``TrackOptions.realistic()``);
    ``rig``: ``euroc`` (default), ``tumvi`` or a calibration file/folder (``calibration``, a
    :class:`Calibration`, overrides it); ``imu_noise``: the IMU densities (``None``: the rig's);
    ``noise_scale`` multiplies the IMU noise densities (0: noise-free); ``real_imu``: an ASL ``imu0/data.csv``
    replayed instead of synthesising; ``blank``: ``(start, duration)`` windows (relative to the sequence
    start) of feature-poor images; ``exposure_variation``: relative amplitude of slow gain changes;
    ``motion_blur_s``: exposure time averaged over ``motion_blur_samples`` sub-renders (0: off);
    ``static_s``: built-in shapes stand still this long first (for a static initialisation of the back end;
    ``vio simulate`` uses 2 s by default, the API 0); ``imu_error``: an explicit
    :class:`vio.imu.ImuErrorModel` (``T_a``, ``T_ω``, ``T_s``, initial biases as given) used instead of the
    ``imu_model`` preset (API only).
    """

    trajectory: str = "figure8"
    start_s: float = 0.0
    duration_s: float | None = 30.0
    seed: int = 0
    stereo: bool = True
    imu_rate_hz: float = 200.0
    camera_rate_hz: float = 20.0
    imu_noise: ImuNoise | None = None
    imu_model: str | None = None
    noise_scale: float = 1.0
    real_imu: str | None = None
    time_offset_s: float = 0.0
    features_only: bool = False
    blank: list[tuple[float, float]] = field(default_factory=list)
    image_noise: float = 2.0
    exposure_variation: float = 0.0
    motion_blur_s: float = 0.0
    motion_blur_samples: int = 4
    static_s: float = 0.0
    knot_dt_s: float = 0.1
    tracks: TrackOptions | None = None
    calibration: Calibration | None = None
    overwrite: bool = False
    imu_error: ImuErrorModel | None = None
    realism: str = "ideal"
    rig: str = "euroc"
    vibration: VibrationOptions | None = None

    def resolved(self) -> SimConfig:
        """A copy with every ``None`` default filled in for ``realism`` and ``rig`` (what is simulated, and
        what ``simulation.yaml`` records). Nested options given as mappings (a YAML file read back) are
        converted."""
        check_realism(self.realism)
        real = self.realism == "real"
        cal = self.calibration or rig_calibration(self.rig)
        noise = self.imu_noise if self.imu_noise is not None else cal.imu
        if isinstance(noise, dict):
            noise = ImuNoise(**noise)
        tracks = self.tracks if self.tracks is not None else (TrackOptions.realistic() if real else TrackOptions())
        if isinstance(tracks, dict):
            tracks = TrackOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in tracks.items()})
        vib = self.vibration if self.vibration is not None else (VibrationOptions() if real else None)
        if isinstance(vib, dict):
            vib = VibrationOptions(**vib)
        if vib is not None:
            vib.check()
        model = self.imu_model if self.imu_model is not None else ("full" if real else "biased")
        return replace(self, imu_noise=noise, imu_model=model, tracks=tracks, vibration=vib, calibration=cal)

    def resolved_calibration(self) -> Calibration:
        cfg = self.resolved()
        cal = cfg.calibration
        if not cfg.stereo:
            cal = cal.mono(cal.cam_ids[0])
        noise = replace(cfg.imu_noise.scaled(cfg.noise_scale), rate_hz=cfg.imu_rate_hz)
        return Calibration(dict(cal.cameras), dict(cal.T_IC), noise, cfg.time_offset_s, cfg.camera_rate_hz)


def load_sim_config(path: str | Path) -> SimConfig:
    """The resolved :class:`SimConfig` of a ``simulation.yaml`` (a sequence folder or the file): the same
    sequence is made again by ``make_sequence_in_memory(load_sim_config(DIR))``."""
    import yaml

    p = Path(path)
    if p.is_dir():
        p = p / "simulation.yaml"
    try:
        d = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InputError(f"cannot read the simulation configuration ({e})", file=p) from None
    if not isinstance(d, dict):
        raise InputError("expected a mapping of SimConfig fields", file=p)
    d["blank"] = [tuple(b) for b in d.get("blank") or []]
    if d.get("imu_error") is not None:
        d["imu_error"] = ImuErrorModel(**{k: np.asarray(v) for k, v in d["imu_error"].items()})
    unknown = sorted(set(d) - set(SimConfig.__dataclass_fields__))
    if unknown:
        raise InputError(f"unknown field(s) {unknown}", file=p)
    return SimConfig(**d).resolved()


@dataclass
class SimResult:
    """A simulated sequence in memory (images are rendered on demand by :meth:`frames`)."""

    config: SimConfig
    calibration: Calibration
    spline: SE3BSpline
    scene: Scene
    imu: ImuData
    groundtruth: Trajectory              # IMU rate, with velocities and biases
    camera_times_ns: NDArray[np.int64]   # image stamps (camera clock)
    tracks: list[FrameTracks] | None = None
    track_landmarks: dict[int, int] | None = None
    track_outliers: list[dict[int, NDArray[np.int8]]] | None = None   # outlier kind per observation
    out_dir: Path | None = None
    stats: dict = field(default_factory=dict)
    _renderer: StereoRenderer | None = field(default=None, repr=False)

    @property
    def renderer(self) -> StereoRenderer:
        if self._renderer is None:
            self._renderer = StereoRenderer(self.scene, self.calibration.cameras, self.calibration.T_IC)
        return self._renderer

    def exposure_time_ns(self, k: int) -> int:
        """True (IMU-clock) time of frame ``k``'s exposure."""
        return int(self.camera_times_ns[k]) + int(round(self.config.time_offset_s * 1e9))

    def camera_pose(self, k: int, cam_id: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """True ``(R_GC, p_CinG)`` of camera ``cam_id`` at frame ``k``'s exposure."""
        R, p = self.spline.pose([self.exposure_time_ns(k)])
        T = self.calibration.T_IC[cam_id]
        return R[0] @ T[:3, :3], R[0] @ T[:3, 3] + p[0]

    def visible_landmarks(self, k: int, cam_id: int = 0, **options) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Truth for front-end tests: indices of the landmarks camera ``cam_id`` sees in frame ``k`` and their
        exact raw pixels (see :meth:`vio.sim.scene.Scene.visible_landmarks` for ``options``)."""
        R_GC, p_GC = self.camera_pose(k, cam_id)
        return self.scene.visible_landmarks(R_GC, p_GC, self.calibration.cameras[cam_id], **options)

    def depth(self, k: int, cam_id: int = 0) -> NDArray[np.float32]:
        """Depth image (camera-frame ``Z`` [m] per raw pixel) of frame ``k``: truth for flow and triangulation."""
        R_GC, p_GC = self.camera_pose(k, cam_id)
        return self.renderer.cams[cam_id].render_depth(R_GC, p_GC)

    def render_frame(self, k: int) -> dict[int, NDArray[np.uint8]]:
        return _render(self, k)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[CameraFrame]:
        stop = len(self.camera_times_ns) if stop is None else stop
        for k in range(start, stop):
            yield CameraFrame(int(self.camera_times_ns[k]), k, self.render_frame(k))


# ----------------------------------------------------------------------------------------------
def _gain(config: SimConfig, t_rel_s: float) -> float:
    if config.exposure_variation <= 0:
        return 1.0
    rng = np.random.default_rng([config.seed, 7])
    f = rng.uniform(0.02, 0.2, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    return float(1.0 + config.exposure_variation * np.mean(np.sin(2 * np.pi * f * t_rel_s + ph)) * np.sqrt(2))


def _render(res: SimResult, k: int) -> dict[int, NDArray[np.uint8]]:
    cfg = res.config
    t_true = res.exposure_time_ns(k)
    t_rel = (int(res.camera_times_ns[k]) - int(res.camera_times_ns[0])) * 1e-9
    flat = any(s <= t_rel < s + d for s, d in cfg.blank)
    opt = RenderOptions(noise_sigma=cfg.image_noise, gain=_gain(cfg, t_rel), flat=flat)
    r = res.renderer
    if cfg.motion_blur_s > 0 and cfg.motion_blur_samples > 1:
        n = cfg.motion_blur_samples
        offs = (np.arange(n) + 0.5) / n - 0.5
        ts = np.clip(t_true + np.round(offs * cfg.motion_blur_s * 1e9).astype(np.int64),
                     res.spline.t_min_ns, res.spline.t_max_ns)
        R, p = res.spline.pose(ts)
        acc: dict[int, NDArray[np.float32]] = {}
        sub = replace(opt, noise_sigma=0.0)
        for j in range(n):
            for c, img in r.render(R[j], p[j], sub, seed=0).items():
                acc[c] = acc.get(c, 0) + img.astype(np.float32)
        out = {}
        import cv2

        for c, a in acc.items():
            f = a / n
            if opt.noise_sigma > 0:
                noise = np.empty_like(f)
                cv2.setRNGSeed((cfg.seed * 1_000_003 + k * 8 + c) & 0x7FFFFFFF)
                cv2.randn(noise, 0.0, float(opt.noise_sigma))
                f += noise
            out[c] = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        return out
    R, p = res.spline.pose([t_true])
    return r.render(R[0], p[0], opt, seed=(cfg.seed * 1_000_003 + k) & 0x3FFFFFFF)


def _imu_times(spline: SE3BSpline, rate_hz: float) -> NDArray[np.int64]:
    if rate_hz <= 0:
        raise ConfigError("the IMU rate must be positive")
    return spline.sample_times(rate_hz)


def _camera_times(spline: SE3BSpline, rate_hz: float, offset_ns: int) -> NDArray[np.int64]:
    if rate_hz <= 0:
        raise ConfigError("the camera rate must be positive")
    step = int(round(1e9 / rate_hz))
    t0 = spline.t_min_ns + max(0, -offset_ns)
    t1 = spline.t_max_ns - max(0, offset_ns)
    if t1 < t0:
        raise ConfigError("the time offset is longer than the sequence")
    return t0 + step * np.arange((t1 - t0) // step + 1, dtype=np.int64)


def _read_real_imu(path: str, t0: int, t1: int) -> ImuData:
    from vio.io.asl import read_imu_csv

    imu, _ = read_imu_csv(path)
    m = (imu.t_ns >= t0) & (imu.t_ns <= t1)
    if m.sum() < 2:
        raise InputError(f"the recorded IMU has no samples in the trajectory's window [{t0}, {t1}] ns "
                         "(is it the IMU of the same recording as the trajectory?)", file=path)
    return ImuData(imu.t_ns[m], imu.gyro[m], imu.accel[m])


def _recorded_biases(trajectory: str, t_ns: NDArray[np.int64]) -> NDArray[np.float64]:
    """Biases of a recorded ground truth (ASL files with state) at ``t_ns``, else zeros (with a warning)."""
    from vio.trajectory import read_trajectory

    traj = read_trajectory(trajectory)
    if traj.biases is None:
        log.warning("replaying a recorded IMU: %s has no biases, the ground-truth biases are written as zeros",
                    trajectory)
        return np.zeros((t_ns.size, 6))
    rel = (t_ns - traj.t_ns[0]).astype(np.float64)
    knots = (traj.t_ns - traj.t_ns[0]).astype(np.float64)
    return np.column_stack([np.interp(rel, knots, traj.biases[:, j]) for j in range(6)])


def _imu(config: SimConfig, cal: Calibration, spline: SE3BSpline) -> tuple[ImuData, NDArray[np.float64]]:
    """IMU readings (synthesised, or the recorded ones replayed) and the true biases (N, 6)."""
    if config.real_imu:
        imu = _read_real_imu(config.real_imu, spline.t_min_ns, spline.t_max_ns)
        return imu, _recorded_biases(config.trajectory, imu.t_ns)
    t_imu = _imu_times(spline, config.imu_rate_hz)
    k = spline.kinematics(t_imu)
    model = (config.imu_error if config.imu_error is not None
             else ImuErrorModel.preset(config.imu_model, np.random.default_rng([config.seed, 3])))
    imu, biases = synthesize_imu(k["omega_I"], k["a_G"], k["R_GI"], t_imu, cal.imu, model,
                                 np.random.default_rng([config.seed, 4]))
    vib = config.vibration
    if vib is not None and vib.scale > 0:
        spectrum = load_vibration_spectrum(vib.model).above_floor(cal.imu).scaled(vib.scale)
        weights = regime_weights(t_imu, np.linalg.norm(k["v"], axis=1), vib)
        x = synthesize_vibration(spectrum, len(t_imu), 1e9 * (len(t_imu) - 1) / float(t_imu[-1] - t_imu[0]),
                                 np.random.default_rng([config.seed, 6]), weights)
        imu = ImuData(imu.t_ns, imu.gyro + x[:, :3], imu.accel + x[:, 3:])
    return imu, biases


def simulate_imu(config: SimConfig) -> tuple[ImuData, Trajectory, SE3BSpline]:
    """Only the IMU part of a simulation (no scene, no images or tracks): ``(imu, groundtruth, spline)``,
    the same readings as :func:`make_sequence_in_memory` gives for this configuration."""
    cfg = config.resolved()
    cal = cfg.resolved_calibration()
    spline = _spline(cfg, cal)
    imu, biases = _imu(cfg, cal, spline)
    return imu, _groundtruth(spline, imu, biases), spline


def _spline(config: SimConfig, cal: Calibration) -> SE3BSpline:
    if config.duration_s is not None and config.duration_s <= 0:
        raise ConfigError("duration must be positive")
    if config.duration_s is None and _is_shape(config.trajectory):
        raise ConfigError("a built-in shape needs a duration")
    return make_trajectory(config.trajectory, config.duration_s, config.start_s, config.seed, config.static_s,
                           cal.T_IC[cal.cam_ids[0]], config.knot_dt_s)


def _groundtruth(spline: SE3BSpline, imu: ImuData, biases: NDArray[np.float64]) -> Trajectory:
    Rg, pg = spline.pose(imu.t_ns)
    return Trajectory(imu.t_ns, pg, rot_to_quat(Rg), velocities=spline.velocity(imu.t_ns), biases=biases,
                      name="groundtruth")


def make_sequence_in_memory(config: SimConfig) -> SimResult:
    """Trajectory, scene, IMU (or tracks) in memory; images are rendered lazily by ``SimResult.frames``.
    ``SimResult.config`` is the resolved configuration (:meth:`SimConfig.resolved`)."""
    config = config.resolved()
    cal = config.resolved_calibration()
    spline = _spline(config, cal)
    offset_ns = int(round(config.time_offset_s * 1e9))
    t_cam = _camera_times(spline, config.camera_rate_hz, offset_ns)
    # scene around the cameras' path
    t_path = spline.sample_times(10.0)
    R, p = spline.pose(t_path)
    cam_path = np.concatenate([R @ cal.T_IC[c][:3, 3] + p for c in cal.cam_ids])
    scene = build_scene(cam_path, seed=config.seed)
    imu, biases = _imu(config, cal, spline)
    res = SimResult(config, cal, spline, scene, imu, _groundtruth(spline, imu, biases), t_cam)
    if config.features_only:
        tt = t_cam + offset_ns
        sim = simulate_tracks(scene, cal, t_cam, spline.pose(tt), config.tracks,
                              np.random.default_rng([config.seed, 5]))
        if config.blank:
            sim = _blank_tracks(sim, t_cam, config.blank)
        res.tracks, res.track_landmarks, res.track_outliers = sim.tracks, sim.truth, sim.outliers
    return res


def _blank_tracks(sim: SimTracks, t_cam: NDArray[np.int64], blank: list[tuple[float, float]]) -> SimTracks:
    """Features-only blank windows: no observation inside a window, and the tracks after it are new tracks
    (ids shifted by 10⁷ per window passed), as a front end would restart them."""
    from vio.types import CameraTracks, FrameTracks

    t_rel = (t_cam - t_cam[0]) * 1e-9
    shift = 10_000_000
    truth = sim.truth
    out, flags_out, truth_out = [], [], dict(truth)
    for k, (fr, flags) in enumerate(zip(sim.tracks, sim.outliers)):
        inside = any(s_ <= t_rel[k] < s_ + d for s_, d in blank)
        passed = sum(1 for s_, d in blank if t_rel[k] >= s_ + d)
        cams, fl = {}, {}
        for c, ct in fr.cameras.items():
            if inside:
                cams[c] = CameraTracks(c, ct.ids[:0], ct.uv[:0], ct.xy[:0], None if ct.ages is None else ct.ages[:0])
                fl[c] = flags[c][:0]
            else:
                ids = ct.ids + passed * shift
                if passed:
                    truth_out.update({int(i) + passed * shift: truth[int(i)] for i in ct.ids if int(i) in truth})
                cams[c] = CameraTracks(c, ids, ct.uv, ct.xy, ct.ages)
                fl[c] = flags[c]
        out.append(FrameTracks(fr.t_ns, cams, fr.frame_index))
        flags_out.append(fl)
    return SimTracks(out, truth_out, flags_out)


def _is_shape(name: str) -> bool:
    from vio.sim.trajectories import SHAPES

    return name in SHAPES


def write_landmarks(path: str | Path, scene: Scene) -> None:
    rows = ["#id,x [m],y [m],z [m],nx,ny,nz,surface,box"]
    for i in range(scene.num_landmarks):
        x, y, z = scene.landmarks[i]
        nx, ny, nz = scene.landmark_normals[i]
        rows.append(f"{i},{x:.6f},{y:.6f},{z:.6f},{nx:.6f},{ny:.6f},{nz:.6f},{int(scene.landmark_surface[i])},"
                    f"{int(scene.landmark_box[i])}")
    Path(path).write_text("\n".join(rows) + "\n")


def _config_yaml(cfg: SimConfig) -> str:
    import yaml

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        return v

    d = asdict(cfg)
    d.pop("calibration", None)
    return yaml.safe_dump(plain(d), sort_keys=False)


def simulate(config: SimConfig, out_dir: str | Path, progress: bool = False) -> SimResult:
    """Simulate and write an ASL sequence folder (see the module docstring); returns the in-memory result."""
    from vio.io.asl_writer import AslWriter

    out = Path(out_dir)
    t_start = time.perf_counter()
    res = make_sequence_in_memory(config)
    config = res.config
    res.out_dir = out
    cal = res.calibration
    out.mkdir(parents=True, exist_ok=True)
    if config.overwrite and (out / "mav0").is_dir():
        # replace the previous sequence completely (no stale images or track files)
        import shutil

        shutil.rmtree(out / "mav0")
        for name in ("tracks.csv", "track_landmarks.csv", "track_outliers.csv"):
            (out / name).unlink(missing_ok=True)
    writer = AslWriter(out, overwrite=config.overwrite)
    with writer:
        yaml_noise = cal.imu
        if config.noise_scale == 0 and not config.real_imu:
            # a filter needs non-zero densities: sensor.yaml keeps the nominal ones (simulation.yaml says 0)
            yaml_noise = replace(config.imu_noise, rate_hz=config.imu_rate_hz)
            log.info("noise-free IMU: imu0/sensor.yaml lists the nominal noise densities")
        writer.write_imu(res.imu, yaml_noise)
        for c in cal.cam_ids:
            writer.write_camera_calibration(c, cal.cameras[c], cal.T_IC[c], config.camera_rate_hz)
        writer.write_groundtruth(res.groundtruth)
        n_frames = len(res.camera_times_ns)
        t_render = 0.0
        if config.features_only:
            write_tracks_csv(out / "tracks.csv", res.tracks or [])
            (out / "track_landmarks.csv").write_text(
                "#feature_id,landmark_id\n" + "".join(f"{f},{lm}\n" for f, lm in (res.track_landmarks or {}).items()))
            write_outliers_csv(out / "track_outliers.csv",
                               SimTracks(res.tracks or [], res.track_landmarks or {}, res.track_outliers or []))
            # uniform placeholder images keep the folder a valid sequence (``vio info``, ``vio run --tracks``)
            for c in cal.cam_ids:
                cam = cal.cameras[c]
                blank = np.full((cam.height, cam.width), 128, np.uint8)
                for t in res.camera_times_ns:
                    writer.add_image(c, int(t), blank)
        else:
            from vio.progress import Progress

            with Progress(n_frames, "rendering", "frame", enabled=progress) as bar:
                for k in range(n_frames):
                    t0 = time.perf_counter()
                    imgs = res.render_frame(k)
                    t_render += time.perf_counter() - t0
                    for c, img in imgs.items():
                        writer.add_image(c, int(res.camera_times_ns[k]), img)
                    bar.update(1)
    write_tum(res.groundtruth, out / "groundtruth.txt")
    write_landmarks(out / "landmarks.csv", res.scene)
    # Kalibr files beside the sequence: the sensor.yaml calibration plus the camera-IMU time offset
    # (timeshift_cam_imu, which EuRoC files lack)
    write_kalibr_camchain(out / "camchain-imucam.yaml", replace(cal, imu=yaml_noise), out / "imu.yaml", rostopics=True)
    (out / "simulation.yaml").write_text(_config_yaml(config))
    res.stats = {"frames": n_frames, "cameras": len(cal.cam_ids), "imu_samples": len(res.imu),
                 "duration_s": (res.spline.t_max_ns - res.spline.t_min_ns) * 1e-9,
                 "render_s": t_render, "total_s": time.perf_counter() - t_start,
                 "landmarks": res.scene.num_landmarks, **res.scene.info}
    if t_render > 0:
        res.stats["render_fps_per_camera"] = n_frames * len(cal.cam_ids) / t_render
    return res
