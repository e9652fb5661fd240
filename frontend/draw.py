"""Debug pictures of feature tracks (BGR ``uint8``, for rerun, the README and eyeballing)."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.types import FrameTracks

#: Colours (BGR) of well-known back-end statuses; other strings get a stable colour from their hash.
STATUS_COLOURS = {
    "msckf": (80, 220, 80), "slam": (255, 160, 40), "new": (0, 220, 255), "tracked": (200, 200, 200),
    "outlier": (40, 40, 255), "rejected": (40, 40, 255), "chi2": (40, 40, 255), "lost": (120, 120, 120),
    "init": (255, 80, 255),
}
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px
_SCALE = 1 << _SHIFT


def age_colour(ages: NDArray) -> NDArray[np.uint8]:
    """BGR per age: 1 red, 5 yellow, >= 10 green (HSV hue ramp)."""
    a = np.clip((np.asarray(ages, dtype=float) - 1.0) / 9.0, 0.0, 1.0)
    hsv = np.stack([a * 60.0, np.full_like(a, 255), np.full_like(a, 255)], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2BGR).reshape(-1, 3)


def status_colour(status: str) -> tuple[int, int, int]:
    if status in STATUS_COLOURS:
        return STATUS_COLOURS[status]
    h = zlib.crc32(status.encode()) & 0xFFFFFF
    return (64 + (h & 0xBF), 64 + ((h >> 8) & 0xBF), 64 + ((h >> 16) & 0xBF))


def _bgr(img: NDArray) -> NDArray[np.uint8]:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def draw_tracks(images: dict[int, NDArray], tracks: FrameTracks, history: dict[int, NDArray] | None = None,
                status: dict[int, str] | None = None, order: list[int] | None = None) -> NDArray[np.uint8]:
    """Panels side by side (cameras in ``order``), features as circles, tails from ``history``.

    ``history[id]``: ``(H, 2)`` past left-camera positions, newest first, NaN where unknown.
    """
    order = [k for k in (order or sorted(images)) if k in images]
    if not order:
        raise InputError("no image to draw on")
    panels = [_bgr(images[k]) for k in order]
    H = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((0, H - p.shape[0]), (0, 0), (0, 0))) for p in panels]
    x_off = np.cumsum([0] + [p.shape[1] for p in panels[:-1]])
    canvas = np.concatenate(panels, axis=1)
    legend: dict[str, tuple[int, int, int]] = {}
    for k, off in zip(order, x_off):
        ct = tracks.cameras.get(k)
        if ct is None or len(ct) == 0:
            continue
        if status is not None:
            names = [status.get(int(i), "untracked") for i in ct.ids]
            cols = np.array([status_colour(n) for n in names], np.uint8)
            for n in names:
                legend.setdefault(n, status_colour(n))
        else:
            ages = ct.ages if ct.ages is not None else np.ones(len(ct), np.int64)
            cols = age_colour(ages)
        if history and k == order[0]:
            for fid, c in zip(ct.ids, cols):
                h = history.get(int(fid))
                if h is None:
                    continue
                h = h[np.all(np.isfinite(h), axis=1)]
                if len(h) >= 2:
                    pts = np.round((h + [off, 0]) * _SCALE).astype(np.int32).reshape(-1, 1, 2)
                    cv2.polylines(canvas, [pts], False, tuple(int(v) for v in c), 1, cv2.LINE_AA, _SHIFT)
        centres = np.round((ct.uv + [off, 0]) * _SCALE).astype(np.int32)
        for (u, v), c in zip(centres, cols):
            cv2.circle(canvas, (int(u), int(v)), 3 * _SCALE, tuple(int(x) for x in c), 1, cv2.LINE_AA, _SHIFT)
        label = f"cam{k}: {len(ct)} features"
        cv2.putText(canvas, label, (int(off) + 8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(canvas, label, (int(off) + 8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    if status is None:
        legend = {"age 1": tuple(int(v) for v in age_colour([1])[0]),
                  "age 5": tuple(int(v) for v in age_colour([5])[0]),
                  "age 10+": tuple(int(v) for v in age_colour([10])[0])}
    y = 38
    for name, c in (sorted(legend.items()) if status is not None else legend.items()):
        cv2.circle(canvas, (14, y - 4), 4, c, -1, cv2.LINE_AA)
        cv2.putText(canvas, name, (24, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(canvas, name, (24, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        y += 16
    return canvas
