"""Pose bookkeeping between COLMAP cameras and vio body (IMU) frames, and metric scale from a baseline.

COLMAP stores ``cam_from_world`` = ``T_CW`` (maps world points into the camera). vio wants body poses
``T_GI`` with G the reconstruction's world: ``T_GI = T_GC · T_CI`` with ``T_GC = T_CW⁻¹`` and
``T_CI = T_IC⁻¹`` from the calibration (``calib.T_IC[k]`` maps camera-k points into the IMU frame).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import InputError
from vio.geometry import transform_inverse

Array = NDArray[np.float64]


def rigid_to_matrix(rigid) -> Array:
    """A ``pycolmap.Rigid3d`` (or any object with ``matrix() -> 3x4``) as a 4x4 matrix."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix(), dtype=float)
    return T


def body_from_camera_pose(T_CW: ArrayLike, T_IC: ArrayLike) -> Array:
    """Body pose ``T_GI`` from a camera's ``cam_from_world`` ``T_CW`` and its extrinsics ``T_IC``.

    Works on one 4x4 or a stack ``(N, 4, 4)`` of ``T_CW``.
    """
    T_CW = np.asarray(T_CW, dtype=float)
    T_CI = transform_inverse(np.asarray(T_IC, dtype=float))
    return transform_inverse(T_CW) @ T_CI


def stereo_from_extrinsics(T_IC0: ArrayLike, T_IC1: ArrayLike) -> Array:
    """``T_C1C0`` (cam0 points into cam1) from the two camera-to-IMU extrinsics: ``T_C1I · T_IC0``."""
    return transform_inverse(np.asarray(T_IC1, dtype=float)) @ np.asarray(T_IC0, dtype=float)


def scale_from_baseline(T_C0W: ArrayLike, T_C1W: ArrayLike, baseline_m: float) -> tuple[float, float, int]:
    """Metric scale of a model from stereo pairs registered independently.

    ``T_C0W``, ``T_C1W``: ``(N, 4, 4)`` ``cam_from_world`` of the two cameras at the same N instants, in
    model units. The model's baseline ``|c0 - c1|`` (camera centres) is compared with the calibrated
    ``baseline_m``: returns ``(scale, relative_spread, n)`` with ``scale = baseline_m / median(|c0 - c1|)``
    (multiply model lengths by it to get metres) and ``relative_spread`` the median absolute deviation of
    the per-pair scales divided by the scale.
    """
    A = np.asarray(T_C0W, dtype=float).reshape(-1, 4, 4)
    B = np.asarray(T_C1W, dtype=float).reshape(-1, 4, 4)
    if A.shape != B.shape or len(A) == 0:
        raise InputError(f"scale from baseline needs matching non-empty pose stacks, got {len(A)} and {len(B)}")
    if not baseline_m > 0:
        raise InputError(f"stereo baseline must be positive, got {baseline_m}", field="T_IC")
    c0 = transform_inverse(A)[:, :3, 3]
    c1 = transform_inverse(B)[:, :3, 3]
    d = np.linalg.norm(c0 - c1, axis=1)
    ok = d > 0
    if not np.any(ok):
        raise InputError("scale from baseline: the two cameras coincide in every pair")
    s_each = baseline_m / d[ok]
    s = float(np.median(s_each))
    spread = float(np.median(np.abs(s_each - s)) / s)
    return s, spread, int(ok.sum())


def motion_extent(T_GI: ArrayLike) -> tuple[float, float]:
    """``(max distance from the first position [model units], max rotation from the first pose [deg])``."""
    T = np.asarray(T_GI, dtype=float).reshape(-1, 4, 4)
    if len(T) == 0:
        return 0.0, 0.0
    dist = float(np.max(np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1)))
    R_rel = np.einsum("ji,njk->nik", T[0, :3, :3], T[:, :3, :3])
    cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return dist, float(np.degrees(np.max(np.arccos(cos))))
