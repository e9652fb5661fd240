"""Feature observations over the sliding window, stored per frame and gathered per feature.

Each frame (keyed by its clone time ``t_ns``) keeps, per camera, the sorted feature ids and their
undistorted normalised coordinates, and its frame number (frames added so far: the age of a track
observation, for the track-drift model of :mod:`backend.msckf`, is the difference of frame numbers).
:meth:`FeatureDatabase.gather` collects the observations of a set of feature ids over the window into padded
arrays (:class:`FeatureObs`), vectorised with ``searchsorted`` per (clone, camera) instead of Python loops over
observations.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.types import FrameTracks

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class FeatureObs:
    """Padded observations of ``F`` features in ``M`` slots, packed left; slot 0 (oldest) is the anchor."""

    ids: IntArray            # (F,)
    clone_idx: IntArray      # (F, M) index into the clone list passed to gather
    cam_idx: IntArray        # (F, M) index into the camera list passed to gather
    xy: Array                # (F, M, 2)
    mask: NDArray[np.bool_]  # (F, M)
    n_clones: IntArray       # (F,) distinct clones observing the feature
    uv: Array | None = None  # (F, M, 2) raw pixel coordinates (only from a database with ``keep_uv``)
    frame: IntArray | None = None  # (F, M) frame number of each observation (None: the clone index stands in)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, keep: NDArray[np.bool_]) -> FeatureObs:
        """The features where ``keep`` is true (in their order), padding trimmed to the longest."""
        return self.take(np.flatnonzero(keep))

    def take(self, idx: IntArray) -> FeatureObs:
        """The features ``idx`` in that order, padding trimmed to the longest."""
        idx = np.asarray(idx, dtype=np.int64)
        m = max(int(self.mask[idx].sum(axis=1).max()), 1) if idx.size else 1

        def cut(a: NDArray | None) -> NDArray | None:
            return None if a is None else a[idx, :m]

        return FeatureObs(self.ids[idx], cut(self.clone_idx), cut(self.cam_idx), cut(self.xy), cut(self.mask),
                          self.n_clones[idx], cut(self.uv), cut(self.frame))

    def ages(self) -> IntArray:
        """``(F, M)`` frames since each feature's first (slot 0) observation; 0 in the padding."""
        t = self.clone_idx if self.frame is None else self.frame
        return np.where(self.mask, t - t[:, :1], 0)


class FeatureDatabase:
    """Per-frame feature observations for the frames of the window.

    With ``keep_uv`` the raw pixel coordinates are kept too (``uv_frames``, same order as ``frames``), for
    the pixel-space measurements of online intrinsic calibration.
    """

    def __init__(self, keep_uv: bool = False) -> None:
        self.frames: OrderedDict[int, dict[int, tuple[IntArray, Array]]] = OrderedDict()
        self.keep_uv = keep_uv
        self.uv_frames: dict[int, dict[int, Array]] = {}
        self.frame_no: dict[int, int] = {}
        self._added = 0

    def add_frame(self, t_ns: int, tracks: FrameTracks) -> None:
        rec: dict[int, tuple[IntArray, Array]] = {}
        uv_rec: dict[int, Array] = {}
        for cam_id, ct in tracks.cameras.items():
            ids = np.asarray(ct.ids, dtype=np.int64)
            xy = np.asarray(ct.xy, dtype=float).reshape(-1, 2)
            uv = np.asarray(ct.uv, dtype=float).reshape(-1, 2) if self.keep_uv else xy
            finite = np.all(np.isfinite(xy), axis=1) & np.all(np.isfinite(uv), axis=1)
            ids, xy, uv = ids[finite], xy[finite], uv[finite]
            order = np.argsort(ids, kind="stable")
            ids, xy, uv = ids[order], xy[order], uv[order]
            if ids.size > 1:  # duplicate ids in one camera: keep the first
                first = np.concatenate([[True], ids[1:] != ids[:-1]])
                ids, xy, uv = ids[first], xy[first], uv[first]
            rec[int(cam_id)] = (ids, xy)
            if self.keep_uv:
                uv_rec[int(cam_id)] = uv
        self.frames[int(t_ns)] = rec
        self.frame_no[int(t_ns)] = self._added
        self._added += 1
        if self.keep_uv:
            self.uv_frames[int(t_ns)] = uv_rec

    def remove_frame(self, t_ns: int) -> None:
        self.frames.pop(int(t_ns), None)
        self.uv_frames.pop(int(t_ns), None)
        self.frame_no.pop(int(t_ns), None)

    def frame_ids(self, t_ns: int) -> IntArray:
        rec = self.frames.get(int(t_ns), {})
        arrs = [ids for ids, _ in rec.values()]
        return np.unique(np.concatenate(arrs)) if arrs else np.zeros(0, dtype=np.int64)

    def all_ids(self) -> IntArray:
        arrs = [ids for rec in self.frames.values() for ids, _ in rec.values()]
        return np.unique(np.concatenate(arrs)) if arrs else np.zeros(0, dtype=np.int64)

    def remove_features(self, ids: IntArray) -> None:
        """Delete every observation of ``ids`` (after an update used or rejected them)."""
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        if ids.size == 0:
            return
        for t, rec in self.frames.items():
            for cam_id, (fid, xy) in list(rec.items()):
                if fid.size == 0:
                    continue
                pos = np.minimum(np.searchsorted(ids, fid), ids.size - 1)
                drop = ids[pos] == fid
                if np.any(drop):
                    rec[cam_id] = (fid[~drop], xy[~drop])
                    if self.keep_uv:
                        self.uv_frames[t][cam_id] = self.uv_frames[t][cam_id][~drop]

    def gather(self, ids: IntArray, clone_times: list[int], cam_ids: list[int]) -> FeatureObs:
        """Observations of ``ids`` (sorted, unique) in the frames ``clone_times`` and cameras ``cam_ids``."""
        ids = np.asarray(ids, dtype=np.int64)
        F, K, C = ids.shape[0], len(clone_times), len(cam_ids)
        found = np.zeros((F, K, C), dtype=bool)
        xy = np.zeros((F, K, C, 2))
        uv = np.zeros((F, K, C, 2)) if self.keep_uv else None
        fno = np.array([self.frame_no.get(int(t), k) for k, t in enumerate(clone_times)], dtype=np.int64)
        for k, t in enumerate(clone_times):
            rec = self.frames.get(int(t))
            if rec is None:
                continue
            for c, cam in enumerate(cam_ids):
                if cam not in rec:
                    continue
                fid, fxy = rec[cam]
                if fid.size == 0:
                    continue
                pos = np.minimum(np.searchsorted(fid, ids), fid.size - 1)
                hit = fid[pos] == ids
                found[:, k, c] = hit
                xy[hit, k, c] = fxy[pos[hit]]
                if uv is not None:
                    uv[hit, k, c] = self.uv_frames[int(t)][cam][pos[hit]]
        n_clones = found.any(axis=2).sum(axis=1)
        found2 = found.reshape(F, K * C)
        xy2 = xy.reshape(F, K * C, 2)
        order = np.argsort(~found2, axis=1, kind="stable")
        M = max(int(found2.sum(axis=1).max()) if F else 1, 1)
        order = order[:, :M]
        mask = np.take_along_axis(found2, order, axis=1)
        xy_p = np.take_along_axis(xy2, order[..., None], axis=1)
        uv_p = None if uv is None else np.take_along_axis(uv.reshape(F, K * C, 2), order[..., None], axis=1)
        clone_idx = (order // C).astype(np.int64)
        return FeatureObs(ids, clone_idx, (order % C).astype(np.int64), xy_p, mask, n_clones.astype(np.int64), uv_p,
                          fno[clone_idx] if K else np.zeros_like(clone_idx))
