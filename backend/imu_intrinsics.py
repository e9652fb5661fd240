"""Online calibration of the IMU intrinsics: parametrisation, corrected readings and their Jacobians.

The lecture's model (``vio/imu.py``, :class:`vio.imu.ImuErrorModel`) maps the true body rate ``ω`` and
specific force ``a`` (both in I) to the readings

    ω_m = T_ω ω + T_s a + b_g + n_g,        a_m = T_a a + b_a + n_a.

Propagation needs the inverse direction, so (as OpenVINS' ``ov_msckf`` does) the filter estimates the
inverses ``D_ω = T_ω⁻¹``, ``D_a = T_a⁻¹`` and ``T_s`` itself:

    a = D_a (a_m - b_a),                    ω = D_ω (ω_m - b_g - T_s a).

``D_ω`` and ``D_a`` are lower triangular (6 parameters each, in column order
``(0,0), (1,0), (2,0), (1,1), (2,1), (2,2)``): a full 3x3 matrix has 3 more degrees of freedom, a rotation
of the sensor axes, which is indistinguishable from a rotation of the IMU frame itself (i.e. from the
camera-IMU extrinsic rotation). The inverse of a lower-triangular matrix is lower triangular, so
``T_ω``, ``T_a`` that are lower triangular (scale on the diagonal, misalignment below it) are represented
exactly. ``T_s`` has 9 parameters (row-major). All parameters are additive (Euclidean) errors.

The parameters live in one :class:`ImuIntrinsics` block (a :class:`backend.state.VectorBlock`) whose
layout (:class:`IntrinsicsLayout`) is ``[D_ω (6), D_a (6)]`` when scale/misalignment is estimated and
``[T_s (9)]`` after them when the g-sensitivity is; the block is constant in time (its transition is
the identity) and enters the IMU error transition through the extra columns ``Φ_x``
(:func:`chain_step_jacobians`, used by :func:`backend.propagation.propagate`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from backend.state import VectorBlock
from vio.errors import ConfigError

Array = NDArray[np.float64]

#: Row and column indices of the 6 lower-triangular entries, in parameter order (column-major).
TRI_ROWS = np.array([0, 1, 2, 1, 2, 2])
TRI_COLS = np.array([0, 0, 0, 1, 1, 2])
#: Parameters of the diagonal (scale) entries within a 6-vector.
TRI_DIAG = np.array([0, 3, 5])
#: Parameters of the off-diagonal (misalignment) entries within a 6-vector.
TRI_OFF = np.array([1, 2, 4])


def tri_to_mat(x: ArrayLike) -> Array:
    """Lower-triangular 3x3 matrix from its 6 parameters (column order)."""
    M = np.zeros((3, 3))
    M[TRI_ROWS, TRI_COLS] = np.asarray(x, dtype=float).reshape(6)
    return M


def mat_to_tri(M: ArrayLike, tol: float = 1e-9, name: str = "matrix") -> Array:
    """The 6 parameters of a lower-triangular matrix; :class:`ConfigError` when it is not triangular."""
    M = np.asarray(M, dtype=float)
    if M.shape != (3, 3):
        raise ConfigError(f"{name} must be 3x3, got shape {M.shape}")
    upper = M[np.triu_indices(3, 1)]
    if np.any(np.abs(upper) > tol * max(1.0, float(np.abs(M).max()))):
        raise ConfigError(f"{name} must be lower triangular (its inverse is estimated as a lower-triangular "
                          f"matrix); upper entries {upper}")
    return M[TRI_ROWS, TRI_COLS].copy()


@dataclass(frozen=True)
class IntrinsicsLayout:
    """Which intrinsics are estimated: ``scale_misalignment`` (``D_ω``, ``D_a``), ``g_sensitivity`` (``T_s``)."""

    scale_misalignment: bool = True
    g_sensitivity: bool = False

    @property
    def size(self) -> int:
        return 12 * self.scale_misalignment + 9 * self.g_sensitivity

    @property
    def DW(self) -> slice | None:
        return slice(0, 6) if self.scale_misalignment else None

    @property
    def DA(self) -> slice | None:
        return slice(6, 12) if self.scale_misalignment else None

    @property
    def TS(self) -> slice | None:
        o = 12 if self.scale_misalignment else 0
        return slice(o, o + 9) if self.g_sensitivity else None


def correct_readings(w_m: Array, a_m: Array, bg: Array, ba: Array, Dw: Array, Da: Array, Ts: Array
                     ) -> tuple[Array, Array]:
    """``ω = D_ω (ω_m - b_g - T_s a)``, ``a = D_a (a_m - b_a)`` for readings ``(N,3)`` (rows are samples)."""
    s = np.asarray(a_m, dtype=float) - ba
    a = s @ Da.T
    u = np.asarray(w_m, dtype=float) - bg - a @ Ts.T
    return u @ Dw.T, a


class ImuIntrinsics(VectorBlock):
    """The estimated IMU intrinsics (one additive block); matrices default to ``D = I``, ``T_s = 0``."""

    def __init__(self, layout: IntrinsicsLayout, Dw: ArrayLike | None = None, Da: ArrayLike | None = None,
                 Ts: ArrayLike | None = None) -> None:
        if layout.size == 0:
            raise ConfigError("ImuIntrinsics needs scale_misalignment or g_sensitivity")
        self.layout = layout
        eye = np.eye(3)
        self._Dw_fixed = eye if Dw is None else np.asarray(Dw, dtype=float)
        self._Da_fixed = eye if Da is None else np.asarray(Da, dtype=float)
        self._Ts_fixed = np.zeros((3, 3)) if Ts is None else np.asarray(Ts, dtype=float)
        parts = []
        if layout.scale_misalignment:
            parts += [mat_to_tri(self._Dw_fixed, name="D_ω"), mat_to_tri(self._Da_fixed, name="D_a")]
        if layout.g_sensitivity:
            parts.append(self._Ts_fixed.reshape(9))
        super().__init__(np.concatenate(parts), name="imu_intrinsics")

    # --- the matrices at the current estimate ------------------------------------------------
    @property
    def Dw(self) -> Array:
        s = self.layout.DW
        return self._Dw_fixed if s is None else tri_to_mat(self.value[s])

    @property
    def Da(self) -> Array:
        s = self.layout.DA
        return self._Da_fixed if s is None else tri_to_mat(self.value[s])

    @property
    def Ts(self) -> Array:
        s = self.layout.TS
        return self._Ts_fixed if s is None else self.value[s].reshape(3, 3).copy()

    @property
    def T_g(self) -> Array:
        """The lecture's ``T_ω = D_ω⁻¹``."""
        return np.linalg.inv(self.Dw)

    @property
    def T_a(self) -> Array:
        """The lecture's ``T_a = D_a⁻¹``."""
        return np.linalg.inv(self.Da)

    def correct(self, w_m: Array, a_m: Array, bg: Array, ba: Array) -> tuple[Array, Array]:
        """Corrected readings ``ω, a`` (see :func:`correct_readings`)."""
        return correct_readings(w_m, a_m, bg, ba, self.Dw, self.Da, self.Ts)

    # --- Jacobians ---------------------------------------------------------------------------
    def reading_jacobians(self, w_m: Array, a_m: Array, bg: Array, ba: Array) -> tuple[Array, Array]:
        """``∂ω/∂x (N,3,k)`` and ``∂a/∂x (N,3,k)`` of the corrected readings w.r.t. the block's parameters."""
        L = self.layout
        Dw, Da, Ts = self.Dw, self.Da, self.Ts
        s = np.asarray(a_m, dtype=float) - ba                       # (N,3)
        a = s @ Da.T
        u = np.asarray(w_m, dtype=float) - bg - a @ Ts.T
        N = s.shape[0]
        Jw = np.zeros((N, 3, L.size))
        Ja = np.zeros((N, 3, L.size))
        DwTs = Dw @ Ts
        if L.scale_misalignment:
            o = L.DW.start
            Jw[:, TRI_ROWS, o + np.arange(6)] = u[:, TRI_COLS]          # ∂(D_ω u)/∂D_ij = e_i u_j
            o = L.DA.start
            Ja[:, TRI_ROWS, o + np.arange(6)] = s[:, TRI_COLS]          # ∂(D_a s)/∂D_ij = e_i s_j
            Jw[:, :, L.DA] = -np.einsum("ij,njk->nik", DwTs, Ja[:, :, L.DA])
        if L.g_sensitivity:
            o = L.TS.start
            rows = np.repeat(np.arange(3), 3)
            cols = np.tile(np.arange(3), 3)
            E = np.zeros((N, 3, 9))
            E[:, rows, np.arange(9)] = a[:, cols]                       # ∂(T_s a)/∂T_ij = e_i a_j
            Jw[:, :, o:o + 9] = -np.einsum("ij,njk->nik", Dw, E)
        return Jw, Ja

    def chain_step_jacobians(self, F: Array, G: Array, w_m: Array, a_m: Array, bg: Array, ba: Array) -> Array:
        """Turn the per-step transitions of the plain model into those of the corrected readings.

        ``F (N,15,15)``, ``G (N,15,12)`` come from :func:`backend.propagation.propagate` built with the
        corrected readings; there the bias columns are ``-∂x'/∂ω`` and ``-∂x'/∂a`` (rows θ, p, v), and the
        white-noise columns of ``G`` are ``-∂x'/∂(ω, a)`` too. Modified in place: the bias columns become
        ``∂x'/∂b_g = -∂x'/∂ω · (-D_ω)`` and ``∂x'/∂b_a = ∂x'/∂ω · D_ω T_s D_a + ∂x'/∂a · D_a``, the noise
        columns map the raw readings' noise through ``D_ω``, ``D_a``, ``T_s``. Returns ``E (N,15,k)``, the
        per-step columns of the intrinsic parameters.
        """
        Dw, Da, Ts = self.Dw, self.Da, self.Ts
        Cg = F[:, 0:9, 9:12].copy()                  # -∂x'/∂ω
        Ca = F[:, 0:9, 12:15].copy()                 # -∂x'/∂a
        M = Dw @ Ts @ Da
        F[:, 0:9, 9:12] = Cg @ Dw
        F[:, 0:9, 12:15] = Ca @ Da - Cg @ M
        Gg = G[:, :, 0:3].copy()
        Ga = G[:, :, 3:6].copy()
        G[:, :, 0:3] = Gg @ Dw
        G[:, :, 3:6] = Ga @ Da - Gg @ M
        Jw, Ja = self.reading_jacobians(w_m, a_m, bg, ba)
        E = np.zeros((F.shape[0], 15, self.size))
        E[:, 0:9, :] = -(Cg @ Jw) - (Ca @ Ja)
        return E

    def rest_bias_jacobian(self, w_mean: Array, a_mean: Array, bg: Array, ba: Array) -> Array:
        """``J (15 x k)``: how the errors of biases read off a still window depend on the intrinsics' errors.

        At rest the corrected rate vanishes, ``D_ω (ω̄_m - b_g - T_s a) = 0``, so ``δb_g = D_ω⁻¹ ∂ω/∂x δx``; the
        static initialiser sets ``b_a`` along the measured up direction ``u`` such that ``|a| = g``, so
        ``δb_a = u uᵀ D_a⁻¹ ∂a/∂x δx`` (the horizontal part goes into the tilt, which has its own prior)."""
        Jw, Ja = self.reading_jacobians(np.asarray(w_mean)[None], np.asarray(a_mean)[None], bg, ba)
        u = np.asarray(a_mean, dtype=float) - ba
        u = u / np.linalg.norm(u)
        J = np.zeros((15, self.size))
        J[9:12] = np.linalg.solve(self.Dw, Jw[0])
        J[12:15] = np.outer(u, u) @ np.linalg.solve(self.Da, Ja[0])
        return J


def prior_covariance(layout: IntrinsicsLayout, sigma_scale: float, sigma_misalignment: float,
                     sigma_g_sensitivity: float) -> Array:
    """Diagonal prior of the block: diagonal entries of ``D`` ``sigma_scale``, entries below it
    ``sigma_misalignment``, every ``T_s`` entry ``sigma_g_sensitivity``."""
    d = np.zeros(layout.size)
    if layout.scale_misalignment:
        for s in (layout.DW, layout.DA):
            v = np.empty(6)
            v[TRI_DIAG] = sigma_scale
            v[TRI_OFF] = sigma_misalignment
            d[s] = v
    if layout.g_sensitivity:
        d[layout.TS] = sigma_g_sensitivity
    return np.diag(d ** 2)


def matrix_from_config(values: Sequence[float], default: Array, name: str) -> Array:
    """A 3x3 matrix from 9 row-major config values (empty: ``default``)."""
    if len(values) == 0:
        return default.copy()
    if len(values) != 9:
        raise ConfigError(f"{name} needs 9 row-major values (or none), got {len(values)}")
    M = np.asarray(values, dtype=float).reshape(3, 3)
    if not np.all(np.isfinite(M)):
        raise ConfigError(f"{name} has non-finite values")
    return M


def intrinsics_from_lecture(layout: IntrinsicsLayout, T_g: Array | None = None, T_a: Array | None = None,
                            T_s: Array | None = None) -> ImuIntrinsics:
    """The block from the lecture's matrices (``D_ω = T_ω⁻¹``, ``D_a = T_a⁻¹``); identity/zero by default."""
    def inv(T, name):
        if T is None:
            return np.eye(3)
        if abs(np.linalg.det(T)) < 1e-6:
            raise ConfigError(f"{name} is singular")
        return np.linalg.inv(T)

    return ImuIntrinsics(layout, inv(T_g, "T_g"), inv(T_a, "T_a"), T_s)


@dataclass
class IntrinsicsEstimate:
    """The current estimate in the lecture's terms and the covariance of the block's parameters."""

    T_g: Array
    T_a: Array
    T_s: Array
    Dw: Array
    Da: Array
    value: Array
    cov: Array
    layout: IntrinsicsLayout


def make_intrinsics(config) -> ImuIntrinsics:
    """The block described by a :class:`backend.config.CalibConfig` (``imu_intrinsics``, ``g_sensitivity``,
    initial values ``imu_init_T_g/T_a/T_s``, 9 row-major values each)."""
    layout = IntrinsicsLayout(bool(config.imu_intrinsics), bool(config.g_sensitivity))
    eye = np.eye(3)
    T_g = matrix_from_config(config.imu_init_T_g, eye, "backend.calib.imu_init_T_g")
    T_a = matrix_from_config(config.imu_init_T_a, eye, "backend.calib.imu_init_T_a")
    T_s = matrix_from_config(config.imu_init_T_s, np.zeros((3, 3)), "backend.calib.imu_init_T_s")
    return intrinsics_from_lecture(layout, T_g, T_a, T_s)
