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
5. **Refinement** with :func:`scipy.optimize.least_squares` (sparse finite-difference Jacobian, Huber
   loss) over all frame poses, velocities, one gyro and one accelerometer bias, and the features, with
   whitened reprojection residuals, preintegration residuals (bias-corrected to first order) and weak bias
   priors. The gauge (first position, first yaw) is held fixed: the first rotation moves only in roll/pitch.
6. **Covariance** ``(JᵀJ)⁻¹`` of the refined problem, mapped to the error states of the estimator
   (``[δθ, δp, δv, δbg, δba]`` with right perturbation for the IMU, ``[δθ, δp]`` per clone) plus a small
   gauge term (global yaw and position, ``gauge_sigma_yaw``, ``gauge_sigma_p``), optionally inflated.
7. **Quality gates**: reprojection RMS, condition number of the linear system, gravity residual.

Time: tracks are stamped on the camera clock; everything in the result is on the IMU clock
(``t_imu = t_cam + calib.time_offset_s``), as the estimator's states and clones are.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq, least_squares
from scipy.sparse import lil_matrix

from backend.init import gravity_aligned_rotation
from backend.preintegration import Preintegrated, preintegrate
from vio.calib import Calibration
from vio.errors import ConfigError, InputError
from vio.geometry import so3_exp, so3_log
from vio.imu import G_VEC, GRAVITY
from vio.types import FrameTracks, ImuData

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

#: Reasons for not initialising (``info["reason"]``).
REASONS = ("too_short", "no_imu", "static", "low_parallax", "low_excitation", "few_features",
           "ill_conditioned", "gravity", "reprojection", "failed")


@dataclass(frozen=True)
class DynamicInitConfig:
    """Settings of :func:`dynamic_initialize` (all times in seconds)."""

    window_s: float = 1.5                 # use the frames of the last window_s before the newest frame
    min_window_s: float = 0.75            # shorter windows are "too_short"
    min_frames: int = 8
    frame_stride: int = 1                 # use every n-th frame of the window (the newest always)
    use_stereo: bool = True               # also use the other cameras' observations (shared ids)
    min_track_frames: int = 4             # frames a feature must be seen in (any camera)
    max_features: int = 80                # longest tracks first
    min_features: int = 15
    pixel_sigma: float = 1.0              # measurement std [px]
    min_parallax_deg: float = 2.0         # median rotation-compensated parallax of the features
    static_max_accel_std: float = 0.15    # m/s² per axis: IMU "still" (as the static initialiser)
    static_max_gyro_std: float = 0.02     # rad/s per axis
    min_accel_excitation: float = 0.1     # m/s²: std of |a_m| over the window, mono rigs only
    max_condition: float = 1e9            # of the column-normalised linear system
    max_gravity_residual_deg: float = 10.0  # angle between unconstrained and |g|-constrained gravity
    max_reproj_rms_px: float = 3.0        # after refinement
    refine: bool = True
    max_nfev: int = 30
    huber_sigmas: float = 3.0             # Huber threshold in whitened units
    bg_prior_sigma: float = 0.05          # rad/s (weak prior towards 0)
    ba_prior_sigma: float = 0.3           # m/s² (weak prior towards 0)
    cov_inflation: float = 1.0            # multiplies the covariance
    gauge_sigma_yaw: float = 1e-4         # rad: global yaw uncertainty added (unobservable)
    gauge_sigma_p: float = 1e-4           # m: global position uncertainty added (unobservable)
    min_sigma_bias: tuple[float, float] = (1e-4, 1e-3)  # floor of the bias std (bg rad/s, ba m/s²)

    def validate(self) -> None:
        if self.window_s <= 0 or self.min_window_s <= 0 or self.min_window_s > self.window_s:
            raise ConfigError("dynamic init: need 0 < min_window_s <= window_s")
        if self.min_frames < 3 or self.frame_stride < 1 or self.min_track_frames < 2:
            raise ConfigError("dynamic init: min_frames >= 3, frame_stride >= 1, min_track_frames >= 2")
        if self.pixel_sigma <= 0 or self.cov_inflation <= 0 or self.max_features < 1:
            raise ConfigError("dynamic init: pixel_sigma, cov_inflation and max_features must be positive")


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
    if cfg.frame_stride > 1:
        win = win[::-1][::cfg.frame_stride][::-1]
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
    # condition number of the column-normalised full normal matrix (features, velocity, gravity)
    n = 6 + 3 * n_feat
    H = np.zeros((n, n))
    H[:6, :6] = H_ss
    for j in range(n_feat):
        sl = slice(6 + 3 * j, 9 + 3 * j)
        H[sl, sl] = H_ff[j]
        H[sl, :6] = H_fs[j]
        H[:6, sl] = H_fs[j].T
    d = 1.0 / np.sqrt(np.maximum(np.diagonal(H), 1e-300))
    ev = np.linalg.eigvalsh(H * d[:, None] * d[None, :])
    cond = float(ev[-1] / max(ev[0], 1e-300))
    # depths of the observations for reweighting
    pk = v0 * t[obs.k, None] + 0.5 * g0 * t[obs.k, None] ** 2 + dp_0k[obs.k]
    P_I = np.einsum("nji,nj->ni", R_0k[obs.k], P[obs.f] - pk)
    P_C = np.einsum("nij,nj->ni", R_CI[obs.c], P_I - p_CinI[obs.c])
    return {"v0": v0, "g0": g0, "P": P, "g_free": g_free, "cond": cond, "depth": P_C[:, 2]}


# ----------------------------------------------------------------------------------------------
class _Problem:
    """The refinement problem (module doc, step 5) in G with the gauge of the first frame fixed."""

    def __init__(self, obs: _Obs, pre: list[Preintegrated], R: Array, p: Array, v: Array, bg: Array, ba: Array,
                 P: Array, R_CI: Array, p_CinI: Array, sigma_xy: float, cfg: DynamicInitConfig) -> None:
        self.obs, self.pre = obs, pre
        self.K = R.shape[0]
        self.F = P.shape[0]
        self.R0, self.p0, self.v0, self.bg0, self.ba0, self.P0 = R, p, v, bg, ba, P
        self.R_CI, self.p_CinI = R_CI, p_CinI
        self.sigma_xy = sigma_xy
        self.cfg = cfg
        K, F = self.K, self.F
        # parameter layout: frame 0 roll/pitch (2, left in G) | frames 1.. [θ (right), p] | v (3K) | bg | ba | P
        self.i_rp = np.arange(0, 2)
        self.i_th = 2 + 6 * (np.arange(1, K) - 1)[:, None] + np.arange(3)
        self.i_p = self.i_th + 3
        o = 2 + 6 * (K - 1)
        self.i_v = o + 3 * np.arange(K)[:, None] + np.arange(3)
        o += 3 * K
        self.i_bg = o + np.arange(3)
        self.i_ba = o + 3 + np.arange(3)
        o += 6
        self.i_P = o + 3 * np.arange(F)[:, None] + np.arange(3)
        self.n = o + 3 * F
        self.T = np.array([q.dt for q in pre])
        W = []
        for q in pre:
            C = q.cov + np.eye(9) * 1e-12
            W.append(np.linalg.inv(np.linalg.cholesky(C)))
        self.W = np.array(W)                                          # whitening L⁻¹ (K-1, 9, 9)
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

    def unpack(self, x: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
        K = self.K
        R = np.empty((K, 3, 3))
        R[0] = so3_exp(np.array([x[0], x[1], 0.0])) @ self.R0[0]
        R[1:] = self.R0[1:] @ so3_exp(x[self.i_th])
        p = self.p0.copy()
        p[1:] = p[1:] + x[self.i_p]
        v = self.v0 + x[self.i_v]
        bg = self.bg0 + x[self.i_bg]
        ba = self.ba0 + x[self.i_ba]
        P = self.P0 + x[self.i_P]
        return R, p, v, bg, ba, P

    def residuals(self, x: Array) -> Array:
        R, p, v, bg, ba, P = self.unpack(x)
        o = self.obs
        # reprojection
        P_I = np.einsum("nji,nj->ni", R[o.k], P[o.f] - p[o.k])
        P_C = np.einsum("nij,nj->ni", self.R_CI[o.c], P_I - self.p_CinI[o.c])
        z = P_C[:, 2]
        z = np.where(np.abs(z) < 1e-6, 1e-6, z)
        r_img = ((P_C[:, :2] / z[:, None]) - o.xy) / self.sigma_xy
        # preintegration between consecutive frames
        dbg = bg - self.bg_lin
        dba = ba - self.ba_lin
        dR = self.dR @ so3_exp(self.JR @ dbg)
        dv = self.dv + self.Jvg @ dbg + self.Jva @ dba
        dp = self.dp + self.Jpg @ dbg + self.Jpa @ dba
        Ri, Rj = R[:-1], R[1:]
        T = self.T[:, None]
        g = G_VEC
        r_th = so3_log(np.swapaxes(dR, 1, 2) @ np.swapaxes(Ri, 1, 2) @ Rj)
        r_v = np.einsum("nji,nj->ni", Ri, v[1:] - v[:-1] - g * T) - dv
        r_p = np.einsum("nji,nj->ni", Ri, p[1:] - p[:-1] - v[:-1] * T - 0.5 * g * T ** 2) - dp
        r_pre = np.einsum("nij,nj->ni", self.W, np.concatenate([r_th, r_v, r_p], axis=1))
        r_prior = np.concatenate([bg / self.cfg.bg_prior_sigma, ba / self.cfg.ba_prior_sigma])
        return np.concatenate([r_img.ravel(), r_pre.ravel(), r_prior])

    def sparsity(self) -> lil_matrix:
        o = self.obs
        n_img = 2 * len(o)
        n_pre = 9 * (self.K - 1)
        S = lil_matrix((n_img + n_pre + 6, self.n), dtype=int)

        def pose_cols(k: int) -> list[int]:
            return list(self.i_rp) if k == 0 else list(self.i_th[k - 1]) + list(self.i_p[k - 1])

        for r in range(len(o)):
            cols = pose_cols(int(o.k[r])) + list(self.i_P[o.f[r]])
            for rr in (2 * r, 2 * r + 1):
                S[rr, cols] = 1
        common = list(self.i_bg) + list(self.i_ba)
        for i in range(self.K - 1):
            cols = pose_cols(i) + pose_cols(i + 1) + list(self.i_v[i]) + list(self.i_v[i + 1]) + common
            for rr in range(n_img + 9 * i, n_img + 9 * i + 9):
                S[rr, cols] = 1
        for j in range(6):
            S[n_img + n_pre + j, common[j]] = 1
        return S

    def output_map(self, R: Array, p: Array, v: Array, P: Array) -> tuple[Array, Array]:
        """Linear maps from parameter errors and from the gauge ``[δψ, δt]`` to the output error vector
        ``[IMU newest (15), clone_0 (6), ..., clone_{K-1} (6)]``."""
        K = self.K
        m = 15 + 6 * K
        Tm = np.zeros((m, self.n))
        Ug = np.zeros((m, 4))
        ez = np.array([0.0, 0.0, 1.0])

        def rot_rows(k: int, rows: slice) -> None:
            if k == 0:   # left roll/pitch δφ_G -> right δθ = R_0ᵀ δφ_G
                Tm[rows, self.i_rp] = (R[0].T)[:, 0:2]
            else:
                Tm[rows, self.i_th[k - 1]] = np.eye(3)

        def pos_rows(k: int, rows: slice) -> None:
            if k > 0:
                Tm[rows, self.i_p[k - 1]] = np.eye(3)

        kN = K - 1
        rot_rows(kN, slice(0, 3))
        pos_rows(kN, slice(3, 6))
        Tm[6:9, self.i_v[kN]] = np.eye(3)
        Tm[9:12, self.i_bg] = np.eye(3)
        Tm[12:15, self.i_ba] = np.eye(3)
        # gauge: global yaw ψ about G z (left) and translation t
        Ug[0:3, 0] = R[kN].T @ ez
        Ug[3:6, 0] = np.cross(ez, p[kN])
        Ug[3:6, 1:4] = np.eye(3)
        Ug[6:9, 0] = np.cross(ez, v[kN])
        for k in range(K):
            o = 15 + 6 * k
            rot_rows(k, slice(o, o + 3))
            pos_rows(k, slice(o + 3, o + 6))
            Ug[o:o + 3, 0] = R[k].T @ ez
            Ug[o + 3:o + 6, 0] = np.cross(ez, p[k])
            Ug[o + 3:o + 6, 1:4] = np.eye(3)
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
    excitation = float(np.std(np.linalg.norm(a_w, axis=1)))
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
    prob = _Problem(obs, pre, R, p, v, bg, ba, P, R_CI, p_CinI, sigma_xy, cfg)
    x = np.zeros(prob.n)
    r_lin = prob.residuals(x)
    n_img = 2 * len(obs)
    figures["reproj_rms_px_linear"] = float(np.sqrt(np.mean(r_lin[:n_img] ** 2)) * cfg.pixel_sigma)
    nfev = 0
    if cfg.refine:
        sol = least_squares(prob.residuals, x, jac_sparsity=prob.sparsity(), method="trf", loss="huber",
                            f_scale=cfg.huber_sigmas, x_scale="jac", max_nfev=cfg.max_nfev, tr_solver="lsmr")
        x = sol.x
        J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
        nfev = int(sol.nfev)
    else:
        from scipy.optimize._numdiff import approx_derivative
        J = approx_derivative(prob.residuals, x, sparsity=prob.sparsity()).toarray()
    R, p, v, bg, ba, P = prob.unpack(x)
    r = prob.residuals(x)
    rms_px = float(np.sqrt(np.mean(r[:n_img] ** 2)) * cfg.pixel_sigma)
    figures.update(reproj_rms_px=rms_px, nfev=nfev)
    if not np.isfinite(rms_px) or rms_px > cfg.max_reproj_rms_px:
        return _fail(info, "reprojection", **figures)

    # covariance
    Hm = J.T @ J
    try:
        L = np.linalg.cholesky(Hm + np.eye(prob.n) * 1e-9 * np.mean(np.diagonal(Hm)))
        Linv = np.linalg.inv(L)
        Cx = Linv.T @ Linv
    except np.linalg.LinAlgError:
        return _fail(info, "ill_conditioned", **figures)
    Tm, Ug = prob.output_map(R, p, v, P)
    Sg = np.diag([cfg.gauge_sigma_yaw ** 2] + [cfg.gauge_sigma_p ** 2] * 3)
    C = cfg.cov_inflation * (Tm @ Cx @ Tm.T) + Ug @ Sg @ Ug.T
    # floors on the bias variances (the window says little about slow bias drift)
    for sl, s in ((slice(9, 12), cfg.min_sigma_bias[0]), (slice(12, 15), cfg.min_sigma_bias[1])):
        d = np.diagonal(C)[sl]
        C[sl, sl] += np.diag(np.maximum(s ** 2 - d, 0.0))
    C = 0.5 * (C + C.T)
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
    from backend.state import ImuState, PoseClone, StateManager

    K = len(result.frames)
    keep = list(range(K)) if max_clones is None else list(range(max(0, K - max_clones), K))
    imu = ImuState(result.t_ns, result.R_GI, result.p_IinG, result.v_IinG, result.bg, result.ba)
    C = result.cov_joint
    sm = StateManager(imu, C[:15, :15].copy())
    idx_prev = [np.arange(15)]
    for k in keep:
        f = result.frames[k]
        c = PoseClone(f.t_ns, f.R_GI, f.p_IinG, f.R_GI, f.p_IinG)
        ik = 15 + 6 * k + np.arange(6)
        prev = np.concatenate(idx_prev)
        sm.add_block(c, C[np.ix_(ik, ik)].copy(), C[np.ix_(prev, ik)].copy())
        sm.clones[int(f.t_ns)] = c
        idx_prev.append(ik)
    return sm
