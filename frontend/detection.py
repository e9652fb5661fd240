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
#: Beyond this share of the grid cells, FAST runs on the whole image (fewer, larger calls).
_WHOLE_IMAGE_SHARE = 0.5
#: The 8 neighbouring cells ``(dy, dx)`` of the non-maximum suppression.
_NEIGHBOURS = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])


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
    x, y = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])  # (short axes are slow)
    cx, cy = np.floor(x / min_distance).astype(np.int64), np.floor(y / min_distance).astype(np.int64)
    W = int(cx.max()) + 3
    key = (cy + 1) * W + (cx + 1)
    order = np.lexsort((-resp, key))  # by cell, strongest first
    first = np.ones(n, bool)
    ko = key[order]
    first[1:] = ko[1:] != ko[:-1]
    win = order[first]  # one per cell
    # neighbour check among winners through a dense lookup of cell -> winner index, all 8 neighbours at once
    lut = np.full(W * (int(cy.max()) + 3), -1, np.int64)
    kw = key[win]
    lut[kw] = win
    nb = lut[kw[:, None] + (_NEIGHBOURS[:, 0] * W + _NEIGHBOURS[:, 1])[None, :]]  # (n_win, 8)
    has = nb >= 0
    nbs = np.where(has, nb, 0)
    dx, dy = x[nbs] - x[win][:, None], y[nbs] - y[win][:, None]
    rn, rw = resp[nbs], resp[win][:, None]
    stronger = (rn > rw) | ((rn == rw) & (nbs < win[:, None]))
    beaten = np.any(has & stronger & (dx * dx + dy * dy < min_distance * min_distance), axis=1)
    return win[~beaten]


def _cell_of(p: NDArray, shape: tuple[int, int], rows: int, cols: int) -> NDArray[np.int64]:
    h, w = shape
    c = np.clip((p[:, 0] * cols / w).astype(np.int64), 0, cols - 1)
    r = np.clip((p[:, 1] * rows / h).astype(np.int64), 0, rows - 1)
    return r * cols + c


def _grid_order(pts: NDArray, resp: NDArray, used: NDArray[np.int64], shape: tuple[int, int], rows: int,
                cols: int) -> tuple[NDArray[np.intp], NDArray[np.int64]]:
    """Candidates in the order the grid balance takes them, and the occupancy level each one fills."""
    cells = _cell_of(pts, shape, rows, cols)
    order = np.lexsort((-resp, cells))
    sc = cells[order]
    start = np.searchsorted(sc, sc, side="left")
    rank = np.arange(len(sc)) - start  # rank of each candidate within its cell
    level = used[sc] + rank  # the cell's occupancy once this candidate is added (minus one)
    # fill the emptiest cells first (strongest first among equals): a cell gets another feature only
    # when no cell with fewer features has candidates left
    pick = np.lexsort((-resp[order], level))
    return order[pick], level[pick]


def select_on_grid(pts: NDArray, resp: NDArray, existing: NDArray, num_needed: int,
                   shape: tuple[int, int], rows: int, cols: int) -> NDArray[np.intp]:
    """Indices (at most ``num_needed``) of candidates, emptiest grid cells first, strongest first."""
    if num_needed <= 0 or len(pts) == 0:
        return np.zeros(0, np.intp)
    used = np.bincount(_cell_of(np.asarray(existing).reshape(-1, 2), shape, rows, cols), minlength=rows * cols)
    return _grid_order(pts, resp, used, shape, rows, cols)[0][:num_needed]


def _filter(pts: NDArray[np.float32], shape: tuple[int, int], config: TrackerConfig, mask: NDArray | None,
            occ: NDArray[np.uint8] | None) -> NDArray[np.bool_]:
    """Candidates away from the border, inside the mask and away from existing features (``occ``)."""
    h, w = shape
    b = config.border_px
    ok = (pts[:, 0] >= b) & (pts[:, 0] <= w - 1 - b) & (pts[:, 1] >= b) & (pts[:, 1] <= h - 1 - b)
    if mask is not None:
        ok &= mask[np.clip(pts[:, 1].astype(np.intp), 0, h - 1), np.clip(pts[:, 0].astype(np.intp), 0, w - 1)] > 0
    if occ is not None:
        ok &= occ[np.clip(np.round(pts[:, 1] / _OCC_SCALE).astype(np.intp), 0, occ.shape[0] - 1),
                  np.clip(np.round(pts[:, 0] / _OCC_SCALE).astype(np.intp), 0, occ.shape[1] - 1)] == 0
    return ok


def _strips(cells: NDArray[np.bool_], shape: tuple[int, int], rows: int, cols: int
            ) -> list[tuple[int, int, int, int]]:
    """Pixel boxes ``(x0, y0, x1, y1)`` of the runs of selected cells along each grid row."""
    h, w = shape
    if cells.all():
        return [(0, 0, w, h)]
    out = []
    sel = cells.reshape(rows, cols).tolist()
    for r in range(rows):
        c = 0
        while c < cols:
            if not sel[r][c]:
                c += 1
                continue
            c1 = c
            while c1 + 1 < cols and sel[r][c1 + 1]:
                c1 += 1
            out.append((-(-c * w // cols), -(-r * h // rows), -(-(c1 + 1) * w // cols), -(-(r + 1) * h // rows)))
            c = c1 + 1
    return out


def _fast_in_cells(image: NDArray[np.uint8], cells: NDArray[np.bool_], threshold: int, config: TrackerConfig,
                   mask: NDArray | None, occ: NDArray[np.uint8] | None
                   ) -> tuple[NDArray[np.float32], NDArray[np.float32], int]:
    """Filtered FAST candidates inside the selected grid cells, and the number of raw corners there.

    Each run of cells along a grid row is one FAST call on a view of the image with a 4 px margin
    (FAST's circle and its 3x3 suppression), so the corners found are those of a whole-image run."""
    h, w = image.shape[:2]
    m = 4
    det = cv2.FastFeatureDetector_create(int(threshold), True)
    P, S, raw = [], [], 0
    for x0, y0, x1, y1 in _strips(cells, (h, w), config.grid_rows, config.grid_cols):
        ex0, ey0 = max(x0 - m, 0), max(y0 - m, 0)
        kps = det.detect(image[ey0:min(y1 + m, h), ex0:min(x1 + m, w)])
        if not kps:
            continue
        pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32) + np.float32([ex0, ey0])
        core = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
        raw += int(core.sum())
        P.append(pts[core])
        S.append(np.array([k.response for k in kps], np.float32)[core])
    if not P:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), raw
    pts, resp = np.concatenate(P), np.concatenate(S)
    ok = _filter(pts, (h, w), config, mask, occ)
    pts, resp = pts[ok], resp[ok]
    keep = suppress_non_max(pts, resp, config.min_distance)
    return pts[keep], resp[keep], raw


def _first_cells(used: NDArray[np.int64], num_needed: int) -> NDArray[np.bool_]:
    """The emptiest cells: those at the lowest occupancy levels that hold ``num_needed`` more features
    before they reach the occupancy of the next fuller cells."""
    counts = used.tolist()
    levels = sorted(set(counts))
    for v, nxt in zip(levels[:-1], levels[1:]):
        # cells at most v full can be filled up to level nxt - 1 before any other cell competes
        if sum(nxt - u for u in counts if u <= v) >= num_needed:
            return used <= v
    return np.ones(len(used), bool)


def _detect_fast(image: NDArray[np.uint8], existing: NDArray, num_needed: int, config: TrackerConfig,
                 mask: NDArray | None, occ: NDArray[np.uint8] | None) -> NDArray[np.float32]:
    """FAST detection in the emptiest grid cells, widened until the grid balance is settled.

    When the whole image has fewer than ``3 * num_needed`` corners, the threshold is halved (down to
    ``fast_threshold_min``) and the search starts again.

    The grid balance takes candidates by the occupancy level they fill; a cell outside the searched
    ones offers candidates from its own occupancy up, so once every pick fills a level below the
    emptiest unsearched cell, searching the other cells could not change the picks. Otherwise the search widens
    to the cells up to the highest level picked, or to the whole image when the searched cells gave
    too few candidates. The non-maximum suppression
    runs over the searched cells only: a candidate next to a stronger one in an unsearched (fuller)
    cell may be taken, at ``min_distance`` from existing features like every candidate."""
    h, w = image.shape[:2]
    rows, cols = config.grid_rows, config.grid_cols
    used = np.bincount(_cell_of(existing, (h, w), rows, cols), minlength=rows * cols) if len(existing) \
        else np.zeros(rows * cols, np.int64)
    cells = _first_cells(used, num_needed)
    if cells.sum() > _WHOLE_IMAGE_SHARE * len(cells):
        cells[:] = True
    done = np.zeros_like(cells)
    th = int(config.fast_threshold)
    P, S, raw = [], [], 0
    while True:
        pts, resp, n_raw = _fast_in_cells(image, cells & ~done, th, config, mask, occ)
        P.append(pts)
        S.append(resp)
        raw += n_raw
        done |= cells
        pts, resp = np.concatenate(P), np.concatenate(S)
        order, level = _grid_order(pts, resp, used, (h, w), rows, cols)
        order, level = order[:num_needed], level[:num_needed]
        if len(order) == num_needed and (done.all() or level.max() < used[~done].min()):
            return pts[order]  # no unsearched cell could offer a candidate at a level picked
        if done.all():
            if raw >= 3 * num_needed or th <= config.fast_threshold_min:
                return pts[order]
            # too few corners in the whole image: halve the threshold (down to fast_threshold_min), again
            th = max(config.fast_threshold_min, th // 2)
            P, S, raw = [], [], 0
            done[:] = False
            continue
        # widen to the cells up to the highest level picked (at least the emptiest unsearched ones), or
        # to the whole image when the searched cells gave too few candidates (the emptiest cells are
        # often textureless: widening level by level would cost more FAST calls than it saves)
        cells = done | (used <= int(level.max())) if len(order) == num_needed else np.ones_like(done)
        if cells.sum() > _WHOLE_IMAGE_SHARE * len(cells):  # one FAST call costs less than many strips
            cells[:] = True
            done[:] = False
            P, S, raw = [], [], 0


def detect_features(image: NDArray[np.uint8], existing: NDArray, num_needed: int, config: TrackerConfig,
                    mask: NDArray[np.uint8] | None = None) -> NDArray[np.float32]:
    """New feature positions ``(K, 2)`` (``K <= num_needed``) away from the ``existing`` ones.

    ``mask``: optional uint8 image, nonzero where features may be detected. FAST runs only in the
    emptiest grid cells (see :func:`_detect_fast`); Shi-Tomasi, whose quality threshold is relative to
    the strongest corner of the image, on the whole image.
    """
    if num_needed <= 0:
        return np.zeros((0, 2), np.float32)
    h, w = image.shape[:2]
    existing = np.asarray(existing, dtype=np.float64).reshape(-1, 2)
    occ = occupancy_mask((h, w), existing, config.min_distance) if len(existing) and config.min_distance > 0 \
        else None
    if config.detector == "fast":
        return _detect_fast(image, existing, num_needed, config, mask, occ)
    pts, resp = shi_tomasi_candidates(image, config.shi_tomasi_quality, config.shi_tomasi_block)
    if len(pts) == 0:
        return pts
    ok = _filter(pts, (h, w), config, mask, occ)
    pts, resp = pts[ok], resp[ok]
    keep = suppress_non_max(pts, resp, config.min_distance)
    pts, resp = pts[keep], resp[keep]
    sel = select_on_grid(pts, resp, existing, num_needed, (h, w), config.grid_rows, config.grid_cols)
    return pts[sel]
