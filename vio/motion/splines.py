"""Scalar/vector splines through samples, and an SO(3) quadratic spline (lecture section 2).

Quadratic spline (the lecture's). On segment ``k`` (``[t_{k-1}, t_k]``, ``k = 1..K``)
``p(t) = a_k t² + b_k t + c_k``. Matching both ends gives 2K equations, continuity of the first
derivative at the K-1 inner knots (``2 a_k t_k + b_k = 2 a_{k+1} t_k + b_{k+1}``) K-1 more, and one
closing condition makes the 3K equations square. The code uses the same polynomials written in the
local variable ``u = t - t_{k-1}``: ``p = y_{k-1} + m_{k-1} u + α_k u²`` where ``m_k`` is the slope at knot
``k``. The end-point and continuity equations then reduce to the two-term recurrence

    ``m_{k-1} + m_k = 2 δ_k``,  ``δ_k = (y_k - y_{k-1}) / h_k``,  ``α_k = (δ_k - m_{k-1}) / h_k``

so every ``m_k`` is affine in ``m_0`` (``m_k = β_k + (-1)^k m_0``) and the closing condition fixes ``m_0``:

* ``"first_linear"`` — the lecture's: the first segment is linear, ``a_1 = 0`` (``m_0 = δ_1``).
* ``"last_linear"`` — the last segment is linear, ``a_K = 0``.
* ``"not_a_knot"`` — the first two segments are one parabola (``a_1 = a_2``); reproduces any quadratic.
* ``"min_curvature"`` — ``m_0`` minimises ``∫ p''(t)² dt`` over the whole spline. The recurrence never damps
  an error in ``m_0`` (it flips sign at every knot), so a badly chosen closing condition shows up as an
  alternating wiggle over the *whole* trajectory; this choice removes most of it.

Cubic splines (C², ``"natural"`` or ``"not-a-knot"``) wrap :class:`scipy.interpolate.CubicSpline`.

Rotations. :class:`SO3QuadraticSpline` carries the quadratic spline to SO(3): on segment ``k``
``R(t) = R_{k-1} Exp(θ_k(u))`` with ``θ_k(u) = b_k u + a_k u²`` and ``θ_k(h_k) = φ_k = Log(R_{k-1}ᵀ R_k)``.
The body angular rate is ``ω = J_r(θ) θ'``, and continuity of ω at the knots gives
``b_{k+1} = J_r(φ_k) (2 φ_k / h_k - b_k) = 2 φ_k / h_k - J_r(φ_k) b_k``. It is C¹ on SO(3) (continuous
angular velocity) and hits every knot exactly; the same closing conditions apply (``b_1`` affine again).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import VioError
from vio.geometry import quat_to_rot, rot_to_quat, so3_exp, so3_log, so3_right_jacobian

Array = NDArray[np.float64]

#: Closing conditions of the quadratic spline.
QUADRATIC_CLOSINGS = ("first_linear", "last_linear", "not_a_knot", "min_curvature")
#: Boundary conditions of the cubic spline.
CUBIC_BOUNDARIES = ("natural", "not-a-knot")


def _check_knots(t: ArrayLike, y: ArrayLike, min_points: int = 2) -> tuple[Array, Array, bool]:
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float)
    scalar = y.ndim == 1
    y = y.reshape(t.size, -1)
    if t.size < min_points:
        raise VioError(f"spline needs at least {min_points} samples, got {t.size}")
    if np.any(np.diff(t) <= 0):
        raise VioError("spline knots must increase strictly")
    if not np.all(np.isfinite(y)):
        raise VioError("spline values must be finite")
    return t, y, scalar


def _segment(t: Array, tq: Array) -> tuple[NDArray[np.int64], Array]:
    """Segment ``k`` (0-based: ``[t_k, t_{k+1}]``) of each query and the local offset ``u``."""
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    return k, tq - t[k]


class QuadraticSpline:
    """The lecture's C¹ piecewise-quadratic spline through ``(t_k, y_k)``, per column of ``y``.

    ``closing`` is one of :data:`QUADRATIC_CLOSINGS`. With two samples every closing gives the line.
    Outside ``[t_0, t_K]`` the end parabolas are continued.
    """

    def __init__(self, t: ArrayLike, y: ArrayLike, closing: str = "first_linear") -> None:
        if closing not in QUADRATIC_CLOSINGS:
            raise VioError(f"unknown quadratic closing condition '{closing}' "
                           f"(choose from {', '.join(QUADRATIC_CLOSINGS)})")
        self.t, self.y, self._scalar = _check_knots(t, y)
        self.closing = closing
        h = np.diff(self.t)[:, None]                         # (K, 1)
        delta = np.diff(self.y, axis=0) / h                  # (K, d)
        K = h.shape[0]
        sign = (-1.0) ** np.arange(K + 1)[:, None]           # σ_k = (-1)^k
        # m_k = β_k + σ_k m_0 with β_0 = 0: σ_k β_k = σ_{k-1} β_{k-1} + 2 σ_k δ_k.
        beta = np.zeros((K + 1, self.y.shape[1]))
        beta[1:] = sign[1:] * np.cumsum(2.0 * sign[1:] * delta, axis=0)
        if K == 1 or closing == "first_linear":
            m0 = delta[0]
        elif closing == "last_linear":                       # m_{K-1} = δ_K
            m0 = sign[K - 1] * (delta[K - 1] - beta[K - 1])
        elif closing == "not_a_knot":                        # α_1 = α_2
            h1, h2 = h[0, 0], h[1, 0]
            m0 = (delta[0] / h1 - (delta[1] - 2.0 * delta[0]) / h2) / (1.0 / h1 + 1.0 / h2)
        else:                                                # min Σ α_k² h_k = Σ (δ_k - m_{k-1})² / h_k
            w = 1.0 / h
            m0 = np.sum(w * sign[:-1] * (delta - beta[:-1]), axis=0) / np.sum(w)
        self.slopes = beta + sign * m0                        # m_k, (K+1, d)
        self.alpha = (delta - self.slopes[:-1]) / h           # α_k, (K, d)

    def __call__(self, tq: ArrayLike, nu: int = 0) -> Array:
        """Value (``nu=0``), first or second derivative at ``tq``."""
        tq = np.asarray(tq, dtype=float)
        shape = tq.shape
        k, u = _segment(self.t, tq.reshape(-1))
        u = u[:, None]
        if nu == 0:
            out = self.y[k] + self.slopes[k] * u + self.alpha[k] * u * u
        elif nu == 1:
            out = self.slopes[k] + 2.0 * self.alpha[k] * u
        elif nu == 2:
            out = np.broadcast_to(2.0 * self.alpha[k], (k.size, self.y.shape[1])).copy()
        else:
            out = np.zeros((k.size, self.y.shape[1]))
        return out.reshape(shape) if self._scalar else out.reshape(shape + (self.y.shape[1],))

    def coefficients_global(self) -> tuple[Array, Array, Array]:
        """The lecture's ``(a_k, b_k, c_k)`` with ``p = a_k t² + b_k t + c_k`` in absolute ``t``."""
        t0 = self.t[:-1, None]
        a = self.alpha
        b = self.slopes[:-1] - 2.0 * a * t0
        c = self.y[:-1] - self.slopes[:-1] * t0 + a * t0 * t0
        return a, b, c


class CubicSpline:
    """C² cubic spline through ``(t_k, y_k)`` per column; ``bc`` is ``"natural"`` or ``"not-a-knot"``."""

    def __init__(self, t: ArrayLike, y: ArrayLike, bc: str = "not-a-knot") -> None:
        from scipy.interpolate import CubicSpline as _Cubic

        bc = bc.replace("_", "-")
        if bc not in CUBIC_BOUNDARIES:
            raise VioError(f"unknown cubic boundary condition '{bc}' (choose from {', '.join(CUBIC_BOUNDARIES)})")
        self.t, self.y, self._scalar = _check_knots(t, y)
        self.bc = bc
        if self.t.size == 2:                                   # a line; scipy needs 3 points for not-a-knot
            self._spline = _Cubic(self.t, self.y, bc_type="natural", axis=0, extrapolate=True)
        else:
            self._spline = _Cubic(self.t, self.y, bc_type=bc, axis=0, extrapolate=True)

    def __call__(self, tq: ArrayLike, nu: int = 0) -> Array:
        tq = np.asarray(tq, dtype=float)
        out = self._spline(tq.reshape(-1), nu)
        return out.reshape(tq.shape) if self._scalar else out.reshape(tq.shape + (self.y.shape[1],))


def make_vector_spline(kind: str, t: ArrayLike, y: ArrayLike, condition: str | None = None):
    """``"quadratic"`` (closing ``condition``) or ``"cubic"`` (boundary ``condition``) spline."""
    if kind == "quadratic":
        return QuadraticSpline(t, y, condition or "first_linear")
    if kind == "cubic":
        return CubicSpline(t, y, condition or "not-a-knot")
    raise VioError(f"unknown spline kind '{kind}' (quadratic or cubic)")


class SO3QuadraticSpline:
    """C¹ quadratic spline on SO(3) through rotations ``R_k`` (see the module docstring).

    ``R(t)`` and the body angular rate ``ω(t)`` (in the rotating frame, ``Ṙ = R [ω]x``) at any time;
    outside the knots the end segments are continued.
    """

    def __init__(self, t: ArrayLike, quat_xyzw: ArrayLike, closing: str = "first_linear") -> None:
        if closing not in QUADRATIC_CLOSINGS:
            raise VioError(f"unknown quadratic closing condition '{closing}' "
                           f"(choose from {', '.join(QUADRATIC_CLOSINGS)})")
        q = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
        self.t, _, _ = _check_knots(t, q)
        self.closing = closing
        self.R = quat_to_rot(q)
        h = np.diff(self.t)
        K = h.size
        phi = so3_log(np.swapaxes(self.R[:-1], -1, -2) @ self.R[1:])      # (K, 3)
        J = so3_right_jacobian(phi)                                       # (K, 3, 3)
        # b_k = β_k + M_k b_1 (0-based: b[0] is the first segment's initial rate).
        beta = np.zeros((K, 3))
        M = np.zeros((K, 3, 3))
        M[0] = np.eye(3)
        for k in range(1, K):
            beta[k] = 2.0 * phi[k - 1] / h[k - 1] - J[k - 1] @ beta[k - 1]
            M[k] = -J[k - 1] @ M[k - 1]
        if K == 1 or closing == "first_linear":
            b1 = phi[0] / h[0]
        elif closing == "last_linear":                                    # a_K = 0: b_K = φ_K / h_K
            b1 = np.linalg.lstsq(M[-1], phi[-1] / h[-1] - beta[-1], rcond=None)[0]
        elif closing == "not_a_knot":                                     # a_1 = a_2
            A = np.eye(3) / h[0] + J[0] / h[1]
            rhs = phi[0] / h[0] ** 2 - phi[1] / h[1] ** 2 + 2.0 * phi[0] / (h[0] * h[1])
            b1 = np.linalg.solve(A, rhs)
        else:                                                             # min Σ |a_k|² h_k
            r = phi / h[:, None] - beta
            w = 1.0 / h
            N = np.einsum("k,kji,kjl->il", w, M, M)
            g = np.einsum("k,kji,kj->i", w, M, r)
            b1 = np.linalg.solve(N, g)
        self.b = beta + M @ b1                                            # (K, 3)
        self.a = (phi - self.b * h[:, None]) / (h * h)[:, None]

    def _theta(self, tq: Array) -> tuple[NDArray[np.int64], Array, Array]:
        k, u = _segment(self.t, tq)
        u = u[:, None]
        theta = self.b[k] * u + self.a[k] * u * u
        dtheta = self.b[k] + 2.0 * self.a[k] * u
        return k, theta, dtheta

    def rotation(self, tq: ArrayLike) -> Array:
        """``R(t)`` as ``(N, 3, 3)``."""
        k, theta, _ = self._theta(np.asarray(tq, dtype=float).reshape(-1))
        return self.R[k] @ so3_exp(theta)

    def quat(self, tq: ArrayLike) -> Array:
        return rot_to_quat(self.rotation(tq))

    def angular_velocity(self, tq: ArrayLike) -> Array:
        """Body angular rate ``ω(t) = J_r(θ) θ'`` as ``(N, 3)``."""
        _, theta, dtheta = self._theta(np.asarray(tq, dtype=float).reshape(-1))
        return np.einsum("nij,nj->ni", so3_right_jacobian(theta), dtheta)


class SO3CubicSpline:
    """C² cubic spline on SO(3): :class:`scipy.spatial.transform.RotationSpline` (cubic in the rotation
    vector relative to the previous knot, angular rate and acceleration continuous). Outside the knots
    the end rotation is continued at the end angular rate (constant angular rate)."""

    def __init__(self, t: ArrayLike, quat_xyzw: ArrayLike) -> None:
        from scipy.spatial.transform import Rotation, RotationSpline

        q = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
        self.t, _, _ = _check_knots(t, q)
        self._spline = RotationSpline(self.t, Rotation.from_quat(q))

    def rotation(self, tq: ArrayLike) -> Array:
        tq = np.asarray(tq, dtype=float).reshape(-1)
        tc = np.clip(tq, self.t[0], self.t[-1])
        R = self._spline(tc).as_matrix()
        out = tq != tc
        if np.any(out):
            w = self._spline(tc[out], 1)                       # body rate at the end knot
            R[out] = R[out] @ so3_exp(w * (tq[out] - tc[out])[:, None])
        return R

    def quat(self, tq: ArrayLike) -> Array:
        return rot_to_quat(self.rotation(tq))

    def angular_velocity(self, tq: ArrayLike) -> Array:
        """Body angular rate ``ω`` (``Ṙ = R [ω]x``); constant outside the knots."""
        tq = np.clip(np.asarray(tq, dtype=float).reshape(-1), self.t[0], self.t[-1])
        return self._spline(tq, 1)
