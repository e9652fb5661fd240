"""Keyframes by image motion, and the KLT tracking that links the other frames to them.

Only keyframes go through SIFT, matching and incremental mapping; the frames between them are
localised afterwards against the keyframes' 3D points (:mod:`vio.reference.localize`). A frame becomes
a keyframe when, since the last keyframe, the median displacement of the corners tracked with
pyramidal Lucas-Kanade on the first camera exceeds ``flow_px``, when fewer than ``min_tracked`` of those
corners survive, or when ``max_gap`` frames have passed (so that a still camera still gets keyframes
and no frame is far from one). The last frame is always a keyframe.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.progress import Progress

log = logging.getLogger(__name__)

#: Lucas-Kanade window, pyramid levels and termination (iterations, epsilon)
KLT_WINDOW = 21
KLT_LEVELS = 3
KLT_CRITERIA = (20, 0.03)
#: forward-backward check: a track is kept when tracking back lands within this many pixels
KLT_FB_MAX_PX = 0.5


@dataclass(frozen=True)
class KeyframeOptions:
    """When a frame becomes a keyframe (``flow_px <= 0``: every frame is one)."""

    flow_px: float = 30.0        #: median corner displacement since the last keyframe [px]
    min_tracked: float = 0.7     #: ... or fewer than this share of its corners still tracked
    max_gap: int = 10            #: ... or this many frames since the last keyframe
    corners: int = 300           #: Shi-Tomasi corners tracked for the decision

    @property
    def enabled(self) -> bool:
        return self.flow_px > 0


def read_gray(path: str) -> NDArray[np.uint8]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"cannot read image {path}", file=path)
    return img


def klt_track(prev: NDArray[np.uint8], img: NDArray[np.uint8], pts: NDArray[np.float64], check: bool = True
              ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Track ``pts`` (N, 2) from ``prev`` into ``img``; returns the new positions and a mask of the tracks
    that were found, stayed inside the image and (``check``) passed the forward-backward check."""
    import cv2

    n = len(pts)
    if n == 0:
        return np.empty((0, 2)), np.zeros(0, dtype=bool)
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, *KLT_CRITERIA)
    lk = {"winSize": (KLT_WINDOW, KLT_WINDOW), "maxLevel": KLT_LEVELS, "criteria": crit}
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0, None, **lk)
    q = p1.reshape(-1, 2).astype(np.float64)
    h, w = img.shape[:2]
    ok = (st1.ravel() == 1) & (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    if check:
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, **lk)
        ok &= (st2.ravel() == 1) & (np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1) < KLT_FB_MAX_PX)
    return q, ok


def _corners(img: NDArray[np.uint8], n: int) -> NDArray[np.float64]:
    import cv2

    c = cv2.goodFeaturesToTrack(img, n, 0.01, 8)
    return np.empty((0, 2)) if c is None else c.reshape(-1, 2).astype(np.float64)


def select_keyframes(paths: Sequence[str], opts: KeyframeOptions = KeyframeOptions(), *,
                     progress: bool = True) -> NDArray[np.int64]:
    """Indices (sorted, first and last included) of the keyframes among the images ``paths`` of one camera."""
    n = len(paths)
    if not opts.enabled or n <= 2:
        return np.arange(n, dtype=np.int64)
    if opts.max_gap < 1:
        raise InputError(f"keyframe max_gap must be >= 1, got {opts.max_gap}", field="max_gap")
    kf = [0]
    prev = read_gray(paths[0])
    ref = _corners(prev, opts.corners)
    cur, alive = ref.copy(), np.ones(len(ref), dtype=bool)
    with Progress(n - 1, "keyframes", unit="frame", enabled=progress) as bar:
        for i in range(1, n):
            img = read_gray(paths[i])
            idx = np.flatnonzero(alive)
            q, ok = klt_track(prev, img, cur[idx], check=False)   # a median needs no per-track check
            cur[idx[ok]] = q[ok]
            alive[idx[~ok]] = False
            tracked = alive.sum() / max(1, len(ref))
            flow = float(np.median(np.linalg.norm(cur[alive] - ref[alive], axis=1))) if alive.any() else np.inf
            if (flow > opts.flow_px or tracked < opts.min_tracked or i - kf[-1] >= opts.max_gap
                    or i == n - 1):
                kf.append(i)
                ref = _corners(img, opts.corners)
                cur, alive = ref.copy(), np.ones(len(ref), dtype=bool)
            prev = img
            bar.update(1, status=f"{len(kf)} keyframes")
    log.info("%d keyframes of %d frames (flow > %.0f px, < %.0f %% tracked or %d frames apart)", len(kf), n,
             opts.flow_px, 100 * opts.min_tracked, opts.max_gap)
    return np.array(kf, dtype=np.int64)
