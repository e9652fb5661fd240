"""The sparse point cloud of a reference, cleaned with open3d and written as PLY."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)


def auto_voxel_size(xyz: NDArray[np.float64], fraction: float = 0.005) -> float:
    """A voxel edge of ``fraction`` of the robust (5-95 percentile) bounding-box diagonal."""
    if len(xyz) < 2:
        return 0.0
    lo, hi = np.percentile(xyz, 5, axis=0), np.percentile(xyz, 95, axis=0)
    return float(fraction * np.linalg.norm(hi - lo))


def clean_cloud(xyz: NDArray[np.float64], rgb: NDArray[np.uint8] | None = None, *, nb_neighbors: int = 20,
                std_ratio: float = 2.0, voxel_size: float | None = None):
    """Statistical outlier removal then voxel-grid down-sampling.

    Returns ``(open3d.geometry.PointCloud, stats)`` with ``stats`` = point counts at each step and the
    voxel size used (``voxel_size=None``: :func:`auto_voxel_size`; ``0``: no down-sampling).
    """
    import open3d as o3d

    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if rgb is not None and len(rgb) == len(xyz):
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64).reshape(-1, 3) / 255.0)
    stats: dict = {"points_raw": int(len(xyz))}
    if len(xyz) > nb_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    stats["points_inliers"] = int(len(pcd.points))
    vs = auto_voxel_size(np.asarray(pcd.points)) if voxel_size is None else float(voxel_size)
    if vs > 0 and len(pcd.points):
        pcd = pcd.voxel_down_sample(vs)
    stats["voxel_size"] = vs
    stats["points_final"] = int(len(pcd.points))
    return pcd, stats


def write_cloud(pcd, path: str | Path) -> None:
    import open3d as o3d

    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        from vio.errors import VioError

        raise VioError(f"open3d could not write {path}")


def reconstruction_points(rec) -> tuple[NDArray[np.float64], NDArray[np.uint8], NDArray[np.int64]]:
    """``(xyz (N,3), rgb (N,3) uint8, track_length (N,))`` of a pycolmap reconstruction."""
    pts = rec.points3D
    n = len(pts)
    xyz = np.empty((n, 3))
    rgb = np.empty((n, 3), dtype=np.uint8)
    tl = np.empty(n, dtype=np.int64)
    for i, p in enumerate(pts.values()):
        xyz[i] = p.xyz
        rgb[i] = p.color
        tl[i] = p.track.length()
    return xyz, rgb, tl
