"""Alignment of an estimated trajectory to a reference: Umeyama SE(3)/Sim(3), 4-DoF position+yaw.

Every alignment returns ``(R, t, s)`` with ``p_ref ≈ s R p_est + t`` (estimate frame into the reference
frame); the aligned estimate is ``est.transformed(T, s)`` with ``T = [[R, t], [0, 1]]``, which also rotates
orientations (``R_GI' = R R_GI``) and the position block of covariances (``s R P s Rᵀ``).

* ``se3`` / ``sim3``: Umeyama (PAMI 1991), closed form by SVD of the cross-covariance; the same
  equations as ``evo.core.geometry.umeyama_alignment``.
* ``posyaw``: the four directions VIO cannot observe, yaw about gravity (z of G) and translation,
  in closed form: after centring, ``yaw = atan2(Σ (x_x y_y - x_y y_x), Σ (x_x y_x + x_y y_y))``.
* ``none``: identity.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import AlignmentError
from vio.geometry import align_posyaw, make_transform, yaw_of, yaw_transform
from vio.trajectory import Trajectory

METHODS = ("se3", "sim3", "posyaw", "none")


@dataclass(frozen=True)
class Alignment:
    """``p_ref = scale * rotation @ p_est + translation`` found from ``frames`` associated poses."""

    method: str
    rotation: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    translation: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    frames: int = 0
    note: str = ""

    @property
    def transform(self) -> NDArray[np.float64]:
        """The rigid part as a 4x4 matrix (the scale is applied to positions first)."""
        return make_transform(self.rotation, self.translation)

    @property
    def yaw_deg(self) -> float:
        return float(np.degrees(yaw_of(self.rotation)))

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory expressed in the reference frame (covariances rotated/scaled with it)."""
        return traj.transformed(self.transform, self.scale)

    def to_dict(self) -> dict:
        return {"method": self.method, "rotation": np.asarray(self.rotation).tolist(),
                "translation": np.asarray(self.translation).tolist(), "scale": float(self.scale),
                "yaw_deg": self.yaw_deg, "frames": int(self.frames), "note": self.note}


def _check_points(x: NDArray, y: NDArray, need: int) -> tuple[NDArray, NDArray]:
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise AlignmentError(f"alignment needs two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    if x.shape[0] < need:
        raise AlignmentError(f"alignment needs at least {need} associated poses, got {x.shape[0]}")
    return x, y


def umeyama(x: ArrayLike, y: ArrayLike, with_scale: bool = False
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """``(R, t, s)`` minimising ``Σ |y_i - (s R x_i + t)|²`` for ``(N, 3)`` points ``x`` (estimate)
    and ``y`` (reference); ``s = 1`` unless ``with_scale``."""
    x, y = _check_points(x, y, 3)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    n = x.shape[0]
    sigma_x = float(np.sum(xc * xc)) / n
    cov = yc.T @ xc / n
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise AlignmentError("degenerate point set (collinear or a single point): Umeyama alignment is undefined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.sum(d * np.diag(S)) / sigma_x) if with_scale else 1.0
    t = my - s * R @ mx
    return R, t, s


def fit_alignment(est_positions: ArrayLike, ref_positions: ArrayLike, method: str, frames: int | None = None
          ) -> Alignment:
    """Align associated positions (``est[k]`` with ``ref[k]``) by ``method`` on the first ``frames``
    pairs (all when ``None`` or ``<= 0``)."""
    x = np.asarray(est_positions, dtype=float)
    y = np.asarray(ref_positions, dtype=float)
    if frames is not None and frames > 0:
        x, y = x[:frames], y[:frames]
    n = int(x.shape[0])
    if method == "none":
        return Alignment("none", frames=0)
    if method in ("se3", "sim3"):
        R, t, s = umeyama(x, y, with_scale=method == "sim3")
    elif method == "posyaw":
        R, t, s = align_posyaw(x, y)
    else:
        raise AlignmentError(f"unknown alignment '{method}' (choose from {', '.join(METHODS)})")
    return Alignment(method, R, t, s, n)


def truth_in_gauge(est: Trajectory, truth: Trajectory, index: int = 0) -> Trajectory:
    """The truth in the filter's gauge: moved by the yaw and translation that put its pose ``index`` onto the
    estimate's pose ``index`` (``est`` and ``truth`` associated pose by pose).

    A filter fixes the directions it cannot observe, yaw and position, at its first pose: its covariances are
    relative to that pose (tiny at the start, growing with the drift). NEES is meaningful only in that gauge; a
    trajectory-wide alignment moves part of the drift into the first poses, where the covariance is small."""
    R_z, t = yaw_transform(est.rotations[index], est.positions_xyz[index], truth.rotations[index],
                           truth.positions_xyz[index])
    return truth.transformed(make_transform(R_z, t))


__all__ = ["Alignment", "AlignmentError", "METHODS", "align_posyaw", "fit_alignment", "truth_in_gauge", "umeyama"]
