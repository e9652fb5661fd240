"""Options of the feature tracker: one frozen dataclass, YAML keys equal to the field names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from vio.errors import ConfigError
from vio.options import Options


@dataclass(frozen=True)
class TrackerConfig(Options):
    """Front-end options (section ``frontend:`` of a vio YAML configuration).

    Pixel thresholds refer to the raw image of the camera; geometric checks convert them to normalised
    units with the camera's focal length.
    """

    SECTION = "frontend"

    # detection -------------------------------------------------------------------------------------
    #: Features kept per frame (left camera); new ones are detected when tracks die.
    num_features: int = 200
    #: Detect only when fewer than ``redetect_ratio * num_features`` features remain (1.0: every frame
    #: that misses a single feature).
    redetect_ratio: float = 0.95
    #: Minimum distance between features [px].
    min_distance: float = 12.0
    #: Detection grid: at most ``ceil(num_features / (rows * cols))`` features per cell.
    grid_rows: int = 6
    grid_cols: int = 8
    #: Corner detector.
    detector: Literal["fast", "shi-tomasi"] = "fast"
    #: FAST intensity threshold; lowered automatically (down to ``fast_threshold_min``) when a frame has
    #: too few corners.
    fast_threshold: int = 20
    fast_threshold_min: int = 7
    #: Shi-Tomasi: minimum eigenvalue relative to the strongest corner of the frame, and block size.
    shi_tomasi_quality: float = 0.01
    shi_tomasi_block: int = 3
    #: No detection closer than this to the image border [px].
    border_px: int = 10
    #: Optional detection mask per camera: an image file (nonzero = usable) for the left camera;
    #: masks can also be passed to :class:`frontend.Tracker` as arrays.
    mask_file: str | None = None

    # temporal tracking (pyramidal Lucas-Kanade) ------------------------------------------------------
    #: Pyramid levels above the full image (``maxLevel`` of OpenCV) of temporal tracking without gyro
    #: prediction, with it, and of left-right matching. With the gyro, 2 levels halve the LK time but
    #: lost accuracy on the simulator (figure8 within 1 px 85.8 % instead of 93.0 %: the gyro bias and
    #: the translation flow exceed the capture range), hence 3.
    pyramid_levels: int = 3
    pyramid_levels_gyro: int = 3
    stereo_pyramid_levels: int = 3
    #: Pyramid levels of the first LK pass when the features' positions are predicted (gyro and/or
    #: ``flow_prediction``); the features it loses get a second pass with ``pyramid_levels_gyro`` (with
    #: the gyro) or ``pyramid_levels`` (see ``retry_lost_ratio``). Equal to those: a single pass. A good
    #: prediction needs no large capture range, and coarse levels can pull a well-predicted feature off:
    #: from the same predictions on four rendered flights, 1 level lost 20-30 % fewer tracks than 3 with
    #: the same error against the true displacement (median, p99, share beyond 1 px); 0 levels is faster
    #: still but had more beyond 3 px on figure8 (0.074 % against 0.050 %). See docs/frontend.md.
    pyramid_levels_predicted: int = 1
    #: The second pass runs only when the first loses more than this share of the features (0: whenever
    #: it loses any). On rendered flights it recovers almost none (0.01-0.07 of 1.4 lost per frame), and
    #: 0.05 saves its two LK calls on most frames (~0.4 ms); on the real EuRoC moving slice it recovers
    #: tracks (survival over the slice 81.5 % with 0, 79.0 % with 0.05), hence 0.
    retry_lost_ratio: float = 0.0
    #: LK window edge [px] (odd).
    window: int = 9
    #: LK termination: iterations and step size [px].
    lk_iterations: int = 15
    lk_epsilon: float = 0.03
    #: Forward-backward check: a track is kept when tracking it back lands within this of its start [px]
    #: (<= 0 disables the backward pass).
    fb_threshold_px: float = 0.5
    #: Reject tracks whose mean absolute patch difference (LK error, grey levels) exceeds this (0: off).
    max_patch_error: float = 30.0
    #: Use the gyroscope samples between frames to predict feature positions (initial flow of LK).
    gyro_prediction: bool = True
    #: Add to the prediction each feature's flow of the last frame that the rotation did not explain
    #: (translation, gyro bias), or its whole last flow without the gyro; new features take the median
    #: over the tracked ones. It changes slowly from frame to frame: on a rendered EuRoC V1_02 flight the
    #: prediction error falls from 1.6 px (median; p90 7.6 px) with the gyro alone to 0.2 px (p90 0.9 px).
    flow_prediction: bool = True
    #: End tracks after this many frames (0: never). KLT's error against the true projection grows with
    #: the viewpoint change since detection (docs/frontend.md: ~0.1 px after 2 frames, ~0.4 px after
    #: 10-20); shorter tracks trade length for accuracy.
    max_track_length: int = 0
    #: Drift correction: align each feature's patch from its anchor frame to the current image and take
    #: that position when it is within ``reference_max_shift_px`` of the frame-to-frame one (else the
    #: feature is re-anchored). See ``frontend/reference.py``.
    reference_patches: bool = False
    reference_max_shift_px: float = 1.0

    # outlier rejection -------------------------------------------------------------------------------
    #: "auto": 2-point RANSAC with the gyroscope rotation when gyro samples are given, else the
    #: fundamental matrix (8-point RANSAC) on normalised coordinates; "essential": 5-point RANSAC.
    ransac: Literal["auto", "2pt", "fundamental", "essential", "none"] = "auto"
    #: Epipolar distance threshold of temporal RANSAC [px].
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.99
    #: Iterations of the 2-point RANSAC (hypotheses drawn at once).
    ransac_iterations: int = 32
    #: Every this many frames, also test the tracks against the geometry between now and this many frames
    #: ago (fundamental-matrix RANSAC on the stored positions; 0: off, at most ``history - 1``): slow
    #: drift and slides along the
    #: short-baseline epipolar line become visible over the longer baseline (simulator, figure8 4 s:
    #: beyond 3 px 1.1 % -> 0.4 %, within 1 px 91.0 % -> 91.9 %, mean track length 20.2 -> 20.0).
    long_baseline_frames: int = 5

    # stereo ------------------------------------------------------------------------------------------
    #: Match left-camera features into the right camera (when the calibration has two cameras).
    stereo: bool = True
    #: Epipolar distance threshold of left-right matches [px, right image].
    stereo_epipolar_px: float = 1.5
    #: LK window of left-right matching [px] (odd; larger than the temporal one: left and right images
    #: differ more than consecutive frames).
    stereo_window: int = 11
    #: Features the first left-right pass misses (and that had no match before) get one second attempt
    #: (once per feature) from the position at this depth [m] (0: no retry): near objects have large
    #: disparities.
    stereo_retry_depth_m: float = 0.7
    #: Right-to-left check of stereo matches (a second LK pass) [px]; <= 0 disables it (default: the
    #: epipolar and depth checks alone gave the same accuracy on the simulator, for one LK pass less).
    stereo_fb_threshold_px: float = 0.0
    #: Minimum depth of a stereo match [m] (rejects matches on the wrong side of the epipole).
    stereo_min_depth_m: float = 0.1
    #: Depth assumed for the initial guess of a new feature's right position [m] (0: infinity).
    stereo_init_depth_m: float = 0.0

    # image pre-processing ----------------------------------------------------------------------------
    #: Contrast-limited adaptive histogram equalisation of each image before tracking.
    clahe: bool = False
    clahe_clip: float = 2.0
    clahe_tiles: int = 8
    #: Track-history length kept for the debug image [frames].
    history: int = 12

    def __post_init__(self) -> None:
        checks = [
            (self.num_features >= 1, "num_features must be >= 1"),
            (0.0 < self.redetect_ratio <= 1.0, "redetect_ratio must be in (0, 1]"),
            (self.min_distance >= 0, "min_distance must be >= 0"),
            (self.grid_rows >= 1 and self.grid_cols >= 1, "grid_rows and grid_cols must be >= 1"),
            (1 <= self.fast_threshold_min <= self.fast_threshold, "need 1 <= fast_threshold_min <= fast_threshold"),
            (self.shi_tomasi_quality > 0, "shi_tomasi_quality must be > 0"),
            (self.shi_tomasi_block >= 3 and self.shi_tomasi_block % 2 == 1, "shi_tomasi_block must be odd, >= 3"),
            (self.border_px >= 0, "border_px must be >= 0"),
            (0 <= self.pyramid_levels <= 8, "pyramid_levels must be in 0..8"),
            (0 <= self.pyramid_levels_gyro <= 8, "pyramid_levels_gyro must be in 0..8"),
            (0 <= self.stereo_pyramid_levels <= 8, "stereo_pyramid_levels must be in 0..8"),
            (0 <= self.pyramid_levels_predicted <= 8, "pyramid_levels_predicted must be in 0..8"),
            (0.0 <= self.retry_lost_ratio <= 1.0, "retry_lost_ratio must be in [0, 1]"),
            (self.window >= 5 and self.window % 2 == 1, "window must be odd and >= 5"),
            (self.lk_iterations >= 1, "lk_iterations must be >= 1"),
            (self.lk_epsilon > 0, "lk_epsilon must be > 0"),
            (self.ransac_threshold_px > 0, "ransac_threshold_px must be > 0"),
            (0.0 < self.ransac_confidence < 1.0, "ransac_confidence must be in (0, 1)"),
            (self.ransac_iterations >= 1, "ransac_iterations must be >= 1"),
            (self.stereo_epipolar_px > 0, "stereo_epipolar_px must be > 0"),
            (self.stereo_init_depth_m >= 0, "stereo_init_depth_m must be >= 0"),
            (self.stereo_retry_depth_m >= 0, "stereo_retry_depth_m must be >= 0"),
            (self.stereo_window >= 5 and self.stereo_window % 2 == 1, "stereo_window must be odd and >= 5"),
            (self.clahe_clip > 0 and self.clahe_tiles >= 1, "clahe_clip must be > 0 and clahe_tiles >= 1"),
            (self.history >= 2, "history must be >= 2"),
            (self.reference_max_shift_px > 0, "reference_max_shift_px must be > 0"),
            (self.max_track_length >= 0, "max_track_length must be >= 0"),
            (0 <= self.long_baseline_frames < self.history, "long_baseline_frames must be in 0..history-1"),
            (self.detector in ("fast", "shi-tomasi"),
             f"detector must be 'fast' or 'shi-tomasi', got {self.detector!r}"),
            (self.ransac in ("auto", "2pt", "fundamental", "essential", "none"),
             f"ransac must be auto, 2pt, fundamental, essential or none, got {self.ransac!r}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"frontend: {msg}")
