"""Corner detection on a grid: FAST or Shi-Tomasi candidates, minimum distance, balanced cells.

All selection steps are vectorised (no Python loop per feature):

1. candidates: FAST corners (with their score) or local maxima of the Shi-Tomasi minimum eigenvalue;
2. a mask removes candidates near the border, outside a user mask and within ``min_distance`` of an
   existing feature (a low-resolution occupancy image dilated by a disc);
3. non-maximum suppression at ``min_distance``: the strongest candidate of each ``min_distance``
   cell wins, and loses again if a stronger winner of a neighbouring cell is closer than ``min_distance``;
4. grid balance: candidates are taken by the occupancy their cell would reach (existing + rank), so the
   emptiest cells are refilled first and the features spread evenly; a well-textured cell takes more
   only when the others have no candidates left, so the total stays at the target in poor texture too.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from frontend.config import TrackerConfig

#: Resolution of the occupancy image used for the minimum-distance mask [px per cell].
_OCC_SCALE = 2


def fast_candidates(image: NDArray[np.uint8], threshold: int, min_count: int = 0,
                    threshold_min: int = 7) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """FAST corners ``(M, 2)`` and scores ``(M,)``; the threshold is halved until ``min_count`` are found."""
    th = int(threshold)
    while True:
        kps = cv2.FastFeatureDetector_create(th, True).detect(image)
        if len(kps) >= min_count or th <= threshold_min:
            break
        th = max(threshold_min, th // 2)
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    return pts, resp


def shi_tomasi_candidates(image: NDArray[np.uint8], quality: float, block: int = 3
                          ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Local maxima (3x3) of the minimum eigenvalue above ``quality * max``: points and eigenvalues."""
    eig = cv2.cornerMinEigenVal(image, block, 3)
    emax = float(eig.max()) if eig.size else 0.0
    if emax <= 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    peak = (eig >= cv2.dilate(eig, None)) & (eig > quality * emax)
    v, u = np.nonzero(peak)
    return np.stack([u, v], axis=1).astype(np.float32), eig[v, u].astype(np.float32)


def occupancy_mask(shape: tuple[int, int], points: NDArray, radius: float) -> NDArray[np.uint8]:
    """Low-resolution image (``_OCC_SCALE`` px per cell), 255 within ``radius`` of any of ``points``."""
    h, w = shape
    hs, ws = (h + _OCC_SCALE - 1) // _OCC_SCALE, (w + _OCC_SCALE - 1) // _OCC_SCALE
    occ = np.zeros((hs, ws), np.uint8)
    if len(points) and radius > 0:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2) / _OCC_SCALE
        c = np.clip(np.round(p[:, 0]).astype(int), 0, ws - 1)
        r = np.clip(np.round(p[:, 1]).astype(int), 0, hs - 1)
        occ[r, c] = 255
        k = int(np.ceil(radius / _OCC_SCALE))
        occ = cv2.dilate(occ, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
    return occ


def suppress_non_max(pts: NDArray, resp: NDArray, min_distance: float) -> NDArray[np.intp]:
    """Indices of candidates kept by a grid non-maximum suppression at ``min_distance``.

    Kept candidates are at least ``min_distance`` apart except in the rare chain case (A beats B, B
    beats C, A is dropped by another): the rule never keeps a candidate that a kept, stronger neighbour
    within ``min_distance`` beats.
    """
    n = len(pts)
    if n == 0 or min_distance <= 0:
        return np.arange(n)
    cell = np.floor(pts / min_distance).astype(np.int64)
    cx, cy = cell[:, 0], cell[:, 1]
    W = int(cx.max()) + 3
    key = (cy + 1) * W + (cx + 1)
    order = np.lexsort((-resp, key))  # by cell, strongest first
    first = np.ones(n, bool)
    first[1:] = key[order][1:] != key[order][:-1]
    win = order[first]  # one per cell
    # neighbour check among winners through a dense lookup of cell -> winner index
    H = int(cy.max()) + 3
    lut = np.full(W * H, -1, np.int64)
    lut[key[win]] = win
    keep = np.ones(len(win), bool)
    pw, rw = pts[win], resp[win]
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            nb = lut[key[win] + dy * W + dx]
            has = nb >= 0
            nbs = np.where(has, nb, 0)
            d2 = np.sum((pts[nbs] - pw) ** 2, axis=1)
            stronger = (resp[nbs] > rw) | ((resp[nbs] == rw) & (nbs < win))
            keep &= ~(has & stronger & (d2 < min_distance * min_distance))
    return win[keep]


def select_on_grid(pts: NDArray, resp: NDArray, existing: NDArray, num_needed: int,
                   shape: tuple[int, int], rows: int, cols: int) -> NDArray[np.intp]:
    """Indices (at most ``num_needed``) of candidates, emptiest grid cells first, strongest first."""
    if num_needed <= 0 or len(pts) == 0:
        return np.zeros(0, np.intp)
    h, w = shape

    def cell_of(p: NDArray) -> NDArray[np.int64]:
        c = np.clip((p[:, 0] * cols / w).astype(np.int64), 0, cols - 1)
        r = np.clip((p[:, 1] * rows / h).astype(np.int64), 0, rows - 1)
        return r * cols + c

    used = np.bincount(cell_of(existing), minlength=rows * cols) if len(existing) else np.zeros(rows * cols, int)
    cells = cell_of(pts)
    order = np.lexsort((-resp, cells))
    sc = cells[order]
    start = np.searchsorted(sc, sc, side="left")
    rank = np.arange(len(sc)) - start  # rank of each candidate within its cell
    level = used[sc] + rank  # the cell's occupancy once this candidate is added (minus one)
    # fill the emptiest cells first (strongest first among equals): a cell gets another feature only
    # when no cell with fewer features has candidates left
    pick = np.lexsort((-resp[order], level))
    return order[pick[:num_needed]]


def detect_features(image: NDArray[np.uint8], existing: NDArray, num_needed: int, config: TrackerConfig,
                    mask: NDArray[np.uint8] | None = None) -> NDArray[np.float32]:
    """New feature positions ``(K, 2)`` (``K <= num_needed``) away from the ``existing`` ones.

    ``mask``: optional uint8 image, nonzero where features may be detected.
    """
    if num_needed <= 0:
        return np.zeros((0, 2), np.float32)
    h, w = image.shape[:2]
    if config.detector == "fast":
        pts, resp = fast_candidates(image, config.fast_threshold, min_count=3 * num_needed,
                                    threshold_min=config.fast_threshold_min)
    else:
        pts, resp = shi_tomasi_candidates(image, config.shi_tomasi_quality, config.shi_tomasi_block)
    if len(pts) == 0:
        return pts
    b = config.border_px
    ok = (pts[:, 0] >= b) & (pts[:, 0] <= w - 1 - b) & (pts[:, 1] >= b) & (pts[:, 1] <= h - 1 - b)
    ui, vi = pts[:, 0].astype(np.intp), pts[:, 1].astype(np.intp)
    if mask is not None:
        ok &= mask[np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)] > 0
    if len(existing) and config.min_distance > 0:
        occ = occupancy_mask((h, w), existing, config.min_distance)
        ok &= occ[np.clip(np.round(pts[:, 1] / _OCC_SCALE).astype(np.intp), 0, occ.shape[0] - 1),
                  np.clip(np.round(pts[:, 0] / _OCC_SCALE).astype(np.intp), 0, occ.shape[1] - 1)] == 0
    pts, resp = pts[ok], resp[ok]
    keep = suppress_non_max(pts, resp, config.min_distance)
    pts, resp = pts[keep], resp[keep]
    sel = select_on_grid(pts, resp, np.asarray(existing).reshape(-1, 2), num_needed, (h, w),
                         config.grid_rows, config.grid_cols)
    return pts[sel]
