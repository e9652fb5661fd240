"""The visual-inertial estimator: initialisation, IMU propagation, cloning, MSCKF and SLAM updates, ZUPT.

Per frame (``feed_tracks``):

1. propagate the IMU state and covariance to the image time (``t_imu = t_cam + t_d``, ``t_d`` the configured
   or, with ``calib_time_offset``, the estimated time offset; with ``calib_imu_intrinsics`` the readings are
   corrected by the estimated ``D_ω, D_a, T_s``, ``backend/imu_intrinsics.py``);
2. clone the IMU pose (a new :class:`~backend.state.PoseClone` keyed by the image time; with an estimated
   ``t_d`` the clone also depends on it, ``backend/calibration.py``);
3. zero-velocity update when the IMU and the image disparity both say "still" (``backend/zupt.py``);
4. with ``max_slam_features > 0``: update the SLAM landmarks seen in this frame, marginalise lost ones
   (``backend/slam.py``);
5. MSCKF update with the features that were lost in this frame and, when the window is full, with the
   features seen in the oldest clone (long tracks become SLAM landmarks when there is room);
6. marginalise the oldest clone (sliding window of ``window_size`` clones).

Online camera calibration (``calib_extrinsics``, ``calib_time_offset``, ``calib_intrinsics``) adds blocks to the
state that the MSCKF and SLAM updates estimate jointly; :meth:`Estimator.calibration_estimate` reports them.

Before initialisation IMU readings are buffered; static initialisation happens at the first frame for
which the preceding ``init_window_s`` of IMU is still; while the device moves, the dynamic initialiser
(``backend/dynamic_init.py``) is tried every ``dynamic_init_every`` frames.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from backend.calibration import CalibOptions, OnlineCalibration
from backend.features import FeatureDatabase
from backend.imu_intrinsics import ImuIntrinsics, IntrinsicsEstimate, make_intrinsics, prior_covariance
from backend.init import static_initialize
from backend.msckf import REJ_CHI2, REJ_TRI, USED, Extrinsics, MsckfParams, msckf_update
from backend.propagation import ImuBuffer, integrate_mean, propagate
from backend.state import ImuState, StateManager
from vio.calib import Calibration
from vio.errors import ConfigError, EstimationError
from vio.geometry import rot_to_quat
from vio.imu import G_VEC, GRAVITY
from vio.options import Options
from vio.types import CameraTracks, Estimate, FrameTracks, ImuData, ImuSample

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


#: SLAM track model of the KLT front end (``slam_track_drift_px`` / ``slam_max_updates`` = -1 with `vio run`):
#: measured on rendered sequences, its tracks drift from a fixed surface point by ~0.1 px per sqrt(frame)
#: (median; heavy-tailed, rms ~0.25), a temporally correlated error that an EKF landmark would otherwise
#: average as if independent (docs/backend.md, "SLAM with the real front end").
KLT_TRACK_DRIFT_PX = 0.2
KLT_SLAM_MAX_UPDATES = 20


@dataclass(frozen=True)
class EstimatorConfig(Options):
    """Back-end settings; YAML keys are the field names."""

    SECTION = "backend"

    window_size: int = 11                 # m: number of clones kept
    max_msckf_features: int = 80          # features per MSCKF update (longest tracks first)
    min_track_length: int = 3             # distinct clones a feature needs for an update
    pixel_noise: float = 1.0              # measurement std [px], converted with the focal length
    chi2_multiplier: float = 1.0          # Mahalanobis gate = multiplier * chi2_95(dof)
    imu_noise_inflation: float = 1.0      # multiplies every IMU noise density
    use_fej: bool = True                  # first-estimate Jacobians (consistency)
    min_depth: float = 0.2                # m
    max_depth: float = 60.0               # m
    min_parallax_deg: float = 0.3         # largest ray angle a feature must reach
    max_reproj_px: float = 5.0            # triangulation reprojection gate [px]
    # static initialisation
    init_window_s: float = 1.0
    init_max_accel_std: float = 0.15      # m/s², per axis over the window
    init_max_gyro_std: float = 0.02       # rad/s, per axis
    init_sigma_rollpitch: float = 0.01    # rad
    init_sigma_yaw: float = 1e-4          # rad (gauge: yaw is unobservable)
    init_sigma_p: float = 1e-4            # m (gauge)
    init_sigma_v: float = 0.02            # m/s
    init_sigma_bg: float = 2e-3           # rad/s
    init_sigma_ba: float = 0.05           # m/s²
    # zero-velocity update
    zupt: bool = True
    zupt_max_disparity_px: float = 2.0    # median feature motion over zupt_disparity_frames frames [px]
    zupt_disparity_frames: int = 5        # baseline of the disparity test (frame noise does not accumulate)
    zupt_imu_threshold: float = 10.0      # imu_still_statistic (≈1 when still), zupt_imu_test="statistic"
    zupt_sigma_v: float = 0.01            # m/s
    zupt_detector: str = "both"           # "both" (IMU and disparity), "imu", "disparity", "either" (backend/zupt.py)
    zupt_imu_test: str = "chi2"           # "chi2": zero-motion residual with P vs χ²₀.₉₅(6); "statistic": older test
    zupt_chi2_multiplier: float = 1.0     # gate of the IMU test and of the update
    zupt_release_multiplier: float = 1.5  # IMU gate this much wider while already still (hysteresis)
    zupt_noise_multiplier: float = 1.0    # inflates the IMU white-noise variance in the zero-motion residual
    zupt_imu_update: bool = False         # also update with ω_m − b_g = 0, a_m − b_a + R_GIᵀ g = 0
    zupt_hold: bool = True                # zero relative motion between clones; drop clones made while still
    zupt_hold_to: str = "previous"        # hold to the "previous" clone or to the "anchor" (the clone before the stop)
    zupt_sigma_hold_p: float = 1e-3       # m per frame
    zupt_sigma_hold_theta: float = 1e-3   # rad per frame
    zupt_skip_msckf: bool = False         # while still: drop the features lost instead of an MSCKF update
    # dynamic initialisation (sequences that start in motion; backend/dynamic_init.py)
    dynamic_init: bool = True             # try a visual-inertial alignment when the IMU is not still
    dynamic_init_window_s: float = 2.0    # frames of the last window used by the alignment
    dynamic_init_every: int = 5           # frames between attempts (an attempt costs ~0.1-0.3 s)
    # SLAM features (backend/slam.py; opt-in, 0 = MSCKF only)
    max_slam_features: int = 0            # landmarks kept in the state (measured choice 40); 0 = off
    slam_min_track_length: int = 0        # distinct clones a track needs to become a landmark; 0 = window_size + 1
    slam_pixel_noise: float = 1.0         # measurement std of landmark observations [px]
    slam_max_fails: int = 3               # consecutive χ² failures before a landmark is marginalised
    slam_parametrization: str = "global"  # "global" (p_FinG) or "anchored_inverse_depth" (anchor = a clone)
    slam_selection: str = "spread"        # candidates first: "spread" (in the image) or "track_length" (longest)
    slam_max_updates: int = -1            # updates after which a landmark is marginalised (its track restarts as
    #                                       an MSCKF feature); 0 = never; -1 = auto (KLT_SLAM_MAX_UPDATES with the
    #                                       KLT front end of `vio run`, else 0)
    slam_track_drift_px: float = -1.0     # landmark random walk [px per sqrt(frame)] for KLT track drift; -1 = auto
    #                                       (KLT_TRACK_DRIFT_PX with the KLT front end of `vio run`, else 0)
    # online calibration (backend/calibration.py; each part opt-in)
    calib_extrinsics: bool = False        # camera-IMU rotation and translation of every camera
    calib_time_offset: bool = False       # camera-IMU time offset t_d (t_imu = t_cam + t_d)
    calib_intrinsics: bool = False        # fx, fy, cx, cy and distortion (pixel-space MSCKF residuals)
    calib_sigma_ext_rot: float = 0.035    # rad, prior std of the extrinsic rotation (2°)
    calib_sigma_ext_pos: float = 0.02     # m, prior std of the extrinsic translation
    calib_sigma_time_offset: float = 0.01  # s, prior std of t_d
    calib_sigma_focal: float = 5.0        # px, prior std of fx, fy
    calib_sigma_center: float = 5.0       # px, prior std of cx, cy
    calib_sigma_distortion: float = 0.01  # prior std of each distortion coefficient
    # IMU intrinsics (backend/imu_intrinsics.py; opt-in, docs/imu_intrinsics.md)
    calib_imu_intrinsics: bool = False    # estimate D_ω = T_ω⁻¹, D_a = T_a⁻¹ (scale + misalignment, lower tri.)
    calib_g_sensitivity: bool = False     # estimate the gyroscope g-sensitivity T_s
    calib_sigma_imu_scale: float = 0.01   # prior std of the diagonal entries of D_ω, D_a
    calib_sigma_imu_misalignment: float = 0.01  # prior std of the entries below the diagonal
    calib_sigma_g_sensitivity: float = 1e-3  # prior std of each T_s entry [rad/s per m/s²]
    calib_imu_init_T_g: tuple[float, ...] = ()  # initial T_ω, 9 values row-major (empty: identity)
    calib_imu_init_T_a: tuple[float, ...] = ()  # initial T_a, 9 values row-major (empty: identity)
    calib_imu_init_T_s: tuple[float, ...] = ()  # initial T_s, 9 values row-major (empty: zero)

    def validate(self) -> None:
        if self.window_size < 3:
            raise ConfigError("window_size must be at least 3")
        if self.min_track_length < 2:
            raise ConfigError("min_track_length must be at least 2")
        if self.pixel_noise <= 0 or self.chi2_multiplier <= 0 or self.imu_noise_inflation <= 0:
            raise ConfigError("pixel_noise, chi2_multiplier and imu_noise_inflation must be positive")
        if self.max_slam_features < 0 or self.slam_min_track_length < 0 or self.slam_pixel_noise <= 0 \
                or self.slam_max_fails < 1:
            raise ConfigError("max_slam_features, slam_min_track_length must be >= 0, slam_pixel_noise > 0, "
                              "slam_max_fails >= 1")
        if self.slam_max_updates < -1 or (self.slam_track_drift_px < 0 and self.slam_track_drift_px != -1):
            raise ConfigError("slam_max_updates must be >= 0 or -1 (auto), slam_track_drift_px >= 0 or -1 (auto)")
        if self.slam_parametrization not in ("global", "anchored_inverse_depth"):
            raise ConfigError("slam_parametrization must be 'global' or 'anchored_inverse_depth'")
        if self.slam_selection not in ("track_length", "spread"):
            raise ConfigError("slam_selection must be 'track_length' or 'spread'")
        if self.max_slam_features > 0 and self.calib_intrinsics:
            raise ConfigError("max_slam_features > 0 with calib_intrinsics is not supported (landmark updates carry "
                              "no intrinsic Jacobian): estimate the intrinsics in a run without SLAM features")
        if (self.max_slam_features > 0 and self.calib_extrinsics
                and self.slam_parametrization == "anchored_inverse_depth"):
            raise ConfigError("calib_extrinsics with SLAM features needs slam_parametrization: global (anchored "
                              "landmarks carry no extrinsic Jacobian)")
        sig = {k: getattr(self, k) for k in ("calib_sigma_ext_rot", "calib_sigma_ext_pos", "calib_sigma_time_offset",
                                             "calib_sigma_focal", "calib_sigma_center", "calib_sigma_distortion")}
        bad = [k for k, v in sig.items() if not v > 0]
        if bad:
            raise ConfigError(f"{', '.join(bad)} must be positive")
        if min(self.calib_sigma_imu_scale, self.calib_sigma_imu_misalignment, self.calib_sigma_g_sensitivity) <= 0:
            raise ConfigError("calib_sigma_imu_scale, calib_sigma_imu_misalignment, calib_sigma_g_sensitivity "
                              "must be positive")
        if (self.calib_imu_init_T_g or self.calib_imu_init_T_a) and not self.calib_imu_intrinsics:
            raise ConfigError("calib_imu_init_T_g/T_a need calib_imu_intrinsics: true")
        if self.calib_imu_init_T_s and not self.calib_g_sensitivity:
            raise ConfigError("calib_imu_init_T_s needs calib_g_sensitivity: true")
        if self.calib_imu_intrinsics or self.calib_g_sensitivity:
            make_intrinsics(self)  # raises ConfigError on bad initial values
        from backend.zupt import DETECTORS, HOLD_TO, IMU_TESTS

        if (self.zupt_detector not in DETECTORS or self.zupt_imu_test not in IMU_TESTS
                or self.zupt_hold_to not in HOLD_TO):
            raise ConfigError(f"zupt_detector must be one of {DETECTORS}, zupt_imu_test one of {IMU_TESTS}, "
                              f"zupt_hold_to one of {HOLD_TO}")
        if min(self.zupt_sigma_v, self.zupt_chi2_multiplier, self.zupt_release_multiplier, self.zupt_noise_multiplier,
               self.zupt_sigma_hold_p, self.zupt_sigma_hold_theta, self.zupt_imu_threshold,
               self.zupt_max_disparity_px) <= 0:
            raise ConfigError("zupt_sigma_*, zupt_*_multiplier, zupt_imu_threshold and zupt_max_disparity_px "
                              "must be positive")

    def for_klt_front_end(self) -> EstimatorConfig:
        """This configuration with the ``-1`` (auto) SLAM track-model options resolved for tracks of the KLT
        front end (``frontend/``): its tracks drift slowly over the surface (``docs/backend.md``, "SLAM with the
        real front end"). :class:`vio.pipeline.Pipeline` applies it when it runs the front end itself."""
        kw = {}
        if self.slam_track_drift_px < 0:
            kw["slam_track_drift_px"] = KLT_TRACK_DRIFT_PX
        if self.slam_max_updates < 0:
            kw["slam_max_updates"] = KLT_SLAM_MAX_UPDATES
        return replace(self, **kw) if kw else self

    def calib_options(self) -> CalibOptions:
        """The online-calibration part of the configuration."""
        return CalibOptions(self.calib_extrinsics, self.calib_time_offset, self.calib_intrinsics,
                            self.calib_sigma_ext_rot, self.calib_sigma_ext_pos, self.calib_sigma_time_offset,
                            self.calib_sigma_focal, self.calib_sigma_center, self.calib_sigma_distortion)


_STATUS = {USED: "msckf", REJ_TRI: "rejected_triangulation", REJ_CHI2: "rejected_chi2"}


class Estimator:
    """MSCKF visual-inertial odometry over a calibrated rig (mono or stereo)."""

    def __init__(self, calib: Calibration, config: EstimatorConfig | None = None) -> None:
        self.calib = calib
        self.config = config or EstimatorConfig()
        self.config.validate()
        self.cam_ids = calib.cam_ids
        self.ext = Extrinsics.from_T_IC([np.asarray(calib.T_IC[c], dtype=float) for c in self.cam_ids])
        self.noise = calib.imu.scaled(self.config.imu_noise_inflation)
        self.focal = float(np.mean([np.mean(calib.cameras[c].intrinsics[:2]) for c in self.cam_ids]))
        c = self.config
        self.params = MsckfParams(sigma_norm=c.pixel_noise / self.focal, chi2_multiplier=c.chi2_multiplier,
                                  min_depth=c.min_depth, max_depth=c.max_depth,
                                  min_parallax_rad=float(np.deg2rad(c.min_parallax_deg)),
                                  max_reproj=c.max_reproj_px / self.focal, use_fej=c.use_fej,
                                  sigma_pixel=c.pixel_noise)
        self.offset_ns = int(round(calib.time_offset_s * 1e9))
        self.imu_buf = ImuBuffer()
        #: Online calibration blocks (None unless a ``calib_*`` option is on); ``self.ext`` follows them.
        self.online_calib: OnlineCalibration | None = None
        if c.calib_options().any:
            self.online_calib = OnlineCalibration(c.calib_options(), self.ext.R_CI, self.ext.p_IinC,
                                                  [calib.cameras[k] for k in self.cam_ids], calib.time_offset_s)
        self._t_cam: int | None = None
        self.db = FeatureDatabase(keep_uv=c.calib_intrinsics)
        self.sm: StateManager | None = None
        self.timing: dict[str, float] = {}
        self._status: dict[int, str] = {}
        self._last: Estimate | None = None
        self.frames = 0
        self.zupt_active = False
        self._history: deque[dict[int, tuple[NDArray[np.int64], Array]]] = deque(
            maxlen=max(self.config.zupt_disparity_frames, 1) + 1)
        #: Frames kept before initialisation, for the dynamic initialiser.
        self._init_frames: deque[FrameTracks] = deque()
        self.init_info: dict = {}
        #: Estimated IMU intrinsics (issue 8.4): None unless calib_imu_intrinsics / calib_g_sensitivity.
        self.intrinsics: ImuIntrinsics | None = None
        self._still_means: tuple[Array, Array] | None = None
        # --- SLAM features hook (issue 8.1): None unless max_slam_features > 0 ---------------------
        self.slam = None
        if c.max_slam_features > 0:
            from backend.slam import SlamManager, SlamParams

            self.slam = SlamManager(SlamParams(
                max_features=c.max_slam_features, min_track=c.slam_min_track_length or c.window_size + 1,
                sigma_norm=c.slam_pixel_noise / self.focal, chi2_multiplier=c.chi2_multiplier,
                max_fails=c.slam_max_fails, min_depth=c.min_depth, max_depth=c.max_depth,
                min_parallax_rad=self.params.min_parallax_rad, max_reproj=self.params.max_reproj,
                use_fej=c.use_fej, parametrization=c.slam_parametrization, window_size=c.window_size,
                selection=c.slam_selection, max_updates=max(c.slam_max_updates, 0),
                drift_norm=max(c.slam_track_drift_px, 0.0) / self.focal),
                self.ext, self.cam_ids)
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
        c = self.config
        first = self.imu_buf.first_t
        if first is None or t_ns - first < c.init_window_s * 1e9 * 0.95:
            return False
        _, w, a = self.imu_buf.window(t_ns - int(c.init_window_s * 1e9), t_ns)
        init = static_initialize(w, a, c.init_max_accel_std, c.init_max_gyro_std)
        if init is None:
            return False
        self._still_means = (w.mean(axis=0), a.mean(axis=0))  # IMU intrinsics: biases at rest depend on them
        self._start(t_ns, init.R_GI, np.zeros(3), np.zeros(3), init.bg, init.ba,
                    self.default_initial_covariance(init.R_GI))
        log.info("static initialisation at t=%.3f s (accel std %.3g, gyro std %.3g)", t_ns * 1e-9,
                 init.accel_std, init.gyro_std)
        return True

    def default_initial_covariance(self, R_GI: Array) -> Array:
        """15x15 initial covariance from the ``init_sigma_*`` options (roll/pitch/yaw given in G)."""
        c = self.config
        P = np.zeros((15, 15))
        # roll/pitch/yaw in G, mapped to the body (right) perturbation: δθ = R_GIᵀ δθ_G
        Sg = np.diag([c.init_sigma_rollpitch ** 2, c.init_sigma_rollpitch ** 2, c.init_sigma_yaw ** 2])
        S = ImuState
        P[S.TH, S.TH] = R_GI.T @ Sg @ R_GI
        P[S.P, S.P] = np.eye(3) * c.init_sigma_p ** 2
        P[S.V, S.V] = np.eye(3) * c.init_sigma_v ** 2
        P[S.BG, S.BG] = np.eye(3) * c.init_sigma_bg ** 2
        P[S.BA, S.BA] = np.eye(3) * c.init_sigma_ba ** 2
        return P

    def _start(self, t_imu_ns: int, R_GI: Array, p: Array, v: Array, bg: Array, ba: Array, P: Array) -> None:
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
        """Online-calibration values and standard deviations (``OnlineCalibration.estimate``), None when off."""
        if self.online_calib is None:
            return None
        return self.online_calib.estimate(self.sm)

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
        if not (c.calib_imu_intrinsics or c.calib_g_sensitivity):
            return
        self.intrinsics = x = make_intrinsics(c)
        P_x = prior_covariance(x.layout, c.calib_sigma_imu_scale, c.calib_sigma_imu_misalignment,
                               c.calib_sigma_g_sensitivity)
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
        last = self.imu_buf.last_t
        if last is not None and last < t_ns - 0.1e9:
            log.warning("IMU ends %.3f s before the image at t=%.3f s; holding the last reading",
                        (t_ns - last) * 1e-9, t_ns * 1e-9)
        dt, w, a = self.imu_buf.interval(imu.t_ns, t_ns)
        res = propagate(imu, dt, w, a, self.noise, use_fej=self.config.use_fej, intrinsics=self.intrinsics)
        if res.Phi_x is None:
            sm.propagate(res.Phi, res.Q)
        else:
            sm.propagate_with(res.Phi, res.Phi_x, [self.intrinsics], res.Q)
        imu.R, imu.p, imu.v, imu.t_ns = res.R, res.p, res.v, int(t_ns)
        imu.set_fej()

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
            from backend.zupt import ZeroVelocityUpdater, ZuptParams

            zu = self._zupter = ZeroVelocityUpdater(ZuptParams(
                detector=c.zupt_detector, imu_test=c.zupt_imu_test, imu_threshold=c.zupt_imu_threshold,
                chi2_multiplier=c.zupt_chi2_multiplier, release_multiplier=c.zupt_release_multiplier,
                noise_multiplier=c.zupt_noise_multiplier,
                max_disparity_px=c.zupt_max_disparity_px, sigma_v=c.zupt_sigma_v, imu_update=c.zupt_imu_update,
                hold=c.zupt_hold, hold_to=c.zupt_hold_to, skip_msckf=c.zupt_skip_msckf,
                sigma_hold_p=c.zupt_sigma_hold_p, sigma_hold_theta=c.zupt_sigma_hold_theta,
                use_fej=c.use_fej), self.noise, G_VEC)
        if not c.zupt or t_prev is None:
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
        t_ns = int(tracks.t_ns) + self.offset_ns
        t0 = time.perf_counter()
        self.frames += 1
        if self.sm is None:
            if not self._try_init(t_ns):
                self._status = {int(i): "tracked" for ct in tracks.cameras.values() for i in ct.ids}
                if self._try_dynamic_init(tracks):
                    self._last = self._estimate()
                    self.timing = {"propagation": 0.0, "update": time.perf_counter() - t0,
                                   "total": time.perf_counter() - t0, "features_used": 0}
                    return self._last
                return None
            self._init_frames.clear()
        sm = self.sm
        if sm.clones and t_ns <= next(reversed(sm.clones)):
            log.warning("frame at t=%.3f s is not after the previous one; ignored", t_ns * 1e-9)
            return self._last
        t_prev = next(reversed(sm.clones)) if sm.clones else None
        oc = self.online_calib
        self._t_cam = int(tracks.t_ns)
        self._propagate_to(int(tracks.t_ns) + self._td_ns())
        t1 = time.perf_counter()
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
        self.zupt_active = self._zupt(t_prev, t_ns)
        m = self.config.window_size
        full = len(sm.clones) > m
        status: dict[int, str] = {int(i): "tracked" for i in self.db.frame_ids(t_ns)}
        if self.slam is not None:  # --- SLAM hook 1: update/marginalise landmarks, drop their ids ---
            self.slam.update(sm, t_ns, self.db, status)
            if oc is not None:
                oc.sync()
        lost, old_ids = self._select_features(t_ns, full)
        if self.slam is not None and old_ids.size:  # --- SLAM hook 2: long tracks become landmarks ---
            new = self.slam.initialize(sm, list(sm.clones.values()), self.db, old_ids, status, t_ns=t_ns)
            old_ids = np.setdiff1d(old_ids, new, assume_unique=True)
            if oc is not None:
                oc.sync()
        cand = np.union1d(lost, old_ids)
        clone_list = list(sm.clones.values())
        stats: dict = {}
        if cand.size:
            obs = self.db.gather(cand, list(sm.clones), self.cam_ids)
            enough = obs.n_clones >= self.config.min_track_length
            for i in obs.ids[~enough & np.isin(obs.ids, lost)]:
                status[int(i)] = "lost"
            if np.any(enough):
                use = obs.subset(enough)
                if len(use) > self.config.max_msckf_features:
                    order = np.argsort(-use.n_clones, kind="stable")[: self.config.max_msckf_features]
                    keep = np.zeros(len(use), dtype=bool)
                    keep[order] = True
                    use = use.subset(keep)
                params = self.params
                if oc is not None and oc.options.extrinsics:
                    params = replace(params, max_reproj=params.max_reproj + oc.reprojection_slack(sm))
                outcome, stats = msckf_update(sm, clone_list, use, self.ext, params, t_ns=t_ns, calib=oc)
                for i, o in zip(use.ids, outcome):
                    status[int(i)] = _STATUS[int(o)]
                self.db.remove_features(np.union1d(use.ids, lost))
            else:
                self.db.remove_features(lost)
        if oc is not None:
            oc.sync()
        if full:
            oldest = sm.oldest_clone
            sm.marginalize(oldest)
            self.db.remove_frame(oldest.t_ns)
        self.imu_buf.discard_before(sm.imu.t_ns - int(2e9))
        sm.check(t_ns)
        t2 = time.perf_counter()
        self.timing = {"propagation": t1 - t0, "update": t2 - t1, "total": t2 - t0,
                       "features_used": stats.get("used", 0)}
        self.timing.update({k[2:]: v for k, v in stats.items() if k.startswith("t_")})
        self._status = status
        self._last = self._estimate()
        return self._last

    def _try_dynamic_init(self, tracks: FrameTracks) -> bool:
        """Visual-inertial alignment over the last frames (the device is moving, so the static
        initialiser cannot start). On success the state holds the IMU state and one clone per
        keyframe of the window, whose tracks enter the feature database."""
        c = self.config
        if not c.dynamic_init:
            return False
        from backend.dynamic_init import DynamicInitConfig, build_state, dynamic_initialize

        frames = self._init_frames
        frames.append(tracks)
        keep_ns = int((c.dynamic_init_window_s + 0.5) * 1e9)
        while frames and tracks.t_ns - frames[0].t_ns > keep_ns:
            frames.popleft()
        dcfg = DynamicInitConfig(window_s=c.dynamic_init_window_s)
        # (1 ms slack: frame stamps are quantised, a 0.75 s window at 20 Hz may measure 0.7499... s)
        if tracks.t_ns - frames[0].t_ns < dcfg.min_window_s * 1e9 - 1e6 or self.imu_buf.n == 0:
            return False
        # first attempt as soon as the window is long enough, then every dynamic_init_every frames
        last = self.init_info.get("attempt_frame")
        if last is not None and self.frames - last < max(c.dynamic_init_every, 1):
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
