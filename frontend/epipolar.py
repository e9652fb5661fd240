"""Two-view geometry of the front end: gyro rotation, epipolar errors, RANSAC, stereo checks.

Conventions: ``x0, x1`` are undistorted normalised coordinates ``(N, 2)`` of the same points in two
views; ``R_10, t_10`` map view-0 camera points into view 1 (``P1 = R_10 P0 + t_10``), so the essential
matrix is ``E = [t_10]x R_10`` and ``x1ᵀ E x0 = 0`` (homogeneous coordinates). Distances are in
normalised units; callers convert pixel thresholds with the focal length.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from vio.geometry import hat, so3_exp
from vio.types import ImuData

Array = NDArray[np.float64]


def cross(a: Array, b: Array) -> Array:
    """Row-wise cross product of ``(..., 3)`` arrays (``numpy.cross`` costs ~25 µs of overhead per call)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def homogeneous(x: NDArray) -> Array:
    x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


# ----------------------------------------------------------------------------------------------
# gyroscope rotation between frames
# ----------------------------------------------------------------------------------------------
def integrate_gyro(imu: ImuData, t0_ns: int, t1_ns: int) -> Array:
    """``R_{I(t0) I(t1)}``: the IMU rotation from ``t1`` to ``t0`` (maps I(t1) vectors into I(t0)).

    ``ω`` is interpolated linearly between samples (held constant before the first and after the
    last one) and integrated by the midpoint rule: ``R = Π Exp(ω̄_k Δt_k)`` over the sample intervals
    clipped to ``[t0, t1]``. No samples, or ``t1 <= t0``, gives the identity.
    """
    if imu is None or len(imu) == 0 or t1_ns <= t0_ns:
        return np.eye(3)
    t = np.asarray(imu.t_ns, dtype=np.int64)
    w = np.asarray(imu.gyro, dtype=np.float64).reshape(-1, 3)
    inner = t[(t > t0_ns) & (t < t1_ns)]
    knots = np.concatenate([[t0_ns], inner, [t1_ns]]).astype(np.int64)
    ts = (knots - t0_ns).astype(np.float64) * 1e-9
    tr = (t - t0_ns).astype(np.float64) * 1e-9
    wk = np.stack([np.interp(ts, tr, w[:, i]) for i in range(3)], axis=1)
    phis = 0.5 * (wk[1:] + wk[:-1]) * np.diff(ts)[:, None]
    Rs = so3_exp(phis)
    R = np.eye(3)
    for Rk in Rs:
        R = R @ Rk
    return R


def camera_rotation(R_I0I1: Array, T_IC: Array) -> Array:
    """``R_{C0 C1} = R_CI R_{I0 I1} R_IC`` for a camera rigidly attached with extrinsics ``T_IC``."""
    R_IC = np.asarray(T_IC)[:3, :3]
    return R_IC.T @ R_I0I1 @ R_IC


def rotate_normalized(xy: NDArray, R_10: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Where points at infinity seen at ``xy`` in view 0 appear in view 1 (``b1 ∝ R_10 b0``).

    Returns the normalised coordinates and a mask of points in front of view 1.
    """
    b = homogeneous(xy) @ np.asarray(R_10).T
    front = b[:, 2] > 1e-6
    z = np.where(front, b[:, 2], 1.0)
    return b[:, :2] / z[:, None], front


# ----------------------------------------------------------------------------------------------
# epipolar errors
# ----------------------------------------------------------------------------------------------
def essential_from_pose(R_10: Array, t_10: Array) -> Array:
    return hat(np.asarray(t_10, dtype=np.float64)) @ np.asarray(R_10, dtype=np.float64)


def sampson_distance(E: Array, x0: NDArray, x1: NDArray) -> Array:
    """First-order geometric error ``|x1ᵀ E x0| / sqrt(|(E x0)_12|² + |(Eᵀ x1)_12|²)`` per point.

    ``E`` may be a stack ``(M, 3, 3)``, giving ``(M, N)``.
    """
    b0, b1 = homogeneous(x0), homogeneous(x1)
    E = np.asarray(E, dtype=np.float64)
    Ex0 = b0 @ np.swapaxes(E, -1, -2)  # (..., N, 3)
    Etx1 = b1 @ E
    num = np.sum(Ex0 * b1, axis=-1)
    den = Ex0[..., 0] ** 2 + Ex0[..., 1] ** 2 + Etx1[..., 0] ** 2 + Etx1[..., 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def _sampson_translations(T: Array, a: Array, b1: Array, R: Array) -> Array:
    """Sampson distances ``(M, N)`` of ``E_m = [t_m]x R`` for many unit translations ``T (M, 3)``.

    ``a = R b0``. Every term is linear in ``t``: ``b1ᵀ E b0 = t · (a × b1)``, the first two components
    of ``E b0 = t × a`` are ``t · (0, a_z, -a_y)`` and ``t · (-a_z, 0, a_x)``, those of
    ``Eᵀ b1 = -Rᵀ (t × b1)`` are ``-t · (b1 × r_k)`` (``r_k``: column k of R). So one ``(M, 3) @ (3, 5N)``
    product gives them all.
    """
    N = len(a)
    K = np.empty((3, 5 * N))
    K[:, :N] = cross(a, b1).T
    K[0, N:2 * N] = 0.0
    K[1, N:2 * N] = a[:, 2]
    K[2, N:2 * N] = -a[:, 1]
    K[0, 2 * N:3 * N] = -a[:, 2]
    K[1, 2 * N:3 * N] = 0.0
    K[2, 2 * N:3 * N] = a[:, 0]
    K[:, 3 * N:] = (b1 @ np.concatenate([hat(R[:, 0]), hat(R[:, 1])], axis=1)).T.reshape(2, 3, N) \
        .transpose(1, 0, 2).reshape(3, 2 * N)
    G = T @ K
    den = np.einsum("mkn,mkn->mn", G[:, N:].reshape(-1, 4, N), G[:, N:].reshape(-1, 4, N))
    return np.abs(G[:, :N]) / np.sqrt(np.maximum(den, 1e-300))


def epipolar_line_distance(E: Array, x0: NDArray, x1: NDArray) -> Array:
    """Distance of ``x1`` from the epipolar line ``E x0`` in view 1 (normalised units)."""
    b0, b1 = homogeneous(x0), homogeneous(x1)
    line = b0 @ np.asarray(E).T
    return np.abs(np.sum(line * b1, axis=1)) / np.sqrt(np.maximum(line[:, 0] ** 2 + line[:, 1] ** 2, 1e-300))


# ----------------------------------------------------------------------------------------------
# RANSAC
# ----------------------------------------------------------------------------------------------
def ransac_2pt(x0: NDArray, x1: NDArray, R_10: Array, threshold: float, iterations: int = 64,
               rng: np.random.Generator | None = None, refine_rotation: bool = True,
               rotation_slack: float = 3.0, rotation_only_ratio: float = 0.95
               ) -> tuple[NDArray[np.bool_], Array, Array]:
    """IMU-aided 2-point RANSAC: the rotation is known (up to gyro bias), the translation direction sampled.

    With ``a = R_10 b0`` the epipolar constraint is ``t · (a × b1) = 0``, so two correspondences give
    ``t = n_i × n_j`` (``n = a × b1``). Pure rotation is no degenerate case: every inlier's ``n`` is ~0.

    The gyro rotation is off by the gyro bias (EuRoC: ~0.08 rad/s, 2 px in 50 ms), so with
    ``refine_rotation`` hypotheses are scored at ``rotation_slack * threshold`` and the winner's
    consensus set is refined (local optimisation, Gauss-Newton with Huber weights on the Sampson error)
    over a rotation correction and the translation direction; the final inliers are those within
    ``threshold`` of the refined model. Without it, hypotheses are scored at ``threshold`` (MSAC).

    Near-zero translation makes the epipolar test vacuous (any direction fits the inliers, and the
    best hypothesis is the one that "explains" the most outliers). So the rotation-only model (pure-
    rotation reprojection error, rotation refined the same way) is tried too and wins when it keeps at
    least ``rotation_only_ratio`` times as many points (0 disables it); ``t`` is then zero.

    Returns ``(inlier mask, R_10 refined, t_10 direction)``.
    """
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1, 2)
    x1 = np.asarray(x1, dtype=np.float64).reshape(-1, 2)
    N = len(x0)
    R_10 = np.asarray(R_10, dtype=np.float64)
    if N < 3:
        return np.ones(N, bool), R_10, np.zeros(3)
    rng = np.random.default_rng(0) if rng is None else rng
    b0, b1 = homogeneous(x0), homogeneous(x1)
    n = cross(b0 @ R_10.T, b1)
    i = rng.integers(0, N, iterations)
    j = (i + 1 + rng.integers(0, N - 1, iterations)) % N
    T = cross(n[i], n[j])
    norm = np.linalg.norm(T, axis=1)
    valid = norm > 1e-12
    if not np.any(valid):  # no parallax at all: every point agrees with the rotation
        return rotation_residual(R_10, b0, x1) < threshold * rotation_slack, R_10, np.zeros(3)
    T = T[valid] / norm[valid, None]
    score_thr = threshold * (rotation_slack if refine_rotation else 1.0)
    d = _sampson_translations(T, b0 @ R_10.T, b1, R_10)
    cost = np.minimum(d, score_thr) ** 2
    best = int(np.argmin(cost.sum(axis=1)))
    t = T[best]
    consensus = d[best] < score_thr
    near = rotation_residual(R_10, b0, x1) < score_thr if rotation_only_ratio > 0 else None
    R = R_10
    if refine_rotation and consensus.sum() >= 5:
        R, t = _refine_pose(b0[consensus], b1[consensus], R_10, t, threshold)
    elif consensus.sum() >= 3:  # translation only: smallest singular vector of the inliers' n
        t = np.linalg.svd(n[consensus], full_matrices=False)[2][-1]
    inl = sampson_distance(essential_from_pose(R, t), x0, x1) < threshold
    if near is not None:
        # model selection: with (almost) no translation the epipolar constraint is vacuous and the
        # translation direction can be chosen to "explain" outliers; the rotation-only model (3 DOF,
        # reprojection error) is preferred when it keeps nearly as many points. It is refined only when
        # it has a chance (enough points near it at the scoring threshold).
        if near.sum() >= 0.8 * rotation_only_ratio * inl.sum():
            R_rot = _refine_rotation(b0[near], x1[near], R_10, threshold) if refine_rotation and near.sum() >= 3 \
                else R_10
            inl_rot = rotation_residual(R_rot, b0, x1) < threshold
            if inl_rot.sum() >= rotation_only_ratio * inl.sum():
                return inl_rot, R_rot, np.zeros(3)
    return inl, R, t


def rotation_residual(R_10: Array, b0: Array, x1: Array) -> Array:
    """Distance between ``x1`` and the rotated ``b0`` (pure-rotation reprojection error, normalised)."""
    p = b0 @ R_10.T
    z = np.where(p[:, 2] > 1e-9, p[:, 2], np.nan)
    d = np.linalg.norm(p[:, :2] / z[:, None] - x1, axis=1)
    return np.where(np.isfinite(d), d, np.inf)


def _refine_rotation(b0: Array, x1: Array, R: Array, k: float, iterations: int = 3) -> Array:
    """Gauss-Newton (Huber) on ``R ← R Exp(δ)`` minimising the pure-rotation reprojection error.

    ``∂(R Exp(δ) b0)/∂δ = -R [b0]x``, whose row k is ``b0 × r_k`` (``r_k``: row k of R)."""
    for _ in range(iterations):
        p = b0 @ R.T
        z = p[:, 2:3]
        uv = p[:, :2] / z
        r = (uv - x1).reshape(-1)
        D = b0 @ np.concatenate([hat(R[0]), hat(R[1]), hat(R[2])], axis=1)  # (N, 9): rows of ∂p/∂δ
        J = ((D[:, :6].reshape(-1, 2, 3) - uv[:, :, None] * D[:, None, 6:]) / z[:, :, None]).reshape(-1, 3)
        ra = np.abs(r)
        w = np.where(ra < k, 1.0, k / np.maximum(ra, 1e-300))
        H = J.T @ (J * w[:, None]) + 1e-12 * np.eye(3)
        step = -np.linalg.solve(H, J.T @ (w * r))
        R = R @ so3_exp(step)
        if np.max(np.abs(step)) < 1e-10:
            break
    return R


def _refine_pose(b0: Array, b1: Array, R: Array, t: Array, k: float, iterations: int = 3
                 ) -> tuple[Array, Array]:
    """Gauss-Newton (Huber, scale ``k``) on ``R ← R Exp(δ)``, ``t ← normalise(t + B w)``.

    Residual ``r_i = t · (R b0_i × b1_i) / s_i`` with ``s_i`` the Sampson denominator at the current
    estimate (iteratively reweighted). ``∂r/∂δ = (b0 × Rᵀ (b1 × t)) / s``, ``∂r/∂w = (R b0 × b1)ᵀ B / s``.
    With ``[t]x`` as a matrix: ``E b0 = a [t]xᵀ`` (rows, ``a = b0 Rᵀ``) and ``Eᵀ b1 = b1 [t]x R``, which is
    also ``Rᵀ (b1 × t)``.
    """
    for _ in range(iterations):
        a = b0 @ R.T
        m = cross(a, b1)
        e = m @ t
        Ht = hat(t)
        Eb0 = a @ Ht[:2].T  # first two components of t × R b0
        Etb1 = b1 @ (Ht @ R)  # Eᵀ b1 = -Rᵀ (t × b1) = Rᵀ (b1 × t)
        s = np.sqrt(np.maximum(np.einsum("ij,ij->i", Eb0, Eb0) + Etb1[:, 0] ** 2 + Etb1[:, 1] ** 2, 1e-18))
        r = e / s
        u = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        B1 = Ht @ u
        B1 /= np.sqrt(B1 @ B1)
        B = np.stack([B1, Ht @ B1], axis=1)  # (3, 2)
        J = np.concatenate([cross(b0, Etb1), m @ B], axis=1) / s[:, None]
        ra = np.abs(r)
        w = np.where(ra < k, 1.0, k / np.maximum(ra, 1e-300))
        H = J.T @ (J * w[:, None])
        H += np.eye(5) * (1e-9 + 1e-4 * np.max(np.diag(H)))
        step = -np.linalg.solve(H, J.T @ (w * r))
        R = R @ so3_exp(step[:3])
        t = t + B @ step[3:]
        t = t / np.sqrt(t @ t)
        if np.max(np.abs(step)) < 1e-9:
            break
    return R, t


def ransac_fundamental(x0: NDArray, x1: NDArray, threshold: float, confidence: float = 0.99
                       ) -> NDArray[np.bool_]:
    """8-point RANSAC (OpenCV ``findFundamentalMat``) on normalised coordinates; inlier mask.

    OpenCV's mask comes from the best minimal (7-point) model, which is noisy: at a 1 px threshold it
    drops ~20 % of the inliers of a 0.3 px-noise scene. Two rounds of local optimisation (8-point
    fit on the inliers, re-classification by the Sampson distance) bring that below 1 %.
    """
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1, 2)
    x1 = np.asarray(x1, dtype=np.float64).reshape(-1, 2)
    if len(x0) < 15:
        return np.ones(len(x0), bool)
    F, mask = cv2.findFundamentalMat(x0, x1, cv2.FM_RANSAC, threshold, confidence)
    if F is None or mask is None:
        return np.ones(len(x0), bool)
    inl = mask.ravel().astype(bool)
    for _ in range(2):
        if inl.sum() < 8:
            break
        F2, _ = cv2.findFundamentalMat(x0[inl], x1[inl], cv2.FM_8POINT)
        if F2 is None or F2.shape != (3, 3):
            break
        inl = sampson_distance(F2, x0, x1) < threshold
    return inl


def ransac_essential(x0: NDArray, x1: NDArray, threshold: float, confidence: float = 0.99
                     ) -> NDArray[np.bool_]:
    """5-point RANSAC (OpenCV ``findEssentialMat`` with an identity camera matrix); inlier mask."""
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1, 2)
    x1 = np.asarray(x1, dtype=np.float64).reshape(-1, 2)
    if len(x0) < 10:
        return np.ones(len(x0), bool)
    E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), cv2.RANSAC, confidence, threshold)
    if E is None or mask is None:
        return np.ones(len(x0), bool)
    return mask.ravel().astype(bool)


# ----------------------------------------------------------------------------------------------
# stereo
# ----------------------------------------------------------------------------------------------
def inverse_depth(x0: NDArray, x1: NDArray, R_10: Array, t_10: Array) -> Array:
    """Inverse depth ``ρ = 1/Z0`` of each correspondence along view 0's ray (least squares; may be < 0).

    From ``b1 × (Z0 R b0 + t) = 0``, i.e. ``m = -ρ k`` with ``m = b1 × R b0``, ``k = b1 × t``:
    ``ρ = -(m · k) / |k|²`` (stable at infinity, where ``m → 0``).
    """
    b0, b1 = homogeneous(x0), homogeneous(x1)
    m = cross(b1, b0 @ np.asarray(R_10).T)
    k = cross(b1, np.broadcast_to(np.asarray(t_10, dtype=np.float64), b1.shape))
    return -np.sum(m * k, axis=1) / np.maximum(np.sum(k * k, axis=1), 1e-300)


def stereo_check(x0: NDArray, x1: NDArray, R_10: Array, t_10: Array, epipolar_threshold: float,
                 min_depth: float, parallax_tolerance: float, rho: Array | None = None) -> NDArray[np.bool_]:
    """Left-right match test: on the epipolar line and at a plausible depth.

    ``epipolar_threshold``: max distance to the epipolar line in view 1 (normalised units).
    ``min_depth``: matches closer than this [m] are rejected. ``parallax_tolerance``: matches behind the
    camera (negative inverse depth) are accepted only within this parallax (normalised units, i.e. noise
    around infinity). ``rho``: :func:`inverse_depth` of the matches when the caller has it already.
    """
    E = essential_from_pose(R_10, t_10)
    ok = epipolar_line_distance(E, x0, x1) < epipolar_threshold
    if rho is None:
        rho = inverse_depth(x0, x1, R_10, t_10)
    baseline = float(np.linalg.norm(t_10))
    rho_tol = parallax_tolerance / max(baseline, 1e-12)
    ok &= (rho > -rho_tol) & (rho < 1.0 / max(min_depth, 1e-9))
    return ok
