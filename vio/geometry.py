"""SO(3) and SE(3): the only module with exponential maps, logarithms and their Jacobians.

Conventions (see ``CONVENTIONS.md``):

* Rotation matrices ``R_AB`` rotate vectors from frame B into frame A.
* Quaternions are Hamilton, stored scalar-last ``[x, y, z, w]`` (as ``scipy.spatial.transform``).
  Other orders (EuRoC ``wxyz``, COLMAP ``wxyz``) are converted by the I/O layer with
  :func:`quat_wxyz_to_xyzw` / :func:`quat_xyzw_to_wxyz` only.
* Perturbations are on the right (local): ``R = R_hat @ Exp(dtheta)``, so
  ``R ⊞ d = R Exp(d)`` and ``R1 ⊟ R2 = Log(R2ᵀ R1)``.
* SE(3) tangent vectors are ordered ``xi = [rho, phi]`` (translation part first, rotation second),
  ``Exp(xi) = [[Exp(phi), J_l(phi) rho], [0, 1]]``.
* The right Jacobian satisfies ``Exp(phi + d) ≈ Exp(phi) Exp(J_r(phi) d)``; the left one
  ``Exp(phi + d) ≈ Exp(J_l(phi) d) Exp(phi)``; ``J_l(phi) = J_r(-phi) = Exp(phi) J_r(phi)``.

Every function accepts a single element (``(3,)``, ``(3, 3)``, ``(4, 4)``, ``(6,)``) or a stack with
leading batch dimensions (``(..., 3)`` etc.), unless it says otherwise.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import AlignmentError, VioError

Array = NDArray[np.float64]

#: Below this angle (rad) the closed forms are replaced by their Taylor series.
_SMALL = 1e-7


# ----------------------------------------------------------------------------------------------
# so(3)
# ----------------------------------------------------------------------------------------------
def hat(v: ArrayLike) -> Array:
    """Skew-symmetric matrix ``[v]x`` such that ``hat(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def vee(M: ArrayLike) -> Array:
    """Inverse of :func:`hat` (uses the antisymmetric part of ``M``)."""
    M = np.asarray(M, dtype=float)
    return 0.5 * np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1
    )


def _angle_terms(phi: Array) -> tuple[Array, Array, Array, Array]:
    """Angle, ``sin(θ)/θ``, ``(1-cos θ)/θ²`` and ``(θ - sin θ)/θ³`` with series near zero."""
    if phi.shape == (3,):   # one vector: the same operations on floats (numpy's order of the sum)
        x, y, z = phi.tolist()
        theta2 = x * x + y * y + z * z
        theta = math.sqrt(theta2)
        if theta < 1e-4:
            return (np.float64(theta), np.float64(1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0),
                    np.float64(0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0),
                    np.float64(1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0))
        sin, t2 = float(np.sin(theta)), theta * theta
        return (np.float64(theta), np.float64(sin / theta), np.float64((1.0 - float(np.cos(theta))) / t2),
                np.float64((theta - sin) / (t2 * theta)))
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    if not small.any():     # the closed forms only
        sin, t2 = np.sin(theta), theta * theta
        return theta, sin / theta, (1.0 - np.cos(theta)) / t2, (theta - sin) / (t2 * theta)
    ts = np.where(small, 1.0, theta)
    t2s = ts * ts
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, (1.0 - np.cos(ts)) / t2s)
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0, (ts - np.sin(ts)) / (t2s * ts))
    return theta, a, b, c


def so3_exp(phi: ArrayLike) -> Array:
    """Rotation matrix ``Exp(phi) = I + sinθ/θ [φ]x + (1-cosθ)/θ² [φ]x²`` (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    _, a, b, _ = _angle_terms(phi)
    K = hat(phi)
    K2 = K @ K
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * K2


def so3_log(R: ArrayLike) -> Array:
    """Rotation vector ``Log(R)`` with angle in ``[0, π]``; stable near 0 and near π."""
    R = np.asarray(R, dtype=float)
    # Going through the quaternion is accurate over the whole range, including θ ≈ π.
    return quat_to_rotvec(rot_to_quat(R))


def so3_right_jacobian(phi: ArrayLike) -> Array:
    """``J_r(φ) = I - (1-cosθ)/θ² [φ]x + (θ-sinθ)/θ³ [φ]x²``."""
    phi = np.asarray(phi, dtype=float)
    _, _, b, c = _angle_terms(phi)
    K = hat(phi)
    return np.eye(3) - b[..., None, None] * K + c[..., None, None] * (K @ K)


def so3_left_jacobian(phi: ArrayLike) -> Array:
    """``J_l(φ) = J_r(-φ) = I + (1-cosθ)/θ² [φ]x + (θ-sinθ)/θ³ [φ]x²``."""
    return so3_right_jacobian(-np.asarray(phi, dtype=float))


def so3_right_jacobian_inv(phi: ArrayLike) -> Array:
    """``J_r(φ)⁻¹ = I + ½[φ]x + (1/θ² - (1+cosθ)/(2θ sinθ)) [φ]x²`` (singular at θ = 2π)."""
    phi = np.asarray(phi, dtype=float)
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    d = np.where(
        small,
        1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0,
        1.0 / (ts * ts) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)),
    )
    K = hat(phi)
    return np.eye(3) + 0.5 * K + d[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi: ArrayLike) -> Array:
    """``J_l(φ)⁻¹ = J_r(-φ)⁻¹``."""
    return so3_right_jacobian_inv(-np.asarray(phi, dtype=float))


def so3_boxplus(R: ArrayLike, d: ArrayLike) -> Array:
    """``R ⊞ d = R Exp(d)`` (right perturbation)."""
    return np.asarray(R, dtype=float) @ so3_exp(d)


def so3_boxminus(R1: ArrayLike, R2: ArrayLike) -> Array:
    """``R1 ⊟ R2 = Log(R2ᵀ R1)``, so that ``R2 ⊞ (R1 ⊟ R2) = R1``."""
    R1 = np.asarray(R1, dtype=float)
    R2 = np.asarray(R2, dtype=float)
    return so3_log(np.swapaxes(R2, -1, -2) @ R1)


def normalize_rotation(R: ArrayLike) -> Array:
    """Nearest rotation matrix (SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# ----------------------------------------------------------------------------------------------
# rotations about the vertical: yaw, the rotation taking a direction to z, yaw + translation fits
# ----------------------------------------------------------------------------------------------
def rot_z(yaw: ArrayLike) -> Array:
    """Rotation by ``yaw`` (rad) about z."""
    yaw = np.asarray(yaw, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def yaw_of(R: ArrayLike) -> Array | float:
    """Yaw (rad) of the rotation about z nearest to ``R``: ``atan2(R₁₀ - R₀₁, R₀₀ + R₁₁)``, the twist about z
    (``2 atan2(q_z, q_w)`` of its quaternion). ``yaw_of(rot_z(ψ)) = ψ``; unlike the Euler yaw
    ``atan2(R₁₀, R₀₀)`` it stays well defined when the body x axis is near vertical."""
    R = np.asarray(R, dtype=float)
    y = np.arctan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])
    return float(y) if y.ndim == 0 else y


def rotation_to_z(v: ArrayLike) -> Array:
    """The smallest rotation ``R`` with ``R @ v / |v| = [0, 0, 1]``."""
    v = np.asarray(v, dtype=float) / np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(v, z)
    s, c = np.linalg.norm(axis), float(v @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(axis / s * np.arctan2(s, c))


def yaw_transform(R_a: ArrayLike, p_a: ArrayLike, R_b: ArrayLike, p_b: ArrayLike) -> tuple[Array, Array]:
    """``(R_z, t)``, a yaw about z and a translation that move pose ``b`` onto pose ``a``: ``t + R_z p_b = p_a``
    and ``R_z = rot_z(yaw_of(R_a R_bᵀ))`` (roll and pitch differences stay). Maps a frame whose yaw and origin
    are a gauge (a filter's world) onto another at one pose."""
    R_z = rot_z(yaw_of(np.asarray(R_a, dtype=float) @ np.asarray(R_b, dtype=float).T))
    return R_z, np.asarray(p_a, dtype=float) - R_z @ np.asarray(p_b, dtype=float)


def align_posyaw(x: ArrayLike, y: ArrayLike, with_scale: bool = False) -> tuple[Array, Array, float]:
    """Yaw about z and translation (and optionally scale) minimising ``Σ |y_i - (s R_z x_i + t)|²`` for ``(N, 3)``
    points ``x`` and ``y`` (``N >= 2``); :class:`vio.errors.AlignmentError` when the yaw is undefined."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise AlignmentError(f"alignment needs two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    if x.shape[0] < 2:
        raise AlignmentError(f"alignment needs at least 2 associated poses, got {x.shape[0]}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    a = float(np.sum(xc[:, 0] * yc[:, 0] + xc[:, 1] * yc[:, 1]))
    b = float(np.sum(xc[:, 0] * yc[:, 1] - xc[:, 1] * yc[:, 0]))
    if np.hypot(a, b) <= 1e-12 * max(1.0, float(np.sum(xc[:, :2] ** 2))):
        raise AlignmentError("degenerate point set (no horizontal extent): the yaw is undefined")
    R = rot_z(np.arctan2(b, a))
    s = 1.0
    if with_scale:
        s = float(np.sum(yc * (xc @ R.T)) / np.sum(xc * xc))
    t = my - s * R @ mx
    return R, t, s


# ----------------------------------------------------------------------------------------------
# quaternions (Hamilton, xyzw)
# ----------------------------------------------------------------------------------------------
def quat_normalize(q: ArrayLike) -> Array:
    """Unit quaternion with a non-negative scalar part (``q`` and ``-q`` are the same rotation)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise VioError("cannot normalise a zero quaternion")
    q = q / n
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_to_rot(q_xyzw: ArrayLike) -> Array:
    """Rotation matrix of a Hamilton quaternion ``[x, y, z, w]`` (normalised first)."""
    q = np.asarray(q_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: ArrayLike) -> Array:
    """Hamilton quaternion ``[x, y, z, w]`` (w ≥ 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):   # one rotation: the same operations on floats (numpy's order of the sums)
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
        tr = m00 + m11 + m22
        diag = [m00, m11, m22, tr]
        nan = [k for k, d in enumerate(diag) if d != d]
        k = nan[0] if nan else diag.index(max(diag))
        if k == 3:
            s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
            q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
        elif k == 0:
            s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
            q = [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
        elif k == 1:
            s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
            q = [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
        else:
            s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
            q = [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if n < 1e-12:
            raise VioError("cannot normalise a zero quaternion")
        q = [c / n for c in q]
        return np.array([-c for c in q] if q[3] < 0.0 else q)
    batch = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    if Rf.shape[0] <= 16:   # a few: one by one is faster than the vectorised form
        return np.array([rot_to_quat(m) for m in Rf]).reshape(batch + (4,))
    tr = np.trace(Rf, axis1=1, axis2=2)
    diag = np.stack([Rf[:, 0, 0], Rf[:, 1, 1], Rf[:, 2, 2], tr], axis=1)
    k = np.argmax(diag, axis=1)
    m = Rf
    s3 = 2.0 * np.sqrt(np.maximum(1.0 + tr, 1e-300))
    c3 = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s3, (m[:, 0, 2] - m[:, 2, 0]) / s3,
                   (m[:, 1, 0] - m[:, 0, 1]) / s3, 0.25 * s3], axis=1)
    s0 = 2.0 * np.sqrt(np.maximum(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1e-300))
    c0 = np.stack([0.25 * s0, (m[:, 0, 1] + m[:, 1, 0]) / s0, (m[:, 0, 2] + m[:, 2, 0]) / s0,
                   (m[:, 2, 1] - m[:, 1, 2]) / s0], axis=1)
    s1 = 2.0 * np.sqrt(np.maximum(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2], 1e-300))
    c1 = np.stack([(m[:, 0, 1] + m[:, 1, 0]) / s1, 0.25 * s1, (m[:, 1, 2] + m[:, 2, 1]) / s1,
                   (m[:, 0, 2] - m[:, 2, 0]) / s1], axis=1)
    s2 = 2.0 * np.sqrt(np.maximum(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1], 1e-300))
    c2 = np.stack([(m[:, 0, 2] + m[:, 2, 0]) / s2, (m[:, 1, 2] + m[:, 2, 1]) / s2, 0.25 * s2,
                   (m[:, 1, 0] - m[:, 0, 1]) / s2], axis=1)
    cands = np.stack([c0, c1, c2, c3], axis=0)
    q = cands[k, np.arange(Rf.shape[0])]
    q = quat_normalize(q)
    return q.reshape(batch + (4,))


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Hamilton product ``q1 ⊗ q2`` (xyzw), so that ``R(q1 ⊗ q2) = R(q1) R(q2)``."""
    a = np.asarray(q1, dtype=float)
    b = np.asarray(q2, dtype=float)
    x1, y1, z1, w1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    x2, y2, z2, w2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q: ArrayLike) -> Array:
    """Conjugate (inverse of a unit quaternion)."""
    q = np.array(q, dtype=float)
    q[..., :3] *= -1.0
    return q


def quat_from_rotvec(phi: ArrayLike) -> Array:
    """Quaternion ``q{φ}`` of the rotation ``Exp(φ)``: ``[sin(θ/2) φ/θ, cos(θ/2)]``."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-8
    ts = np.where(small, 1.0, theta)
    s = np.where(small, 0.5 - theta * theta / 48.0, np.sin(0.5 * ts) / ts)
    return np.concatenate([phi * s[..., None], np.cos(0.5 * theta)[..., None]], axis=-1)


def quat_to_rotvec(q_xyzw: ArrayLike) -> Array:
    """Rotation vector of a quaternion (angle in ``[0, π]``)."""
    q = quat_normalize(q_xyzw)
    v = q[..., :3]
    w = q[..., 3]
    n = np.linalg.norm(v, axis=-1)
    small = n < 1e-8
    ns = np.where(small, 1.0, n)
    angle = 2.0 * np.arctan2(n, w)
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300) * (1.0 - n * n / (3.0 * w * w + 1e-300)), angle / ns)
    return v * scale[..., None]


def quat_wxyz_to_xyzw(q_wxyz: ArrayLike) -> Array:
    """Reorder ``[w, x, y, z]`` (EuRoC, COLMAP) to ``[x, y, z, w]``. For the I/O layer."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: ArrayLike) -> Array:
    """Reorder ``[x, y, z, w]`` to ``[w, x, y, z]``. For the I/O layer."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_slerp(q0: ArrayLike, q1: ArrayLike, s: ArrayLike) -> Array:
    """Spherical linear interpolation ``q0 ⊗ q{s Log(q0⁻¹ ⊗ q1)}`` along the short arc."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    s = np.asarray(s, dtype=float)
    d = quat_multiply(quat_conjugate(q0), q1)
    return quat_normalize(quat_multiply(q0, quat_from_rotvec(quat_to_rotvec(d) * s[..., None])))


def interpolate_pose(R0: Array, p0: Array, R1: Array, p1: Array, s: float
                     ) -> tuple[Array, Array, Array, Array]:
    """Pose at fraction ``s`` between two poses: ``R = R₀ Exp(s φ)``, ``φ = Log(R₀ᵀ R₁)`` (the slerp of
    :func:`quat_slerp` on matrices), ``p`` linear.

    Returns ``R, p`` and the Jacobians ``J₀, J₁`` of the interpolated orientation error w.r.t. the two
    orientation errors (right perturbations): ``δθ_s ≈ J₀ δθ₀ + J₁ δθ₁``; positions: ``(1-s) δp₀ + s δp₁``.
    """
    phi = so3_log(R0.T @ R1)
    E = so3_exp(s * phi)
    Jr_s = so3_right_jacobian(s * phi)
    J0 = E.T - s * Jr_s @ so3_left_jacobian_inv(phi)
    J1 = s * Jr_s @ so3_right_jacobian_inv(phi)
    return R0 @ E, (1.0 - s) * p0 + s * p1, J0, J1


# ----------------------------------------------------------------------------------------------
# SE(3): 4x4 homogeneous matrices, tangent xi = [rho, phi]
# ----------------------------------------------------------------------------------------------
def make_transform(R: ArrayLike, p: ArrayLike) -> Array:
    """``T = [[R, p], [0, 1]]``."""
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def transform_inverse(T: ArrayLike) -> Array:
    """``T⁻¹ = [[Rᵀ, -Rᵀ p], [0, 1]]``."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def transform_points(T: ArrayLike, pts: ArrayLike) -> Array:
    """Apply ``T`` to points ``(N, 3)``: ``R p + t``."""
    T = np.asarray(T, dtype=float)
    pts = np.asarray(pts, dtype=float)
    return pts @ T[:3, :3].T + T[:3, 3]


def se3_hat(xi: ArrayLike) -> Array:
    """``xi^ = [[φx, ρ], [0, 0]]``."""
    xi = np.asarray(xi, dtype=float)
    M = np.zeros(xi.shape[:-1] + (4, 4))
    M[..., :3, :3] = hat(xi[..., 3:6])
    M[..., :3, 3] = xi[..., 0:3]
    return M


def se3_vee(M: ArrayLike) -> Array:
    """Inverse of :func:`se3_hat`."""
    M = np.asarray(M, dtype=float)
    return np.concatenate([M[..., :3, 3], vee(M[..., :3, :3])], axis=-1)


def se3_exp(xi: ArrayLike) -> Array:
    """``Exp([ρ, φ]) = [[Exp(φ), J_l(φ) ρ], [0, 1]]``."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., 0:3], xi[..., 3:6]
    return make_transform(so3_exp(phi), (so3_left_jacobian(phi) @ rho[..., None])[..., 0])


def se3_log(T: ArrayLike) -> Array:
    """``Log(T) = [J_l(φ)⁻¹ p, φ]`` with ``φ = Log(R)``."""
    T = np.asarray(T, dtype=float)
    phi = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(phi) @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def se3_adjoint(T: ArrayLike) -> Array:
    """Adjoint for ``xi = [ρ, φ]``: ``Ad_T = [[R, [p]x R], [0, R]]``, ``T Exp(xi) T⁻¹ = Exp(Ad_T xi)``."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., :3, 3:] = hat(T[..., :3, 3]) @ R
    A[..., 3:, 3:] = R
    return A


def _se3_Q(rho: Array, phi: Array) -> Array:
    """Barfoot's ``Q(ρ, φ)`` block of the SE(3) left Jacobian."""
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-3
    ts = np.where(small, 1.0, theta)
    s, c = np.sin(ts), np.cos(ts)
    c1 = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (ts - s) / ts**3)
    c2 = np.where(small, 1.0 / 24.0 - theta2 / 720.0, (ts * ts + 2.0 * c - 2.0) / (2.0 * ts**4))
    c3 = np.where(
        small,
        1.0 / 120.0 - theta2 / 2520.0,
        (2.0 * ts - 3.0 * s + ts * c) / (2.0 * ts**5),
    )
    P, F = hat(rho), hat(phi)
    FP, PF = F @ P, P @ F
    FPF = F @ PF
    Q = (
        0.5 * P
        + c1[..., None, None] * (FP + PF + FPF)
        + c2[..., None, None] * (F @ FP + PF @ F - 3.0 * FPF)
        + c3[..., None, None] * (FPF @ F + F @ FPF)
    )
    return Q


def se3_left_jacobian(xi: ArrayLike) -> Array:
    """``𝒥_l(ξ) = [[J_l(φ), Q(ρ, φ)], [0, J_l(φ)]]``: ``Exp(ξ + d) ≈ Exp(𝒥_l d) Exp(ξ)``."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., 0:3], xi[..., 3:6]
    Jl = so3_left_jacobian(phi)
    J = np.zeros(xi.shape[:-1] + (6, 6))
    J[..., :3, :3] = Jl
    J[..., 3:, 3:] = Jl
    J[..., :3, 3:] = _se3_Q(rho, phi)
    return J


def se3_right_jacobian(xi: ArrayLike) -> Array:
    """``𝒥_r(ξ) = 𝒥_l(-ξ)``: ``Exp(ξ + d) ≈ Exp(ξ) Exp(𝒥_r d)``."""
    return se3_left_jacobian(-np.asarray(xi, dtype=float))


def se3_left_jacobian_inv(xi: ArrayLike) -> Array:
    """Inverse of :func:`se3_left_jacobian` from its block form."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., 0:3], xi[..., 3:6]
    Jli = so3_left_jacobian_inv(phi)
    J = np.zeros(xi.shape[:-1] + (6, 6))
    J[..., :3, :3] = Jli
    J[..., 3:, 3:] = Jli
    J[..., :3, 3:] = -Jli @ _se3_Q(rho, phi) @ Jli
    return J


def se3_right_jacobian_inv(xi: ArrayLike) -> Array:
    """Inverse of :func:`se3_right_jacobian`."""
    return se3_left_jacobian_inv(-np.asarray(xi, dtype=float))


def se3_boxplus(T: ArrayLike, xi: ArrayLike) -> Array:
    """``T ⊞ ξ = T Exp(ξ)`` (right perturbation)."""
    return np.asarray(T, dtype=float) @ se3_exp(xi)


def se3_boxminus(T1: ArrayLike, T2: ArrayLike) -> Array:
    """``T1 ⊟ T2 = Log(T2⁻¹ T1)``."""
    return se3_log(transform_inverse(T2) @ np.asarray(T1, dtype=float))


def numerical_jacobian(f, x: ArrayLike, eps: float = 1e-6, plus=None, minus=None,
                       dim: int | None = None) -> Array:
    """Central-difference Jacobian of ``f`` at ``x``, on manifolds too.

    ``plus(x, d)`` perturbs the input by a tangent vector ``d`` of size ``dim`` (default: ``x + d``,
    ``dim = x.size``); ``minus(a, b)`` compares outputs (default: ``a - b``). The tests check every
    analytic Jacobian against this.
    """
    x = np.asarray(x, dtype=float)
    if dim is None:
        dim = int(x.size) if plus is None else {(3, 3): 3, (4, 4): 6}.get(x.shape, int(x.size))
    plus = plus or (lambda a, d: a + d.reshape(a.shape))
    minus = minus or (lambda a, b: np.asarray(a, dtype=float) - np.asarray(b, dtype=float))
    f0 = f(x)
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        cols.append(np.ravel(minus(f(plus(x, d)), f0) - minus(f(plus(x, -d)), f0)) / (2 * eps))
    return np.stack(cols, axis=-1)
