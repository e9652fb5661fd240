"""The feature tracker: CameraFrame (+ gyro) -> FrameTracks, mono or stereo.

Per frame (left = first camera of the calibration, right = the second):

1. pre-processing: grey conversion, optional CLAHE;
2. prediction: the gyroscope rotation between the frames, ``R_{C_prev C_cur} = R_CI Exp(∫ω dt) R_IC``,
   moves every feature as if it were at infinity (``b_cur ∝ R_{C_prev C_cur}ᵀ b_prev``, through the
   camera model) and gives LK its initial flow (``OPTFLOW_USE_INITIAL_FLOW``);
3. temporal tracking: pyramidal LK forward and backward, patch-error and border checks;
4. outlier rejection: 2-point RANSAC with the gyro rotation, or the fundamental (8-point) or essential
   (5-point) matrix on normalised coordinates;
5. detection of new features on a grid when fewer than ``redetect_ratio * num_features`` remain;
6. stereo: LK from left to right (initial guess from the last disparity of the feature, or from the
   stereo extrinsics at a typical depth), right-to-left check, epipolar and depth checks with
   ``E = [t]x R`` from ``T_C1C0 = T_IC1⁻¹ T_IC0``. Right observations carry the left feature's id.

Ages count the frames a feature has been observed in, the current one included (1 = new).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from frontend.config import TrackerConfig
from frontend.detection import detect_features
from frontend.epipolar import (
    camera_rotation,
    integrate_gyro,
    inverse_depth,
    ransac_2pt,
    ransac_essential,
    ransac_fundamental,
    rotate_normalized,
    stereo_check,
)
from frontend.klt import LKParams, lk, track_fb, track_fb_retry
from frontend.reference import ReferencePatches
from frontend.undistort import undistort_points
from vio.calib import Calibration
from vio.errors import ConfigError, InputError
from vio.types import CameraFrame, CameraTracks, FrameTracks, ImuData

log = logging.getLogger(__name__)

#: Per-feature arrays of the tracker (one row per feature, in the same order).
_FEATURE_ARRAYS = ("ids", "uv", "xy", "ages", "hist", "stereo_offset", "has_offset", "slots", "retried", "flow",
                   "has_flow")


def long_baseline_inliers(cam, uv_old: NDArray, xy_now: NDArray, threshold: float, confidence: float = 0.99
                          ) -> NDArray[np.bool_]:
    """Keep mask of tracks consistent with the two-view geometry between an older frame and now.

    ``uv_old (N, 2)``: raw pixels some frames ago (NaN for tracks younger than that, which are kept),
    ``xy_now``: current normalised coordinates. Fundamental-matrix RANSAC (``threshold`` in normalised
    units) over the longer baseline exposes slow drift that frame-to-frame RANSAC cannot see.
    """
    keep = np.ones(len(xy_now), bool)
    m = np.all(np.isfinite(uv_old), axis=1)
    if m.sum() < 15:
        return keep
    xy_old = undistort_points(cam, uv_old[m])
    ok = np.all(np.isfinite(xy_old), axis=1)
    inl = np.ones(int(m.sum()), bool)
    inl[ok] = ransac_fundamental(xy_old[ok], np.asarray(xy_now)[m][ok], threshold, confidence)
    keep[np.flatnonzero(m)[~inl]] = False
    return keep


class Tracker:
    """KLT feature tracker for one rig (mono, or stereo when the calibration has two cameras).

    ``masks``: optional ``{cam_id: uint8 image}``, nonzero where features may live (detection is
    restricted to it and tracks that move outside are dropped); ``config.mask_file`` gives the left
    camera's mask as an image file.

    After each :meth:`track`, ``timing`` holds the seconds spent per stage and ``stats`` the counts of
    the frame (tracked, rejections by reason, new features, stereo matches).
    """

    def __init__(self, calib: Calibration, config: TrackerConfig | None = None,
                 masks: dict[int, NDArray[np.uint8]] | None = None) -> None:
        self.calib = calib
        self.config = config if config is not None else TrackerConfig()
        cfg = self.config
        if not calib.cam_ids:
            raise ConfigError("frontend: the calibration has no camera")
        self.cam0 = calib.cam_ids[0]
        self.cam1 = calib.cam_ids[1] if (cfg.stereo and len(calib.cam_ids) >= 2) else None
        self.lk_params = LKParams(cfg.window, cfg.pyramid_levels, cfg.lk_iterations, cfg.lk_epsilon)
        self.lk_params_gyro = LKParams(cfg.window, cfg.pyramid_levels_gyro, cfg.lk_iterations, cfg.lk_epsilon)
        self.lk_params_first = LKParams(cfg.window, cfg.pyramid_levels_predicted, cfg.lk_iterations, cfg.lk_epsilon)
        self.stereo_params = LKParams(cfg.stereo_window, cfg.stereo_pyramid_levels, cfg.lk_iterations,
                                      cfg.lk_epsilon)
        self.masks: dict[int, NDArray[np.uint8]] = {}
        if cfg.mask_file:
            self.masks[self.cam0] = self._load_mask(cfg.mask_file, self.cam0)
        for k, m in (masks or {}).items():
            m = np.asarray(m)
            cam = calib.cameras.get(k)
            if cam is None:
                raise ConfigError(f"frontend: mask for camera {k}, which the calibration does not have")
            if m.shape[:2] != (cam.height, cam.width):
                raise ConfigError(f"frontend: mask for camera {k} is {m.shape[1]}x{m.shape[0]}, "
                                  f"the camera is {cam.width}x{cam.height}")
            self.masks[k] = (m.reshape(cam.height, cam.width, -1)[..., 0] > 0).astype(np.uint8) * 255
        self._clahe = cv2.createCLAHE(cfg.clahe_clip, (cfg.clahe_tiles, cfg.clahe_tiles)) if cfg.clahe else None
        if self.cam1 is not None:
            from vio.geometry import transform_inverse

            T_10 = transform_inverse(calib.T_IC[self.cam1]) @ calib.T_IC[self.cam0]
            self.R_10, self.t_10 = T_10[:3, :3].copy(), T_10[:3, 3].copy()
        self.rng = np.random.default_rng(0)
        self.timing: dict[str, float] = {}
        self.stats: dict[str, int | str] = {}
        self.reset()

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all tracks (the next frame starts from fresh detections); ids keep increasing."""
        H = self.config.history
        self._prev_img: NDArray[np.uint8] | None = None
        self._prev_t: int | None = None
        self.ids = np.zeros(0, np.int64)
        self.uv = np.zeros((0, 2), np.float32)
        self.xy = np.zeros((0, 2))
        self.ages = np.zeros(0, np.int64)
        self.hist = np.zeros((0, H, 2), np.float32)
        self.stereo_offset = np.zeros((0, 2), np.float32)
        self.has_offset = np.zeros(0, bool)
        self.retried = np.zeros(0, bool)
        self.slots = np.zeros(0, np.intp)
        self.flow = np.zeros((0, 2), np.float32)  # last flow not explained by the rotation [px]
        self.has_flow = np.zeros(0, bool)
        self._median_flow = np.zeros(2, np.float32)
        cam0 = self.calib.cameras[self.cam0]
        self.refs = (ReferencePatches((cam0.height, cam0.width), self.config.window)
                     if self.config.reference_patches else None)
        if self.refs is not None and self.refs.capacity < self.config.num_features:
            log.warning("image too small for %d reference patches: drift correction off", self.config.num_features)
            self.refs = None
        self._stereo_rho = 0.0  # median inverse depth of the last stereo matches
        self._frame_count = 0
        if not hasattr(self, "_next_id"):
            self._next_id = 0

    def _load_mask(self, path: str, cam_id: int) -> NDArray[np.uint8]:
        if not Path(path).is_file():
            raise InputError("mask image not found", file=path, field="mask_file")
        m = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError("cannot decode the mask image", file=path, field="mask_file")
        self.calib.cameras[cam_id].check_image_size(m, source=path)
        return (m > 0).astype(np.uint8) * 255

    def _image(self, frame: CameraFrame, cam_id: int) -> NDArray[np.uint8]:
        src = frame.paths.get(cam_id, f"frame {frame.index} (t={frame.t_ns}) cam{cam_id}")
        try:
            img = frame.image(cam_id)
        except KeyError:
            raise InputError(f"the frame has no image of camera {cam_id}", file=src) from None
        if img is None:
            raise InputError("no image", file=src)
        img = np.asarray(img)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.dtype != np.uint8:
            if img.dtype == np.uint16:
                img = (img >> 8).astype(np.uint8)
            else:
                raise InputError(f"image type {img.dtype} is not supported (expected 8-bit grey)", file=src)
        self.calib.cameras[cam_id].check_image_size(img, source=src)
        if self._clahe is not None:
            img = self._clahe.apply(img)
        return img

    def _focal(self, cam_id: int) -> float:
        return float(np.mean(self.calib.cameras[cam_id].intrinsics[:2]))

    def _keep(self, m: NDArray[np.bool_]) -> None:
        if self.refs is not None:
            self.refs.release(self.slots[~m])
        for name in _FEATURE_ARRAYS:
            setattr(self, name, getattr(self, name)[m])

    # ------------------------------------------------------------------------------------------
    def track(self, frame: CameraFrame, gyro: ImuData | None = None) -> FrameTracks:
        """Track the features into ``frame``; ``gyro``: IMU samples since the previous frame (or None)."""
        self.timing, self.stats = {}, {}
        tm, st = self.timing, self.stats
        t_start = time.perf_counter()
        img = self._image(frame, self.cam0)
        tm["preprocess"] = time.perf_counter() - t_start
        if self._prev_t is not None and frame.t_ns <= self._prev_t:
            raise InputError(f"frame time {frame.t_ns} ns is not after the previous frame ({self._prev_t} ns)",
                             file=frame.paths.get(self.cam0))
        R_cp = self._gyro_rotation(gyro, int(frame.t_ns))
        st["previous"] = len(self.ids)
        if self._prev_img is not None and len(self.ids):
            self._track_temporal(img, R_cp)
        st["tracked"] = len(self.ids)
        t = time.perf_counter()
        self._detect(img)
        tm["detect"] = time.perf_counter() - t
        t = time.perf_counter()
        cameras = {self.cam0: CameraTracks(self.cam0, self.ids.copy(), self.uv.astype(np.float64),
                                           self.xy.copy(), self.ages.copy())}
        if self.cam1 is not None:
            cameras[self.cam1] = self._stereo(frame, img, st)
            tm["stereo"] = time.perf_counter() - t
        self._prev_img = img
        self._prev_t = int(frame.t_ns)
        tm["total"] = time.perf_counter() - t_start
        return FrameTracks(int(frame.t_ns), cameras, frame_index=int(frame.index))

    def _gyro_rotation(self, gyro: ImuData | None, t_ns: int) -> NDArray[np.float64] | None:
        """``R_cp``: rotation previous camera -> current camera (``b_cur ∝ R_cp b_prev``), None without gyro."""
        if gyro is None or len(gyro) == 0 or self._prev_t is None:
            return None
        off = int(round(self.calib.time_offset_s * 1e9))
        R_I = integrate_gyro(gyro, self._prev_t + off, t_ns + off)
        return camera_rotation(R_I, self.calib.T_IC[self.cam0]).T

    def _track_temporal(self, img: NDArray[np.uint8], R_cp: NDArray[np.float64] | None) -> None:
        """Previous features -> this image: prediction, KLT, undistortion, RANSAC, track bookkeeping."""
        tm = self.timing
        t0 = time.perf_counter()
        base, init = self._predict(R_cp)
        t1 = time.perf_counter()
        tm["predict"] = t1 - t0
        xy_prev, uv = self._klt(img, base, init, R_cp is not None)
        t2 = time.perf_counter()
        tm["klt"] = t2 - t1
        if self.refs is not None and len(uv):
            uv = self._refine_reference(img, uv)
            t = time.perf_counter()
            tm["reference"] = t - t2
            t2 = t
        xy = undistort_points(self.calib.cameras[self.cam0], uv)
        t3 = time.perf_counter()
        tm["undistort"] = t3 - t2
        inl = self._reject_outliers(xy_prev, xy, R_cp)
        self._keep(inl)
        self.uv, self.xy = uv[inl], xy[inl]
        self._advance_tracks()
        tm["ransac"] = time.perf_counter() - t3

    def _predict(self, R_cp: NDArray[np.float64] | None
                 ) -> tuple[NDArray[np.float32] | None, NDArray[np.float32] | None]:
        """``(rotation-only prediction, initial flow of LK)`` of the features in the new image.

        The rotation-only prediction moves each feature as a point at infinity by ``R_cp`` (None without
        gyro prediction: the previous position); the initial flow adds the feature's last unexplained
        flow (``flow_prediction``), or is None when nothing is predicted. Features predicted behind the
        camera or outside the image are dropped."""
        cfg = self.config
        base = None
        if R_cp is not None and cfg.gyro_prediction:
            cam = self.calib.cameras[self.cam0]
            xy_pred, front = rotate_normalized(self.xy, R_cp)
            base = cam.normalized_to_pixel(xy_pred).astype(np.float32)
            inside = front & cam.in_image(base)
            self.stats["predicted_out"] = int(np.sum(~inside))
            if not np.all(inside):
                self._keep(inside)
                base = base[inside]
        if not cfg.flow_prediction:
            return base, base
        start = self.uv if base is None else base
        flow = np.where(self.has_flow[:, None], self.flow, self._median_flow)
        return start, (start + flow).astype(np.float32)

    def _klt(self, img: NDArray[np.uint8], base: NDArray[np.float32] | None, init: NDArray[np.float32] | None,
             gyro: bool) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
        """LK forward / backward from the previous image and the mask check; drops the lost features.

        With a prediction (``init``), a first pass with ``pyramid_levels_predicted`` levels and a second
        one with all levels for the features it lost. Stores the flow not explained by ``base`` for the
        next prediction. Returns the previous normalised coordinates and the new pixel positions of the
        survivors."""
        cfg = self.config
        full = self.lk_params_gyro if gyro else self.lk_params
        if init is None:
            uv, keep, counts = track_fb(self._prev_img, img, self.uv, None, full, cfg.fb_threshold_px,
                                        cfg.max_patch_error)
        else:
            uv, keep, counts = track_fb_retry(self._prev_img, img, self.uv, init, self.lk_params_first, full,
                                              cfg.fb_threshold_px, cfg.max_patch_error, cfg.retry_lost_ratio)
        self.stats.update(counts)
        keep &= self._in_mask(self.cam0, uv, keep)
        if base is not None:
            self.flow = uv - base
            self.has_flow = keep.copy()
            if np.any(keep):
                self._median_flow = np.median(self.flow[keep], axis=0).astype(np.float32)
        xy_prev = self.xy[keep]
        self._keep(keep)
        return xy_prev, uv[keep]

    def _in_mask(self, cam_id: int, uv: NDArray, valid: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Which of ``uv`` lie on the usable part of camera ``cam_id``'s mask (all when it has none)."""
        mask = self.masks.get(cam_id)
        if mask is None:
            return np.ones(len(uv), bool)
        h, w = mask.shape
        ui = np.clip(np.round(uv[:, 0]).astype(np.intp), 0, w - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(np.intp), 0, h - 1)
        inm = mask[vi, ui] > 0
        if cam_id == self.cam0:
            self.stats["masked"] = int(np.sum(valid & ~inm))
        return inm

    def _refine_reference(self, img: NDArray[np.uint8], uv: NDArray[np.float32]) -> NDArray[np.float32]:
        """Drift correction against the anchor patches (``reference_patches``); re-anchors the others."""
        q, agree = self.refs.refine(img, uv, self.slots, self.config.reference_max_shift_px)
        uv = np.where(agree[:, None], q, uv)
        self.refs.store(img, uv[~agree], self.slots[~agree])
        self.stats["reanchored"] = int(np.sum(~agree))
        return uv

    def _reject_outliers(self, xy_prev: NDArray[np.float64], xy: NDArray[np.float64],
                         R_cp: NDArray[np.float64] | None) -> NDArray[np.bool_]:
        """Inlier mask of the temporal RANSAC (and of finite undistortion)."""
        cfg = self.config
        method = cfg.ransac
        if method == "auto":
            method = "2pt" if R_cp is not None else "fundamental"
        thr = cfg.ransac_threshold_px / self._focal(self.cam0)
        if method == "2pt":
            inl, _, _ = ransac_2pt(xy_prev, xy, R_cp if R_cp is not None else np.eye(3), thr,
                                   cfg.ransac_iterations, self.rng)
        elif method == "fundamental":
            inl = ransac_fundamental(xy_prev, xy, thr, cfg.ransac_confidence)
        elif method == "essential":
            inl = ransac_essential(xy_prev, xy, thr, cfg.ransac_confidence)
        else:
            inl = np.ones(len(xy), bool)
        inl = inl & np.all(np.isfinite(xy), axis=1)
        self.stats["ransac"] = int(np.sum(~inl))
        self.stats["ransac_method"] = method
        return inl

    def _advance_tracks(self) -> None:
        """Ages and history of the tracked features; the long-baseline check and the length cap."""
        cfg = self.config
        self.ages = self.ages + 1
        self.hist = np.concatenate([self.uv[:, None, :], self.hist[:, :-1]], axis=1)
        self._frame_count += 1
        if cfg.long_baseline_frames > 0 and self._frame_count % cfg.long_baseline_frames == 0:
            # every long_baseline_frames frames: drift builds up slowly, checking more often costs time
            thr = cfg.ransac_threshold_px / self._focal(self.cam0)
            keep_long = long_baseline_inliers(self.calib.cameras[self.cam0], self.hist[:, cfg.long_baseline_frames],
                                              self.xy, thr, cfg.ransac_confidence)
            self.stats["long_baseline"] = int(np.sum(~keep_long))
            if not np.all(keep_long):
                self._keep(keep_long)
        if cfg.max_track_length > 0:
            young = self.ages <= cfg.max_track_length
            self.stats["too_long"] = int(np.sum(~young))
            if not np.all(young):
                self._keep(young)

    def _detect(self, img: NDArray[np.uint8]) -> None:
        """New features where tracks died, when fewer than ``redetect_ratio * num_features`` remain."""
        cfg = self.config
        need = cfg.num_features - len(self.ids)
        self.stats["new"] = 0
        if len(self.ids) >= cfg.redetect_ratio * cfg.num_features or need <= 0:
            return
        cam = self.calib.cameras[self.cam0]
        new = detect_features(img, self.uv, need, cfg, self.masks.get(self.cam0))
        if len(new) == 0:
            return
        xy_new = undistort_points(cam, new)
        ok = np.all(np.isfinite(xy_new), axis=1)
        self._add_features(img, new[ok].astype(np.float32), xy_new[ok])

    def _add_features(self, img: NDArray[np.uint8], uv: NDArray[np.float32], xy: NDArray[np.float64]) -> None:
        k = len(uv)
        ids = np.arange(self._next_id, self._next_id + k, dtype=np.int64)
        self._next_id += k
        hist = np.full((k, self.config.history, 2), np.nan, np.float32)
        hist[:, 0] = uv
        if self.refs is not None:
            slots = self.refs.allocate(k)
            self.refs.store(img, uv, slots)
        else:
            slots = np.zeros(k, np.intp)
        new = {"ids": ids, "uv": uv, "xy": xy, "ages": np.ones(k, np.int64), "hist": hist,
               "stereo_offset": np.zeros((k, 2), np.float32), "has_offset": np.zeros(k, bool),
               "retried": np.zeros(k, bool), "slots": slots, "flow": np.zeros((k, 2), np.float32),
               "has_flow": np.zeros(k, bool)}
        for name in _FEATURE_ARRAYS:
            setattr(self, name, np.concatenate([getattr(self, name), new[name]]))
        self.stats["new"] = k

    # ------------------------------------------------------------------------------------------
    def _stereo(self, frame: CameraFrame, img0: NDArray[np.uint8], st: dict[str, int | str]) -> CameraTracks:
        cfg = self.config
        c1 = self.cam1
        assert c1 is not None
        cam1 = self.calib.cameras[c1]
        img1 = self._image(frame, c1)
        n = len(self.ids)
        empty = CameraTracks(c1, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64))
        if n == 0:
            st["stereo"] = 0
            return empty
        # initial guess: last disparity of the feature, else the extrinsics at the typical depth
        rho = 1.0 / cfg.stereo_init_depth_m if cfg.stereo_init_depth_m > 0 else self._stereo_rho
        guess = (self.uv + self.stereo_offset).astype(np.float32)
        usable = self.has_offset.copy()
        fresh = np.flatnonzero(~self.has_offset)
        if len(fresh):
            guess[fresh], usable[fresh] = self._stereo_guess(rho, fresh)
        uv1, ok, n_lk, n_fb = self._stereo_pass(img0, img1, guess, usable)
        st["stereo_lk_failed"], st["stereo_fb"] = n_lk, n_fb
        if cfg.stereo_retry_depth_m > 0:
            # near features (large disparity) that the first guess missed: one more hypothesis
            retry = ~ok & ~self.has_offset & ~self.retried
            self.retried |= retry  # once per feature
            if np.any(retry):
                g2, u2 = self._stereo_guess(1.0 / cfg.stereo_retry_depth_m)
                idx_r = np.flatnonzero(retry & u2)
                if len(idx_r):
                    uv_r, ok_r, _, _ = self._stereo_pass(img0, img1, g2, u2, idx_r)
                    uv1[idx_r[ok_r]] = uv_r[ok_r]
                    ok[idx_r[ok_r]] = True
                    st["stereo_retry"] = int(ok_r.sum())
        ok &= self._in_mask(c1, uv1, ok)
        idx = np.flatnonzero(ok)
        xy1 = undistort_points(cam1, uv1[idx])
        f1 = self._focal(c1)
        n_matched = len(idx)
        finite = np.all(np.isfinite(xy1), axis=1)
        idx, xy1 = idx[finite], xy1[finite]
        rho_m = inverse_depth(self.xy[idx], xy1, self.R_10, self.t_10)
        geo = stereo_check(self.xy[idx], xy1, self.R_10, self.t_10, cfg.stereo_epipolar_px / f1,
                           cfg.stereo_min_depth_m, cfg.stereo_epipolar_px / f1, rho_m)
        idx, xy1 = idx[geo], xy1[geo]
        st["stereo_epipolar"] = n_matched - len(idx)
        st["stereo"] = len(idx)
        self.has_offset[:] = False
        self.has_offset[idx] = True
        self.stereo_offset[idx] = uv1[idx] - self.uv[idx]
        if len(idx) >= 5:
            self._stereo_rho = float(max(np.median(rho_m[geo]), 0.0))
        return CameraTracks(c1, self.ids[idx].copy(), uv1[idx].astype(np.float64), xy1, self.ages[idx].copy())

    def _stereo_guess(self, rho: float, idx: NDArray[np.intp] | None = None
                      ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Right-image positions of the left features (``idx``, default all) at inverse depth ``rho``
        (0: infinity), and which are usable (in front of the right camera)."""
        cam1 = self.calib.cameras[self.cam1]
        xy, uv = (self.xy, self.uv) if idx is None else (self.xy[idx], self.uv[idx])
        P1 = xy @ self.R_10[:, :2].T + (self.R_10[:, 2] + rho * self.t_10)
        front = P1[:, 2] > 1e-6
        g = cam1.normalized_to_pixel(P1[:, :2] / np.where(front, P1[:, 2], 1.0)[:, None]).astype(np.float32)
        usable = front & np.all(np.isfinite(g), axis=1)
        return np.where(usable[:, None], g, uv).astype(np.float32), usable

    def _stereo_pass(self, img0: NDArray[np.uint8], img1: NDArray[np.uint8], guess: NDArray[np.float32],
                     usable: NDArray[np.bool_], idx: NDArray[np.intp] | None = None
                     ) -> tuple[NDArray[np.float32], NDArray[np.bool_], int, int]:
        """LK left -> right from ``guess`` (features ``idx``, default all) and the right -> left check."""
        cfg = self.config
        idx = np.arange(len(self.uv)) if idx is None else idx
        p0, g = self.uv[idx], guess[idx]
        uv1, ok, err = lk(img0, img1, p0, g, self.stereo_params)
        h, w = img1.shape[:2]
        ok &= usable[idx] & (uv1[:, 0] >= 0) & (uv1[:, 0] <= w - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= h - 1)
        if cfg.max_patch_error > 0:
            ok &= err <= cfg.max_patch_error
        n_lk = int(np.sum(~ok))
        n_fb = 0
        if cfg.stereo_fb_threshold_px > 0 and np.any(ok):
            k = np.flatnonzero(ok)
            back, okb, _ = lk(img1, img0, uv1[k], uv1[k] - (g[k] - p0[k]), self.stereo_params)
            good = okb & (np.linalg.norm(back - p0[k], axis=1) < cfg.stereo_fb_threshold_px)
            n_fb = int(np.sum(~good))
            ok[k[~good]] = False
        return uv1, ok, n_lk, n_fb

    # ------------------------------------------------------------------------------------------
    def debug_image(self, frame: CameraFrame, tracks: FrameTracks, status: dict[int, str] | None = None
                    ) -> NDArray[np.uint8]:
        """BGR picture of ``tracks`` on the frame's images (left, and right beside it for stereo).

        Colour by age (new: red -> yellow -> green: 10+ frames) or, when ``status`` maps feature ids to
        strings (the back end's use of the feature), by status with a legend. Tails show the last
        ``config.history`` positions of the features the tracker still holds.
        """
        from frontend.draw import draw_tracks

        hist = {int(i): h for i, h in zip(self.ids, self.hist)}
        images = {}
        for k in tracks.cameras:
            try:
                images[k] = np.asarray(frame.image(k))
            except KeyError:
                continue
        order = [self.cam0] + ([self.cam1] if self.cam1 is not None else [])
        return draw_tracks(images, tracks, hist, status, order=order)
