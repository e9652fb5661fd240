"""The MSCKF update (Mourikis & Roumeliotis 2007; OpenVINS's ``UpdaterMSCKF``), vectorised over features.

For each feature with observations ``z_ij`` (undistorted normalised coordinates) in clones ``i`` and
cameras ``j``:

* triangulate ``p_f`` from the current clone estimates (:mod:`backend.triangulation`);
* residual ``r = z - π(R_CI R_GIᵀ (p_f - p_IinG) + p_IinC)``;
* Jacobians ``H_x`` (w.r.t. each clone's ``[δθ, δp]``) and ``H_f`` (w.r.t. ``p_f``) evaluated at the
  clones' first estimates (FEJ), so that ``H [N_pos, N_yaw] = 0``;
* the noise is a pixel noise: with the camera models (``Extrinsics.cameras``) each observation's two rows are
  multiplied by ``J_i / f`` (:func:`noise_jacobians`; ``J_i = ∂uv/∂xy`` of its camera at the measured point,
  ``f`` the focal length that converts the pixel settings to ``σ``, ``q``), so that the system is in pixels
  (over ``f``) — on a fisheye ``J_i`` shrinks towards the image edge and a normalised-plane error there is
  several pixels' worth less; alone this is ``R_i = σ_px² (J_iᵀ J_i)⁻¹``;
* whitening with the track's measurement covariance (:func:`track_noise_factor`): white noise ``σ²`` per
  observation and axis plus the track's drift, a random walk shared by its observations (a KLT track follows a
  point that moves slowly over the surface; both cameras of a stereo pair see the same drifted point)::

      Cov(n_i, n_j) = σ² δ_ij + q min(a_i, a_j),   a = frames since the feature's first observation,

  per image axis, ``q = track_drift²`` per frame (both in the pixel domain of the previous step); the system is
  multiplied by ``L⁻¹`` (``L Lᵀ`` that covariance, per feature, batched), so that its noise is white with unit
  variance;
* left null-space projection ``r_o = Nᵀ r``, ``H_o = Nᵀ H_x`` with ``N`` the last columns of the full QR of
  ``H_f`` — removes the feature from the problem;
* Mahalanobis test ``r_oᵀ (H_o P H_oᵀ + I)⁻¹ r_o < k χ²_{0.95}(2n - 3)``;
* robust reweighting (``robust``, :func:`robust_weights`): iteratively reweighted least squares over the
  accepted features, each weighted by a Huber or Cauchy function of its leave-one-out Mahalanobis distance
  (its residual against the state estimated from all the other features); features whose weight falls below
  ``robust_min_weight`` are rejected, the others enter with their weight (noise ``1 / w``);
* the accepted systems are stacked, compressed (QR-equivalent, :func:`compress`) when taller than the state
  they touch, and handed to :meth:`backend.state.StateManager.update` with the clone blocks.

Stereo observations (same feature id in two cameras) are just more rows of the same feature.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_solve, solve_triangular
from scipy.linalg.lapack import dpstrf

from backend.calibration import OnlineCalibration, intrinsic_jacobian
from backend.config import MsckfConfig
from backend.features import FeatureObs
from backend.state import Block, Columns, PoseClone, StateManager
from backend.triangulation import TriangulationResult, triangulate
from vio.camera import CameraModel
from vio.errors import ConfigError
from vio.geometry import hat
from vio.stats import chi2

Array = NDArray[np.float64]

#: Per-feature outcome codes.
USED, REJ_TRI, REJ_CHI2 = 0, 1, 2
_clock = time.perf_counter  # stage timer (benchmarks may swap in time.process_time)


@lru_cache(maxsize=4)
def _chi2_table(p: float, max_dof: int = 1000) -> Array:
    return chi2.ppf(p, np.arange(max_dof + 1)).astype(float)


def chi2_quantile(dof: NDArray[np.int64], p: float) -> Array:
    """The ``p`` quantile of χ²(dof), from a cached table."""
    table = _chi2_table(p)
    dof = np.asarray(dof)
    out = np.empty(dof.shape)
    small = dof < table.shape[0]
    out[small] = table[dof[small]]
    if np.any(~small):
        out[~small] = chi2.ppf(p, dof[~small])
    return out


def chi2_95(dof: NDArray[np.int64]) -> Array:
    """95 % quantile of χ²(dof), from a cached table."""
    return chi2_quantile(dof, 0.95)


class TriangulationGates(Protocol):
    """The triangulation gates (:class:`MsckfParams`, ``backend.slam.SlamParams``)."""

    min_depth: float
    max_depth: float
    min_parallax_rad: float
    max_reproj: float
    focal_px: float | None
    noise_model: str


@dataclass
class MsckfParams:
    """The update's settings in the units it works in (normalised image coordinates, radians); built from the
    ``backend.msckf`` section with :meth:`from_config`."""

    sigma_norm: float                # measurement noise std in normalised image coordinates
    chi2_multiplier: float = 1.0
    min_depth: float = 0.2
    max_depth: float = 60.0
    min_parallax_rad: float = float(np.deg2rad(0.3))
    max_reproj: float = 0.02         # normalised units
    use_fej: bool = True
    sigma_pixel: float = 1.0         # measurement noise std [px] of pixel residuals (online intrinsics)
    drift_norm: float = 0.0          # track drift per sqrt(frame) and axis, normalised units (0: independent)
    drift_pixel: float = 0.0         # the same in pixels (pixel residuals)
    robust: str = "none"             # "none", "huber", "cauchy": reweighting after the χ² gate
    robust_iterations: int = 3       # reweighting passes at most
    robust_min_weight: float = 0.5   # features weighted below this are rejected
    robust_scale: str = "model"      # weights in units of the model ("model") or of the frame's residuals ("median")
    robust_threshold: float = 1.0    # weights fall off beyond this multiple of the χ² gate
    focal_px: float | None = None    # the focal length that converted σ and the drift (None: each camera's own)
    noise_model: str = "pixel"       # "pixel": rows times J_i / f with the camera models; "normalized": σ everywhere

    @classmethod
    def from_config(cls, c: MsckfConfig, focal_px: float, use_fej: bool = True) -> MsckfParams:
        """Pixels converted with the mean focal length ``focal_px``, degrees to radians; an auto (-1) track drift
        counts as 0 here (see ``EstimatorConfig.for_klt_front_end``)."""
        drift = max(c.track_drift_px, 0.0)
        return cls(sigma_norm=c.pixel_noise / focal_px, chi2_multiplier=c.chi2_multiplier, min_depth=c.min_depth,
                   max_depth=c.max_depth, min_parallax_rad=float(np.deg2rad(c.min_parallax_deg)),
                   max_reproj=c.max_reproj_px / focal_px, use_fej=use_fej, sigma_pixel=c.pixel_noise,
                   drift_norm=drift / focal_px, drift_pixel=drift, robust=c.robust,
                   robust_iterations=c.robust_iterations, robust_min_weight=c.robust_min_weight,
                   robust_scale=c.robust_scale, robust_threshold=c.robust_threshold, focal_px=focal_px,
                   noise_model=c.noise_model)


@dataclass
class Extrinsics:
    """The rig: per-camera ``R_CI (C,3,3)`` and ``p_IinC (C,3)`` (the inverse of ``T_IC``) and the camera models
    (for the pixel noise model of the normalised-plane residuals, :func:`noise_jacobians`; None: one noise
    ``σ`` in the normalised plane for every observation, right for undistorted pinholes only)."""

    R_CI: Array
    p_IinC: Array
    cameras: list[CameraModel] | None = None

    @classmethod
    def from_T_IC(cls, T_IC: list[Array], cameras: list[CameraModel] | None = None) -> Extrinsics:
        R_CI = np.stack([T[:3, :3].T for T in T_IC])
        p_IinC = np.stack([-T[:3, :3].T @ T[:3, 3] for T in T_IC])
        return cls(R_CI, p_IinC, None if cameras is None else list(cameras))


def noise_jacobians(cameras: list[CameraModel], xy: Array, cam_idx: NDArray[np.int64],
                    mask: NDArray[np.bool_] | None = None, focal_px: float | None = None) -> Array:
    """``J / f (..., 2, 2)`` of each observation ``xy (..., 2)`` (undistorted normalised) of camera
    ``cameras[cam_idx]``: ``J = ∂uv/∂xy`` (:meth:`vio.camera.CameraModel.normalized_to_pixel_jacobian`) and ``f``
    = ``focal_px`` (default: the camera's mean focal length); the identity where ``mask`` is false. Rows times
    it are in pixels over ``f``: a pixel noise ``σ_px`` is white ``σ_px / f`` there, i.e. ``R = σ_px² (Jᵀ J)⁻¹`` in
    the normalised plane; ≈ I for a pinhole with little distortion."""
    sel_all = np.ones(xy.shape[:-1], dtype=bool) if mask is None else mask
    out = np.broadcast_to(np.eye(2), xy.shape[:-1] + (2, 2)).copy()
    for c, cam in enumerate(cameras):
        sel = sel_all & (cam_idx == c)
        if np.any(sel):
            f = float(np.mean(cam.intrinsics[:2])) if focal_px is None else focal_px
            out[sel] = cam.normalized_to_pixel_jacobian(xy[sel]) / f
    return out


def to_pixel_domain(A: Array, ext: Extrinsics, xy: Array, cam_idx: NDArray[np.int64], mask: NDArray[np.bool_],
                    focal_px: float | None, noise_model: str = "pixel") -> None:
    """In place: the rows of ``A (F, M, 2, c)`` (observation slot x image axis) times each observation's
    :func:`noise_jacobians` (nothing without ``ext.cameras`` or with ``noise_model="normalized"``), before
    :func:`whiten` with the pixel noise and drift over ``f``."""
    if ext.cameras is not None and noise_model == "pixel":
        A[:] = noise_jacobians(ext.cameras, xy, cam_idx, mask, focal_px) @ A


def measurement_jacobians(R_GI: Array, p_IinG: Array, R_CI: Array, p_IinC: Array, p_f: Array,
                          R_lin: Array | None = None, p_lin: Array | None = None, with_extrinsic: bool = False
                          ) -> tuple[Array, ...]:
    """Batched projection of points ``p_f (..., 3)`` seen from IMU poses ``(R_GI, p_IinG)`` through camera
    extrinsics ``(R_CI, p_IinC)`` (all broadcast over leading dims).

    Returns ``z (..., 2)`` (at the estimate), ``H_th (..., 2, 3)``, ``H_p (..., 2, 3)``, ``H_f (..., 2, 3)``
    w.r.t. the right-perturbed orientation, the position and the point; the state parts are evaluated
    at ``(R_lin, p_lin)`` (first estimates) when given. With ``with_extrinsic`` also ``H_e (..., 2, 6)``
    w.r.t. the camera-IMU extrinsic ``[δθ, δp]`` of ``(R_CI, p_IinC)`` (``backend/calibration.py``).
    """
    R_IG = np.swapaxes(R_GI, -1, -2)
    R_CG = R_CI @ R_IG
    P_C = np.einsum("...ij,...j->...i", R_CG, p_f - p_IinG) + p_IinC
    Z = P_C[..., 2]
    z = P_C[..., :2] / Z[..., None]
    Jz = np.zeros(P_C.shape[:-1] + (2, 3))
    Jz[..., 0, 0] = 1.0 / Z
    Jz[..., 1, 1] = 1.0 / Z
    Jz[..., 0, 2] = -P_C[..., 0] / Z ** 2
    Jz[..., 1, 2] = -P_C[..., 1] / Z ** 2
    if R_lin is not None:
        R_IG_l = np.swapaxes(R_lin, -1, -2)
        P_I_l = np.einsum("...ij,...j->...i", R_IG_l, p_f - p_lin)
    else:
        R_IG_l = R_IG
        P_I_l = np.einsum("...ij,...j->...i", R_IG, p_f - p_IinG)
    JR = Jz @ R_CI
    hP = hat(P_I_l)
    H_th = JR @ hP
    H_f = JR @ R_IG_l
    if with_extrinsic:   # w.r.t. the extrinsic (R_CI, p_IinC) with R_CI = R̂_CI Exp(δθ): [-Jz R_CI [P_I]x, Jz]
        return z, H_th, -H_f, H_f, np.concatenate([-H_th, Jz], axis=-1)
    return z, H_th, -H_f, H_f


def compress(Ab: Array) -> Array:
    """Rows ``C`` with ``Cᵀ C = Abᵀ Ab`` and at most ``Ab.shape[1]`` rows: the measurement compression.

    Equivalent to the R factor of a QR decomposition of the tall ``[H | r]`` (an orthogonal transform,
    so isotropic noise stays isotropic) but computed as a rank-revealing pivoted Cholesky factor of the
    small Gram matrix, which is several times faster for tall systems; falls back to QR.
    """
    G = Ab.T @ Ab
    c, piv, rank, info = dpstrf(G, lower=0)
    if info < 0 or rank == 0:
        return np.linalg.qr(Ab, mode="r")
    out = np.zeros((rank, Ab.shape[1]))
    out[:, piv - 1] = np.triu(c)[:rank]
    return out


def nullspace_project(A: Array, k: int) -> None:
    """In place, for a batch ``A (F, n, c)`` whose first ``k`` columns are ``H_f``: apply ``k`` Householder
    reflections so that ``A[:, k:, k:]`` is the system projected on the left null space of ``H_f``
    (``Qᵀ [H_f | H_x | r]`` with ``Q`` the full QR factor of ``H_f``). Zero rows stay zero.
    """
    for j in range(k):
        x = A[:, j:, j]
        nx = np.linalg.norm(x, axis=1)
        alpha = -np.where(x[:, 0] >= 0, 1.0, -1.0) * nx
        v = x.copy()
        v[:, 0] -= alpha
        nv = np.linalg.norm(v, axis=1)
        v /= np.where(nv > 0, nv, 1.0)[:, None]
        sub = A[:, j:, :]
        sub -= (2.0 * v[:, :, None]) * (v[:, None, :] @ sub)


def camera_poses(clones: list[PoseClone], ext: Extrinsics, obs: FeatureObs) -> tuple[Array, Array]:
    """Camera orientation ``R_GC (F, M, 3, 3)`` and position ``p_CinG (F, M, 3)`` of every observation slot."""
    R_GI = np.stack([c.R for c in clones])
    p_I = np.stack([c.p for c in clones])
    R_IC = np.swapaxes(ext.R_CI, -1, -2)
    p_CinI = -np.einsum("cij,cj->ci", R_IC, ext.p_IinC)
    R_GC_kc = R_GI[:, None] @ R_IC[None]                                       # (K, C, 3, 3)
    p_CinG_kc = p_I[:, None] + np.einsum("kij,cj->kci", R_GI, p_CinI)          # (K, C, 3)
    return R_GC_kc[obs.clone_idx, obs.cam_idx], p_CinG_kc[obs.clone_idx, obs.cam_idx]


def triangulate_features(clones: list[PoseClone], obs: FeatureObs, ext: Extrinsics, params: TriangulationGates
                         ) -> TriangulationResult:
    """Triangulate the features of ``obs`` from the current clone estimates with the gates of ``params``; with the
    camera models (``ext.cameras``) weighted by the pixel noise, the reprojection gate in pixels
    (:func:`noise_jacobians`)."""
    R_GC, p_CinG = camera_poses(clones, ext, obs)
    W = None
    if ext.cameras is not None and params.noise_model == "pixel":
        W = noise_jacobians(ext.cameras, obs.xy, obs.cam_idx, obs.mask, params.focal_px)
    return triangulate(R_GC, p_CinG, obs.xy, obs.mask, min_depth=params.min_depth, max_depth=params.max_depth,
                       min_parallax_rad=params.min_parallax_rad, max_reproj=params.max_reproj, noise_jac=W)


def track_noise_factor(ages: NDArray[np.int64], mask: NDArray[np.bool_], sigma: float, drift: float
                       ) -> Array | None:
    """Lower Cholesky factors ``L (F, M, M)`` of one image axis' measurement covariance of each feature's
    observations, ``σ² δ_ij + drift² min(a_i, a_j)`` (``ages`` in frames; padding slots uncorrelated with unit
    variance), or None when ``drift`` is 0 (the covariance is ``σ² I``)."""
    if drift <= 0.0:
        return None
    a = np.where(mask, ages, 0).astype(float)
    C = drift ** 2 * np.minimum(a[:, :, None], a[:, None, :]) * (mask[:, :, None] & mask[:, None, :])
    M = mask.shape[1]
    C[:, np.arange(M), np.arange(M)] += np.where(mask, sigma ** 2, 1.0)
    return np.linalg.cholesky(C)


def whiten(A: Array, sigma: float, ages: NDArray[np.int64] | None = None, mask: NDArray[np.bool_] | None = None,
           drift: float = 0.0) -> None:
    """In place: ``A (F, M, 2, c)`` (rows: observation slot x image axis) multiplied per axis by ``L⁻¹`` of each
    feature's track covariance (:func:`track_noise_factor`; computed once per distinct pattern of ages), or divided by
    ``sigma`` without drift; the noise becomes white with unit variance."""
    if drift <= 0.0 or ages is None or mask is None:
        A /= sigma
        return
    F, M, _, c = A.shape
    pattern = np.where(mask, ages, -1)
    uniq, inv = np.unique(pattern, axis=0, return_inverse=True)
    L_inv = np.linalg.inv(track_noise_factor(np.maximum(uniq, 0), uniq >= 0, sigma, drift))
    A[:] = (L_inv[inv.reshape(-1)] @ A.reshape(F, M, 2 * c)).reshape(F, M, 2, c)


def _buckets(n_rows: NDArray[np.int64], k: int = 3):
    """Indices of the systems in ``k`` groups of similar size and each group's largest row count (padding rows
    cost time, not accuracy)."""
    order = np.argsort(n_rows, kind="stable")
    for sel in np.array_split(order, min(k, n_rows.size)):
        if sel.size:
            yield sel, int(n_rows[sel].max())


def mahalanobis(H: Array, r: Array, n_rows: NDArray[np.int64]) -> Array:
    """``γ = rᵀ (H Hᵀ + I)⁻¹ r`` of each whitened system ``H (F, n, c)``, ``r (F, n)`` (the first ``n_rows`` rows
    real, the rest zero) over a state with a unit prior (columns in the prior's whitened coordinates: ``H L_P``
    for a state of covariance ``P = L_P L_Pᵀ``)."""
    gamma = np.empty(H.shape[0])
    for sel, nr in _buckets(n_rows):
        Hb, rb = H[sel, :nr], r[sel, :nr]
        S = Hb @ np.swapaxes(Hb, 1, 2)
        S[:, np.arange(nr), np.arange(nr)] += 1.0
        gamma[sel] = np.einsum("fi,fi->f", rb, np.linalg.solve(S, rb[..., None])[..., 0])
    return gamma


def prior_whitened(H: Array, P: Array) -> Array:
    """``H L_P`` for ``H (F, n, c)`` and a covariance ``P = L_P L_Pᵀ`` (one large GEMM instead of F small ones)."""
    return (H.reshape(-1, H.shape[-1]) @ _chol_psd(P)).reshape(H.shape)


def _weight(x: Array, mode: str) -> Array:
    """Robust weight of a measurement whose Mahalanobis distance squared is ``x`` times its gate: 1 inside the
    gate; beyond it ``1/sqrt(x)`` (Huber on the distance: bounded influence) or ``1/x`` (Cauchy's tail: the
    influence falls off)."""
    x = np.maximum(x, 1.0)
    return 1.0 / np.sqrt(x) if mode == "huber" else 1.0 / x


def _chol_psd(P: Array) -> Array:
    """Lower Cholesky factor of a covariance, with a relative jitter if it is only semi-definite."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        d = np.maximum(np.diagonal(P), 0.0)
        return np.linalg.cholesky(P + np.diag(1e-12 * d + 1e-300))


def leave_one_out(H: Array, r: Array, n_rows: NDArray[np.int64], w: Array, which: NDArray[np.int64] | None = None
                  ) -> Array:
    """Leave-one-out Mahalanobis distances of ``F`` independent whitened measurements ``r_f = H_f y + n_f`` (``H (F, n,
    c)``, ``r (F, n)``, unit noise, zero rows as padding) of a state with a unit prior ``y ~ N(0, I)``, weighted by
    ``w``: ``γ_f = e_fᵀ S_f⁻¹ e_f`` with ``e_f`` the residual against the weighted estimate from all the other
    measurements and ``S_f = I + H_f Σ_{-f} H_fᵀ``. Computed from the weighted estimate with all of them (``Σ``,
    residual ``e``): ``γ_f = eᵀ (I − wA)⁻¹ (I + (1 − w)A)⁻¹ e`` with ``A = H_f Σ H_fᵀ`` (Woodbury). Only for the
    measurements ``which`` (default all; ``nan`` for the others)."""
    F, _, c = H.shape
    Hw = (H * np.sqrt(w)[:, None, None]).reshape(-1, c)
    Lc = np.linalg.cholesky(np.eye(c) + Hw.T @ Hw)
    y = cho_solve((Lc, True), np.einsum("fnc,fn->c", H, r * w[:, None]))
    gamma = np.full(F, np.nan)
    which = np.arange(F) if which is None else np.asarray(which, dtype=np.int64)
    for part, nr in _buckets(n_rows[which]):
        sel = which[part]
        X = solve_triangular(Lc, H[sel, :nr].reshape(-1, c).T, lower=True, check_finite=False)
        X = X.T.reshape(sel.size, nr, c)
        A = X @ np.swapaxes(X, 1, 2)                                      # H_f Σ H_fᵀ
        wb = w[sel, None, None]
        M = np.eye(nr) + (1.0 - 2.0 * wb) * A                             # (I − wA)(I + (1 − w)A)
        mid = np.flatnonzero((w[sel] > 0) & (w[sel] < 1))
        if mid.size:
            M[mid] -= (wb[mid] * (1.0 - wb[mid])) * (A[mid] @ A[mid])
        eb = r[sel, :nr] - H[sel, :nr] @ y
        gamma[sel] = np.einsum("fi,fi->f", eb, np.linalg.solve(M, eb[..., None])[..., 0])
    return gamma


#: A measurement whose own whitened residual ``rᵀr`` is below this fraction of the reweighting's gate is "quiet":
#: its weight stays 1 without the leave-one-out test (with ``robust_scale="model"``). It cannot pull the estimate
#: much, and the test, the costly part of the reweighting, is then computed for the few others only.
QUIET_FRACTION = 0.5


def robust_weights(H: Array, r: Array, n_rows: NDArray[np.int64], P: Array | None, gate: Array, mode: str,
                   iterations: int = 3, min_weight: float = 0.1, scale: bool = False) -> tuple[Array, Array]:
    """Iteratively reweighted least squares over ``F`` independent whitened measurements ``r_f = H_f δx + n_f``
    (``H (F, n, c)``, ``r (F, n)``, unit noise, zero rows as padding) of a state ``δx ~ N(0, P)`` (``P`` None: ``H``
    is already in the prior's whitened coordinates, :func:`prior_whitened`): each pass computes every measurement's
    :func:`leave_one_out` distance ``γ_f`` under the current weights and sets ``w_f = weight(γ_f / (s² gate_f))``
    (:func:`_weight`; 0 below ``min_weight``); it stops when the weights settle. ``s² = 1``, or with ``scale`` (and
    at least 10 measurements) the robust scale of the residuals: the median of ``γ_f / median(χ²(dof_f))`` of the
    first pass, within ``[0.05, 1]`` — a noise model more cautious than the data (a pixel σ above the tracks' real
    error) then does not hide outliers, and is never made more lenient. Without ``scale``, quiet measurements
    (:data:`QUIET_FRACTION`) keep weight 1 untested (``γ`` nan). Returns ``w (F,)`` and ``γ (F,)`` of the last
    pass."""
    Ht = H if P is None else prior_whitened(H, P)
    F = H.shape[0]
    w = np.ones(F)
    gamma = np.full(F, np.nan)
    which = None if scale else np.flatnonzero(np.einsum("fn,fn->f", r, r) >= QUIET_FRACTION * gate)
    if which is not None and which.size == 0:
        return w, gamma
    s2 = 1.0
    for it in range(max(iterations, 1)):
        gamma = leave_one_out(Ht, r, n_rows, w, which)
        if scale and it == 0 and F >= 10:
            s2 = float(np.clip(np.median(gamma / chi2_quantile(n_rows, 0.5)), 0.05, 1.0))
        w_new = np.where(np.isnan(gamma), 1.0, _weight(np.nan_to_num(gamma) / (s2 * gate), mode))
        w_new[w_new < min_weight] = 0.0
        settled = np.allclose(w_new, w, rtol=0.0, atol=1e-3)
        w = w_new
        if settled:
            break
    return w, gamma


def _pixel_space(z: Array, jac: list[Array], cc: NDArray[np.int64], mask: NDArray[np.bool_],
                 calib: OnlineCalibration, intr_col: NDArray[np.int64]) -> dict[int, Array]:
    """In place: predicted normalised coordinates ``z`` to pixels and the Jacobians ``jac`` (each ``(..., 2, k)``)
    chained with ``∂uv/∂xy`` of each camera; returns the intrinsic Jacobians of the estimated cameras."""
    H_in: dict[int, Array] = {}
    for c, cam in enumerate(calib.cameras):
        sel = mask & (cc == c)
        if not np.any(sel):
            continue
        zn = z[sel]
        J2 = cam.normalized_to_pixel_jacobian(zn)
        for J in jac:
            J[sel] = J2 @ J[sel]
        if intr_col[c] >= 0:
            H_in[c] = intrinsic_jacobian(cam, zn)
        z[sel] = cam.normalized_to_pixel(zn)
    return H_in


def calib_columns(H_e: Array | None, H_in: dict[int, Array], cc: NDArray[np.int64], mask: NDArray[np.bool_],
                  ext_col: NDArray[np.int64], intr_col: NDArray[np.int64], ncal: int) -> Array:
    """The calibration columns ``(F, M, 2, ncal)`` of each observation: its camera's extrinsic Jacobian ``H_e
    (F, M, 2, 6)`` at ``ext_col[c]`` and intrinsic Jacobian ``H_in[c] (n_c, 2, k)`` (observations of camera ``c``
    in mask order) at ``intr_col[c]`` (−1: not estimated)."""
    out = np.zeros(mask.shape + (2, ncal))
    for c in range(ext_col.size):
        sel = mask & (cc == c)
        if ext_col[c] >= 0 and H_e is not None:
            out[sel, :, ext_col[c]:ext_col[c] + 6] = H_e[sel]
        if c in H_in:
            out[sel, :, intr_col[c]:intr_col[c] + H_in[c].shape[-1]] = H_in[c]
    return out


def assemble(cols: Columns, clones: list[PoseClone], obs: FeatureObs, H_f: Array, H_x: Array, res: Array,
             H_cal: Array | None = None) -> Array:
    """The system ``[H_f | H_x | H_calib | r] (F, M, 2, cols.size + 1)`` of padded per-feature observations: ``H_f
    (F, M, 2, 3)`` in the 3 leading columns, each observation's clone Jacobian ``H_x (F, M, 2, 6)`` in the columns
    of its clone, ``H_cal (F, M, 2, n)`` in the columns after the clones, residuals last; zero in the padding."""
    F, M = obs.mask.shape
    w = obs.mask.astype(float)[..., None, None]
    A = np.zeros((F, M, 2, cols.size + 1))
    A[..., 0:3] = H_f * w
    A[..., -1] = res * w[..., 0]
    Ax = A[..., cols.span(clones)].reshape(F, M, 2, len(clones), 6)           # a view into A
    fi, mi = np.nonzero(obs.mask)
    Ax[fi, mi, :, obs.clone_idx[fi, mi], :] = H_x[fi, mi]
    if H_cal is not None and H_cal.shape[-1]:
        A[..., cols.span(clones).stop:cols.size] = H_cal * w
    return A


def clone_jacobians(clones: list[PoseClone], obs: FeatureObs, p_f: Array, ext: Extrinsics, use_fej: bool,
                    with_extrinsic: bool = False) -> tuple[Array, ...]:
    """Prediction ``z (F, M, 2)`` of the points ``p_f (F, 3)`` in every observation slot and the Jacobians w.r.t.
    the observing clone ``[δθ, δp]`` ``(F, M, 2, 6)`` and the point ``(F, M, 2, 3)`` (at the clones' first
    estimates with ``use_fej``), and with ``with_extrinsic`` w.r.t. the camera's extrinsic ``(F, M, 2, 6)``."""
    ci, cc = obs.clone_idx, obs.cam_idx
    R_GI = np.stack([c.R for c in clones])[ci]
    p_I = np.stack([c.p for c in clones])[ci]
    R_lin = np.stack([c.R_fej for c in clones])[ci] if use_fej else None
    p_lin = np.stack([c.p_fej for c in clones])[ci] if use_fej else None
    out = measurement_jacobians(R_GI, p_I, ext.R_CI[cc], ext.p_IinC[cc], p_f[:, None, :], R_lin, p_lin,
                                with_extrinsic=with_extrinsic)
    z, H_th, H_p, H_f = out[:4]
    return (z, np.concatenate([H_th, H_p], axis=-1), H_f) + tuple(out[4:])


def feature_systems(clones: list[PoseClone], sub: FeatureObs, p_f: Array, ext: Extrinsics, params: MsckfParams,
                    calib: OnlineCalibration | None = None) -> tuple[Array, Columns]:
    """The whitened system ``[H_f | H_x | H_calib | r]`` of every feature of ``sub`` (triangulated at ``p_f (F, 3)``):
    ``A (F, M, 2, cols.size + 1)``, rows per observation slot and image axis (zero in the padding), columns
    ``cols`` over ``[clones, calibration blocks]`` after 3 leading ``H_f`` columns; normalised-plane residuals are
    moved to the pixel domain (:func:`to_pixel_domain`) before the whitening with the pixel noise and drift."""
    cc, mask = sub.cam_idx, sub.mask
    ext_col, intr_col, ncal = calib.columns() if calib is not None else (np.zeros(0, np.int64), None, 0)
    cal_blocks: list[Block] = calib.measurement_blocks() if calib is not None else []
    z, H_x, H_f, *H_e = clone_jacobians(clones, sub, p_f, ext, params.use_fej, with_extrinsic=ncal > 0)
    meas, sigma, drift, H_in = sub.xy, params.sigma_norm, params.drift_norm, {}
    pixels = calib is not None and calib.pixel_measurements     # raw pixel residuals: already in the pixel domain
    if pixels:
        if sub.uv is None:
            raise ConfigError("pixel measurements (backend.calib.intrinsics) need a FeatureDatabase(keep_uv=True)")
        meas, sigma, drift = sub.uv, params.sigma_pixel, params.drift_pixel
        H_in = _pixel_space(z, [H_x, H_f, *H_e], cc, mask, calib, intr_col)
    cols = Columns(list(clones) + cal_blocks, lead=3)
    H_cal = calib_columns(H_e[0] if H_e else None, H_in, cc, mask, ext_col, intr_col, ncal) if ncal else None
    A = assemble(cols, clones, sub, H_f, H_x, meas - z, H_cal)
    if not pixels:
        to_pixel_domain(A, ext, sub.xy, cc, mask, params.focal_px, params.noise_model)
    whiten(A, sigma, sub.ages(), mask, drift)
    return A, cols


def gate_and_weigh(proj: Array, n_rows: NDArray[np.int64], P: Array, chi2_multiplier: float, robust: str = "none",
                   iterations: int = 3, min_weight: float = 0.1, scale: bool = True, threshold: float = 1.0
                   ) -> tuple[Array, Array, Array, Array]:
    """The χ² gate and the robust weights of whitened systems ``proj (F, n, c + 1)`` (``[H | r]``, the first
    ``n_rows`` rows real) over a state of covariance ``P``: returns the prior Mahalanobis distances ``γ``, the
    weights ``w`` (0: rejected; 1 or 0 without ``robust``) and the leave-one-out distances of the systems that
    passed the gate (``nan`` for the others, and without reweighting), and ``tr(H P Hᵀ)`` per system (the state's
    share of the innovations); the reweighting's gate is ``threshold`` times the χ² gate (see
    :func:`robust_weights`)."""
    Ht, r = prior_whitened(proj[..., :-1], P), proj[..., -1]
    gamma = mahalanobis(Ht, r, n_rows)
    gate = chi2_multiplier * chi2_95(n_rows)
    w = (gamma < gate).astype(float)
    loo = np.full(gamma.shape, np.nan)
    acc = np.flatnonzero(w > 0)
    if robust != "none" and acc.size > 1:
        w[acc], loo[acc] = robust_weights(Ht[acc], r[acc], n_rows[acc], None, threshold * gate[acc], robust,
                                          iterations, min_weight, scale)
    return gamma, w, loo, np.einsum("fij,fij->f", Ht, Ht)


def stacked_update(sm: StateManager, blocks: list[Block], proj: Array, w: Array, t_ns: int | None) -> int:
    """One EKF update with the whitened systems ``proj (F, n, c + 1)`` weighted by ``w`` (rows times ``sqrt(w)``,
    unit noise), compressed when taller than wide. Returns the number of rows used."""
    use = w > 0
    Ab = (proj[use] * np.sqrt(w[use])[:, None, None]).reshape(-1, proj.shape[-1])   # padded rows add nothing
    if Ab.shape[0] > Ab.shape[1]:
        Ab = compress(Ab)
    sm.update(blocks, Ab[:, :-1], Ab[:, -1], 1.0, t_ns=t_ns)
    return int(Ab.shape[0])


def msckf_update(sm: StateManager, clones: list[PoseClone], obs: FeatureObs, ext: Extrinsics,
                 params: MsckfParams, t_ns: int | None = None, calib: OnlineCalibration | None = None
                 ) -> tuple[NDArray[np.int64], dict]:
    """Run one MSCKF update with the features in ``obs`` (observed in ``clones``).

    With ``calib`` (online calibration) the Jacobians gain columns for its extrinsic and intrinsic blocks
    and, when it estimates intrinsics, the residuals are raw pixels (``obs.uv``) with ``params.sigma_pixel``.
    Returns a per-feature outcome code (``USED``, ``REJ_TRI``, ``REJ_CHI2``: the χ² gate or the robust
    reweighting) and statistics: counts, stage times, and per feature of ``obs`` ``gamma`` (prior Mahalanobis
    distance, ``nan`` if not triangulated), ``dof``, ``weight`` (0: rejected) and ``gamma_loo`` (leave-one-out
    distance, ``nan`` without reweighting).
    """
    F = len(obs)
    outcome = np.full(F, REJ_TRI, dtype=np.int64)
    stats: dict = {"features": F, "used": 0, "rows": 0}
    tick = _clock
    t0 = tick()
    if F == 0:
        return outcome, stats
    tri = triangulate_features(clones, obs, ext, params)
    good = tri.ok
    stats["t_triangulation"] = tick() - t0
    if not np.any(good):
        return outcome, stats
    sub = obs.subset(good)
    A, cols = feature_systems(clones, sub, tri.p_G[good], ext, params, calib)
    A = A.reshape(len(sub), -1, cols.size + 1)
    t1 = tick()
    stats["t_jacobians"] = t1 - t0 - stats["t_triangulation"]
    nullspace_project(A, 3)
    stats["t_nullspace"] = tick() - t1
    proj = A[:, 3:, 3:]                                                        # (Fg, 2M-3, ncol+1)
    n_rows = 2 * sub.mask.sum(axis=1) - 3
    P_cc = sm.cov(cols.blocks)
    gamma, w, loo, hph = gate_and_weigh(proj, n_rows, P_cc, params.chi2_multiplier, params.robust,
                                   params.robust_iterations, params.robust_min_weight, params.robust_scale == "median",
                                   params.robust_threshold)
    accept = w > 0
    t2 = tick()
    stats["t_chi2"] = t2 - t1 - stats["t_nullspace"]
    outcome[good] = np.where(accept, USED, REJ_CHI2)
    for name, v in (("gamma", gamma), ("dof", n_rows), ("weight", w), ("gamma_loo", loo)):
        full = np.zeros(F, dtype=v.dtype) if name in ("dof", "weight") else np.full(F, np.nan)
        full[good] = v
        stats[name] = full
    # the innovation terms of every triangulated feature, before the gate (whitened: rᵀr, tr(H P Hᵀ), dof) for the
    # noise adaptation (backend/noise.py)
    stats["innovation"] = (np.einsum("fi,fi->f", proj[..., -1], proj[..., -1]), hph, n_rows)
    if not np.any(accept):
        return outcome, stats
    t3 = tick()
    stats["rows"] = stacked_update(sm, cols.blocks, proj, w, t_ns)
    stats["t_ekf"] = tick() - t3
    stats["used"] = int(accept.sum())
    return outcome, stats
