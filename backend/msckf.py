"""The MSCKF update (Mourikis & Roumeliotis 2007; OpenVINS's ``UpdaterMSCKF``), vectorised over features.

For each feature with observations ``z_ij`` (undistorted normalised coordinates) in clones ``i`` and
cameras ``j``:

* triangulate ``p_f`` from the current clone estimates (:mod:`backend.triangulation`);
* residual ``r = z - π(R_CI R_GIᵀ (p_f - p_IinG) + p_IinC)``;
* Jacobians ``H_x`` (w.r.t. each clone's ``[δθ, δp]``) and ``H_f`` (w.r.t. ``p_f``) evaluated at the
  clones' first estimates (FEJ), so that ``H [N_pos, N_yaw] = 0``;
* left null-space projection ``r_o = Nᵀ r``, ``H_o = Nᵀ H_x`` with ``N`` the last columns of the full QR of
  ``H_f`` — removes the feature from the problem;
* Mahalanobis test ``r_oᵀ (H_o P H_oᵀ + σ² I)⁻¹ r_o < k χ²_{0.95}(2n - 3)``;
* the accepted systems are stacked, compressed (QR-equivalent, :func:`compress`) when taller than the state
  they touch, and handed to
  :meth:`backend.state.StateManager.update` with the clone blocks.

Stereo observations (same feature id in two cameras) are just more rows of the same feature.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpstrf

from backend.calibration import OnlineCalibration, intrinsic_jacobian
from backend.config import MsckfConfig
from backend.features import FeatureObs
from backend.state import Columns, PoseClone, StateManager
from backend.triangulation import triangulate
from vio.geometry import hat
from vio.stats import chi2

Array = NDArray[np.float64]

#: Per-feature outcome codes.
USED, REJ_TRI, REJ_CHI2 = 0, 1, 2
_clock = time.perf_counter  # stage timer (benchmarks may swap in time.process_time)


@lru_cache(maxsize=1)
def _chi2_table(max_dof: int = 1000, p: float = 0.95) -> Array:
    return chi2.ppf(p, np.arange(max_dof + 1)).astype(float)


def chi2_95(dof: NDArray[np.int64]) -> Array:
    """95 % quantile of χ²(dof), from a cached table."""
    table = _chi2_table()
    dof = np.asarray(dof)
    out = np.empty(dof.shape)
    small = dof < table.shape[0]
    out[small] = table[dof[small]]
    if np.any(~small):
        out[~small] = chi2.ppf(0.95, dof[~small])
    return out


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

    @classmethod
    def from_config(cls, c: MsckfConfig, focal_px: float, use_fej: bool = True) -> MsckfParams:
        """Pixels converted with the mean focal length ``focal_px``, degrees to radians."""
        return cls(sigma_norm=c.pixel_noise / focal_px, chi2_multiplier=c.chi2_multiplier, min_depth=c.min_depth,
                   max_depth=c.max_depth, min_parallax_rad=float(np.deg2rad(c.min_parallax_deg)),
                   max_reproj=c.max_reproj_px / focal_px, use_fej=use_fej, sigma_pixel=c.pixel_noise)


@dataclass
class Extrinsics:
    """Per-camera ``R_CI (C,3,3)`` and ``p_IinC (C,3)`` (the inverse of ``T_IC``)."""

    R_CI: Array
    p_IinC: Array

    @classmethod
    def from_T_IC(cls, T_IC: list[Array]) -> Extrinsics:
        R_CI = np.stack([T[:3, :3].T for T in T_IC])
        p_IinC = np.stack([-T[:3, :3].T @ T[:3, 3] for T in T_IC])
        return cls(R_CI, p_IinC)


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


def msckf_update(sm: StateManager, clones: list[PoseClone], obs: FeatureObs, ext: Extrinsics,
                 params: MsckfParams, t_ns: int | None = None, calib: OnlineCalibration | None = None
                 ) -> tuple[NDArray[np.int64], dict]:
    """Run one MSCKF update with the features in ``obs`` (observed in ``clones``).

    With ``calib`` (online calibration) the Jacobians gain columns for its extrinsic and intrinsic blocks
    and, when it estimates intrinsics, the residuals are raw pixels (``obs.uv``) with ``params.sigma_pixel``.
    Returns a per-feature outcome code (``USED``, ``REJ_TRI``, ``REJ_CHI2``) and statistics.
    """
    F = len(obs)
    outcome = np.full(F, REJ_TRI, dtype=np.int64)
    stats = {"features": F, "used": 0, "rows": 0}
    tick = _clock
    t0 = tick()
    if F == 0:
        return outcome, stats
    K = len(clones)
    R_GI = np.stack([c.R for c in clones])
    p_I = np.stack([c.p for c in clones])
    ci, cc, mask = obs.clone_idx, obs.cam_idx, obs.mask
    R_IC = np.swapaxes(ext.R_CI, -1, -2)
    p_CinI = -np.einsum("cij,cj->ci", R_IC, ext.p_IinC)
    # camera poses per (clone, camera), then gathered per observation
    R_GC_kc = R_GI[:, None] @ R_IC[None]                                       # (K, C, 3, 3)
    p_CinG_kc = p_I[:, None] + np.einsum("kij,cj->kci", R_GI, p_CinI)          # (K, C, 3)
    R_GC = R_GC_kc[ci, cc]
    p_CinG = p_CinG_kc[ci, cc]
    tri = triangulate(R_GC, p_CinG, obs.xy, mask, min_depth=params.min_depth, max_depth=params.max_depth,
                      min_parallax_rad=params.min_parallax_rad, max_reproj=params.max_reproj)
    good = tri.ok
    stats["t_triangulation"] = tick() - t0
    if not np.any(good):
        return outcome, stats
    sub = obs.subset(good)
    gidx = np.flatnonzero(good)
    ci, cc, mask, xy = sub.clone_idx, sub.cam_idx, sub.mask, sub.xy
    Fg, M = mask.shape
    p_f = tri.p_G[good][:, None, :]
    if params.use_fej:
        R_lin = np.stack([c.R_fej for c in clones])[ci]
        p_lin = np.stack([c.p_fej for c in clones])[ci]
    else:
        R_lin = p_lin = None
    ncal = 0
    cal_blocks: list = []
    if calib is not None:
        ext_col, intr_col, ncal = calib.columns()
        cal_blocks = calib.measurement_blocks()
    out = measurement_jacobians(R_GI[ci], p_I[ci], ext.R_CI[cc], ext.p_IinC[cc], p_f, R_lin, p_lin,
                                with_extrinsic=ncal > 0)
    z, H_th, H_p, H_f = out[:4]
    meas = xy
    sigma = params.sigma_norm
    H_in: dict[int, Array] = {}
    if calib is not None and calib.pixel_measurements:
        if sub.uv is None:
            raise ValueError("pixel measurements need a FeatureDatabase(keep_uv=True)")
        meas, sigma = sub.uv, params.sigma_pixel
        for c, cam in enumerate(calib.cameras):
            sel = mask & (cc == c)
            if not np.any(sel):
                continue
            zn = z[sel]
            J2 = cam.normalized_to_pixel_jacobian(zn)
            H_th[sel] = J2 @ H_th[sel]
            H_p[sel] = J2 @ H_p[sel]
            H_f[sel] = J2 @ H_f[sel]
            if ncal:
                out[4][sel] = J2 @ out[4][sel]
            if intr_col[c] >= 0:
                H_in[c] = intrinsic_jacobian(cam, zn)
            z[sel] = cam.normalized_to_pixel(zn)
    w = mask.astype(float)
    n_obs = mask.sum(axis=1)
    upd_blocks = list(clones) + cal_blocks
    cols = Columns(upd_blocks, lead=3)
    ncol = cols.state_size
    # one augmented system per feature: [H_f | H_x | H_calib | r], rows = observation slots x 2
    A = np.zeros((Fg, M, 2, cols.size + 1))
    A[..., 0:3] = H_f * w[..., None, None]
    A[..., -1] = (meas - z) * w[..., None]
    Ax = A[..., cols.span(clones)].reshape(Fg, M, 2, K, 6)                    # a view into A
    fi, mi = np.nonzero(mask)
    kk = ci[fi, mi]
    Ax[fi, mi, :, kk, 0:3] = H_th[fi, mi]
    Ax[fi, mi, :, kk, 3:6] = H_p[fi, mi]
    if ncal:
        Ac = A[..., cols.span(cal_blocks)]
        for c in range(ext_col.size):
            sel = mask & (cc == c)
            if ext_col[c] >= 0:
                Ac[sel, :, ext_col[c]:ext_col[c] + 6] = out[4][sel]
            if c in H_in:
                Ac[sel, :, intr_col[c]:intr_col[c] + H_in[c].shape[-1]] = H_in[c]
    A = A.reshape(Fg, 2 * M, -1)
    t1 = tick()
    stats["t_jacobians"] = t1 - t0 - stats["t_triangulation"]
    nullspace_project(A, 3)
    stats["t_nullspace"] = tick() - t1
    proj = A[:, 3:, 3:]                                                        # (Fg, 2M-3, ncol+1)
    n_rows = 2 * n_obs - 3
    # Mahalanobis gating per feature, in buckets of similar size (padding rows cost time, not accuracy)
    sigma2 = sigma ** 2
    P_cc = sm.cov(upd_blocks)
    gamma = np.empty(Fg)
    order = np.argsort(n_rows, kind="stable")
    for sel in np.array_split(order, min(3, Fg)):
        if sel.size == 0:
            continue
        nr = int(n_rows[sel].max())
        Hb = proj[sel, :nr, :-1]
        rb = proj[sel, :nr, -1]
        HP = (Hb.reshape(-1, ncol) @ P_cc).reshape(Hb.shape)         # one large GEMM instead of F small ones
        S = HP @ np.swapaxes(Hb, 1, 2)
        S[:, np.arange(nr), np.arange(nr)] += sigma2
        gamma[sel] = np.einsum("fi,fi->f", rb, np.linalg.solve(S, rb[..., None])[..., 0])
    accept = gamma < params.chi2_multiplier * chi2_95(n_rows)
    t2 = tick()
    stats["t_chi2"] = t2 - t1 - stats["t_nullspace"]
    outcome[gidx] = np.where(accept, USED, REJ_CHI2)
    stats["gamma"] = gamma
    if not np.any(accept):
        return outcome, stats
    Ab = proj[accept].reshape(-1, ncol + 1)           # padded rows are exactly zero and add nothing
    if Ab.shape[0] > Ab.shape[1]:
        Ab = compress(Ab)
    H = Ab[:, :-1]
    res = Ab[:, -1]
    t3 = tick()
    stats["t_compress"] = t3 - t2
    sm.update(upd_blocks, H, res, sigma2, t_ns=t_ns)
    stats["t_ekf"] = tick() - t3
    stats["used"] = int(accept.sum())
    stats["rows"] = int(H.shape[0])
    return outcome, stats
