"""Drift correction: align each feature's reference patch (from its anchor frame) to the current image.

Frame-to-frame LK accumulates error like a random walk with a bias (on the simulator: 0.08 px after one
frame, 0.4 px after 10-20, 1 px after 40). Each feature therefore keeps its appearance at an anchor
frame; after the frame-to-frame step its position is refined by LK from the anchor patch, starting at the
frame-to-frame estimate (the template-update strategy of Matthews, Ishikawa and Baker, "The Template
Update Problem", PAMI 2004): when the refined position agrees with the frame-to-frame one within
``max_shift_px`` it is taken; otherwise the appearance has changed too much (scale, perspective) and the
feature is re-anchored at its frame-to-frame position.

All reference patches live in one mosaic image (one slot per feature), so a single
``cv2.calcOpticalFlowPyrLK(mosaic, image, slot_centres, positions, maxLevel=0)`` call refines every
feature: no Python loop per feature, no pyramid. (OpenCV's LK wants both images of the same size, so
the mosaic is as large as the camera image: 975 slots at 752x480 with a 13 px window.)
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from vio.errors import VioError


class ReferencePatches:
    """Slots of ``(window + 2 * margin)²`` pixels in a mosaic of the image's size ``shape = (h, w)``."""

    def __init__(self, shape: tuple[int, int], window: int, iterations: int = 10, epsilon: float = 0.01,
                 margin: int = 3) -> None:
        self.window = int(window)
        self.size = self.window + 2 * margin
        self.half = self.size // 2
        h, w = int(shape[0]), int(shape[1])
        self.cols = w // self.size
        self.capacity = self.cols * (h // self.size)
        self.mosaic = np.zeros((h, w), np.uint8)
        self.free = list(range(self.capacity - 1, -1, -1))
        self.frac = np.zeros((self.capacity, 2), np.float32)  # sub-pixel offset of the anchor in its slot
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), float(epsilon))
        r = np.arange(self.size) - self.half
        self._dy, self._dx = np.meshgrid(r, r, indexing="ij")

    def _origin(self, slots: NDArray[np.intp]) -> NDArray[np.int64]:
        return np.stack([(slots % self.cols) * self.size, (slots // self.cols) * self.size], axis=1)

    def centres(self, slots: NDArray[np.intp]) -> NDArray[np.float32]:
        """Anchor positions of ``slots`` in mosaic coordinates."""
        return (self._origin(slots) + self.half + self.frac[slots]).astype(np.float32)

    def allocate(self, n: int) -> NDArray[np.intp]:
        if n > len(self.free):
            raise VioError("reference patch slots exhausted")  # the tracker sizes the capacity
        return np.array([self.free.pop() for _ in range(n)], dtype=np.intp)

    def release(self, slots: NDArray[np.intp]) -> None:
        self.free.extend(int(s) for s in slots)

    def store(self, image: NDArray[np.uint8], uv: NDArray, slots: NDArray[np.intp]) -> None:
        """Copy the patches around ``uv`` (rounded; the fraction is remembered) into ``slots``."""
        if len(slots) == 0:
            return
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        iu = np.round(uv).astype(np.int64)
        self.frac[slots] = (uv - iu).astype(np.float32)
        h, w = image.shape[:2]
        ys = np.clip(iu[:, 1, None, None] + self._dy[None], 0, h - 1)
        xs = np.clip(iu[:, 0, None, None] + self._dx[None], 0, w - 1)
        patches = image[ys, xs]  # (k, size, size), border pixels replicated
        o = self._origin(slots)
        my = o[:, 1, None, None] + self._dy[None] + self.half
        mx = o[:, 0, None, None] + self._dx[None] + self.half
        self.mosaic[my, mx] = patches

    def refine(self, image: NDArray[np.uint8], uv: NDArray, slots: NDArray[np.intp], max_shift_px: float
               ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Positions aligned to the reference patches, and which ones agreed within ``max_shift_px``."""
        if len(slots) == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        start = np.ascontiguousarray(uv, dtype=np.float32).reshape(-1, 1, 2)
        q, st, _ = cv2.calcOpticalFlowPyrLK(self.mosaic, image, self.centres(slots).reshape(-1, 1, 2),
                                            start.copy(), winSize=(self.window, self.window), maxLevel=0,
                                            criteria=self.criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        q = q.reshape(-1, 2)
        ok = (st.ravel() == 1) & np.all(np.isfinite(q), axis=1)
        ok &= np.linalg.norm(q - start.reshape(-1, 2), axis=1) < max_shift_px
        return q, ok
