"""Dynamic (in-motion) initialisation: closed-form visual-inertial alignment, then a small batch refinement.

For sequences that start moving, where the static initialiser (:mod:`backend.init`) cannot be used.
Input: the IMU readings and the feature tracks of the first ~1-2 s; output: the full IMU state at the
newest frame, the poses and velocities of every frame of the window (for the estimator's clones), the
triangulated features, a covariance, and quality figures. See ``docs/dynamic_init.md``.

Method (after Dong-Si & Mourikis 2012 and OpenVINS's ``DynamicInitializer``):

1. **Gates.** The window must be long enough (``min_window_s``, ``min_frames``); when the IMU is still
   *and* the rotation-compensated feature parallax is small the answer is ``"static"`` (use
   :func:`backend.init.static_initialize`); too little parallax (standing, pure rotation) gives
   ``"low_parallax"``; a mono rig without accelerometer excitation gives ``"low_excitation"`` (scale is
   unobservable at constant velocity).
2. **Preintegration** (:mod:`backend.preintegration`) between consecutive frames at ``b_g = b_a = 0``:
   relative rotations ``R_{I0 Ik}`` and increments ``Δp_{0k}`` in the first IMU frame ``I0``.
3. **Linear alignment.** Unknowns: first-frame velocity ``v_0``, gravity ``g_0`` (both in ``I0``) and the
   feature positions ``P_f`` (in ``I0``). With ``p_k = v_0 t_k + ½ g_0 t_k² + Δp_{0k}``, every normalised
   observation ``(x, y)`` of feature ``f`` in camera ``c`` at frame ``k`` gives two rows, linear in the
   unknowns:  ``S R_CI R_kᵀ (P_f - v_0 t_k - ½ g_0 t_k² - Δp_{0k}) = S R_CI p_CinI``,  ``S = [[1,0,-x],[0,1,-y]]``.
   Features and velocity are eliminated (Schur complement), leaving a quadratic in ``g_0`` that is minimised
   on the sphere ``|g_0| = 9.81`` exactly (Lagrange multiplier: secular equation solved by Brent's method);
   the rows are reweighted once by the inverse depths of the first solution.
4. **Gravity-aligned frame.** ``R_GI0`` puts ``-g_0`` on +z with **yaw 0 for the first frame** (the first
   IMU x axis projected on the horizontal plane is G's x axis, as in the static initialiser); the first
   IMU frame is at the origin.
5. **Refinement** by Levenberg-Marquardt (analytic sparse Jacobian, Huber weights on the reprojection)
   over all frame poses, velocities, one gyro and one accelerometer bias, and the features, with whitened
   reprojection residuals, preintegration residuals (bias-corrected to first order) and weak bias
   priors. The gauge (first position, first yaw) is held fixed: the first rotation moves only in roll/pitch.
6. **Covariance** ``(JᵀJ)⁻¹`` of the refined problem, mapped to the error states of the estimator
   (``[δθ, δp, δv, δbg, δba]`` with right perturbation for the IMU, ``[δθ, δp]`` per clone) plus a small
   gauge term (global yaw and position, ``gauge_sigma_yaw``, ``gauge_sigma_p``), optionally inflated.
   Observations whose reprojection error exceeds ``outlier_sigmas`` are then dropped (features left with
   fewer than 3 observations too) and the refinement is repeated.
7. **Quality gates**: condition number of the linear system, gravity residual (angle between the free and
   the constrained gravity), convergence of the refinement, reprojection RMS.

Time: tracks are stamped on the camera clock; everything in the result is on the IMU clock
(``t_imu = t_cam + calib.time_offset_s``), as the estimator's states and clones are.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq
from scipy.sparse import csr_matrix

from backend.config import DynamicInitConfig
from backend.init import gravity_aligned_rotation
from backend.preintegration import Preintegrated, preintegrate
from vio.calib import Calibration
from vio.errors import InputError
from vio.geometry import hat, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inv
from vio.imu import G_VEC, GRAVITY
from vio.types import FrameTracks, ImuData

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

#: Reasons for not initialising (``info["reason"]``).
REASONS = ("too_short", "no_imu", "static", "low_parallax", "low_excitation", "few_features",
           "ill_conditioned", "gravity", "linear_alignment", "not_converged", "reprojection", "uncertain")


@dataclass
class WindowFrame:
    """One frame of the window in G: ``t_ns`` (IMU clock), ``t_cam_ns``, ``R_GI``, ``p_IinG``, ``v_IinG``."""

    t_ns: int
    t_cam_ns: int
    R_GI: Array
    p_IinG: Array
    v_IinG: Array


@dataclass
class DynamicInitResult:
    """The initial state at the newest frame of the window (IMU clock ``t_ns``), all in G.

    ``cov`` (15x15) is over ``[δθ, δp, δv, δbg, δba]`` (right perturbation ``R_GI = R̂ Exp(δθ)``, the rest
    additive), the order of :class:`backend.state.ImuState`. ``cov_joint`` is the joint covariance of
    ``[IMU (15), clone of frames[0] (6), ..., clone of frames[-1] (6)]`` (clone error ``[δθ, δp]``); the
    newest clone has the IMU's pose, so its block equals the IMU's ``[δθ, δp]`` block.
    """

    t_ns: int
    t_cam_ns: int
    R_GI: Array
    p_IinG: Array
    v_IinG: Array
    bg: Array
    ba: Array
    cov: Array
    frames: list[WindowFrame]
    feature_ids: NDArray[np.int64]
    features_G: Array
    cov_joint: Array
    quality: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
class _Obs:
    """Observations of the selected features: frame index, camera index, feature index, xy."""

    def __init__(self, k: Array, c: Array, f: Array, xy: Array) -> None:
        self.k, self.c, self.f, self.xy = k, c, f, xy

    def __len__(self) -> int:
        return int(self.k.shape[0])


def _fail(info: dict | None, reason: str, **extra) -> None:
    msg = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in extra.items())
    log.info("dynamic initialisation: not initialised (%s%s)", reason, f"; {msg}" if msg else "")
    if info is not None:
        info.update(extra)
        info["reason"] = reason
    return None


def _select_frames(tracks: list[FrameTracks], offset_ns: int, cfg: DynamicInitConfig) -> list[FrameTracks]:
    t_new = int(tracks[-1].t_ns)
    win = [f for f in tracks if t_new - int(f.t_ns) <= cfg.window_s * 1e9 + 1e6]
    stride = min(cfg.frame_stride, max(1, len(win) // cfg.min_frames))   # slow cameras: fewer skipped frames
    if stride > 1:
        picked = win[::-1][::stride][::-1]
        if picked[0] is not win[0]:
            picked = [win[0]] + picked          # keep the window's full span
        win = picked
    return win


def _gather(frames: list[FrameTracks], cam_ids: list[int], cfg: DynamicInitConfig
            ) -> tuple[NDArray[np.int64], _Obs]:
    ks, cs, fs, xys = [], [], [], []
    for k, fr in enumerate(frames):
        for ci, c in enumerate(cam_ids):
            ct = fr.cameras.get(c)
            if ct is None or len(ct) == 0:
                continue
            ks.append(np.full(len(ct), k))
            cs.append(np.full(len(ct), ci))
            fs.append(np.asarray(ct.ids, dtype=np.int64))
            xys.append(np.asarray(ct.xy, dtype=float).reshape(-1, 2))
    if not ks:
        return np.zeros(0, dtype=np.int64), _Obs(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int),
                                                  np.zeros((0, 2)))
    k = np.concatenate(ks)
    c = np.concatenate(cs)
    fid = np.concatenate(fs)
    xy = np.concatenate(xys)
    ok = np.all(np.isfinite(xy), axis=1)
    k, c, fid, xy = k[ok], c[ok], fid[ok], xy[ok]
    # frames per feature (any camera)
    pairs = np.unique(np.stack([fid, k], 1), axis=0)
    ids, counts = np.unique(pairs[:, 0], return_counts=True)
    good = counts >= cfg.min_track_frames
    ids, counts = ids[good], counts[good]
    order = np.lexsort((ids, -counts))[: cfg.max_features]
    sel = np.sort(ids[order])
    m = np.isin(fid, sel)
    fidx = np.searchsorted(sel, fid[m])
    return sel, _Obs(k[m], c[m], fidx, xy[m])


def _parallax_deg(obs: _Obs, R_0k: Array, R_IC: Array, n_feat: int) -> float:
    """Median over features of the largest rotation-compensated angle between the first-camera rays."""
    m = obs.c == 0
    if not np.any(m):
        m = np.ones(len(obs), dtype=bool)
    k, c, f, xy = obs.k[m], obs.c[m], obs.f[m], obs.xy[m]
    ray = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ray0 = np.einsum("nij,nj->ni", R_0k[k] @ R_IC[c], ray)          # in I0 (rotation only)
    vals = []
    for j in range(n_feat):
        r = ray0[f == j]
        if r.shape[0] < 2:
            continue
        cosang = np.clip(r @ r[0], -1.0, 1.0)
        vals.append(np.degrees(np.arccos(cosang.min())))
    return float(np.median(vals)) if vals else 0.0


def _sphere_min(M: Array, m: Array, radius: float) -> Array:
    """``argmin gᵀ M g - 2 mᵀ g`` subject to ``|g| = radius`` (M symmetric): ``(M - λ I) g = m``, λ < λ_min."""
    lam, Q = np.linalg.eigh(0.5 * (M + M.T))
    mt = Q.T @ m

    def norm_minus(mu: float) -> float:
        return float(np.linalg.norm(mt / (lam - mu))) - radius

    lo = lam[0] - np.linalg.norm(m) / radius - 1e-12
    hi = lam[0] - max(1e-12, 1e-12 * abs(lam[0]))
    if norm_minus(hi) <= 0 or norm_minus(lo) > 0:   # hard case: fall back to the scaled free solution
        try:
            g = np.linalg.solve(M, m)
        except np.linalg.LinAlgError:
            g = Q[:, 0]
        return radius * g / np.linalg.norm(g)
    mu = brentq(norm_minus, lo, hi, xtol=1e-14, maxiter=200)
    return Q @ (mt / (lam - mu))


def _linear_alignment(obs: _Obs, n_feat: int, t: Array, R_0k: Array, dp_0k: Array, R_CI: Array, p_CinI: Array,
                      depth_w: Array | None) -> dict:
    """Build and solve the linear system (module doc, step 3). Unknowns ``[v0 (3), g0 (3), P (3F)]``."""
    n_obs = len(obs)
    Mk = R_CI[obs.c] @ np.swapaxes(R_0k[obs.k], 1, 2)                 # R_CI R_kᵀ (n,3,3)
    S = np.zeros((n_obs, 2, 3))
    S[:, 0, 0] = 1.0
    S[:, 1, 1] = 1.0
    S[:, :, 2] = -obs.xy
    A2 = S @ Mk                                                       # (n,2,3)
    tk = t[obs.k][:, None, None]
    rhs = np.einsum("nij,nj->ni", A2, dp_0k[obs.k]) + np.einsum("nij,nj->ni", S @ R_CI[obs.c], p_CinI[obs.c])
    if depth_w is not None:
        A2 = A2 * depth_w[:, None, None]
        rhs = rhs * depth_w[:, None]
    A_v = -A2 * tk
    A_g = -0.5 * A2 * tk ** 2
    # normal equations, features eliminated per feature (3x3 blocks)
    Avg = np.concatenate([A_v, A_g], axis=2)                          # (n,2,6)
    H_ss = np.einsum("nki,nkj->ij", Avg, Avg)                         # 6x6
    b_s = np.einsum("nki,nk->i", Avg, rhs)
    H_ff = np.zeros((n_feat, 3, 3))
    H_fs = np.zeros((n_feat, 3, 6))
    b_f = np.zeros((n_feat, 3))
    np.add.at(H_ff, obs.f, np.einsum("nki,nkj->nij", A2, A2))
    np.add.at(H_fs, obs.f, np.einsum("nki,nkj->nij", A2, Avg))
    np.add.at(b_f, obs.f, np.einsum("nki,nk->ni", A2, rhs))
    H_ff += np.eye(3) * 1e-12
    Hinv = np.linalg.inv(H_ff)
    Hs_red = H_ss - np.einsum("fki,fkl,flj->ij", H_fs, Hinv, H_fs)
    bs_red = b_s - np.einsum("fki,fkl,fl->i", H_fs, Hinv, b_f)
    # eliminate v0: quadratic in g
    Hvv, Hvg, Hgg = Hs_red[:3, :3], Hs_red[:3, 3:], Hs_red[3:, 3:]
    bv, bg_ = bs_red[:3], bs_red[3:]
    Hvv_inv = np.linalg.inv(Hvv)
    Mg = Hgg - Hvg.T @ Hvv_inv @ Hvg
    mg = bg_ - Hvg.T @ Hvv_inv @ bv
    try:
        g_free = np.linalg.solve(Mg, mg)
    except np.linalg.LinAlgError:
        g_free = np.full(3, np.nan)
    g0 = _sphere_min(Mg, mg, GRAVITY)
    v0 = Hvv_inv @ (bv - Hvg @ g0)
    s = np.concatenate([v0, g0])
    P = np.einsum("fij,fj->fi", Hinv, b_f - np.einsum("fij,j->fi", H_fs, s))
    # condition number of the velocity-gravity system (features eliminated), column-normalised
    d = 1.0 / np.sqrt(np.maximum(np.diagonal(Hs_red), 1e-300))
    ev = np.linalg.eigvalsh(Hs_red * d[:, None] * d[None, :])
    cond = float(ev[-1] / max(ev[0], 1e-300))
    # depths of the observations for reweighting
    pk = v0 * t[obs.k, None] + 0.5 * g0 * t[obs.k, None] ** 2 + dp_0k[obs.k]
    P_I = np.einsum("nji,nj->ni", R_0k[obs.k], P[obs.f] - pk)
    P_C = np.einsum("nij,nj->ni", R_CI[obs.c], P_I - p_CinI[obs.c])
    return {"v0": v0, "g0": g0, "P": P, "g_free": g_free, "cond": cond, "depth": P_C[:, 2]}


# ----------------------------------------------------------------------------------------------
class _State:
    """Values of the refinement problem: per-frame ``R, p, v`` (G), biases, features (G)."""

    def __init__(self, R: Array, p: Array, v: Array, bg: Array, ba: Array, P: Array) -> None:
        self.R, self.p, self.v, self.bg, self.ba, self.P = R, p, v, bg, ba, P


class _Problem:
    """The refinement problem (module doc, step 5) in G with the gauge of the first frame fixed.

    Parameters (error state at the current estimate): frame 0 roll/pitch (2, a left perturbation in G, so
    yaw and position of the first frame stay fixed) | frames 1.. ``[δθ (right), δp]`` | ``δv`` (3K) |
    ``δbg`` | ``δba`` | features ``δP`` (3F). Residual rows: reprojection (2 per observation, whitened by
    ``sigma_xy``), preintegration (9 per consecutive pair, whitened by its covariance), bias priors (6).
    """

    def __init__(self, obs: _Obs, pre: list[Preintegrated], R_CI: Array, p_CinI: Array, sigma_xy: float,
                 cfg: DynamicInitConfig, K: int, F: int) -> None:
        self.obs, self.pre = obs, pre
        self.K, self.F = K, F
        self.R_CI, self.p_CinI = R_CI, p_CinI
        self.sigma_xy = sigma_xy
        self.cfg = cfg
        self.i_rp = np.arange(0, 2)
        self.i_th = 2 + 6 * (np.arange(1, K) - 1)[:, None] + np.arange(3)     # frames 1..K-1
        self.i_p = self.i_th + 3
        o = 2 + 6 * (K - 1)
        self.i_v = o + 3 * np.arange(K)[:, None] + np.arange(3)
        o += 3 * K
        self.i_bg = o + np.arange(3)
        self.i_ba = o + 3 + np.arange(3)
        o += 6
        self.i_P = o + 3 * np.arange(F)[:, None] + np.arange(3)
        self.n = o + 3 * F
        self.n_img = 2 * len(obs)
        self.n_pre = 9 * (K - 1)
        self.m = self.n_img + self.n_pre + 6
        self.T = np.array([q.dt for q in pre])
        self.W = np.linalg.inv(np.linalg.cholesky(np.array([q.cov for q in pre]) + np.eye(9) * 1e-14))
        self.dR = np.array([q.dR for q in pre])
        self.dv = np.array([q.dv for q in pre])
        self.dp = np.array([q.dp for q in pre])
        self.JR = np.array([q.J_R_bg for q in pre])
        self.Jvg = np.array([q.J_v_bg for q in pre])
        self.Jva = np.array([q.J_v_ba for q in pre])
        self.Jpg = np.array([q.J_p_bg for q in pre])
        self.Jpa = np.array([q.J_p_ba for q in pre])
        self.bg_lin = pre[0].bg
        self.ba_lin = pre[0].ba

    # -----------------------------------------------------------------------------------------
    def retract(self, s: _State, x: Array) -> _State:
        R = s.R.copy()
        R[0] = so3_exp(np.array([x[0], x[1], 0.0])) @ s.R[0]
        R[1:] = s.R[1:] @ so3_exp(x[self.i_th])
        p = s.p.copy()
        p[1:] = p[1:] + x[self.i_p]
        return _State(R, p, s.v + x[self.i_v], s.bg + x[self.i_bg], s.ba + x[self.i_ba], s.P + x[self.i_P])

    def _reproj(self, s: _State) -> tuple[Array, Array, Array]:
        o = self.obs
        P_I = np.einsum("nji,nj->ni", s.R[o.k], s.P[o.f] - s.p[o.k])
        P_C = np.einsum("nij,nj->ni", self.R_CI[o.c], P_I - self.p_CinI[o.c])
        z = P_C[:, 2]
        z = np.where(np.abs(z) < 1e-6, 1e-6, z)
        r = ((P_C[:, :2] / z[:, None]) - o.xy) / self.sigma_xy
        return r, P_I, P_C

    def _preint(self, s: _State) -> tuple[Array, ...]:
        dbg = s.bg - self.bg_lin
        dba = s.ba - self.ba_lin
        phi = self.JR @ dbg
        dv = self.dv + self.Jvg @ dbg + self.Jva @ dba
        dp = self.dp + self.Jpg @ dbg + self.Jpa @ dba
        Ri, Rj = s.R[:-1], s.R[1:]
        T = self.T[:, None]
        g = G_VEC
        A = np.swapaxes(self.dR, 1, 2) @ np.swapaxes(Ri, 1, 2) @ Rj          # ΔRᵀ R_iᵀ R_j
        r_th = so3_log(np.swapaxes(so3_exp(phi), 1, 2) @ A)
        dvG = np.einsum("nji,nj->ni", Ri, s.v[1:] - s.v[:-1] - g * T)
        dpG = np.einsum("nji,nj->ni", Ri, s.p[1:] - s.p[:-1] - s.v[:-1] * T - 0.5 * g * T ** 2)
        e = np.concatenate([r_th, dvG - dv, dpG - dp], axis=1)
        return e, r_th, A, phi, dvG, dpG

    def residuals(self, s: _State) -> Array:
        r_img, _, _ = self._reproj(s)
        e = self._preint(s)[0]
        r_pre = np.einsum("nij,nj->ni", self.W, e)
        r_prior = np.concatenate([s.bg / self.cfg.bg_prior_sigma, s.ba / self.cfg.ba_prior_sigma])
        return np.concatenate([r_img.ravel(), r_pre.ravel(), r_prior])

    def _rot_cols(self, k: int) -> NDArray[np.int64]:
        return self.i_rp if k == 0 else self.i_th[k - 1]

    def jacobian(self, s: _State) -> csr_matrix:
        """Analytic Jacobian of :meth:`residuals` wrt the error parameters at ``s`` (sparse)."""
        rows, cols, vals = [], [], []

        def put(r0: Array, c0: Array, B: Array) -> None:
            """Blocks ``B (n, a, b)`` at rows ``r0 (n, a)`` and columns ``c0 (n, b)``."""
            rows.append(np.broadcast_to(r0[:, :, None], B.shape).ravel())
            cols.append(np.broadcast_to(c0[:, None, :], B.shape).ravel())
            vals.append(B.ravel())

        o = self.obs
        _, P_I, P_C = self._reproj(s)
        z = P_C[:, 2]
        z = np.where(np.abs(z) < 1e-6, 1e-6, z)
        n = len(o)
        D = np.zeros((n, 2, 3))
        D[:, 0, 0] = 1.0 / z
        D[:, 1, 1] = 1.0 / z
        D[:, 0, 2] = -P_C[:, 0] / z ** 2
        D[:, 1, 2] = -P_C[:, 1] / z ** 2
        A = (D @ self.R_CI[o.c]) / self.sigma_xy                                 # (n,2,3) d r / d P_I
        RkT = np.swapaxes(s.R[o.k], 1, 2)
        r_rows = 2 * np.arange(n)[:, None] + np.arange(2)
        put(r_rows, self.i_P[o.f], A @ RkT)
        dth = A @ hat(P_I)                                                       # right perturbation
        m0 = o.k == 0
        m1 = ~m0
        if np.any(m1):
            put(r_rows[m1], self.i_th[o.k[m1] - 1], dth[m1])
            put(r_rows[m1], self.i_p[o.k[m1] - 1], -(A @ RkT)[m1])
        if np.any(m0):
            put(r_rows[m0], np.broadcast_to(self.i_rp, (int(m0.sum()), 2)),
                (dth[m0] @ s.R[0].T)[:, :, 0:2])
        # preintegration
        e, r_th, Aq, phi, dvG, dpG = self._preint(s)
        Np = self.K - 1
        Jri = so3_right_jacobian_inv(r_th)
        Ri = s.R[:-1]
        Rj = s.R[1:]
        RiT = np.swapaxes(Ri, 1, 2)
        T = self.T[:, None, None]
        E_thi = np.zeros((Np, 9, 3))
        E_thi[:, 0:3] = -Jri @ np.swapaxes(Rj, 1, 2) @ Ri
        E_thi[:, 3:6] = hat(dvG)
        E_thi[:, 6:9] = hat(dpG)
        E_thj = np.zeros((Np, 9, 3))
        E_thj[:, 0:3] = Jri
        E_pi = np.zeros((Np, 9, 3))
        E_pi[:, 6:9] = -RiT
        E_pj = np.zeros((Np, 9, 3))
        E_pj[:, 6:9] = RiT
        E_vi = np.zeros((Np, 9, 3))
        E_vi[:, 3:6] = -RiT
        E_vi[:, 6:9] = -RiT * T
        E_vj = np.zeros((Np, 9, 3))
        E_vj[:, 3:6] = RiT
        E_bg = np.zeros((Np, 9, 3))
        E_bg[:, 0:3] = -Jri @ np.swapaxes(Aq, 1, 2) @ so3_right_jacobian(-phi) @ self.JR
        E_bg[:, 3:6] = -self.Jvg
        E_bg[:, 6:9] = -self.Jpg
        E_ba = np.zeros((Np, 9, 3))
        E_ba[:, 3:6] = -self.Jva
        E_ba[:, 6:9] = -self.Jpa
        W = self.W
        p_rows = self.n_img + 9 * np.arange(Np)[:, None] + np.arange(9)
        ii = np.arange(Np)
        # frame i rotation: frame 0 is the left roll/pitch perturbation
        Bi = W @ E_thi
        Bj = W @ E_thj
        if Np > 1:
            put(p_rows[1:], self.i_th[ii[1:] - 1], Bi[1:])
            put(p_rows[1:], self.i_p[ii[1:] - 1], (W @ E_pi)[1:])
        put(p_rows[:1], self.i_rp[None, :], (Bi[:1] @ s.R[0].T)[:, :, 0:2])
        put(p_rows, self.i_th[ii], Bj)
        put(p_rows, self.i_p[ii], W @ E_pj)
        put(p_rows, self.i_v[ii], W @ E_vi)
        put(p_rows, self.i_v[ii + 1], W @ E_vj)
        put(p_rows, np.broadcast_to(self.i_bg, (Np, 3)), W @ E_bg)
        put(p_rows, np.broadcast_to(self.i_ba, (Np, 3)), W @ E_ba)
        pr = self.n_img + self.n_pre + np.arange(6)
        rows.append(pr)
        cols.append(np.concatenate([self.i_bg, self.i_ba]))
        vals.append(np.concatenate([np.full(3, 1.0 / self.cfg.bg_prior_sigma),
                                    np.full(3, 1.0 / self.cfg.ba_prior_sigma)]))
        return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(self.m, self.n))

    def robust_weights(self, r: Array) -> Array:
        """Huber weights per row: per observation (2 rows) on the reprojection, 1 elsewhere."""
        w = np.ones(self.m)
        k = self.cfg.huber_sigmas
        nrm = np.linalg.norm(r[:self.n_img].reshape(-1, 2), axis=1)
        wi = np.where(nrm <= k, 1.0, k / np.maximum(nrm, 1e-12))
        w[:self.n_img] = np.repeat(wi, 2)
        return w

    def cost(self, r: Array) -> float:
        k = self.cfg.huber_sigmas
        nrm = np.linalg.norm(r[:self.n_img].reshape(-1, 2), axis=1)
        img = np.where(nrm <= k, 0.5 * nrm ** 2, k * nrm - 0.5 * k * k).sum()
        return float(img + 0.5 * np.sum(r[self.n_img:] ** 2))

    def _normal(self, s: _State, r: Array) -> tuple[Array, Array]:
        J = self.jacobian(s)
        Jw = J.multiply(self.robust_weights(r)[:, None]).tocsr()
        return (J.T @ Jw).toarray(), -(Jw.T @ r)

    def _schur(self, H: Array, b: Array, lam: float) -> tuple[Array, Array]:
        """Solve ``(H + λ diag H) dx = b`` with the features (3x3 blocks) eliminated; also returns the
        Schur complement (the information of the non-feature parameters)."""
        nx = self.n - 3 * self.F
        d = np.diagonal(H) * (1.0 + lam) + 1e-12
        Hx = H[:nx, :nx].copy()
        Hx[np.diag_indices(nx)] = d[:nx]
        Hxf = H[:nx, nx:].reshape(nx, self.F, 3)
        Hff = H[nx:, nx:].reshape(self.F, 3, self.F, 3)[np.arange(self.F), :, np.arange(self.F), :].copy()
        idx = np.arange(3)
        Hff[:, idx, idx] = d[nx:].reshape(self.F, 3)
        Hff_inv = np.linalg.inv(Hff)
        HxfHi = np.matmul(Hxf.transpose(1, 0, 2), Hff_inv).transpose(1, 0, 2)      # (nx, F, 3)
        S = Hx - HxfHi.reshape(nx, -1) @ Hxf.reshape(nx, -1).T
        bf = b[nx:].reshape(self.F, 3)
        bx = b[:nx] - HxfHi.reshape(nx, -1) @ bf.ravel()
        dx = np.linalg.solve(S, bx)
        df = np.einsum("fij,fj->fi", Hff_inv, bf - (dx @ Hxf.reshape(nx, -1)).reshape(self.F, 3))
        return np.concatenate([dx, df.ravel()]), S

    def solve(self, s: _State, max_iter: int) -> tuple[_State, int, bool]:
        """Levenberg-Marquardt with Huber (IRLS) weights and Nielsen's gain-ratio damping update; returns
        the state, the number of iterations (trial steps) and whether it converged.

        Converged: an accepted step decreased the cost by less than ``cfg.converge_abs`` (cost units are
        ½χ², so this is statistically nothing) or by a relative ``1e-6``, or the step became tiny, or no
        step decreases the cost any more (damping beyond ``1e8``). In a mono window with little
        acceleration the scale/tilt direction is nearly flat in the linearisation but curved in the cost;
        the gain-ratio update tracks the damping that the curvature allows instead of bouncing by 10x,
        which took 3-4x more iterations."""
        lam, nu = 1e-4, 2.0
        r = self.residuals(s)
        c = self.cost(r)
        H, b = self._normal(s, r)
        it = 0
        while it < max_iter:
            it += 1
            try:
                dx, _ = self._schur(H, b, lam)
            except np.linalg.LinAlgError:
                lam, nu = lam * nu, nu * 2.0
                continue
            s_new = self.retract(s, dx)
            r_new = self.residuals(s_new)
            c_new = self.cost(r_new)
            pred = float(dx @ b - 0.5 * dx @ H @ dx)            # decrease predicted by the quadratic model
            if np.isfinite(c_new) and c_new < c and pred > 0:
                rho = (c - c_new) / pred
                dec = c - c_new
                s, r, c = s_new, r_new, c_new
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                if dec < self.cfg.converge_abs or dec < 1e-6 * c or np.max(np.abs(dx)) < 1e-9:
                    return s, it, True
                H, b = self._normal(s, r)
            else:
                lam, nu = lam * nu, nu * 2.0
                if lam > 1e8:
                    return s, it, True
        return s, it, False

    def information(self, s: _State, r: Array) -> Array:
        """Marginal information (features eliminated) of the non-feature parameters at ``s``."""
        H, b = self._normal(s, r)
        return self._schur(H, b, 0.0)[1]

    def output_map(self, s: _State) -> tuple[Array, Array]:
        """Linear maps from parameter errors and from the gauge ``[δψ, δt]`` to the output error vector
        ``[IMU newest (15), clone_0 (6), ..., clone_{K-1} (6)]``."""
        K = self.K
        R, p, v = s.R, s.p, s.v
        m = 15 + 6 * K
        Tm = np.zeros((m, self.n - 3 * self.F))
        Ug = np.zeros((m, 4))
        ez = np.array([0.0, 0.0, 1.0])

        def pose_rows(k: int, o: int) -> None:
            if k == 0:   # left roll/pitch δφ_G -> right δθ = R_0ᵀ δφ_G; position fixed (gauge)
                Tm[o:o + 3, self.i_rp] = (R[0].T)[:, 0:2]
            else:
                Tm[o:o + 3, self.i_th[k - 1]] = np.eye(3)
                Tm[o + 3:o + 6, self.i_p[k - 1]] = np.eye(3)
            Ug[o:o + 3, 0] = R[k].T @ ez             # global yaw (left, about G z) seen as a right perturbation
            Ug[o + 3:o + 6, 0] = np.cross(ez, p[k])
            Ug[o + 3:o + 6, 1:4] = np.eye(3)

        kN = K - 1
        pose_rows(kN, 0)
        Tm[6:9, self.i_v[kN]] = np.eye(3)
        Ug[6:9, 0] = np.cross(ez, v[kN])
        Tm[9:12, self.i_bg] = np.eye(3)
        Tm[12:15, self.i_ba] = np.eye(3)
        for k in range(K):
            pose_rows(k, 15 + 6 * k)
        return Tm, Ug


# ----------------------------------------------------------------------------------------------
def dynamic_initialize(imu: ImuData, tracks: list[FrameTracks], calib: Calibration,
                       config: DynamicInitConfig | None = None, info: dict | None = None
                       ) -> DynamicInitResult | None:
    """Initialise from a moving window (module doc); ``None`` when the window is not informative.

    ``tracks``: the frames so far in time order (camera clock; the window is the last ``config.window_s``
    before the newest one); ``imu``: readings covering the window (IMU clock). ``info`` (optional dict) is
    filled with ``reason`` (``"ok"`` or one of :data:`REASONS`) and the figures computed so far; the reason
    is also logged. Raises :class:`InputError` for malformed input (unordered frames).
    """
    cfg = config or DynamicInitConfig()
    cfg.validate()
    t_start = time.perf_counter()
    if info is not None:
        info.clear()
    if not tracks:
        return _fail(info, "too_short", frames=0)
    t_cam = np.array([int(f.t_ns) for f in tracks], dtype=np.int64)
    if np.any(np.diff(t_cam) <= 0):
        bad = int(np.argmax(np.diff(t_cam) <= 0)) + 1
        raise InputError(f"frame timestamps must increase (frame {bad}: {t_cam[bad]} ns after {t_cam[bad - 1]} ns)",
                         field="tracks.t_ns")
    offset_ns = int(round(calib.time_offset_s * 1e9))
    frames = _select_frames(tracks, offset_ns, cfg)
    t_img = np.array([int(f.t_ns) for f in frames], dtype=np.int64) + offset_ns
    span = (t_img[-1] - t_img[0]) * 1e-9
    if span < cfg.min_window_s * 0.999 or len(frames) < cfg.min_frames:
        return _fail(info, "too_short", window_s=float(span), frames=len(frames))
    if len(imu) < 2 or imu.t_ns[0] > t_img[0] or imu.t_ns[-1] < t_img[-1]:
        return _fail(info, "no_imu", window_s=float(span))
    K = len(frames)
    cam_ids = calib.cam_ids if cfg.use_stereo else calib.cam_ids[:1]
    R_IC = np.array([np.asarray(calib.T_IC[c], dtype=float)[:3, :3] for c in cam_ids])
    p_CinI = np.array([np.asarray(calib.T_IC[c], dtype=float)[:3, 3] for c in cam_ids])
    R_CI = np.swapaxes(R_IC, 1, 2)
    focal = float(np.mean([np.mean(np.asarray(calib.cameras[c].intrinsics, dtype=float)[:2]) for c in cam_ids]))
    sigma_xy = cfg.pixel_sigma / focal

    # IMU excitation over the window
    m_imu = (imu.t_ns >= t_img[0]) & (imu.t_ns <= t_img[-1])
    a_w, w_w = imu.accel[m_imu], imu.gyro[m_imu]
    accel_std = float(np.max(np.std(a_w, axis=0)))
    gyro_std = float(np.max(np.std(w_w, axis=0)))
    imu_still = accel_std <= cfg.static_max_accel_std and gyro_std <= cfg.static_max_gyro_std

    # preintegration at zero biases
    zeros = np.zeros(3)
    pre = [preintegrate(imu, int(t_img[k]), int(t_img[k + 1]), zeros, zeros, calib.imu) for k in range(K - 1)]
    R_0k = np.empty((K, 3, 3))
    dv_0k = np.zeros((K, 3))
    dp_0k = np.zeros((K, 3))
    R_0k[0] = np.eye(3)
    t_rel = (t_img - t_img[0]) * 1e-9
    for k, q in enumerate(pre):
        dp_0k[k + 1] = dp_0k[k] + dv_0k[k] * q.dt + R_0k[k] @ q.dp
        dv_0k[k + 1] = dv_0k[k] + R_0k[k] @ q.dv
        R_0k[k + 1] = R_0k[k] @ q.dR

    # excitation: std of the specific force rotated into I0 (gravity is constant there; what varies is the
    # kinematic acceleration, which makes the scale observable)
    t_w = imu.t_ns[m_imu]
    kk = np.clip(np.searchsorted(t_img, t_w, side="right") - 1, 0, K - 1)
    excitation = float(np.max(np.std(np.einsum("nij,nj->ni", R_0k[kk], a_w), axis=0)))
    feat_ids, obs = _gather(frames, cam_ids, cfg)
    n_feat = int(feat_ids.size)
    parallax = _parallax_deg(obs, R_0k, R_IC, n_feat) if n_feat else 0.0
    figures = {"window_s": float(span), "frames": K, "features": n_feat, "observations": len(obs),
               "parallax_deg": parallax, "accel_std": accel_std, "gyro_std": gyro_std,
               "accel_excitation": excitation}
    if imu_still and parallax < cfg.min_parallax_deg:
        return _fail(info, "static", **figures)
    if parallax < cfg.min_parallax_deg:
        return _fail(info, "low_parallax", **figures)
    if len(cam_ids) == 1 and excitation < cfg.min_accel_excitation:
        return _fail(info, "low_excitation", **figures)
    if n_feat < cfg.min_features:
        return _fail(info, "few_features", **figures)

    # linear alignment, reweighted once by the inverse depths
    lin = _linear_alignment(obs, n_feat, t_rel, R_0k, dp_0k, R_CI, p_CinI, None)
    depth = lin["depth"]
    if np.all(np.isfinite(depth)):
        w = 1.0 / np.clip(np.abs(depth), 0.2, 100.0)
        lin = _linear_alignment(obs, n_feat, t_rel, R_0k, dp_0k, R_CI, p_CinI, w)
    g0, v0, P0 = lin["g0"], lin["v0"], lin["P"]
    g_free = lin["g_free"]
    g_res_deg = float(np.degrees(np.arccos(np.clip(g_free @ g0 / (np.linalg.norm(g_free) * GRAVITY), -1, 1)))) \
        if np.all(np.isfinite(g_free)) else 180.0
    figures.update(condition_number=lin["cond"], gravity_residual_deg=g_res_deg,
                   gravity_norm_free=float(np.linalg.norm(g_free)))
    if not np.isfinite(lin["cond"]) or lin["cond"] > cfg.max_condition:
        return _fail(info, "ill_conditioned", **figures)
    if g_res_deg > cfg.max_gravity_residual_deg:
        return _fail(info, "gravity", **figures)

    # into G: yaw 0 for the first frame, first frame at the origin
    R_GI0 = gravity_aligned_rotation(-g0)
    R = R_GI0 @ R_0k
    p = (v0 * t_rel[:, None] + 0.5 * g0 * t_rel[:, None] ** 2 + dp_0k) @ R_GI0.T
    v = (v0 + g0 * t_rel[:, None] + dv_0k) @ R_GI0.T
    P = P0 @ R_GI0.T
    bg = np.zeros(3)
    ba = np.zeros(3)
    prob = _Problem(obs, pre, R_CI, p_CinI, sigma_xy, cfg, K, n_feat)
    state = _State(R, p, v, bg, ba, P)
    n_img = prob.n_img
    r_lin = prob.residuals(state)
    figures["reproj_rms_px_linear"] = float(np.sqrt(np.mean(r_lin[:n_img] ** 2)) * cfg.pixel_sigma)
    if cfg.refine and not figures["reproj_rms_px_linear"] <= cfg.max_reproj_rms_px_linear:
        # a poor closed-form start (short mono window with little acceleration): the refinement can settle
        # in a wrong minimum with a plausible cost (seen: scale -58 %, NEES 330); wait for a longer window
        return _fail(info, "linear_alignment", **figures)
    iters = 0
    n_outliers = 0
    if cfg.refine:
        state, iters, converged = prob.solve(state, cfg.max_iterations)
        if not converged:
            figures["iterations"] = iters
            return _fail(info, "not_converged", **figures)
        # outliers: drop observations beyond outlier_sigmas (and features left with too few), refine again
        err = np.linalg.norm(prob.residuals(state)[:n_img].reshape(-1, 2), axis=1)
        bad = err > cfg.outlier_sigmas
        if np.any(bad):
            n_outliers = int(bad.sum())
            keep = ~bad
            counts = np.bincount(obs.f[keep], minlength=n_feat)
            keep &= counts[obs.f] >= 3
            feat_keep = np.nonzero(counts >= 3)[0]
            if feat_keep.size < cfg.min_features:
                figures["outliers"] = n_outliers
                return _fail(info, "few_features", **figures)
            remap = np.full(n_feat, -1)
            remap[feat_keep] = np.arange(feat_keep.size)
            obs = _Obs(obs.k[keep], obs.c[keep], remap[obs.f[keep]], obs.xy[keep])
            feat_ids = feat_ids[feat_keep]
            n_feat = int(feat_keep.size)
            state = _State(state.R, state.p, state.v, state.bg, state.ba, state.P[feat_keep])
            prob = _Problem(obs, pre, R_CI, p_CinI, sigma_xy, cfg, K, n_feat)
            n_img = prob.n_img
            state, it2, converged = prob.solve(state, cfg.max_iterations)
            iters += it2
            if not converged:
                figures.update(iterations=iters, outliers=n_outliers)
                return _fail(info, "not_converged", **figures)
        # back to the gauge "first frame yaw 0" (the refinement moves the first frame in roll/pitch about G's
        # axes, which changes its heading slightly); residuals are invariant to a rotation about G z
        x_G = state.R[0] @ np.array([1.0, 0.0, 0.0])
        Rz = so3_exp(np.array([0.0, 0.0, -np.arctan2(x_G[1], x_G[0])]))
        state = _State(Rz @ state.R, state.p @ Rz.T, state.v @ Rz.T, state.bg, state.ba, state.P @ Rz.T)
    r = prob.residuals(state)
    Hm = prob.information(state, r)
    R, p, v, bg, ba, P = state.R, state.p, state.v, state.bg, state.ba, state.P
    rms_px = float(np.sqrt(np.mean(r[:n_img] ** 2)) * cfg.pixel_sigma)
    figures.update(reproj_rms_px=rms_px, iterations=iters, outliers=n_outliers, features=n_feat,
                   observations=len(obs))
    if not np.isfinite(rms_px) or rms_px > cfg.max_reproj_rms_px:
        return _fail(info, "reprojection", **figures)

    # covariance
    try:
        L = np.linalg.cholesky(Hm + np.eye(Hm.shape[0]) * 1e-12 * np.mean(np.diagonal(Hm)))
        Linv = np.linalg.inv(L)
        Cx = Linv.T @ Linv
    except np.linalg.LinAlgError:
        return _fail(info, "ill_conditioned", **figures)
    Tm, Ug = prob.output_map(state)
    Sg = np.diag([cfg.gauge_sigma_yaw ** 2] + [cfg.gauge_sigma_p ** 2] * 3)
    C = cfg.cov_inflation * (Tm @ Cx @ Tm.T) + Ug @ Sg @ Ug.T
    # floors on the bias variances (the window says little about slow bias drift)
    for sl, s in ((slice(9, 12), cfg.min_sigma_bias[0]), (slice(12, 15), cfg.min_sigma_bias[1])):
        d = np.diagonal(C)[sl]
        C[sl, sl] += np.diag(np.maximum(s ** 2 - d, 0.0))
    C = 0.5 * (C + C.T)
    sigma_v = float(np.sqrt(max(np.linalg.eigvalsh(C[6:9, 6:9])[-1], 0.0)))
    figures["sigma_v"] = sigma_v
    full = span >= cfg.window_s * 0.999
    if sigma_v > (cfg.max_sigma_v_full if full else cfg.max_sigma_v):
        # consistent but too uncertain to start a filter (mono, gentle accelerations: the scale, hence the
        # velocity, is still poorly determined): a longer window will do better, so wait while it grows; a
        # velocity error of ~0.1 m/s at the start costs the estimator 1.5-2.5x the ATE of an exact start
        return _fail(info, "uncertain", **figures)
    g_dir_I0 = R[0].T @ G_VEC
    figures["gravity_refine_change_deg"] = float(np.degrees(np.arccos(np.clip(
        g_dir_I0 @ g0 / GRAVITY ** 2, -1.0, 1.0))))
    figures["time_s"] = time.perf_counter() - t_start
    figures["reason"] = "ok"
    if info is not None:
        info.update(figures)
    win = [WindowFrame(int(t_img[k]), int(t_img[k] - offset_ns), R[k], p[k], v[k]) for k in range(K)]
    log.info("dynamic initialisation at t=%.3f s: %d frames, %d features, |v|=%.2f m/s, reprojection %.2f px, "
             "%.3f s", t_img[-1] * 1e-9, K, n_feat, np.linalg.norm(v[-1]), rms_px, figures["time_s"])
    return DynamicInitResult(int(t_img[-1]), int(t_img[-1] - offset_ns), R[-1].copy(), p[-1].copy(), v[-1].copy(),
                             bg, ba, C[:15, :15].copy(), win, feat_ids, P, C, figures)


def build_state(result: DynamicInitResult, max_clones: int | None = None):
    """A :class:`backend.state.StateManager` holding the result's IMU state and the clones of its window.

    Keeps the newest ``max_clones`` frames (all by default; the newest one is the IMU pose itself), with
    their joint covariance (dropping older clones is exact marginalisation of a Gaussian). Clones are added
    oldest first, so ``sm.clones`` is in time order and keyed by the IMU-clock ``t_ns``.
    """
    from backend.state import Columns, ImuState, PoseClone, StateManager

    K = len(result.frames)
    keep = list(range(K)) if max_clones is None else list(range(max(0, K - max_clones), K))
    imu = ImuState(result.t_ns, result.R_GI, result.p_IinG, result.v_IinG, result.bg, result.ba)
    clones = [PoseClone(f.t_ns, f.R_GI, f.p_IinG, f.R_GI, f.p_IinG) for f in result.frames]
    cols = Columns([imu, *clones])           # the layout of result.cov_joint
    kept = [imu] + [clones[k] for k in keep]
    idx = np.concatenate([np.arange(cols[b].start, cols[b].stop) for b in kept])
    return StateManager.from_joint(imu, kept[1:], result.cov_joint[np.ix_(idx, idx)])
