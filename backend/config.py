"""Back-end configuration: one frozen dataclass per component, nested in :class:`EstimatorConfig`.

YAML keys equal the field names (``vio.options``); a section is a nested mapping::

    backend:
      window_size: 11
      msckf: {pixel_noise: 1.0, chi2_multiplier: 1.0}
      init:  {window_s: 1.0}
      zupt:  {enabled: true, detector: both}
      slam:  {max_features: 40}
      calib: {extrinsics: true, time_offset: true}

Unknown keys and wrong types are errors naming the key; flat keys (``zupt_sigma_v``,
``max_slam_features``, ...) are rejected with the name of the nested key to use instead (``MOVED``). Each
component takes its own section (``backend/msckf.py``, ``backend/zupt.py``, ...); nothing copies fields by hand.
Modes are ``Literal`` types, so a misspelt mode is a configuration error, not a silent default.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, ClassVar, Literal

from vio.errors import ConfigError
from vio.options import Options

#: Track model of the KLT front end (``msckf.track_drift_px``, ``slam.track_drift_px`` / ``slam.max_updates`` = -1
#: with ``vio run``): on rendered sequences its tracks drift from a fixed surface point by ~0.1 px per sqrt(frame)
#: (median; heavy-tailed, rms ~0.25), a temporally correlated error that the MSCKF and an EKF landmark would
#: otherwise average as if independent.
KLT_TRACK_DRIFT_PX = 0.2
KLT_SLAM_MAX_UPDATES = 20
#: The same drift for the MSCKF window (``msckf.track_drift_px`` = -1 with ``vio run``): the median of the KLT tracks'
#: drift; with the default 1 px white noise the rms value (the landmarks') costs mono accuracy (docs/backend.md).
KLT_MSCKF_TRACK_DRIFT_PX = 0.1
#: SLAM landmarks with tracks from another front end (``slam.max_features`` = -1 with ``vio run --tracks``).
EXTERNAL_SLAM_FEATURES = 40

Detector = Literal["both", "imu", "disparity", "either"]
ImuTest = Literal["chi2", "statistic"]
HoldTo = Literal["previous", "anchor"]
SlamParametrization = Literal["global", "anchored_inverse_depth"]
SlamSelection = Literal["spread", "track_length"]
RobustLoss = Literal["cauchy", "huber"]
RobustCost = Literal["none", "huber", "cauchy"]
RobustScale = Literal["model", "median"]


def _positive(section: str, obj: Any, names: tuple[str, ...]) -> None:
    bad = [n for n in names if not getattr(obj, n) > 0]
    if bad:
        raise ConfigError(f"backend.{section}: {', '.join(bad)} must be positive")


@dataclass(frozen=True)
class MsckfConfig:
    """MSCKF feature updates (``backend/msckf.py``)."""

    max_features: int = 80                # features per update (longest tracks first)
    min_track_length: int = 3             # distinct clones a feature needs for an update
    pixel_noise: float = 1.0              # measurement std [px], converted with the focal length
    chi2_multiplier: float = 1.0          # Mahalanobis gate = multiplier * chi2_95(dof)
    min_depth: float = 0.2                # m
    max_depth: float = 60.0               # m
    min_parallax_deg: float = 0.3         # largest ray angle a feature must reach
    max_reproj_px: float = 5.0            # triangulation reprojection gate [px]
    first_estimates: bool = False         # feature Jacobians at the clones' first estimates (with use_fej); off:
    #                                       at the current ones (a clone's first estimate is an IMU prediction,
    #                                       centimetres off with a vibrating IMU: monocular runs lost their scale)
    track_drift_px: float = -1.0          # random walk shared by a track's observations [px per sqrt(frame)];
    #                                       -1 = auto (KLT_MSCKF_TRACK_DRIFT_PX with vio's own front end, else 0)
    robust: RobustCost = "cauchy"         # after the χ² gate: reweight features by their leave-one-out distance
    robust_iterations: int = 3            # reweighting passes at most
    robust_min_weight: float = 0.5        # features weighted below this are rejected (Cauchy: beyond 2x the gate)
    robust_scale: RobustScale = "model"   # distances in units of the noise model, or of the frame's median residual
    #                                       (never more lenient than the model)
    robust_threshold: float = 1.0         # weights fall off beyond this multiple of the χ² gate (in that scale)
    noise_model: Literal["pixel", "normalized"] = "pixel"   # pixel: σ and drift are pixel noise, mapped per
    #                                       observation with its camera's ∂uv/∂xy; normalized: one σ/f everywhere

    def validate(self) -> None:
        if self.min_track_length < 2:
            raise ConfigError("backend.msckf.min_track_length must be at least 2")
        if self.max_features < 1:
            raise ConfigError("backend.msckf.max_features must be at least 1")
        _positive("msckf", self, ("pixel_noise", "chi2_multiplier", "min_depth", "max_reproj_px"))
        if self.max_depth <= self.min_depth:
            raise ConfigError("backend.msckf.max_depth must be larger than min_depth")
        if self.track_drift_px < 0 and self.track_drift_px != -1:
            raise ConfigError("backend.msckf.track_drift_px must be >= 0 or -1 (auto)")
        if self.robust_iterations < 1 or not 0.0 <= self.robust_min_weight < 1.0 or not self.robust_threshold > 0:
            raise ConfigError("backend.msckf: robust_iterations must be >= 1, robust_min_weight in [0, 1), "
                              "robust_threshold > 0")

    def for_klt_front_end(self) -> MsckfConfig:
        """The auto (-1) track drift resolved for vio's KLT front end (``KLT_MSCKF_TRACK_DRIFT_PX``)."""
        return replace(self, track_drift_px=KLT_MSCKF_TRACK_DRIFT_PX) if self.track_drift_px < 0 else self


@dataclass(frozen=True)
class InitConfig:
    """Static initialisation (``backend/init.py``) and the initial standard deviations of the state.

    Stillness is judged relative to the readings' own noise (``max_motion_ratio``, ≈1 at rest whatever the
    vibration) and by the image (``max_disparity_px``), not by absolute standard deviations."""

    MOVED: ClassVar[dict[str, str]] = {"max_accel_std": "max_motion_ratio", "max_gyro_std": "max_motion_ratio"}

    window_s: float = 1.0                 # still IMU window before the first frame used
    chunk_s: float = 0.1                  # chunks of the stillness test (and τ of the noise read off the window)
    max_motion_ratio: float = 3.0         # chunk-mean scatter / within-chunk noise per dof (≈1 at rest)
    still_floor_gyro: float = 0.005       # rad/s: chunk means scattering less than this are still in any case
    still_floor_accel: float = 0.05       # m/s²: (motion too small to matter for the initial state)
    max_disparity_px: float = 1.5         # median feature motion over the window [px] (when tracks exist)
    gravity_tolerance: float = 0.5        # | |mean specific force| - g | [m/s²]
    sigma_rollpitch: float = 0.01         # rad (at least; more when the window's noise says so)
    sigma_yaw: float = 1e-4               # rad (gauge: yaw is unobservable)
    sigma_p: float = 1e-4                 # m (gauge)
    sigma_v: float = 0.02                 # m/s
    sigma_bg: float = 2e-3                # rad/s (at least)
    sigma_ba: float = 0.05                # m/s² (at least)

    def validate(self) -> None:
        _positive("init", self, tuple(f.name for f in fields(self)))
        if self.chunk_s * 3 > self.window_s:
            raise ConfigError("backend.init.window_s must hold at least 3 chunks of backend.init.chunk_s")


@dataclass(frozen=True)
class NoiseConfig:
    """The IMU noise the filter assumes: the calibration's (``imu0/sensor.yaml``), raised to what the data show.

    ``from_still``: at a static initialisation the white-noise densities are read off the still window
    (``backend/init.py``, Allan deviation at ``init.chunk_s``), vibration included; where they exceed the
    calibration's, they replace them (the random walks scaled alike). ``adapt``: ``"nis"`` scales the IMU noise
    online so that the MSCKF innovations have the spread their covariance predicts (``backend/noise.py``)."""

    from_still: bool = True
    adapt: Literal["none", "nis"] = "nis"
    adapt_frames: int = 40                # frames of innovations per adaptation step
    adapt_gain: float = 0.5               # a step multiplies the IMU noise by (measured / predicted)^gain
    min_state_share: float = 0.05         # the IMU noise adapts only where tr(H P Hᵀ) is >= this share of the rows
    max_scale: float = 10.0               # bounds of the online scale (relative to the noise at initialisation)
    gap_gyro: float = 0.5                 # rad/s: rotation rate the device may have had while the IMU was silent
    gap_accel: float = 2.0                # m/s²: its acceleration (bridged gaps; long ones reset the filter)
    min_scale: float = 1.0

    def validate(self) -> None:
        if self.adapt_frames < 5:
            raise ConfigError("backend.noise.adapt_frames must be at least 5")
        _positive("noise", self, ("adapt_gain", "max_scale", "min_scale", "min_state_share", "gap_gyro", "gap_accel"))
        if self.min_scale > self.max_scale:
            raise ConfigError("backend.noise.min_scale must not exceed backend.noise.max_scale")


@dataclass(frozen=True)
class DynamicInitConfig:
    """Dynamic (in-motion) initialisation (``backend/dynamic_init.py``; all times in seconds)."""

    MOVED: ClassVar[dict[str, str]] = {"huber_sigmas": "robust_sigmas",
                                       "static_max_accel_std": "static_max_disparity_px",
                                       "static_max_gyro_std": "static_max_disparity_px"}

    enabled: bool = True                  # try a visual-inertial alignment when the IMU is not still
    every: int = 5                        # frames between attempts
    window_s: float = 2.0                 # use the frames of the last window_s before the newest frame (all since
                                          # the first one until then: the window grows from min_window_s)
    min_window_s: float = 0.75            # shorter windows are "too_short"
    min_frames: int = 8
    frame_stride: int = 2                 # every n-th frame (newest, oldest always; less if < min_frames)
    max_keyframes_stereo: int = 11        # stereo rigs: the stride grows in long windows (bounded cost); mono rigs
                                          # keep frame_stride (their scale needs the frames)
    use_stereo: bool = True               # also use the other cameras' observations (shared ids)
    min_track_frames: int = 4             # frames a feature must be seen in (any camera)
    max_features: int = 80                # longest tracks first
    min_features: int = 15
    pixel_sigma: float = 1.0              # measurement std [px]
    static_max_disparity_px: float = 4.0  # median first-to-last feature displacement below this: "static"
    min_parallax_deg: float = 1.0         # median rotation-compensated parallax of the features (gyro bias from
                                          # the images removed)
    gyro_bias_iterations: int = 8         # Gauss-Newton steps of the gyro-bias estimate from the images (0: b_g = 0)
    min_accel_excitation: float = 0.05    # m/s²: std of the specific force in I0 (per axis, max), mono only
    max_condition: float = 1e6            # of the column-normalised velocity-gravity normal matrix
    max_gravity_residual_deg: float = 10.0  # angle between unconstrained and |g|-constrained gravity
    max_reproj_rms_px: float = 3.0        # after refinement
    max_reproj_rms_px_linear: float = 8.0  # of the closed-form solution: beyond, the refinement starts too far
    max_sigma_v: float = 0.05             # m/s: largest velocity std of the result while the window still grows
    max_sigma_v_full: float = 0.1         # m/s: the same once the window spans window_s (waiting adds nothing)
    ransac_iterations: int = 64           # most hypotheses of the linear alignment (adaptive; 0: no RANSAC)
    ransac_subset: int = 5                # features per hypothesis
    ransac_threshold_px: float = 4.0      # inlier reprojection error of the linear alignment [px]
    refine: bool = True
    max_iterations: int = 100             # Levenberg-Marquardt trial steps (not converged by then: None)
    converge_abs: float = 1e-3            # converged when a step decreases the cost (½χ²) by less than this
    robust_loss: RobustLoss = "cauchy"    # loss on the reprojection errors of the refinement: "cauchy", "huber"
    robust_sigmas: float = 3.0            # its scale in whitened units (also the Cauchy scale of the gyro-bias step)
    outlier_sigmas: float = 5.0           # observations beyond this (whitened) are dropped, then refined again
    outlier_track_sigmas: float = 3.0     # and whole tracks whose RMS error is beyond this times the noise level
    bg_prior_sigma: float = 0.05          # rad/s (weak prior towards 0)
    ba_prior_sigma: float = 0.1           # m/s² (prior towards 0; see docs: tilt and b_a trade off)
    cov_inflation: float = 1.0            # multiplies the covariance
    gauge_sigma_yaw: float = 1e-4         # rad: global yaw uncertainty added (unobservable)
    gauge_sigma_p: float = 1e-4           # m: global position uncertainty added (unobservable)
    min_sigma_bias: tuple[float, float] = (1e-4, 1e-3)  # floor of the bias std (bg rad/s, ba m/s²)

    def validate(self) -> None:
        if self.window_s <= 0 or self.min_window_s <= 0 or self.min_window_s > self.window_s:
            raise ConfigError("backend.dynamic_init: need 0 < min_window_s <= window_s")
        if (self.min_frames < 3 or self.max_keyframes_stereo < self.min_frames or self.frame_stride < 1
                or self.min_track_frames < 2 or self.every < 1):
            raise ConfigError("backend.dynamic_init: min_frames >= 3, max_keyframes_stereo >= min_frames, "
                              "frame_stride >= 1, min_track_frames >= 2, every >= 1")
        if self.pixel_sigma <= 0 or self.cov_inflation <= 0 or self.max_features < 1:
            raise ConfigError("backend.dynamic_init: pixel_sigma, cov_inflation and max_features must be positive")
        if self.ransac_iterations < 0 or self.ransac_subset < 2 or self.gyro_bias_iterations < 0:
            raise ConfigError("backend.dynamic_init: ransac_iterations >= 0, ransac_subset >= 2, "
                              "gyro_bias_iterations >= 0")
        _positive("dynamic_init", self, ("ransac_threshold_px", "robust_sigmas", "static_max_disparity_px",
                                         "outlier_sigmas", "outlier_track_sigmas", "bg_prior_sigma", "ba_prior_sigma"))


@dataclass(frozen=True)
class ZuptConfig:
    """Zero-velocity updates while standing still (``backend/zupt.py``)."""

    enabled: bool = True
    detector: Detector = "both"           # "both" (IMU and disparity), "imu", "disparity", "either"
    imu_test: ImuTest = "chi2"            # "chi2": zero-motion residual with P vs χ²₀.₉₅(6); "statistic"
    imu_threshold: float = 10.0           # imu_still_statistic (≈1 when still), imu_test="statistic"
    max_disparity_px: float = 2.0         # median feature motion over disparity_frames frames [px]
    disparity_frames: int = 5             # baseline of the disparity test (frame noise does not accumulate)
    sigma_v: float = 0.01                 # m/s
    chi2_multiplier: float = 1.0          # gate of the IMU test and of the update
    release_multiplier: float = 1.5       # IMU gate this much wider while already still (hysteresis)
    noise_multiplier: float = 1.0         # inflates the IMU white-noise variance in the zero-motion residual
    imu_update: bool = False              # also update with ω_m − b_g = 0, a_m − b_a + R_GIᵀ g = 0
    hold: bool = True                     # zero relative motion between clones; drop clones made while still
    hold_to: HoldTo = "previous"          # hold to the "previous" clone or to the "anchor" (the clone before the stop)
    sigma_hold_p: float = 1e-3            # m per frame
    sigma_hold_theta: float = 1e-3        # rad per frame
    skip_msckf: bool = False              # while still: drop the features lost instead of an MSCKF update

    def validate(self) -> None:
        if self.disparity_frames < 1:
            raise ConfigError("backend.zupt.disparity_frames must be at least 1")
        _positive("zupt", self, ("imu_threshold", "max_disparity_px", "sigma_v", "chi2_multiplier",
                                 "release_multiplier", "noise_multiplier", "sigma_hold_p", "sigma_hold_theta"))


@dataclass(frozen=True)
class SlamConfig:
    """SLAM landmarks in the state (``backend/slam.py``; ``max_features: 0`` is MSCKF only).

    ``max_features: -1`` (auto) lets the pipeline choose by the tracks it runs on: ``EXTERNAL_SLAM_FEATURES``
    with a track file from another front end (often 20-30 tracks per frame: the landmarks keep the information
    of the long tracks that the MSCKF window cuts), 0 with vio's own KLT front end (~200 tracks, where the MSCKF
    alone is as accurate and cheaper). An :class:`backend.estimator.Estimator` made directly reads -1 as 0."""

    max_features: int = -1                # landmarks kept in the state; 0 = off, -1 = auto (see above)
    min_track_length: int = 0             # distinct clones a track needs to become a landmark; 0 = window_size + 1
    pixel_noise: float = 1.0              # measurement std of landmark observations [px]
    max_fails: int = 3                    # consecutive χ² failures before a landmark is marginalised
    parametrization: SlamParametrization = "global"  # p_FinG, or (α, β, ρ) anchored in a clone
    selection: SlamSelection = "spread"   # candidates first: spread over the image, or longest tracks
    max_updates: int = -1                 # updates after which a landmark is marginalised (its track restarts as
    #                                       an MSCKF feature); 0 = never; -1 = auto (the track model of the
    #                                       front end: KLT_SLAM_MAX_UPDATES with vio's own, else 0)
    track_drift_px: float = -1.0          # landmark random walk [px per sqrt(frame)] for drifting tracks; -1 = auto
    #                                       (KLT_TRACK_DRIFT_PX with vio's own front end, else 0)
    robust: RobustCost = "cauchy"         # after the χ² gate: reweight landmarks by their leave-one-out distance
    #                                       (passes, minimum weight, scale: backend.msckf.robust_*)

    def validate(self) -> None:
        if self.max_features < -1 or self.min_track_length < 0 or self.max_fails < 1:
            raise ConfigError("backend.slam: max_features must be >= 0 or -1 (auto), min_track_length >= 0, "
                              "max_fails >= 1")
        _positive("slam", self, ("pixel_noise",))
        if self.max_updates < -1 or (self.track_drift_px < 0 and self.track_drift_px != -1):
            raise ConfigError("backend.slam: max_updates must be >= 0 or -1 (auto), track_drift_px >= 0 or -1 (auto)")

    def for_klt_front_end(self) -> SlamConfig:
        """The auto (-1) track model resolved for vio's KLT front end (``KLT_TRACK_DRIFT_PX``,
        ``KLT_SLAM_MAX_UPDATES``)."""
        kw: dict[str, Any] = {}
        if self.max_features < 0:
            kw["max_features"] = 0
        if self.track_drift_px < 0:
            kw["track_drift_px"] = KLT_TRACK_DRIFT_PX
        if self.max_updates < 0:
            kw["max_updates"] = KLT_SLAM_MAX_UPDATES
        return replace(self, **kw) if kw else self


@dataclass(frozen=True)
class CalibConfig:
    """Online calibration (``backend/calibration.py``, ``backend/imu_intrinsics.py``; each part opt-in)."""

    extrinsics: bool = False              # camera-IMU rotation and translation of every camera
    time_offset: bool = False             # camera-IMU time offset t_d (t_imu = t_cam + t_d)
    intrinsics: bool = False              # fx, fy, cx, cy and distortion (pixel-space MSCKF residuals)
    sigma_ext_rot: float = 0.035          # rad, prior std of the extrinsic rotation (2°)
    sigma_ext_pos: float = 0.02           # m, prior std of the extrinsic translation
    sigma_time_offset: float = 0.01       # s, prior std of t_d
    sigma_focal: float = 5.0              # px, prior std of fx, fy
    sigma_center: float = 5.0             # px, prior std of cx, cy
    sigma_distortion: float = 0.01        # prior std of each distortion coefficient
    imu_intrinsics: bool = False          # estimate D_ω = T_ω⁻¹, D_a = T_a⁻¹ (scale + misalignment, lower tri.)
    g_sensitivity: bool = False           # estimate the gyroscope g-sensitivity T_s
    sigma_imu_scale: float = 0.01         # prior std of the diagonal entries of D_ω, D_a
    sigma_imu_misalignment: float = 0.01  # prior std of the entries below the diagonal
    sigma_g_sensitivity: float = 1e-3     # prior std of each T_s entry [rad/s per m/s²]
    imu_init_T_g: tuple[float, ...] = ()  # initial T_ω, 9 values row-major (empty: identity)
    imu_init_T_a: tuple[float, ...] = ()  # initial T_a, 9 values row-major (empty: identity)
    imu_init_T_s: tuple[float, ...] = ()  # initial T_s, 9 values row-major (empty: zero)

    @property
    def camera(self) -> bool:
        """Whether any camera part (extrinsics, time offset, intrinsics) is estimated."""
        return self.extrinsics or self.time_offset or self.intrinsics

    @property
    def imu(self) -> bool:
        """Whether the IMU intrinsics block is in the state."""
        return self.imu_intrinsics or self.g_sensitivity

    def validate(self) -> None:
        _positive("calib", self, ("sigma_ext_rot", "sigma_ext_pos", "sigma_time_offset", "sigma_focal",
                                  "sigma_center", "sigma_distortion", "sigma_imu_scale", "sigma_imu_misalignment",
                                  "sigma_g_sensitivity"))
        if (self.imu_init_T_g or self.imu_init_T_a) and not self.imu_intrinsics:
            raise ConfigError("backend.calib.imu_init_T_g/T_a need backend.calib.imu_intrinsics: true")
        if self.imu_init_T_s and not self.g_sensitivity:
            raise ConfigError("backend.calib.imu_init_T_s needs backend.calib.g_sensitivity: true")
        if self.imu:
            from backend.imu_intrinsics import make_intrinsics

            make_intrinsics(self)  # raises ConfigError on bad initial values


def _moved() -> dict[str, str]:
    """Flat keys (rejected) -> their place in the nested configuration."""
    out = {"zupt": "zupt.enabled", "dynamic_init": "dynamic_init.enabled",
           "dynamic_init_window_s": "dynamic_init.window_s", "dynamic_init_every": "dynamic_init.every",
           "max_slam_features": "slam.max_features", "max_msckf_features": "msckf.max_features",
           "slam_min_track_length": "slam.min_track_length", "slam_track_drift_px": "slam.track_drift_px"}
    for name in ("min_track_length", "pixel_noise", "chi2_multiplier", "min_depth", "max_depth", "min_parallax_deg",
                 "max_reproj_px"):
        out[name] = f"msckf.{name}"
    out["init_max_accel_std"] = out["init_max_gyro_std"] = "init.max_motion_ratio"
    for prefix, section, cls in (("init_", "init", InitConfig), ("zupt_", "zupt", ZuptConfig),
                                 ("slam_", "slam", SlamConfig), ("calib_", "calib", CalibConfig)):
        for f in fields(cls):
            out.setdefault(prefix + f.name, f"{section}.{f.name}")
    return out


@dataclass(frozen=True)
class EstimatorConfig(Options):
    """Back-end settings (the ``backend`` section); the components' settings are nested sections."""

    SECTION: ClassVar[str] = "backend"
    MOVED: ClassVar[dict[str, str]] = _moved()

    window_size: int = 11                 # m: number of clones kept
    use_fej: bool = True                  # first-estimate Jacobians (consistency): propagation, SLAM landmarks,
    #                                       ZUPT, and the MSCKF features with msckf.first_estimates
    imu_noise_inflation: float = 1.0      # multiplies every IMU noise density
    msckf: MsckfConfig = field(default_factory=MsckfConfig)
    init: InitConfig = field(default_factory=InitConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    dynamic_init: DynamicInitConfig = field(default_factory=DynamicInitConfig)
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    calib: CalibConfig = field(default_factory=CalibConfig)

    def validate(self) -> None:
        if self.window_size < 3:
            raise ConfigError("backend.window_size must be at least 3")
        if not self.imu_noise_inflation > 0:
            raise ConfigError("backend.imu_noise_inflation must be positive")
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v):
                v.validate()
        if self.slam.max_features > 0 and self.calib.intrinsics:
            raise ConfigError("backend.slam.max_features > 0 with backend.calib.intrinsics is not supported "
                              "(landmark updates carry no intrinsic Jacobian): estimate the intrinsics in a run "
                              "without SLAM features")
        if (self.slam.max_features > 0 and self.calib.extrinsics
                and self.slam.parametrization == "anchored_inverse_depth"):
            raise ConfigError("backend.calib.extrinsics with SLAM features needs backend.slam.parametrization: "
                              "global (anchored landmarks carry no extrinsic Jacobian)")

    def for_external_tracks(self) -> EstimatorConfig:
        """This configuration with ``slam.max_features: -1`` (auto) resolved for tracks from another front end:
        ``EXTERNAL_SLAM_FEATURES`` landmarks, unless the online calibration excludes them (intrinsics; extrinsics
        with anchored landmarks), then 0."""
        if self.slam.max_features >= 0:
            return self
        n = EXTERNAL_SLAM_FEATURES
        if self.calib.intrinsics or (self.calib.extrinsics and self.slam.parametrization != "global"):
            n = 0
        return replace(self, slam=replace(self.slam, max_features=n))

    def for_klt_front_end(self) -> EstimatorConfig:
        """This configuration with the ``-1`` (auto) track-model options of the MSCKF and the SLAM landmarks
        resolved for the tracks of vio's KLT front end (``frontend/``), whose tracks drift slowly over the surface.
        The pipeline applies it when it runs the front end itself; external tracks keep 0 (independent errors)."""
        return replace(self, msckf=self.msckf.for_klt_front_end(), slam=self.slam.for_klt_front_end())

    def with_changes(self, changes: dict[str, Any]) -> EstimatorConfig:
        """A copy with ``changes`` applied, nested sections as mappings or dotted keys:
        ``cfg.with_changes({"slam": {"max_features": 40}, "zupt.enabled": False})``. Validated."""
        from vio.options import merge_changes

        return EstimatorConfig.from_dict(merge_changes(self.to_dict(), changes), "backend")


@dataclass(frozen=True)
class AidingConfig(Options):
    """Aiding and motion-constraint options; YAML keys are the field names."""

    SECTION: ClassVar[str] = "aiding"

    gnss_lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)   # p_AinI of the antenna [m]
    uwb_lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)    # p_AinI of the UWB/WiFi tag [m]
    gating: bool = True                  # χ² gate on fixes and ranges
    gate_prob: float = 0.95              # quantile of the gate
    timing: Literal["measurement", "arrival"] = "measurement"  # apply at t_m (clones), or at the newest pose
    gnss_cov_inflation: float = 1.0      # multiplies each fix's covariance
    range_sigma_inflation: float = 1.0   # multiplies each range's sigma
    # ground vehicle: non-holonomic constraint (lateral/vertical body velocity ≈ 0)
    nonholonomic: bool = False
    nhc_sigma: float = 0.05              # m/s
    vehicle_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)   # R_IV = Rz(y) Ry(p) Rx(r): V's axes in I
    # planar motion: p_z ≈ planar_height (None: the height at initialisation)
    planar: bool = False
    planar_sigma: float = 0.02           # m
    planar_height: float | None = None
    # 1-DoF motion along a known path (polyline): distance to the path along its normals ≈ 0
    path_file: str | None = None         # TUM/ASL trajectory whose positions form the path
    path_sigma: float = 0.05             # m
    path_window_m: float = 5.0           # search the match within this arc length of the previous one
    constraint_gating: bool = False      # χ² gate also on the pseudo-measurements
    constraint_every: int = 1            # apply the constraints every n-th frame
    # automatic frame alignment (used by the pipeline, :class:`FrameAligner`): fit yaw + translation of the
    # filter's gauge to G from the first fixes / ranges; until then aiding measurements are only buffered
    auto_align: bool = True
    align_min_path_m: float = 3.0        # filter path length spanned by the buffered measurements
    align_min_points: int = 10           # fixes (or trilaterated UWB positions)
    align_min_spread_m: float = 2.0      # horizontal extent of those points
    align_max_sigma_yaw_deg: float = 5.0  # wait (more points) until the fitted yaw is this certain
    align_sigma_scale: float = 2.0       # prior sigmas = this x the fit's standard deviations
    align_range_window_s: float = 0.5    # ranges within this window form one trilaterated position
    align_max_buffer_s: float = 120.0    # forget buffered measurements older than this (no alignment yet)

    def validate(self) -> None:
        if not 0.0 < self.gate_prob < 1.0:
            raise ConfigError("aiding.gate_prob must be in (0, 1)")
        for name in ("gnss_cov_inflation", "range_sigma_inflation", "nhc_sigma", "planar_sigma", "path_sigma",
                     "path_window_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"aiding.{name} must be positive")
        if self.constraint_every < 1:
            raise ConfigError("aiding.constraint_every must be at least 1")
        for name in ("align_min_spread_m", "align_max_sigma_yaw_deg", "align_sigma_scale", "align_range_window_s",
                     "align_max_buffer_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"aiding.{name} must be positive")
        if self.align_min_points < 3 or self.align_min_path_m < 0:
            raise ConfigError("aiding.align_min_points must be at least 3 and aiding.align_min_path_m not negative")

    def R_IV(self) -> Any:
        """The vehicle frame's axes in I: ``R_IV = Rz(yaw) Ry(pitch) Rx(roll)`` of ``vehicle_rpy_deg``."""
        import numpy as np

        from vio.geometry import so3_exp

        r, p, y = np.radians(self.vehicle_rpy_deg)
        return so3_exp([0.0, 0.0, y]) @ so3_exp([0.0, p, 0.0]) @ so3_exp([r, 0.0, 0.0])
