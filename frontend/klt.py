"""Pyramidal Lucas-Kanade tracking with a forward-backward check (OpenCV ``calcOpticalFlowPyrLK``).

A note on pyramid reuse: OpenCV's C++ API accepts pyramids from ``buildOpticalFlowPyramid``, but its
Python binding cannot pass them back to ``calcOpticalFlowPyrLK`` (OpenCV issue opencv/opencv#4777:
"prevImg is not a numpy array, neither a scalar"). Each call therefore builds its own pyramids; we
measured that a hand-made coarse-to-fine loop over reused ``pyrDown`` levels (``maxLevel=0`` per level)
is no faster, because at 200 features the cost is the per-feature window work, not the pyramids
(see docs/frontend.md). The knobs that matter are the window, the levels and the iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class LKParams:
    window: int = 13
    levels: int = 3
    iterations: int = 15
    epsilon: float = 0.03
    min_eig: float = 1e-4

    @property
    def criteria(self) -> tuple[int, int, float]:
        return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.iterations, self.epsilon)


def lk(prev_img: NDArray[np.uint8], next_img: NDArray[np.uint8], pts: NDArray, init: NDArray | None,
       params: LKParams) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.float32]]:
    """One LK pass: positions in ``next_img``, success mask, mean absolute patch difference."""
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    if len(p0) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, np.float32)
    flags = 0
    p1 = None
    if init is not None:
        p1 = np.ascontiguousarray(init, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, err = cv2.calcOpticalFlowPyrLK(prev_img, next_img, p0, p1, winSize=(params.window, params.window),
                                           maxLevel=params.levels, criteria=params.criteria, flags=flags,
                                           minEigThreshold=params.min_eig)
    p1 = p1.reshape(-1, 2)
    ok = (st.ravel() == 1) & np.all(np.isfinite(p1), axis=1)
    return p1, ok, err.ravel().astype(np.float32)


def track_fb(prev_img: NDArray[np.uint8], next_img: NDArray[np.uint8], pts: NDArray, init: NDArray | None,
             params: LKParams, fb_threshold: float, max_error: float = 0.0
             ) -> tuple[NDArray[np.float32], NDArray[np.bool_], dict[str, int]]:
    """Track ``pts`` from ``prev_img`` into ``next_img`` and back.

    ``init``: predicted positions in ``next_img`` (initial flow), or None. The backward pass starts from
    the forward result moved by the reverse of the predicted flow, so it is as independent of the
    start point as the forward pass. A track is kept when both passes succeed, the backward pass lands
    within ``fb_threshold`` px of the start (skipped when ``fb_threshold <= 0``), the patch error is at
    most ``max_error`` (skipped when 0) and the result lies inside the image.

    Returns ``(positions, keep mask, counts of rejections by reason)``.
    """
    pts = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
    p1, ok_f, err = lk(prev_img, next_img, pts, init, params)
    h, w = next_img.shape[:2]
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    keep = ok_f & inside
    counts = {"lk_failed": int(np.sum(~ok_f)), "left_image": int(np.sum(ok_f & ~inside))}
    if max_error > 0:
        bad = keep & (err > max_error)
        counts["patch_error"] = int(bad.sum())
        keep &= ~bad
    if fb_threshold > 0 and np.any(keep):
        idx = np.flatnonzero(keep)
        back_init = p1[idx] - (init[idx] - pts[idx]) if init is not None else None
        p0b, ok_b, _ = lk(next_img, prev_img, p1[idx], back_init, params)
        d = np.linalg.norm(p0b - pts[idx], axis=1)
        good = ok_b & (d < fb_threshold)
        counts["forward_backward"] = int(np.sum(~good))
        keep[idx[~good]] = False
    return p1, keep, counts


#: At most this many features are tracked on crops of their own (:func:`track_fb_local`); more take
#: one call on the whole images.
LOCAL_MAX = 8


def track_fb_local(prev_img: NDArray[np.uint8], next_img: NDArray[np.uint8], pts: NDArray, init: NDArray | None,
                   params: LKParams, fb_threshold: float, max_error: float = 0.0
                   ) -> tuple[NDArray[np.float32], NDArray[np.bool_], dict[str, int]]:
    """:func:`track_fb` for a few features, each on a crop of both images around its start and prediction.

    A call on the whole images costs about as much for one feature as for two hundred (the pyramids and
    their derivatives are built for the whole image), a crop costs in proportion to its area. Each crop
    reaches ``(window // 2 + 2) * 2**levels`` px beyond the start and the prediction (LK's reach at the
    coarsest level) and starts on a multiple of ``2**levels``, so that its pyramid levels are those of the
    whole image away from the crop's border. A feature that ends outside its crop is lost
    (``left_image``). The loop runs over at most :data:`LOCAL_MAX` features.
    """
    pts = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
    init = pts if init is None else np.asarray(init, dtype=np.float32).reshape(-1, 2)
    h, w = prev_img.shape[:2]
    step = 2 ** params.levels
    reach = (params.window // 2 + 2) * step + 2
    win = (params.window, params.window)
    kw = {"winSize": win, "maxLevel": params.levels, "criteria": params.criteria,
          "flags": cv2.OPTFLOW_USE_INITIAL_FLOW, "minEigThreshold": params.min_eig}
    out = pts.copy()
    keep = np.zeros(len(pts), bool)
    counts = {"lk_failed": 0, "left_image": 0, "patch_error": 0, "forward_backward": 0}
    for i in range(len(pts)):  # plain Python per feature: a few scalars and two OpenCV calls
        (px, py), (gx, gy) = pts[i].tolist(), init[i].tolist()
        x0, y0 = max(int(min(px, gx) - reach) // step * step, 0), max(int(min(py, gy) - reach) // step * step, 0)
        x1, y1 = min(int(max(px, gx) + reach) + 2, w), min(int(max(py, gy) + reach) + 2, h)
        a, b = prev_img[y0:y1, x0:x1], next_img[y0:y1, x0:x1]
        p0 = np.float32([[[px - x0, py - y0]]])
        p1, st, err = cv2.calcOpticalFlowPyrLK(a, b, p0, np.float32([[[gx - x0, gy - y0]]]), **kw)
        qx, qy = p1.ravel().tolist()
        if st[0, 0] != 1 or not (np.isfinite(qx) and np.isfinite(qy)):
            counts["lk_failed"] += 1
            continue
        if not (0 <= qx <= x1 - x0 - 1 and 0 <= qy <= y1 - y0 - 1):
            counts["left_image"] += 1
            continue
        if max_error > 0 and float(err[0, 0]) > max_error:
            counts["patch_error"] += 1
            continue
        out[i] = (qx + x0, qy + y0)
        if fb_threshold > 0:
            back = np.float32([[[qx - (gx - px), qy - (gy - py)]]])
            p0b, stb, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, back, **kw)
            bx, by = p0b.ravel().tolist()
            if stb[0, 0] != 1 or not np.hypot(bx - (px - x0), by - (py - y0)) < fb_threshold:
                counts["forward_backward"] += 1
                continue
        keep[i] = True
    return out, keep, counts


def track_fb_retry(prev_img: NDArray[np.uint8], next_img: NDArray[np.uint8], pts: NDArray, init: NDArray | None,
                   first: LKParams, full: LKParams, fb_threshold: float, max_error: float = 0.0,
                   retry_ratio: float = 0.0) -> tuple[NDArray[np.float32], NDArray[np.bool_], dict[str, int]]:
    """:func:`track_fb` with ``first`` (few pyramid levels: a good prediction needs no large capture range),
    then again with ``full`` for the features the first pass lost, when they are more than
    ``retry_ratio`` of all (a failed prediction; fewer are tracks that end: occlusions, the border).

    Same returns as :func:`track_fb`; the counts by reason are those of the second pass (the final
    rejections) when it ran, plus ``lk_retried`` (features given the second pass) and ``lk_recovered``
    (kept by it).
    """
    p1, keep, counts = track_fb(prev_img, next_img, pts, init, first, fb_threshold, max_error)
    lost = np.flatnonzero(~keep)
    if (first.levels >= full.levels and first.window == full.window) or len(lost) <= retry_ratio * len(keep):
        return p1, keep, counts
    counts = {k: 0 for k in counts}
    counts["lk_retried"] = len(lost)
    counts["lk_recovered"] = 0
    if len(lost):
        pts = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
        retry = track_fb_local if len(lost) <= LOCAL_MAX else track_fb
        q, ok, c2 = retry(prev_img, next_img, pts[lost], None if init is None else np.asarray(init)[lost], full,
                          fb_threshold, max_error)
        p1[lost] = q
        keep[lost] = ok
        counts.update(c2)
        counts["lk_recovered"] = int(ok.sum())
    return p1, keep, counts
