"""Multi-view triangulation of features, vectorised over features.

Inputs are padded arrays over ``F`` features and ``M`` observation slots (``mask`` marks the real
ones, packed to the left; slot 0 is the anchor): camera orientations ``R_GC (F, M, 3, 3)``, camera
positions ``p_CinG (F, M, 3)`` and undistorted normalised measurements ``xy (F, M, 2)``.

1. Linear initialisation: each observation gives two rows ``[[1, 0, -x], [0, 1, -y]] (R_CA P_A + p_AinC) = 0``
   on the point ``P_A`` in the anchor camera; the 3x3 normal equations are solved for all features at once.
2. Gauss-Newton refinement in anchored inverse depth ``(α, β, ρ) = (X/Z, Y/Z, 1/Z)``:
   ``h = R_CA [α, β, 1] + ρ p_AinC``, ``z = h_xy / h_z``.
3. Rejection: anchor depth outside ``[min_depth, max_depth]`` or behind any camera, maximum ray angle
   (parallax) below ``min_parallax_rad``, reprojection error above ``max_reproj`` (normalised units).

With ``noise_jac (F, M, 2, 2)`` (each observation's ``J / f``, ``backend.msckf.noise_jacobians``) every
observation's rows — linear, Gauss-Newton and the reprojection error of the gate — are multiplied by it: the
fit is weighted by the pixel noise and the gate is in pixels (over ``f``), so that a fisheye's edge observations,
whose normalised-plane error is many times a pixel's, neither dominate the fit nor fail a pixel gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Rejection reasons (``TriangulationResult.reason``).
OK, NO_SOLUTION, DEPTH, PARALLAX, REPROJECTION = 0, 1, 2, 3, 4


@dataclass
class TriangulationResult:
    p_G: Array            # (F, 3) point in G
    ok: NDArray[np.bool_]  # (F,)
    reason: NDArray[np.int64]  # (F,) OK / NO_SOLUTION / DEPTH / PARALLAX / REPROJECTION
    inv_depth: Array      # (F, 3) (α, β, ρ) in the anchor camera
    rms: Array            # (F,) RMS reprojection error (normalised units; times ``noise_jac`` when given)


def _relative(R_GC: Array, p_CinG: Array) -> tuple[Array, Array]:
    """Anchor (slot 0) -> each camera: ``R_CA (F,M,3,3)``, ``p_AinC (F,M,3)``."""
    R_CG = np.swapaxes(R_GC, -1, -2)
    R_CA = R_CG @ R_GC[:, :1]
    p_AinC = np.einsum("fmij,fmj->fmi", R_CG, p_CinG[:, :1] - p_CinG)
    return R_CA, p_AinC


def _project(theta: Array, R_CA: Array, p_AinC: Array) -> Array:
    """``h = R_CA [α, β, 1] + ρ p_AinC`` (F, M, 3)."""
    bearing = np.concatenate([theta[:, :2], np.ones((theta.shape[0], 1))], axis=1)
    return np.einsum("fmij,fj->fmi", R_CA, bearing) + theta[:, None, 2:3] * p_AinC


def _linear(R_CA: Array, p_AinC: Array, xy: Array, w: Array, min_depth: float, W: Array | None = None
            ) -> tuple[Array, NDArray[np.bool_]]:
    """Linear initialisation: rows ``[1, 0, -x]`` and ``[0, 1, -y]`` of ``(R_CA P_A + p_AinC) = 0`` (each
    observation's pair times ``W (F, M, 2, 2)`` when given), solved for all features at once; returns ``(α, β, ρ)
    (F, 3)`` (the anchor ray at a nominal 5 m depth where the linear solution is unusable) and which features had a
    solution."""
    x, y = xy[..., 0:1], xy[..., 1:2]
    A0 = (R_CA[..., 0, :] - x * R_CA[..., 2, :]) * w[..., None]          # (F, M, 3)
    A1 = (R_CA[..., 1, :] - y * R_CA[..., 2, :]) * w[..., None]
    b0 = -(p_AinC[..., 0:1] - x * p_AinC[..., 2:3]) * w[..., None]
    b1 = -(p_AinC[..., 1:2] - y * p_AinC[..., 2:3]) * w[..., None]
    if W is None:
        A2 = np.concatenate([A0, A1], axis=1)                              # (F, 2M, 3)
        b2 = np.concatenate([b0, b1], axis=1)                              # (F, 2M, 1)
    else:
        A = W @ np.stack([A0, A1], axis=2)                                 # (F, M, 2, 3)
        b = W @ np.stack([b0, b1], axis=2)
        A2, b2 = A.reshape(A.shape[0], -1, 3), b.reshape(b.shape[0], -1, 1)
    A2T = np.swapaxes(A2, 1, 2)
    ATA = A2T @ A2
    ATb = A2T @ b2
    good = np.abs(np.linalg.det(ATA)) > 1e-18
    ATA[~good] = np.eye(3)
    P_A = np.linalg.solve(ATA, ATb)[..., 0]
    Z = P_A[:, 2]
    bad_init = ~good | (Z < min_depth)
    Zs = np.where(bad_init, 5.0, Z)
    theta = np.stack([np.where(bad_init, xy[:, 0, 0], P_A[:, 0] / Zs),
                      np.where(bad_init, xy[:, 0, 1], P_A[:, 1] / Zs), 1.0 / Zs], axis=1)
    return theta, good


def _refine(theta: Array, R_CA: Array, p_AinC: Array, xy: Array, w: Array, iterations: int, W: Array | None = None
            ) -> tuple[Array, Array, Array]:
    """Gauss-Newton in inverse depth (a small damping keeps it safe), residual and Jacobian rows of each
    observation times ``W (F, M, 2, 2)`` when given: returns ``θ``, the projections ``h (F, M, 3)`` and the masked
    (weighted) residuals ``r (F, M, 2)`` at the result."""
    F = theta.shape[0]
    Jh = np.stack([R_CA[..., :, 0], R_CA[..., :, 1], p_AinC], axis=-1)     # (F, M, 3, 3) dh/dθ
    damp = 1e-9 * np.eye(3)
    for it in range(iterations + 1):
        h = _project(theta, R_CA, p_AinC)
        hz = np.where(np.abs(h[..., 2]) < 1e-9, 1e-9, h[..., 2])
        iz = (w / hz)[..., None]                                          # (F, M, 1)
        z = h[..., :2] * iz
        r = (xy * w[..., None] - z)                                       # masked residual
        if W is not None:
            r = np.einsum("fmij,fmj->fmi", W, r)
        if it == iterations:
            break
        # dz/dθ = (Jh[:2] - z Jh[2]) / h_z
        J = (Jh[..., :2, :] - z[..., None] * Jh[..., 2:3, :]) * iz[..., None]    # (F, M, 2, 3)
        if W is not None:
            J = W @ J
        J2 = J.reshape(F, -1, 3)
        J2T = np.swapaxes(J2, 1, 2)
        JTJ = J2T @ J2 + damp
        JTr = J2T @ r.reshape(F, -1, 1)
        ok_solve = np.abs(np.linalg.det(JTJ)) > 1e-30
        JTJ[~ok_solve] = np.eye(3)
        step = np.linalg.solve(JTJ, JTr)[..., 0]
        step[~ok_solve] = 0.0
        theta = theta + step
    return theta, h, r


def triangulate(R_GC: Array, p_CinG: Array, xy: Array, mask: NDArray[np.bool_], *, min_depth: float = 0.2,
                max_depth: float = 60.0, min_parallax_rad: float = np.deg2rad(0.5), max_reproj: float = 0.01,
                iterations: int = 2, noise_jac: Array | None = None) -> TriangulationResult:
    """Triangulate ``F`` features from their padded observations (see the module docstring)."""
    F = xy.shape[0]
    w = mask.astype(float)
    R_CA, p_AinC = _relative(R_GC, p_CinG)
    theta, solved = _linear(R_CA, p_AinC, xy, w, min_depth, noise_jac)
    theta, h, r = _refine(theta, R_CA, p_AinC, xy, w, iterations, noise_jac)
    reason = np.where(solved, OK, NO_SOLUTION).astype(np.int64)
    cost = np.einsum("fmi,fmi->f", r, r)
    rms = np.sqrt(cost / np.maximum(mask.sum(axis=1), 1))
    rho = theta[:, 2]
    depth_A = 1.0 / np.where(np.abs(rho) < 1e-12, 1e-12, rho)
    depth_all = h[..., 2] * depth_A[:, None]
    depth_ok = (rho > 0) & (depth_A >= min_depth) & (depth_A <= max_depth) & \
        np.all((depth_all > 0.5 * min_depth) | ~mask, axis=1)
    # parallax: largest angle between the anchor ray and any other ray, in G
    bear_A = np.concatenate([theta[:, :2], np.ones((F, 1))], axis=1) * depth_A[:, None]
    p_G = np.einsum("fij,fj->fi", R_GC[:, 0], bear_A) + p_CinG[:, 0]
    rays = p_G[:, None, :] - p_CinG
    rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
    cosang = np.where(mask, np.einsum("fmi,fi->fm", rays, rays[:, 0]), 1.0)
    parallax = np.arccos(np.clip(cosang.min(axis=1), -1.0, 1.0))
    reason[(reason == OK) & ~depth_ok] = DEPTH
    reason[(reason == OK) & (parallax < min_parallax_rad)] = PARALLAX
    max_err = np.sqrt(np.max(np.einsum("fmi,fmi->fm", r, r), axis=1))
    reason[(reason == OK) & (max_err > max_reproj)] = REPROJECTION
    return TriangulationResult(p_G, reason == OK, reason, theta, rms)
