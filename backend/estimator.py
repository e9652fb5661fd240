"""The visual-inertial estimator: initialisation, IMU propagation, cloning, MSCKF and SLAM updates, ZUPT.

Per frame (``feed_tracks``):

1. propagate the IMU state and covariance to the image time (``t_imu = t_cam + t_d``, ``t_d`` the configured
   or, with ``calib.time_offset``, the estimated time offset; with ``calib.imu_intrinsics`` the readings are
   corrected by the estimated ``D_ω, D_a, T_s``, ``backend/imu_intrinsics.py``);
2. clone the IMU pose (a new :class:`~backend.state.PoseClone` keyed by the image time; with an estimated
   ``t_d`` the clone also depends on it, ``backend/calibration.py``);
3. zero-velocity update when the IMU and the image disparity both say "still" (``backend/zupt.py``);
4. with ``slam.max_features > 0``: update the SLAM landmarks seen in this frame, marginalise lost ones
   (``backend/slam.py``);
5. MSCKF update with the features that were lost in this frame and, when the window is full, with the
   features seen in the oldest clone (long tracks become SLAM landmarks when there is room);
6. marginalise the oldest clone (sliding window of ``window_size`` clones).

Online camera calibration (``calib.extrinsics``, ``calib.time_offset``, ``calib.intrinsics``) adds blocks to the
state that the MSCKF and SLAM updates estimate jointly; :meth:`Estimator.calibration_estimate` reports them.

Before initialisation IMU readings are buffered; static initialisation happens at the first frame for
which the preceding ``init.window_s`` of IMU is still; while the device moves, the dynamic initialiser
(``backend/dynamic_init.py``) is tried every ``dynamic_init.every`` frames.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from backend.calibration import OnlineCalibration
from backend.config import EstimatorConfig
from backend.features import FeatureDatabase
from backend.imu_intrinsics import ImuIntrinsics, IntrinsicsEstimate, make_intrinsics, prior_covariance
from backend.init import StaticInit, static_initialize
from backend.msckf import REJ_CHI2, REJ_TRI, USED, Extrinsics, MsckfParams, msckf_update
from backend.noise import NoiseAdapter
from backend.propagation import ImuBuffer, integrate_mean, propagate
from backend.state import ImuState, StateManager
from vio.calib import Calibration
from vio.errors import ConfigError, EstimationError
from vio.geometry import rot_to_quat
from vio.imu import G_VEC, GRAVITY
from vio.types import CameraTracks, Estimate, Event, FrameTracks, ImuData, ImuSample

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


_STATUS = {USED: "msckf", REJ_TRI: "rejected_triangulation", REJ_CHI2: "rejected_chi2"}


class Estimator:
    """MSCKF visual-inertial odometry over a calibrated rig (mono or stereo)."""

    def __init__(self, calib: Calibration, config: EstimatorConfig | None = None) -> None:
        self.calib = calib
        self.config = config or EstimatorConfig()
        self.config.validate()
        self.cam_ids = calib.cam_ids
        self.ext = Extrinsics.from_T_IC([np.asarray(calib.T_IC[c], dtype=float) for c in self.cam_ids],
                                        [calib.cameras[c] for c in self.cam_ids])
        self.noise = calib.imu.scaled(self.config.imu_noise_inflation)
        self._noise0 = self.noise         # what the noise adapter scales (set again when the filter starts)
        self.focal = float(np.mean([np.mean(calib.cameras[c].intrinsics[:2]) for c in self.cam_ids]))
        c = self.config
        self.params = self._params0 = MsckfParams.from_config(c.msckf, self.focal,
                                                              c.use_fej and c.msckf.first_estimates)
        self.adapter = NoiseAdapter(c.noise)
        self.offset_ns = int(round(calib.time_offset_s * 1e9))
        self.imu_buf = ImuBuffer()
        #: Online calibration blocks (None unless a ``calib_*`` option is on); ``self.ext`` follows them.
        self.online_calib: OnlineCalibration | None = None
        if c.calib.camera:
            self.online_calib = OnlineCalibration(c.calib, self.ext.R_CI, self.ext.p_IinC,
                                                  [calib.cameras[k] for k in self.cam_ids], calib.time_offset_s)
        self._t_cam: int | None = None
        self.db = FeatureDatabase(keep_uv=c.calib.intrinsics)
        self.sm: StateManager | None = None
        self.timing: dict[str, float] = {}
        self._status: dict[int, str] = {}
        self._last: Estimate | None = None
        self.frames = 0
        self.zupt_active = False
        self._history: deque[dict[int, tuple[NDArray[np.int64], Array]]] = deque(
            maxlen=max(self.config.zupt.disparity_frames, 1) + 1)
        #: Frames kept before initialisation, for the dynamic initialiser.
        self._init_frames: deque[FrameTracks] = deque()
        self.init_info: dict = {}
        #: the last static-initialisation test (reason, motion ratio, disparity)
        self.static_info: dict = {}
        #: white-noise densities read off the static-initialisation window (None before / without one)
        self.noise_identified: dict | None = None
        self._events: list[Event] = []
        self._gap_reported: int | None = None
        #: Estimated IMU intrinsics: None unless calib.imu_intrinsics / calib.g_sensitivity.
        self.intrinsics: ImuIntrinsics | None = None
        self._still_means: tuple[Array, Array] | None = None
        # SLAM landmarks (backend/slam.py): None unless slam.max_features > 0
        self.slam = None
        if c.slam.max_features > 0:
            from backend.slam import SlamManager, SlamParams

            self.slam = SlamManager(SlamParams.from_config(c.slam, c.msckf, self.focal, c.window_size, c.use_fej),
                                    self.ext, self.cam_ids)
            self._slam_sigma0 = self.slam.params.sigma_norm
            if self.online_calib is not None:
                self.slam.ext_blocks = self.online_calib.ext_blocks

    # ------------------------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self.sm is not None

    def feed_imu(self, sample: ImuSample) -> None:
        self.imu_buf.append(int(sample.t_ns), np.asarray(sample.gyro, dtype=float),
                            np.asarray(sample.accel, dtype=float))

    def last_feature_status(self) -> dict[int, str]:
        return dict(self._status)

    # ------------------------------------------------------------------------------------------
    def _try_init(self, t_ns: int) -> bool:
        """Static initialisation at IMU-clock time ``t_ns`` when the preceding ``init.window_s`` is still (IMU
        relative to its own noise, and the image: ``backend/init.py``)."""
        c = self.config
        first = self.imu_buf.first_t
        if first is None or t_ns - first < c.init.window_s * 1e9 * 0.95:
            return False
        _, w, a = self.imu_buf.window(t_ns - int(c.init.window_s * 1e9), t_ns)
        disparity, jitter = self._init_disparity_px()
        init, test = static_initialize(w, a, self.calib.imu.rate_hz, c.init, disparity, jitter)
        self.static_info = {"reason": test.reason or "still", "motion_ratio": test.motion_ratio,
                            "gravity_error": test.gravity_error, "disparity_px": test.disparity_px}
        if init is None:
            return False
        self._still_means = (w.mean(axis=0), a.mean(axis=0))  # IMU intrinsics: biases at rest depend on them
        self._use_identified_noise(init)
        P = self.default_initial_covariance(init.R_GI, sigma_tilt=init.sigma_tilt, sigma_bg=init.sigma_bg,
                                            sigma_ba=init.sigma_ba)
        self._start(t_ns, init.R_GI, np.zeros(3), np.zeros(3), init.bg, init.ba, P)
        log.info("static initialisation at t=%.3f s (motion ratio %.2f, disparity %.2f px; noise read off the "
                 "window: gyro %.3g rad/s/√Hz, accel %.3g m/s²/√Hz)", t_ns * 1e-9, test.motion_ratio,
                 test.disparity_px, init.gyro_noise, init.accel_noise)
        return True

    def _use_identified_noise(self, init: StaticInit) -> None:
        """With ``noise.from_still``: the white-noise densities read off the still window where they exceed the
        calibration's (vibration), the random walks scaled alike (they cannot be read off a short window)."""
        c = self.config
        base = self.calib.imu.scaled(c.imu_noise_inflation)
        self.noise_identified = {"gyro_noise": init.gyro_noise, "accel_noise": init.accel_noise}
        if not c.noise.from_still:
            return
        fg = max(1.0, init.gyro_noise / base.gyro_noise)
        fa = max(1.0, init.accel_noise / base.accel_noise)
        self.noise = replace(base, gyro_noise=base.gyro_noise * fg, gyro_walk=base.gyro_walk * fg,
                             accel_noise=base.accel_noise * fa, accel_walk=base.accel_walk * fa)

    def _init_disparity_px(self) -> tuple[float, float]:
        """Median feature displacement [px] over the static-initialisation window (first camera with tracks):
        between the newest buffered frame and the oldest one within ``init.window_s`` of it, and between the
        newest and the one before (the tracks' own frame-to-frame jitter). NaN without any tracks (an IMU-only
        decision), inf when the frames share too few features (the view changed)."""
        frames = self._init_frames
        nan = float("nan")
        if len(frames) < 2 or not any(len(ct) for ct in frames[-1].cameras.values()):
            return nan, nan
        newest = frames[-1]
        t0 = newest.t_ns - int(self.config.init.window_s * 1e9)
        oldest = next(f for f in frames if f.t_ns >= t0)
        if oldest is newest:
            return nan, nan
        return self._median_displacement_px(oldest, newest), self._median_displacement_px(frames[-2], newest)

    def _median_displacement_px(self, a: FrameTracks, b: FrameTracks) -> float:
        for cam, cb in b.cameras.items():
            ca = a.cameras.get(cam)
            if ca is None or not len(ca) or not len(cb):
                continue
            _, ka, kb = np.intersect1d(ca.ids, cb.ids, assume_unique=True, return_indices=True)
            d = np.linalg.norm(np.asarray(ca.xy)[ka] - np.asarray(cb.xy)[kb], axis=1)
            return float(np.median(d) * self.focal) if d.size >= 5 else float("inf")
        return float("inf")

    def default_initial_covariance(self, R_GI: Array, sigma_tilt: float = 0.0, sigma_bg: float = 0.0,
                                   sigma_ba: float = 0.0) -> Array:
        """15x15 initial covariance from the ``init.sigma_*`` options (roll/pitch/yaw given in G); the
        ``sigma_*`` arguments raise the roll/pitch and bias terms when the data say they are less certain."""
        c = self.config.init
        P = np.zeros((15, 15))
        # roll/pitch/yaw in G, mapped to the body (right) perturbation: δθ = R_GIᵀ δθ_G
        s_rp = max(c.sigma_rollpitch, sigma_tilt)
        Sg = np.diag([s_rp ** 2, s_rp ** 2, c.sigma_yaw ** 2])
        S = ImuState
        P[S.TH, S.TH] = R_GI.T @ Sg @ R_GI
        P[S.P, S.P] = np.eye(3) * c.sigma_p ** 2
        P[S.V, S.V] = np.eye(3) * c.sigma_v ** 2
        P[S.BG, S.BG] = np.eye(3) * max(c.sigma_bg, sigma_bg) ** 2
        P[S.BA, S.BA] = np.eye(3) * max(c.sigma_ba, sigma_ba) ** 2
        return P

    def _apply_noise_scales(self) -> None:
        """The noise the adapter asks for (``backend/noise.py``): the initial IMU noise times its scale, never
        below the calibration's; the pixel noise of the MSCKF and SLAM updates times the square root of its
        variance scale."""
        a, base = self.adapter, self.calib.imu.scaled(self.config.imu_noise_inflation)
        n = self._noise0.scaled(a.imu_scale)
        self.noise = replace(n, **{k: max(getattr(n, k), getattr(base, k))
                                   for k in ("gyro_noise", "gyro_walk", "accel_noise", "accel_walk")})
        f = float(np.sqrt(a.pixel_var_scale))
        self.params = replace(self._params0, sigma_norm=self._params0.sigma_norm * f,
                              sigma_pixel=self._params0.sigma_pixel * f)
        if self.slam is not None:
            self.slam.params = replace(self.slam.params, sigma_norm=self._slam_sigma0 * f)
        if getattr(self, "_zupter", None) is not None:
            self._zupter.noise = self.noise

    def _start(self, t_imu_ns: int, R_GI: Array, p: Array, v: Array, bg: Array, ba: Array, P: Array) -> None:
        self._noise0 = self.noise                     # the noise at initialisation: what the adapter scales
        self.sm = StateManager(ImuState(t_imu_ns, R_GI, p, v, bg, ba), P)
        if self.online_calib is not None:
            self.online_calib.add_to(self.sm)
        self._add_imu_intrinsics()

    def _td_ns(self) -> int:
        """The current camera-IMU time offset estimate [ns] (the configured one when it is not estimated)."""
        oc = self.online_calib
        if oc is None or oc.td is None:
            return self.offset_ns
        return int(round(oc.time_offset_s * 1e9))

    def calibration_estimate(self) -> dict | None:
        """Online-calibration values and standard deviations (``OnlineCalibration.estimate``), None when off or
        not initialised."""
        if self.online_calib is None or self.sm is None:
            return None
        return self.online_calib.estimate(self.sm)

    def noise_estimate(self) -> dict[str, float]:
        """The noise the filter uses now: IMU densities and random walks (identified at the stand-still and scaled
        by the adaptation) and the pixel noise [px]."""
        n = self.noise
        return {"gyro_noise": float(n.gyro_noise), "gyro_walk": float(n.gyro_walk),
                "accel_noise": float(n.accel_noise), "accel_walk": float(n.accel_walk),
                "pixel_noise_px": float(self.params.sigma_pixel)}

    def landmarks(self) -> tuple[NDArray[np.int64], Array] | None:
        """``(ids, p_FinG (L, 3))`` of the SLAM landmarks in the state (the filter's world frame), None when SLAM
        landmarks are off (``backend.slam.max_features: 0``)."""
        if self.slam is None:
            return None
        return self.slam.ids, self.slam.positions()

    def take_events(self) -> list[Event]:
        """The events the back end recorded since the last call (IMU gaps, ...), oldest first."""
        out, self._events = self._events, []
        return out

    def _event(self, t_ns: int, kind: str, message: str) -> None:
        self._events.append(Event(int(t_ns), kind, message))

    def summary(self) -> dict:
        """Figures of the whole run for ``summary.json``: SLAM landmark counts, the last initialisation attempt."""
        out: dict = {}
        if self.slam is not None:
            out["slam_landmarks_initialised"] = int(self.slam.total_initialized)
            out["slam_landmarks_at_end"] = len(self.slam.landmarks)
        if self.init_info:
            out["dynamic_init_last_attempt"] = {k: v for k, v in self.init_info.items()
                                               if isinstance(v, (int, float, str, bool))}
        if self.static_info:
            out["static_init_last_test"] = dict(self.static_info)
        noise = self.noise_estimate()
        out["pixel_noise_px"] = noise.pop("pixel_noise_px")
        out["imu_noise"] = {**noise, "identified": self.noise_identified, "adapted_scale": self.adapter.imu_scale,
                            "adaptation_steps": len(self.adapter.history)}
        return out

    def _pixel_tracks(self, tracks: FrameTracks) -> FrameTracks:
        """With online intrinsics: normalised coordinates recomputed from the raw pixels with the current
        intrinsics (the front end undistorted with the initial ones)."""
        cams = {}
        for k, ct in tracks.cameras.items():
            cam = self.online_calib.cameras[self.cam_ids.index(k)] if k in self.cam_ids else None
            if cam is None or len(ct) == 0:
                cams[k] = ct
                continue
            uv = np.asarray(ct.uv, dtype=float).reshape(-1, 2)
            cams[k] = CameraTracks(k, ct.ids, uv, cam.pixel_to_normalized(uv), ct.ages)
        return FrameTracks(tracks.t_ns, cams, tracks.frame_index)

    def _add_imu_intrinsics(self) -> None:
        """Append the IMU-intrinsics block (with its prior) when enabled; no-op otherwise."""
        c = self.config
        if not c.calib.imu:
            return
        self.intrinsics = x = make_intrinsics(c.calib)
        P_x = prior_covariance(x.layout, c.calib.sigma_imu_scale, c.calib.sigma_imu_misalignment,
                               c.calib.sigma_g_sensitivity)
        still, self._still_means = self._still_means, None
        if still is None or self.sm.clones:
            self.sm.add_block(x, P_x)
            return
        # static start: the biases were read off the still window with the intrinsics' initial values, so
        # their errors depend on the intrinsics' errors (at rest ω = 0 and |a| = g): couple them
        imu = self.sm.imu
        f = x.Da @ still[1]
        imu.ba = still[1] - np.linalg.solve(x.Da, f * (GRAVITY / np.linalg.norm(f)))  # |D_a (ā - b_a)| = g
        imu.bg = still[0] - x.Ts @ (x.Da @ (still[1] - imu.ba))                     # ω = 0
        self.sm.add_block_coupled(x, P_x, x.rest_bias_jacobian(still[0], still[1], imu.bg, imu.ba))

    def imu_intrinsics_estimate(self) -> IntrinsicsEstimate | None:
        """Current IMU intrinsics (lecture's ``T_ω, T_a, T_s`` and the estimated ``D_ω, D_a``) with the
        covariance of the block's parameters; None when not estimated or not initialised."""
        x = self.intrinsics
        if x is None or self.sm is None:
            return None
        return IntrinsicsEstimate(x.T_g, x.T_a, x.Ts, x.Dw, x.Da, x.value.copy(), self.sm.cov([x]).copy(), x.layout)

    def _corrected(self, w: Array, a: Array, imu: ImuState) -> tuple[Array, Array, Array, Array]:
        """Readings and biases for the plain model: unchanged without intrinsics, else the corrected
        readings with zero biases (``ω - 0 = D_ω (ω_m - b_g - T_s a)``, ``a - 0 = D_a (a_m - b_a)``)."""
        if self.intrinsics is None:
            return w, a, imu.bg, imu.ba
        wc, ac = self.intrinsics.correct(w, a, imu.bg, imu.ba)
        return wc, ac, np.zeros(3), np.zeros(3)

    def initialize(self, t_ns: int, R_GI: Array, p_IinG: Array, v_IinG: Array, bg: Array | None = None,
                   ba: Array | None = None, P_imu: Array | None = None) -> None:
        """Start the filter from a given state at camera-clock time ``t_ns`` (e.g. a dynamic initialiser
        or ground truth); ``P_imu`` is the 15x15 ``[δθ, δp, δv, δbg, δba]`` covariance (default: the
        ``init_sigma_*`` options). The next :meth:`feed_tracks` propagates from there."""
        R_GI = np.asarray(R_GI, dtype=float)
        P = self.default_initial_covariance(R_GI) if P_imu is None else np.asarray(P_imu, dtype=float)
        if P.shape != (15, 15) or not np.all(np.isfinite(P)):
            raise ConfigError("initialize(): P_imu must be a finite 15x15 matrix")
        zero = np.zeros(3)
        self._start(int(t_ns) + self.offset_ns, R_GI, np.asarray(p_IinG, float), np.asarray(v_IinG, float),
                    zero if bg is None else np.asarray(bg, float), zero if ba is None else np.asarray(ba, float), P)

    def _propagate_to(self, t_ns: int) -> None:
        sm = self.sm
        imu = sm.imu
        if t_ns <= imu.t_ns:
            return
        dt, w, a = self.imu_buf.interval(imu.t_ns, t_ns)
        res = propagate(imu, dt, w, a, self.noise, use_fej=self.config.use_fej, intrinsics=self.intrinsics)
        if res.Phi_x is None:
            sm.propagate(res.Phi, res.Q)
        else:
            sm.propagate_with(res.Phi, res.Phi_x, [self.intrinsics], res.Q)
        imu.R, imu.p, imu.v, imu.t_ns = res.R, res.p, res.v, int(t_ns)
        imu.set_fej()
        self._bridge_gap(dt, t_ns)

    def _bridge_gap(self, dt: Array, t_ns: int) -> None:
        """Time without IMU readings in the last propagation (sub-intervals longer than 1.5 sample periods) was
        bridged by holding a reading: add the uncertainty of the unmeasured motion (``noise.gap_gyro``,
        ``noise.gap_accel``: rotation rate and acceleration the device may have had) and report the gap once."""
        gap = float(np.sum(np.maximum(dt - 1.5 / self.calib.imu.rate_hz, 0.0)))
        if gap <= 0.0:
            return
        c, S = self.config.noise, ImuState
        q = np.zeros(15)
        q[S.TH] = (c.gap_gyro * gap) ** 2
        q[S.V] = (c.gap_accel * gap) ** 2
        q[S.P] = (0.5 * c.gap_accel * gap ** 2) ** 2
        self.sm.add_noise([self.sm.imu], q)
        last = self.imu_buf.last_t
        if gap > 0.05 and last != self._gap_reported:
            self._gap_reported = last
            msg = (f"{gap:.3f} s without IMU readings before the image at t={t_ns * 1e-9:.3f} s: bridged with the "
                   f"uncertainty of {c.gap_gyro:g} rad/s and {c.gap_accel:g} m/s² of unmeasured motion")
            log.debug("%s", msg)
            self._event(t_ns, "imu_bridged", msg)

    def _disparity_px(self) -> float:
        """Median feature displacement [px] between the newest frame and the one ``zupt_disparity_frames``
        before it (first camera), inf when too few features are shared."""
        if len(self._history) < 2:
            return np.inf
        a = self._history[0]
        b = self._history[-1]
        vals = []
        for cam in b:
            if cam not in a:
                continue
            ia, xa = a[cam]
            ib, xb = b[cam]
            common, ka, kb = np.intersect1d(ia, ib, assume_unique=True, return_indices=True)
            if common.size:
                vals.append(np.linalg.norm(xa[ka] - xb[kb], axis=1))
        if not vals:
            return np.inf
        v = np.concatenate(vals)
        return float(np.median(v) * self.focal) if v.size >= 5 else np.inf

    def _zupt(self, t_prev: int | None, t_ns: int) -> bool:
        """Zero-velocity update at the new frame (``backend/zupt.py``); may marginalise the previous clone
        when it was made during the same standstill."""
        c = self.config
        zu = getattr(self, "_zupter", None)
        if zu is None:
            from backend.zupt import ZeroVelocityUpdater

            zu = self._zupter = ZeroVelocityUpdater(c.zupt, self.noise, G_VEC, use_fej=c.use_fej)
        if not c.zupt.enabled or t_prev is None:
            zu.reset()
            return False
        _, w, a = self.imu_buf.window(t_prev, t_ns)
        if self.intrinsics is not None:   # the updater subtracts the biases itself: corrected readings + biases
            w_c, a_c, _, _ = self._corrected(w, a, self.sm.imu)
            w, a = w_c + self.sm.imu.bg, a_c + self.sm.imu.ba
        return zu.try_update(self.sm, self.db, t_prev, t_ns, w, a, self._disparity_px())

    def _select_features(self, t_ns: int, full: bool) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Feature ids to use now: lost in this frame, plus (window full) those seen in the oldest clone."""
        current = self.db.frame_ids(t_ns)
        all_ids = self.db.all_ids()
        lost = np.setdiff1d(all_ids, current, assume_unique=True)
        if full:
            oldest = next(iter(self.sm.clones))
            old_ids = np.intersect1d(self.db.frame_ids(oldest), current, assume_unique=True)
        else:
            old_ids = np.zeros(0, dtype=np.int64)
        return lost, old_ids

    def feed_tracks(self, tracks: FrameTracks) -> Estimate | None:
        """One camera frame's tracks: propagate to it, clone, ZUPT, SLAM and MSCKF updates, slide the window
        (module docstring). Returns the estimate at the frame, None before initialisation."""
        t_ns = int(tracks.t_ns) + self.offset_ns
        t0 = time.perf_counter()
        self.frames += 1
        if self.sm is None:
            if not self._initialise(tracks, t_ns, t0):
                return None
            if self.sm.clones:                  # the dynamic initialiser built the window from this frame
                return self._last
        sm = self.sm
        if sm.clones and t_ns <= next(reversed(sm.clones)):
            log.warning("frame at t=%.3f s is not after the previous one; ignored", t_ns * 1e-9)
            return self._last
        t_prev = next(reversed(sm.clones)) if sm.clones else None
        self._add_frame(tracks, t_ns)
        t1 = time.perf_counter()
        self.zupt_active = self._zupt(t_prev, t_ns)
        full = len(sm.clones) > self.config.window_size
        status: dict[int, str] = {int(i): "tracked" for i in self.db.frame_ids(t_ns)}
        stats = self._update_window(t_ns, full, status)
        if full:
            oldest = sm.oldest_clone
            sm.marginalize(oldest)
            self.db.remove_frame(oldest.t_ns)
        self.imu_buf.discard_before(sm.imu.t_ns - int(2e9))
        if self.adapter.end_frame(t_ns):
            self._apply_noise_scales()
        sm.check(t_ns)
        t2 = time.perf_counter()
        self.timing = {"propagation": t1 - t0, "update": t2 - t1, "total": t2 - t0,
                       "features_used": stats.get("used", 0)}
        self.timing.update({k[2:]: v for k, v in stats.items() if k.startswith("t_")})
        self._status = status
        self._last = self._estimate()
        return self._last

    def _initialise(self, tracks: FrameTracks, t_ns: int, t0: float) -> bool:
        """Before initialisation: buffer the frame and try the static, then the dynamic initialiser. True when
        the filter runs from now on (after a dynamic start, ``_last`` is already the estimate at this frame)."""
        self._keep_init_frame(tracks)
        if self._try_init(t_ns):
            self._init_frames.clear()
            return True
        self._status = {int(i): "tracked" for ct in tracks.cameras.values() for i in ct.ids}
        if not self._try_dynamic_init(tracks):
            return False
        self._last = self._estimate()
        self.timing = {"propagation": 0.0, "update": time.perf_counter() - t0, "total": time.perf_counter() - t0,
                       "features_used": 0}
        return True

    def _add_frame(self, tracks: FrameTracks, t_ns: int) -> None:
        """Propagate to the frame, clone the IMU pose (with the time-offset Jacobian when it is estimated) and
        enter its tracks into the feature database."""
        sm, oc = self.sm, self.online_calib
        self._t_cam = int(tracks.t_ns)
        self._propagate_to(int(tracks.t_ns) + self._td_ns())
        extra = None
        if oc is not None and oc.td is not None:
            w_m, a_m = self.imu_buf._interp(sm.imu.t_ns)
            w_c, _, bg_c, _ = self._corrected(w_m[None], a_m[None], sm.imu)   # the body rate at the clone
            extra = oc.clone_jacobian(w_c[0] - bg_c, sm.imu.v)
        sm.clone_imu(t_ns, extra)
        if oc is not None and oc.pixel_measurements:
            tracks = self._pixel_tracks(tracks)
        self.db.add_frame(t_ns, tracks)
        self._history.append(dict(self.db.frames[t_ns]))

    def _update_window(self, t_ns: int, full: bool, status: dict[int, str]) -> dict:
        """The frame's SLAM and MSCKF updates; ``status`` gets what happened to each feature. Returns the MSCKF
        statistics."""
        sm, oc = self.sm, self.online_calib
        if self.slam is not None:      # update / marginalise the landmarks seen now, drop their ids
            self.slam.update(sm, t_ns, self.db, status)
            if oc is not None:
                oc.sync()
        lost, old_ids = self._select_features(t_ns, full)
        if self.slam is not None and old_ids.size:     # long tracks become landmarks when there is room
            new = self.slam.initialize(sm, list(sm.clones.values()), self.db, old_ids, status, t_ns=t_ns)
            old_ids = np.setdiff1d(old_ids, new, assume_unique=True)
            if oc is not None:
                oc.sync()
        stats = self._msckf(t_ns, lost, np.union1d(lost, old_ids), status)
        if oc is not None:
            oc.sync()
        return stats

    def _msckf(self, t_ns: int, lost: NDArray[np.int64], cand: NDArray[np.int64], status: dict[int, str]) -> dict:
        """MSCKF update with the candidate features that have enough clones (longest tracks first, at most
        ``msckf.max_features``); features lost with too few are dropped."""
        if not cand.size:
            return {}
        sm, oc, c = self.sm, self.online_calib, self.config.msckf
        obs = self.db.gather(cand, list(sm.clones), self.cam_ids)
        enough = obs.n_clones >= c.min_track_length
        for i in obs.ids[~enough & np.isin(obs.ids, lost)]:
            status[int(i)] = "lost"
        if not np.any(enough):
            self.db.remove_features(lost)
            return {}
        use = obs.subset(enough)
        if len(use) > c.max_features:
            keep = np.zeros(len(use), dtype=bool)
            keep[np.argsort(-use.n_clones, kind="stable")[: c.max_features]] = True
            use = use.subset(keep)
        params = self.params
        if oc is not None and oc.options.extrinsics:
            params = replace(params, max_reproj=params.max_reproj + oc.reprojection_slack(sm))
        outcome, stats = msckf_update(sm, list(sm.clones.values()), use, self.ext, params, t_ns=t_ns, calib=oc)
        if "innovation" in stats:
            self.adapter.add(*stats["innovation"])
        for i, o in zip(use.ids, outcome):
            status[int(i)] = _STATUS[int(o)]
        self.db.remove_features(np.union1d(use.ids, lost))
        return stats

    def _keep_init_frame(self, tracks: FrameTracks) -> None:
        """Buffer the tracks of a frame before initialisation: the windows of both initialisers."""
        c = self.config
        frames = self._init_frames
        frames.append(tracks)
        keep_ns = int((max(c.dynamic_init.window_s, c.init.window_s) + 0.5) * 1e9)
        while frames and tracks.t_ns - frames[0].t_ns > keep_ns:
            frames.popleft()

    def _try_dynamic_init(self, tracks: FrameTracks) -> bool:
        """Visual-inertial alignment over the last frames (the device is moving, so the static
        initialiser cannot start). On success the state holds the IMU state and one clone per
        keyframe of the window, whose tracks enter the feature database."""
        c = self.config
        if not c.dynamic_init.enabled:
            return False
        from backend.dynamic_init import build_state, dynamic_initialize

        frames = self._init_frames
        dcfg = c.dynamic_init
        # (1 ms slack: frame stamps are quantised, a 0.75 s window at 20 Hz may measure 0.7499... s)
        if tracks.t_ns - frames[0].t_ns < dcfg.min_window_s * 1e9 - 1e6 or self.imu_buf.n == 0:
            return False
        # first attempt as soon as the window is long enough, then every dynamic_init_every frames
        last = self.init_info.get("attempt_frame")
        if last is not None and self.frames - last < c.dynamic_init.every:
            return False
        buf = self.imu_buf
        imu = ImuData(buf.t[:buf.n].copy(), buf.w[:buf.n].copy(), buf.a[:buf.n].copy())
        info: dict = {}
        res = dynamic_initialize(imu, list(frames), self.calib, dcfg, info)
        info["attempt_frame"] = self.frames
        self.init_info = info
        if res is None:
            log.debug("dynamic initialisation at t=%.3f s not possible: %s", tracks.t_ns * 1e-9, info.get("reason"))
            return False
        self.sm = build_state(res, max_clones=c.window_size)
        self._noise0 = self.noise
        if self.online_calib is not None:
            self.online_calib.add_to(self.sm)
        self._t_cam = int(tracks.t_ns)
        self._add_imu_intrinsics()
        by_time = {int(f.t_ns): f for f in frames}
        for f in res.frames:
            if f.t_ns in self.sm.clones and int(f.t_cam_ns) in by_time:
                self.db.add_frame(f.t_ns, by_time[int(f.t_cam_ns)])
                self._history.append(dict(self.db.frames[f.t_ns]))
        frames.clear()
        log.info("dynamic initialisation at t=%.3f s (speed %.2f m/s, %d clones)", res.t_ns * 1e-9,
                 float(np.linalg.norm(res.v_IinG)), len(self.sm.clones))
        return True

    # ------------------------------------------------------------------------------------------
    def _estimate(self) -> Estimate:
        sm = self.sm
        imu = sm.imu
        P = sm.cov([imu])
        idx = np.r_[np.arange(15)[ImuState.P], np.arange(15)[ImuState.TH]]   # pose covariance order [δp, δθ]
        cov = P[np.ix_(idx, idx)]
        t_cam = self._t_cam if self._t_cam is not None else imu.t_ns - self.offset_ns
        return Estimate(t_cam, rot_to_quat(imu.R), imu.p.copy(), imu.v.copy(), imu.bg.copy(),
                        imu.ba.copy(), cov, {"zupt": self.zupt_active, "clones": len(sm.clones)})

    def state_covariance(self) -> Array:
        """The full IMU error covariance ``[δθ, δp, δv, δbg, δba]`` (15x15)."""
        if self.sm is None:
            raise EstimationError("not initialised")
        return self.sm.cov([self.sm.imu]).copy()

    def predict(self, t_ns: int) -> Estimate:
        """Pose at camera-clock time ``t_ns`` propagated (mean only) from the latest estimate; the filter is
        not modified. Needs IMU up to ``t_ns`` (the last reading is held beyond it)."""
        if self.sm is None:
            raise EstimationError("predict() before initialisation", t_ns=t_ns)
        imu = self.sm.imu
        t_imu = int(t_ns) + self._td_ns()
        if t_imu <= imu.t_ns:
            est = self._estimate()
            return est
        dt, w, a = self.imu_buf.interval(imu.t_ns, t_imu)
        w, a, bg, ba = self._corrected(w, a, imu)
        R, p, v = integrate_mean(imu.R, imu.p, imu.v, bg, ba, dt, w, a)
        return Estimate(int(t_ns), rot_to_quat(R), p, v, imu.bg.copy(), imu.ba.copy(), None, {"predicted": True})

    def predict_many(self, t_ns: NDArray[np.int64]) -> tuple[NDArray[np.int64], Array, Array, Array]:
        """:meth:`predict` at each of ``t_ns`` in one pass (the IMU readings they share integrated once): the
        ``t_ns``, ``quat_xyzw (N, 4)``, ``p_IinG (N, 3)`` and ``v_IinG (N, 3)`` of each ``predict(t)``."""
        from backend.propagation import integrate_mean_many

        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if self.sm is None:
            raise EstimationError("predict() before initialisation", t_ns=int(t[0]) if t.size else None)
        imu = self.sm.imu
        t_imu = t + self._td_ns()
        ahead = t_imu > imu.t_ns
        t_out = np.where(ahead, t, self._t_cam if self._t_cam is not None else imu.t_ns - self.offset_ns)
        R = np.repeat(imu.R[None], t.size, axis=0)
        p, v = np.repeat(imu.p[None], t.size, axis=0), np.repeat(imu.v[None], t.size, axis=0)
        if np.any(ahead):
            dt, w, a, start = self.imu_buf.intervals(imu.t_ns, t_imu[ahead])
            w, a, bg, ba = self._corrected(w, a, imu)
            R[ahead], p[ahead], v[ahead] = integrate_mean_many(imu.R, imu.p, imu.v, bg, ba, dt, w, a, start)
        return t_out, rot_to_quat(R), p, v
