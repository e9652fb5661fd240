"""Dynamic (in-motion) initialisation: robust closed-form visual-inertial alignment, then a small batch refinement.

For sequences that start moving, where the static initialiser (:mod:`backend.init`) cannot be used.
Input: the IMU readings and the feature tracks of the first ~1-2 s; output: the full IMU state at the
newest frame, the poses and velocities of every keyframe of the window (for the estimator's clones), the
triangulated features, a covariance, and quality figures. See ``docs/dynamic_init.md``.

Method (after Dong-Si & Mourikis 2012, OpenVINS's ``DynamicInitializer`` and the rotation-translation
decoupling of He et al. 2023):

1. **Gates** that cost microseconds: window length, IMU coverage; the image does not move (median
   first-to-last feature displacement below ``static_max_disparity_px``: ``"static"``, the static
   initialiser's case), decided before any preintegration.
2. **Preintegration** (:mod:`backend.preintegration`) between keyframes at ``b_g = b_a = 0``, composed from
   per-frame intervals that are cached across attempts (consecutive windows overlap) and integrated in one
   vectorised batch.
3. **Gyroscope bias** from the images alone: for keyframe pairs the epipolar constraint
   ``tᵀ ((R_CI ΔR(b_g) R_IC f_j) × f_i) = 0`` with the translation direction ``t`` eliminated (smallest
   eigenvector, Kneip & Lynen 2013); Gauss-Newton on ``b_g`` and the directions with Cauchy weights. A real
   MEMS gyro's bias (0.08 rad/s on EuRoC) rotates a 2 s window by 9°: the linear alignment at zero gyro bias
   then misfits by tens of pixels.
4. Gates on the bias-corrected rotation-compensated parallax (``"low_parallax"``), the accelerometer
   excitation of a mono rig (``"low_excitation"``) and the feature count (``"few_features"``).
5. **Linear alignment** with RANSAC over features. Unknowns: first-frame velocity ``v_0``, gravity ``g_0``
   (both in the first IMU frame ``I0``) and the feature positions ``P_f``. With
   ``p_k = v_0 t_k + ½ g_0 t_k² + Δp_{0k}`` every normalised observation ``(x, y)`` of feature ``f`` in camera
   ``c`` at keyframe ``k`` gives two rows, linear in the unknowns:
   ``S R_CI R_kᵀ (P_f - v_0 t_k - ½ g_0 t_k² - Δp_{0k}) = S R_CI p_CinI``,  ``S = [[1,0,-x],[0,1,-y]]``.
   Each feature is eliminated once into a 6x6 normal block over ``(v_0, g_0)``; a hypothesis sums the blocks
   of ``ransac_subset`` random features and minimises the quadratic in ``g_0`` on the sphere ``|g_0| = 9.81``
   (Lagrange multiplier: the secular equation solved by safeguarded Newton); hypotheses are scored by the
   reprojection errors of all observations (truncated at ``ransac_threshold_px``). The best one's inliers are
   refitted (reweighted by the inverse depths) and re-classified once.
6. **Gravity-aligned frame.** ``R_GI0`` puts ``-g_0`` on +z with **yaw 0 for the first frame**; the first
   IMU frame is at the origin.
7. **Refinement** by Levenberg-Marquardt over all keyframe poses, velocities, one gyro and one accelerometer
   bias and the features (eliminated by the Schur complement), with whitened reprojection residuals under a
   robust loss (``robust_loss``), preintegration residuals (bias-corrected to first order) and weak bias
   priors. The normal equations are assembled from per-observation blocks. The gauge (first position, first
   yaw) is fixed: the first rotation moves only in roll/pitch. Observations beyond ``outlier_sigmas`` and
   tracks beyond ``outlier_track_sigmas`` times the window's noise level are dropped and the refinement
   repeated.
8. **Covariance** of the refined problem (features marginalised), mapped to the error states of the
   estimator (``[δθ, δp, δv, δbg, δba]`` with right perturbation for the IMU, ``[δθ, δp]`` per clone, laid
   out by :class:`backend.state.Columns`) plus a small gauge term (global yaw and position).
9. **Quality gates**: condition number and gravity residual of the linear system, the inliers' linear
   reprojection RMS, convergence, final reprojection RMS, velocity uncertainty.

Time: tracks are stamped on the camera clock; everything in the result is on the IMU clock
(``t_imu = t_cam + calib.time_offset_s``), as the estimator's states and clones are.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix

from backend.config import DynamicInitConfig
from backend.init import gravity_aligned_rotation
from backend.preintegration import Preintegrated, imu_interval, preintegrate_batch
from backend.state import Columns, ImuState, PoseClone, StateManager
from vio.calib import Calibration
from vio.errors import InputError
from vio.geometry import hat, rot_z, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inv
from vio.imu import G_VEC, GRAVITY, ImuNoise
from vio.types import FrameTracks, ImuData

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

#: Reasons for not initialising (``info["reason"]``).
REASONS = ("too_short", "no_imu", "static", "low_parallax", "low_excitation", "few_features", "few_inliers",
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
    """Observations of the selected features: keyframe index, camera index, feature index, xy."""

    def __init__(self, k: NDArray[np.int64], c: NDArray[np.int64], f: NDArray[np.int64], xy: Array) -> None:
        self.k, self.c, self.f, self.xy = k, c, f, xy

    def __len__(self) -> int:
        return int(self.k.shape[0])

    def subset(self, keep: NDArray[np.bool_], remap: NDArray[np.int64]) -> _Obs:
        """The observations ``keep``, feature indices renumbered by ``remap`` (old index -> new)."""
        return _Obs(self.k[keep], self.c[keep], remap[self.f[keep]], self.xy[keep])


@dataclass
class _Rig:
    """The cameras used: ``R_IC, R_CI, p_CinI`` stacked per camera index, and ``sigma_xy`` (normalised units)."""

    R_IC: Array
    R_CI: Array
    p_CinI: Array
    focal: float
    sigma_xy: float


def _fail(info: dict | None, reason: str, **extra) -> None:
    msg = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in extra.items())
    log.info("dynamic initialisation: not initialised (%s%s)", reason, f"; {msg}" if msg else "")
    if info is not None:
        info.update(extra)
        info["reason"] = reason
    return None


class _GroupSum:
    """``out[g] = Σ_{i: idx[i] = g} X[i]`` as a sparse product, built once per index (``np.add.at`` is ~10x
    slower); call it on arrays ``X`` with ``len(idx)`` rows."""

    def __init__(self, idx: NDArray[np.int64], n_groups: int) -> None:
        n = idx.shape[0]
        self.n, self.n_groups = n, n_groups
        self.S = csr_matrix((np.ones(n), (idx, np.arange(n))), shape=(n_groups, n))

    def __call__(self, X: Array) -> Array:
        return np.asarray(self.S @ X.reshape(self.n, -1)).reshape((self.n_groups,) + X.shape[1:])


def _rig(calib: Calibration, cfg: DynamicInitConfig) -> tuple[list[int], _Rig]:
    cam_ids = calib.cam_ids if cfg.use_stereo else calib.cam_ids[:1]
    R_IC = np.array([np.asarray(calib.T_IC[c], dtype=float)[:3, :3] for c in cam_ids])
    p_CinI = np.array([np.asarray(calib.T_IC[c], dtype=float)[:3, 3] for c in cam_ids])
    focal = float(np.mean([np.mean(np.asarray(calib.cameras[c].intrinsics, dtype=float)[:2]) for c in cam_ids]))
    return cam_ids, _Rig(R_IC, np.swapaxes(R_IC, 1, 2), p_CinI, focal, cfg.pixel_sigma / focal)


def _select_frames(tracks: list[FrameTracks], cfg: DynamicInitConfig, stereo: bool
                   ) -> tuple[list[FrameTracks], list[int]]:
    """The window (frames of the last ``window_s``) and the indices of its keyframes in it."""
    t_new = int(tracks[-1].t_ns)
    win = [f for f in tracks if t_new - int(f.t_ns) <= cfg.window_s * 1e9 + 1e6]
    stride = min(cfg.frame_stride, max(1, len(win) // cfg.min_frames))   # slow cameras: fewer skipped frames
    if stereo:                                                            # long windows: bounded cost
        stride = max(stride, int(np.ceil((len(win) - 1) / max(cfg.max_keyframes_stereo - 1, 1))))
    key = list(range(len(win) - 1, -1, -stride))[::-1]
    if key[0] != 0:
        key = [0] + key                         # keep the window's full span
    return win, key


def _gather(frames: list[FrameTracks], cam_ids: list[int], cfg: DynamicInitConfig
            ) -> tuple[NDArray[np.int64], _Obs]:
    """Observations of the features seen in at least ``min_track_frames`` keyframes (longest tracks first,
    at most ``max_features``)."""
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
        z = np.zeros(0, dtype=np.int64)
        return z, _Obs(z, z, z, np.zeros((0, 2)))
    k, c, fid, xy = np.concatenate(ks), np.concatenate(cs), np.concatenate(fs), np.concatenate(xys)
    ok = np.all(np.isfinite(xy), axis=1)
    k, c, fid, xy = k[ok], c[ok], fid[ok], xy[ok]
    pairs = np.unique(np.stack([fid, k], 1), axis=0)                  # frames per feature (any camera)
    ids, counts = np.unique(pairs[:, 0], return_counts=True)
    good = counts >= cfg.min_track_frames
    ids, counts = ids[good], counts[good]
    sel = np.sort(ids[np.lexsort((ids, -counts))[: cfg.max_features]])
    m = np.isin(fid, sel)
    return sel, _Obs(k[m], c[m], np.searchsorted(sel, fid[m]), xy[m])


def _first_obs(obs: _Obs, n_feat: int) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Observations of the first camera (all when it has none) and, per feature, the index of its first one."""
    m = obs.c == 0
    if not np.any(m):
        m = np.ones(len(obs), dtype=bool)
    idx = np.nonzero(m)[0]
    order = idx[np.lexsort((obs.k[idx], obs.f[idx]))]
    first = np.full(n_feat, -1)
    f_sorted = obs.f[order]
    starts = np.r_[True, f_sorted[1:] != f_sorted[:-1]]
    first[f_sorted[starts]] = order[starts]
    return m, first


def _median_max_per_feature(vals: Array, f: NDArray[np.int64], n_feat: int, seen: NDArray[np.int64]) -> float:
    best = np.zeros(n_feat)
    np.maximum.at(best, f, vals)
    counts = np.bincount(seen, minlength=n_feat)
    best = best[counts >= 2]
    return float(np.median(best)) if best.size else 0.0


def _disparity_px(obs: _Obs, n_feat: int, focal: float) -> float:
    """Median over features of the raw image displacement between their first and last observation [px] (the
    first camera's); a still rig sees only the tracker's noise, whatever its IMU does."""
    if n_feat == 0:
        return 0.0
    m, first = _first_obs(obs, n_feat)
    idx = np.nonzero(m)[0]
    order = idx[np.lexsort((obs.k[idx], obs.f[idx]))]
    f_sorted = obs.f[order]
    ends = np.r_[f_sorted[1:] != f_sorted[:-1], True]
    last = np.full(n_feat, -1)
    last[f_sorted[ends]] = order[ends]
    ok = (first >= 0) & (last != first)
    if not np.any(ok):
        return 0.0
    return float(np.median(np.linalg.norm(obs.xy[last[ok]] - obs.xy[first[ok]], axis=1)) * focal)


def _parallax_deg(obs: _Obs, n_feat: int, R_0k: Array, R_IC: Array) -> float:
    """Median over features of the largest rotation-compensated angle between the first-camera rays."""
    if n_feat == 0:
        return 0.0
    m, first = _first_obs(obs, n_feat)
    ray = np.concatenate([obs.xy, np.ones((len(obs), 1))], axis=1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ray0 = np.einsum("nij,nj->ni", R_0k[obs.k] @ R_IC[obs.c], ray)     # in I0 (rotation only)
    f = obs.f[m]
    cosang = np.clip(np.einsum("ni,ni->n", ray0[m], ray0[first[f]]), -1.0, 1.0)
    return _median_max_per_feature(np.degrees(np.arccos(cosang)), f, n_feat, f)


# ----------------------------------------------------------------------------------------------
# preintegration, cached per camera-frame interval
# ----------------------------------------------------------------------------------------------
_CACHE: OrderedDict[tuple, Preintegrated] = OrderedDict()
_CACHE_SIZE = 2048


def _cached(key: tuple, make) -> Preintegrated:
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    pre = make()
    _CACHE[key] = pre
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return pre


def _interval_key(imu: ImuData, t0_ns: int, t1_ns: int, noise: ImuNoise | None) -> tuple:
    """Cache key of a zero-bias preintegration: the interval and a digest of the readings it uses."""
    i0 = int(np.searchsorted(imu.t_ns, t0_ns, side="left")) - 1
    i1 = int(np.searchsorted(imu.t_ns, t1_ns, side="right")) + 1
    sl = slice(max(i0, 0), i1)
    h = hashlib.blake2b(np.ascontiguousarray(imu.t_ns[sl]).tobytes(), digest_size=16)
    h.update(np.ascontiguousarray(imu.gyro[sl]).tobytes())
    h.update(np.ascontiguousarray(imu.accel[sl]).tobytes())
    nk = (noise.gyro_noise, noise.accel_noise) if noise is not None else None
    return int(t0_ns), int(t1_ns), h.digest(), nk


def _preintegrate_keyframes(imu: ImuData, t_frames: NDArray[np.int64], key: list[int],
                            noise: ImuNoise | None) -> list[Preintegrated]:
    """Zero-bias increments between consecutive keyframes (IMU-clock frame times ``t_frames``), composed from
    the camera-frame intervals. Both are cached by content, so consecutive attempts (overlapping windows)
    integrate only the new frames' readings, all of them in one batch."""
    zeros = np.zeros(3)
    frame_keys = {j: _interval_key(imu, int(t_frames[j]), int(t_frames[j + 1]), noise)
                  for j in range(key[0], key[-1])}
    missing = [j for j, k in frame_keys.items() if k not in _CACHE]
    if missing:
        spans = [(int(t_frames[j]), int(t_frames[j + 1])) for j in missing]
        new = preintegrate_batch([imu_interval(imu, t0, t1) for t0, t1 in spans], zeros, zeros, noise, spans)
        for j, q in zip(missing, new):
            _cached(frame_keys[j], lambda q=q: q)
    def frame(j: int) -> Preintegrated:
        t0, t1 = int(t_frames[j]), int(t_frames[j + 1])
        return _cached(frame_keys[j], lambda: preintegrate_batch([imu_interval(imu, t0, t1)], zeros, zeros,
                                                                 noise, [(t0, t1)])[0])

    out = []
    for a, b in zip(key[:-1], key[1:]):
        def make(a: int = a, b: int = b) -> Preintegrated:
            q = frame(a)
            for j in range(a + 1, b):
                q = q.then(frame(j))
            return q

        span_key = ("span", tuple(int(t) for t in t_frames[a:b + 1])) + _interval_key(
            imu, int(t_frames[a]), int(t_frames[b]), noise)
        out.append(_cached(span_key, make))
    return out


def _chain(pre: list[Preintegrated], bg: Array) -> tuple[Array, Array, Array]:
    """``R_0k, Δv_0k, Δp_0k`` (in I0) of every keyframe from the increments corrected to gyro bias ``bg``."""
    K = len(pre) + 1
    R_0k = np.empty((K, 3, 3))
    dv_0k = np.zeros((K, 3))
    dp_0k = np.zeros((K, 3))
    R_0k[0] = np.eye(3)
    for k, q in enumerate(pre):
        dR, dv, dp = q.corrected(bg, q.ba)
        dp_0k[k + 1] = dp_0k[k] + dv_0k[k] * q.dt + R_0k[k] @ dp
        dv_0k[k + 1] = dv_0k[k] + R_0k[k] @ dv
        R_0k[k + 1] = R_0k[k] @ dR
    return R_0k, dv_0k, dp_0k


def _pairs(obs: _Obs, K: int, gap: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs ``(i, j)`` of first-camera observations of one feature in keyframes ``k`` and ``k + gap``."""
    idx = np.nonzero(obs.c == 0)[0]
    key = obs.f[idx] * K + obs.k[idx]
    order = np.argsort(key)
    ks = key[order]
    if ks.size == 0:
        return idx[:0], idx[:0]
    pos = np.clip(np.searchsorted(ks, key + gap), 0, ks.size - 1)
    match = (ks[pos] == key + gap) & (obs.k[idx] < K - gap)
    return idx[match], idx[order[pos[match]]]


class _Epipolar:
    """Epipolar residuals of keyframe pairs ``(k, k + gap)`` as a function of the gyro bias (module doc,
    step 3): ``r = tᵀ ((R_CI ΔR(b_g) R_IC f_j) × f_i)`` with ``t`` the pair's translation direction, the
    smallest eigenvector of ``Σ w n nᵀ`` (which makes ``Σ w r²`` the sum of the pairs' smallest eigenvalues).
    Longer gaps see the bias as a larger rotation for the same pixel noise."""

    def __init__(self, obs: _Obs, pre: list[Preintegrated], rig: _Rig, gaps: tuple[int, ...] = (1, 2, 4),
                 max_pairs: int = 300) -> None:
        K = len(pre) + 1
        dR1 = np.array([q.dR for q in pre])
        JR1 = np.array([q.J_R_bg for q in pre])
        ii, jj, pp, dR, JR = [], [], [], [], []
        n_span = 0
        for gap in gaps:
            if gap >= K:
                continue
            i, j = _pairs(obs, K, gap)
            if i.size > max_pairs:        # enough for three parameters; keeps the cost bounded in stereo
                keep = np.linspace(0, i.size - 1, max_pairs).astype(int)
                i, j = i[keep], j[keep]
            # span (k, k + gap): ΔR = ΔR_k ... ΔR_{k+gap-1}, J_R = ΔR_bcᵀ J_ab + J_bc composed
            D, J = dR1[:K - gap].copy(), JR1[:K - gap].copy()
            for m in range(1, gap):
                D, J = D @ dR1[m:K - gap + m], np.swapaxes(dR1[m:K - gap + m], 1, 2) @ J + JR1[m:K - gap + m]
            ii.append(i)
            jj.append(j)
            pp.append(obs.k[i] + n_span)
            dR.append(D)
            JR.append(J)
            n_span += K - gap
        i, j = np.concatenate(ii), np.concatenate(jj)
        self.p = np.concatenate(pp)
        fi = np.concatenate([obs.xy[i], np.ones((i.size, 1))], axis=1)
        fj = np.concatenate([obs.xy[j], np.ones((j.size, 1))], axis=1)
        self.fi = fi / np.linalg.norm(fi, axis=1, keepdims=True)
        self.fjI = (fj / np.linalg.norm(fj, axis=1, keepdims=True)) @ rig.R_IC[0].T    # f_j in I_{k+gap}
        self.dR, self.JR = np.concatenate(dR), np.concatenate(JR)
        self.R_CI = rig.R_CI[0]
        self.by_pair = _GroupSum(self.p, n_span)

    def __len__(self) -> int:
        return int(self.p.size)

    def evaluate(self, bg: Array, w: Array, jac: bool) -> tuple[Array, Array | None, Array | None]:
        """Residuals at ``b_g`` (translation directions re-solved with weights ``w``) and, with ``jac``,
        their Jacobians wrt ``b_g`` and wrt each pair's direction ``t`` (2 tangent dimensions)."""
        Rp = (self.dR @ so3_exp(self.JR @ bg))[self.p]                              # ΔR(b_g) per observation
        RfI = np.einsum("nij,nj->ni", Rp, self.fjI)                                 # f_j rotated into I_k
        n = np.cross(RfI @ self.R_CI.T, self.fi)
        V = np.linalg.eigh(self.by_pair(w[:, None, None] * n[:, :, None] * n[:, None, :]))[1][self.p]
        t = V[:, :, 0]
        r = np.einsum("ni,ni->n", t, n)
        if not jac:
            return r, None, None
        # d r / d b_g = tᵀ hat(f_i) R_CI ΔR(b_g) hat(f_j in I) J_R (first order), as vector products
        u = np.einsum("nji,nj->ni", Rp, np.cross(t, self.fi) @ self.R_CI)
        Jb = np.einsum("ni,nij->nj", np.cross(u, self.fjI), self.JR[self.p])
        return r, Jb, np.einsum("ni,nij->nj", n, V[:, :, 1:])                      # t moved in its tangent plane


def _gyro_bias(obs: _Obs, pre: list[Preintegrated], rig: _Rig, cfg: DynamicInitConfig) -> tuple[Array, float]:
    """Gyroscope bias from the epipolar geometry of consecutive keyframes (first camera): Levenberg-Marquardt
    on the Cauchy-weighted epipolar cost (reweighted at every accepted step) with the ``bg_prior_sigma``
    prior. Returns the bias and the robust RMS of the epipolar residuals [px] (NaN: too few pairs)."""
    bg = np.zeros(3)
    ep = _Epipolar(obs, pre, rig)
    if len(ep) < 8 or cfg.gyro_bias_iterations == 0:
        return bg, float("nan")
    s2, c2, ip = rig.sigma_xy ** 2, (cfg.robust_sigmas * rig.sigma_xy) ** 2, 1.0 / cfg.bg_prior_sigma ** 2
    w = np.ones(len(ep))

    lam = 1e-3
    lin = ep.evaluate(bg, w, True)
    for _ in range(cfg.gyro_bias_iterations):
        r, Jb, Jt = lin
        w = 1.0 / (1.0 + r ** 2 / c2)
        c0 = float(np.sum(w * r ** 2) / s2 + ip * bg @ bg)
        # Gauss-Newton over (b_g, t of every pair), the directions eliminated per pair (2x2 blocks): with t
        # held fixed the steps are far too short (t follows b_g and flattens the cost)
        wt = w[:, None] / s2
        A = ep.by_pair((Jt * wt)[:, :, None] * Jt[:, None, :]) + np.eye(2) * 1e-12
        C = ep.by_pair((Jt * wt)[:, :, None] * Jb[:, None, :])
        gt = ep.by_pair(Jt * wt * r[:, None])
        CtAi = np.swapaxes(C, 1, 2) @ np.linalg.inv(A)
        H = (Jb * wt).T @ Jb - np.sum(CtAi @ C, axis=0) + np.eye(3) * ip
        g = (Jb * wt).T @ r - np.einsum("pij,pj->i", CtAi, gt) + ip * bg
        while lam < 1e6:
            step = np.linalg.solve(H + lam * np.diag(np.diagonal(H)), g)
            trial = ep.evaluate(bg - step, w, True)          # accepted: also the next linearisation
            if float(np.sum(w * trial[0] ** 2) / s2 + ip * (bg - step) @ (bg - step)) < c0:
                bg, lam, lin = bg - step, max(lam / 3.0, 1e-6), trial
                break
            lam *= 4.0
        else:
            break
        if np.max(np.abs(step)) < 1e-5:      # rad/s: far below what the window can tell
            break
    r = lin[0]
    return bg, float(np.sqrt(np.sum(w * r ** 2) / np.sum(w)) * rig.focal)


# ----------------------------------------------------------------------------------------------
# linear alignment (module doc, step 5)
# ----------------------------------------------------------------------------------------------
@dataclass
class _Kin:
    """Keyframe kinematics in I0 from the gyro-corrected preintegration: times, ``R_0k``, ``Δv_0k``, ``Δp_0k``."""

    t: Array
    R_0k: Array
    dv_0k: Array
    dp_0k: Array


@dataclass
class _FeatureBlocks:
    """Per feature: ``H_ff⁻¹ (F,3,3)``, ``H_fs (F,3,6)``, ``b_f (F,3)`` and the feature-eliminated normal block
    over ``s = (v_0, g_0)``: ``M_f (F,6,6)``, ``m_f (F,6)``."""

    Hff_inv: Array
    Hfs: Array
    bf: Array
    M: Array
    m: Array


def _feature_blocks(obs: _Obs, n_feat: int, kin: _Kin, rig: _Rig, w: Array | None) -> _FeatureBlocks:
    Mk = rig.R_CI[obs.c] @ np.swapaxes(kin.R_0k[obs.k], 1, 2)           # R_CI R_kᵀ (n,3,3)
    S = np.zeros((len(obs), 2, 3))
    S[:, 0, 0] = 1.0
    S[:, 1, 1] = 1.0
    S[:, :, 2] = -obs.xy
    A2 = S @ Mk                                                        # (n,2,3)
    tk = kin.t[obs.k][:, None, None]
    rhs = np.einsum("nij,nj->ni", A2, kin.dp_0k[obs.k]) + np.einsum("nij,nj->ni", S @ rig.R_CI[obs.c],
                                                                     rig.p_CinI[obs.c])
    if w is not None:
        A2 = A2 * w[:, None, None]
        rhs = rhs * w[:, None]
    Z = np.concatenate([A2, -A2 * tk, -0.5 * A2 * tk ** 2, rhs[:, :, None]], axis=2)   # [P_f | v0 | g0 | rhs]
    G = _GroupSum(obs.f, n_feat)(np.swapaxes(Z, 1, 2) @ Z)                               # (F,10,10)
    H_ff, H_fs, H_ss = G[:, 0:3, 0:3].copy(), G[:, 0:3, 3:9], G[:, 3:9, 3:9]
    b_f, b_s = G[:, 0:3, 9], G[:, 3:9, 9]
    H_ff += np.eye(3) * 1e-12 * (1.0 + np.trace(H_ff, axis1=1, axis2=2))[:, None, None]
    Hi = np.linalg.inv(H_ff)
    HsfHi = np.swapaxes(H_fs, 1, 2) @ Hi                               # (F,6,3)
    M = H_ss - HsfHi @ H_fs
    m = b_s - np.einsum("fij,fj->fi", HsfHi, b_f)
    return _FeatureBlocks(Hi, H_fs, b_f, M, m)


def _sphere_min(M: Array, m: Array, radius: float) -> Array:
    """``argmin gᵀ M g - 2 mᵀ g`` subject to ``|g| = radius`` for a batch (``M (H,3,3)`` symmetric,
    ``m (H,3)``): ``(M - μ I) g = m`` with ``μ < λ_min``; ``|g(μ)|`` grows monotonically on ``(-∞, λ_min)``,
    so μ is found by Newton's method on ``1/r - 1/|g(μ)|`` safeguarded by bisection (vectorised over the
    batch). Hard case (``m ⊥`` the smallest eigenvector): the scaled free solution."""
    lam, Q = np.linalg.eigh(0.5 * (M + np.swapaxes(M, 1, 2)))
    mt = np.einsum("hji,hj->hi", Q, m)
    lo = lam[:, 0] - np.linalg.norm(m, axis=1) / radius - 1e-12
    hi = lam[:, 0] - np.maximum(1e-12, 1e-12 * np.abs(lam[:, 0]))

    def norm_minus(mu: Array) -> Array:
        return np.linalg.norm(mt / (lam - mu[:, None]), axis=1) - radius

    ok = (norm_minus(hi) > 0) & (norm_minus(lo) <= 0)
    mu = lo.copy()
    for _ in range(60):            # Newton on 1/r - 1/|g(μ)| (nearly linear), kept inside the bracket
        q = mt / (lam - mu[:, None])
        nq = np.linalg.norm(q, axis=1)
        if np.all((np.abs(nq - radius) <= 1e-11 * radius) | ~ok):      # (not ok: hard case, handled below)
            break
        pos = nq > radius
        hi = np.where(pos, mu, hi)
        lo = np.where(pos, lo, mu)
        dn = np.sum(q ** 2 / (lam - mu[:, None]), axis=1) / np.maximum(nq, 1e-300)     # d|g|/dμ
        psi = 1.0 / radius - 1.0 / np.maximum(nq, 1e-300)
        new = mu - psi * nq ** 2 / np.maximum(dn, 1e-300)
        mu = np.where((new > lo) & (new < hi), new, 0.5 * (lo + hi))
    lo = mu
    g = np.einsum("hij,hj->hi", Q, mt / (lam - lo[:, None]))
    if not np.all(ok):
        bad = ~ok
        lam_b = np.where(np.abs(lam[bad]) > 1e-300, lam[bad], 1e-300)
        gf = np.einsum("hij,hj->hi", Q[bad], mt[bad] / lam_b)
        g[bad] = radius * gf / np.maximum(np.linalg.norm(gf, axis=1, keepdims=True), 1e-300)
    return g


def _solve_vg(M: Array, m: Array) -> tuple[Array, Array, Array]:
    """``v_0, g_0 (|g_0| = 9.81)`` and the free ``g`` from normal blocks ``M (H,6,6)``, ``m (H,6)``."""
    Hvv, Hvg, Hgg = M[:, :3, :3], M[:, :3, 3:], M[:, 3:, 3:]
    Hvv_inv = np.linalg.inv(Hvv + np.eye(3) * 1e-12 * (1.0 + np.trace(Hvv, axis1=1, axis2=2))[:, None, None])
    HgvHi = np.swapaxes(Hvg, 1, 2) @ Hvv_inv
    Mg = Hgg - HgvHi @ Hvg
    mg = m[:, 3:] - np.einsum("hij,hj->hi", HgvHi, m[:, :3])
    g0 = _sphere_min(Mg, mg, GRAVITY)
    v0 = np.einsum("hij,hj->hi", Hvv_inv, m[:, :3] - np.einsum("hij,hj->hi", Hvg, g0))
    try:
        g_free = np.linalg.solve(Mg, mg[..., None])[..., 0]
    except np.linalg.LinAlgError:
        g_free = np.full_like(g0, np.nan)
    return v0, g0, g_free


def _reproj_err(obs: _Obs, kin: _Kin, rig: _Rig, fb: _FeatureBlocks, v0: Array, g0: Array
                ) -> tuple[Array, Array, Array]:
    """Reprojection error norms (normalised units, ``(H, n)``), depths ``(H, n)`` and the features
    ``P (H, F, 3)`` (in I0) of hypotheses ``v0, g0 (H, 3)``."""
    s = np.concatenate([v0, g0], axis=1)
    P = np.einsum("fij,hfj->hfi", fb.Hff_inv, fb.bf[None] - np.einsum("fij,hj->hfi", fb.Hfs, s))
    t = kin.t[:, None]
    pk = v0[:, None, :] * t + 0.5 * g0[:, None, :] * t ** 2 + kin.dp_0k[None]      # (H,K,3)
    d = P[:, obs.f] - pk[:, obs.k]                                                  # (H,n,3)
    M = rig.R_CI[obs.c] @ np.swapaxes(kin.R_0k[obs.k], 1, 2)                        # (n,3,3)
    P_C = np.einsum("nij,hnj->hni", M, d) - (rig.R_CI[obs.c] @ rig.p_CinI[obs.c][:, :, None])[None, :, :, 0]
    z = P_C[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    err = np.linalg.norm(P_C[..., :2] / zs[..., None] - obs.xy[None], axis=2)
    err = np.where(z > 1e-3, err, 1.0)                                              # behind the camera: outlier
    return err, z, P


def _inlier_features(obs: _Obs, n_feat: int, inl: NDArray[np.bool_], min_frames: int) -> NDArray[np.bool_]:
    """Features with inlier observations in at least ``min_frames`` keyframes."""
    K = int(obs.k.max()) + 1 if len(obs) else 1
    seen = np.zeros((n_feat, K), dtype=bool)
    seen[obs.f[inl], obs.k[inl]] = True
    return seen.sum(axis=1) >= min_frames


def _classify(obs: _Obs, n_feat: int, err: Array, tau: float) -> NDArray[np.bool_]:
    """Inlier observations against one hypothesis: of features whose median error is below ``tau`` (a wrong
    track: jumped, sliding), the observations within ``3 tau`` (a gross single-frame error). The closed form
    misfits good observations by a few pixels where the window is weak (no accelerometer bias, algebraic
    error), which is why single observations are judged loosely here and finely by the refinement."""
    order = np.lexsort((err, obs.f))
    f_s = obs.f[order]
    counts = np.bincount(f_s, minlength=n_feat)
    start = np.r_[0, np.cumsum(counts)[:-1]]
    med = np.full(n_feat, np.inf)
    has = counts > 0
    med[has] = err[order][start[has] + (counts[has] - 1) // 2]
    return (med[obs.f] < tau) & (err < 3.0 * tau)


def _ransac(obs: _Obs, n_feat: int, kin: _Kin, rig: _Rig, cfg: DynamicInitConfig
            ) -> tuple[NDArray[np.bool_], int]:
    """RANSAC over features (module doc, step 5): the inlier observations of the best hypothesis and the
    number of hypotheses scored. Deterministic (fixed seed)."""
    fb = _feature_blocks(obs, n_feat, kin, rig, None)
    tau = cfg.ransac_threshold_px / rig.focal
    sub = min(cfg.ransac_subset, n_feat)
    rng = np.random.default_rng(0)
    best_cost, best_inl, n_hyp, needed = np.inf, np.ones(len(obs), dtype=bool), 0, cfg.ransac_iterations
    batch = 16
    while n_hyp < min(needed, cfg.ransac_iterations):
        pick = np.argsort(rng.random((batch, n_feat)), axis=1)[:, :sub]
        v0, g0, _ = _solve_vg(fb.M[pick].sum(axis=1), fb.m[pick].sum(axis=1))
        err, _, _ = _reproj_err(obs, kin, rig, fb, v0, g0)
        cost = np.minimum(err, tau) ** 2
        cost = np.where(np.isfinite(cost), cost, tau ** 2).sum(axis=1)
        n_hyp += batch
        h = int(np.argmin(cost))
        if cost[h] < best_cost:
            best_cost, best_inl = cost[h], _classify(obs, n_feat, err[h], tau)
            ratio = float(np.mean(_inlier_features(obs, n_feat, best_inl, cfg.min_track_frames)))
            p_good = max(ratio, 1e-3) ** sub
            needed = int(np.ceil(np.log(1e-3) / np.log(max(1.0 - p_good, 1e-12)))) if p_good < 1 else 1
    return best_inl, n_hyp


def _linear_alignment(obs: _Obs, n_feat: int, kin: _Kin, rig: _Rig) -> dict:
    """Least-squares ``v_0, g_0, P`` from all the given observations, reweighted once by the inverse depths
    (the algebraic error is depth x reprojection error); condition number of the ``(v_0, g_0)`` system."""
    w = None
    for _ in range(2):
        fb = _feature_blocks(obs, n_feat, kin, rig, w)
        M, m = fb.M.sum(axis=0), fb.m.sum(axis=0)
        v0, g0, g_free = _solve_vg(M[None], m[None])
        err, depth, P = _reproj_err(obs, kin, rig, fb, v0, g0)
        if not np.all(np.isfinite(depth)):
            break
        w = 1.0 / np.clip(np.abs(depth[0]), 0.2, 100.0)
    d = 1.0 / np.sqrt(np.maximum(np.diagonal(M), 1e-300))
    ev = np.linalg.eigvalsh(M * d[:, None] * d[None, :])
    return {"v0": v0[0], "g0": g0[0], "P": P[0], "g_free": g_free[0], "err": err[0],
            "cond": float(ev[-1] / max(ev[0], 1e-300))}


def _robust_alignment(obs: _Obs, feat_ids: NDArray[np.int64], kin: _Kin, rig: _Rig, cfg: DynamicInitConfig
                      ) -> tuple[_Obs, NDArray[np.int64], dict, dict]:
    """RANSAC, then the inliers refitted and re-classified once; returns the inlier observations of the
    inlier features (renumbered), their ids, the linear solution and figures."""
    n_feat = int(feat_ids.size)
    inl, n_hyp = (_ransac(obs, n_feat, kin, rig, cfg) if cfg.ransac_iterations > 0
                  else (np.ones(len(obs), dtype=bool), 0))
    tau = cfg.ransac_threshold_px / rig.focal
    keep_f = _inlier_features(obs, n_feat, inl, cfg.min_track_frames)
    lin: dict = {}
    changed = True
    if keep_f.sum() >= 2:       # refit on the inliers, re-classify the kept features' observations against it
        remap = np.cumsum(keep_f) - 1
        lin = _linear_alignment(obs.subset(inl & keep_f[obs.f], remap), int(keep_f.sum()), kin, rig)
        all_k = keep_f[obs.f]
        prev = inl & all_k
        inl = np.zeros(len(obs), dtype=bool)
        inl[all_k] = _classify(obs.subset(all_k, remap), int(keep_f.sum()),
                               _point_errors(obs.subset(all_k, remap), kin, rig, lin), tau)
        changed = not np.array_equal(inl, prev)
    keep_f = _inlier_features(obs, n_feat, inl, cfg.min_track_frames)
    remap = np.cumsum(keep_f) - 1
    o = obs.subset(inl & keep_f[obs.f], remap)
    figures = {"ransac_hypotheses": n_hyp, "inlier_features": int(keep_f.sum()), "linear_outliers": len(obs) - len(o),
               "inlier_ratio": float(np.mean(inl & keep_f[obs.f])) if len(obs) else 0.0}
    if keep_f.sum() >= 2 and (not lin or changed):
        lin = _linear_alignment(o, int(keep_f.sum()), kin, rig)
    return o, feat_ids[keep_f], lin, figures


def _point_errors(obs: _Obs, kin: _Kin, rig: _Rig, lin: dict) -> Array:
    """Reprojection error norms (normalised) of ``obs`` against the linear solution's points and trajectory."""
    t = kin.t[obs.k][:, None]
    pk = lin["v0"] * t + 0.5 * lin["g0"] * t ** 2 + kin.dp_0k[obs.k]
    P_I = np.einsum("nji,nj->ni", kin.R_0k[obs.k], lin["P"][obs.f] - pk)
    P_C = np.einsum("nij,nj->ni", rig.R_CI[obs.c], P_I - rig.p_CinI[obs.c])
    z = P_C[:, 2]
    err = np.linalg.norm(P_C[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None] - obs.xy, axis=1)
    return np.where(z > 1e-3, err, np.inf)


# ----------------------------------------------------------------------------------------------
# refinement (module doc, step 7)
# ----------------------------------------------------------------------------------------------
class _State:
    """Values of the refinement problem: per-keyframe ``R, p, v`` (G), biases, features (G)."""

    def __init__(self, R: Array, p: Array, v: Array, bg: Array, ba: Array, P: Array) -> None:
        self.R, self.p, self.v, self.bg, self.ba, self.P = R, p, v, bg, ba, P


class _Problem:
    """The refinement problem in G with the gauge of the first frame fixed.

    Parameters (error state at the current estimate): frame 0 roll/pitch (2, a left perturbation in G, so
    yaw and position of the first frame stay fixed) | frames 1.. ``[δθ (right), δp]`` | ``δv`` (3K) |
    ``δbg`` | ``δba`` | features ``δP`` (3F). Residual rows: reprojection (2 per observation, whitened by
    ``sigma_xy``), preintegration (9 per consecutive pair, whitened by its covariance), bias priors (6).

    Internally the Jacobian is built over an extended layout with 6 columns for every frame (frame 0: left
    rotation in G, position) — ``[poses (6K) | v (3K) | bg | ba]`` then the features; the 4 gauge columns
    (frame 0 yaw and position) are dropped (``self.free``).
    """

    def __init__(self, obs: _Obs, pre: list[Preintegrated], rig: _Rig, cfg: DynamicInitConfig, K: int, F: int
                 ) -> None:
        self.obs, self.pre, self.rig, self.cfg = obs, pre, rig, cfg
        self.K, self.F = K, F
        self.sigma_xy = rig.sigma_xy
        self.o_v, self.o_b = 6 * K, 9 * K                              # offsets of v and [bg, ba] in them
        self.nxe = self.o_b + 6                                        # extended non-feature columns
        self.free = np.r_[0:2, 6:self.nxe]
        self.nx = self.free.size
        self.n = self.nx + 3 * F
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
        self._by_k = _GroupSum(obs.k, K)
        self._by_kf = _GroupSum(obs.k * F + obs.f, K * F)
        self._by_f = _GroupSum(obs.f, F)
        self._memo_r: tuple = (None, None)        # (state, value) of the last evaluation (states are not mutated)
        self._memo_p: tuple = (None, None)

    def retract(self, s: _State, x: Array) -> _State:
        K = self.K
        th = x[2:2 + 6 * (K - 1)].reshape(K - 1, 6)
        o = 2 + 6 * (K - 1)
        v = x[o:o + 3 * K].reshape(K, 3)
        o += 3 * K
        R = s.R.copy()
        R[0] = so3_exp(np.array([x[0], x[1], 0.0])) @ s.R[0]
        R[1:] = s.R[1:] @ so3_exp(th[:, :3])
        p = s.p.copy()
        p[1:] = p[1:] + th[:, 3:]
        return _State(R, p, s.v + v, s.bg + x[o:o + 3], s.ba + x[o + 3:o + 6],
                      s.P + x[self.nx:].reshape(self.F, 3))

    def _reproj(self, s: _State) -> tuple[Array, Array, Array]:
        if self._memo_r[0] is s:
            return self._memo_r[1]
        out = self._reproj_eval(s)
        self._memo_r = (s, out)
        return out

    def _preint(self, s: _State) -> tuple[Array, ...]:
        if self._memo_p[0] is s:
            return self._memo_p[1]
        out = self._preint_eval(s)
        self._memo_p = (s, out)
        return out

    def _reproj_eval(self, s: _State) -> tuple[Array, Array, Array]:
        o = self.obs
        P_I = np.einsum("nji,nj->ni", s.R[o.k], s.P[o.f] - s.p[o.k])
        P_C = np.einsum("nij,nj->ni", self.rig.R_CI[o.c], P_I - self.rig.p_CinI[o.c])
        z = P_C[:, 2]
        z = np.where(np.abs(z) < 1e-6, 1e-6, z)
        r = ((P_C[:, :2] / z[:, None]) - o.xy) / self.sigma_xy
        return r, P_I, P_C

    def _preint_eval(self, s: _State) -> tuple[Array, ...]:
        dbg = s.bg - self.bg_lin
        dba = s.ba - self.ba_lin
        phi = self.JR @ dbg
        dv = self.dv + self.Jvg @ dbg + self.Jva @ dba
        dp = self.dp + self.Jpg @ dbg + self.Jpa @ dba
        Ri, Rj = s.R[:-1], s.R[1:]
        T = self.T[:, None]
        A = np.swapaxes(self.dR, 1, 2) @ np.swapaxes(Ri, 1, 2) @ Rj          # ΔRᵀ R_iᵀ R_j
        r_th = so3_log(np.swapaxes(so3_exp(phi), 1, 2) @ A)
        dvG = np.einsum("nji,nj->ni", Ri, s.v[1:] - s.v[:-1] - G_VEC * T)
        dpG = np.einsum("nji,nj->ni", Ri, s.p[1:] - s.p[:-1] - s.v[:-1] * T - 0.5 * G_VEC * T ** 2)
        e = np.concatenate([r_th, dvG - dv, dpG - dp], axis=1)
        return e, r_th, A, phi, dvG, dpG

    def residuals(self, s: _State) -> Array:
        r_img, _, _ = self._reproj(s)
        e = self._preint(s)[0]
        r_pre = np.einsum("nij,nj->ni", self.W, e)
        r_prior = np.concatenate([s.bg / self.cfg.bg_prior_sigma, s.ba / self.cfg.ba_prior_sigma])
        return np.concatenate([r_img.ravel(), r_pre.ravel(), r_prior])

    def _image_blocks(self, s: _State) -> tuple[Array, Array]:
        """Per observation: Jacobian wrt its frame's extended pose ``(n,2,6)`` and its feature ``(n,2,3)``."""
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
        A = (D @ self.rig.R_CI[o.c]) / self.sigma_xy                             # (n,2,3) d r / d P_I
        ARt = A @ np.swapaxes(s.R[o.k], 1, 2)
        Jp = np.empty((n, 2, 6))
        Jp[:, :, 0:3] = A @ hat(P_I)                                             # right perturbation
        m0 = o.k == 0
        Jp[m0, :, 0:3] = Jp[m0, :, 0:3] @ s.R[0].T                              # frame 0: left, in G
        Jp[:, :, 3:6] = -ARt
        return Jp, ARt

    def _other_jacobian(self, s: _State) -> Array:
        """Dense Jacobian of the preintegration and prior rows over the extended non-feature columns."""
        Np = self.K - 1
        e, r_th, Aq, phi, dvG, dpG = self._preint(s)
        Jri = so3_right_jacobian_inv(r_th)
        Ri, Rj = s.R[:-1], s.R[1:]
        RiT = np.swapaxes(Ri, 1, 2)
        T = self.T[:, None, None]
        E = np.zeros((Np, 9, 6 * 2 + 3 * 2 + 6))        # [pose i | pose j | v_i | v_j | bg | ba]
        E[:, 0:3, 0:3] = -Jri @ np.swapaxes(Rj, 1, 2) @ Ri
        E[:, 3:6, 0:3] = hat(dvG)
        E[:, 6:9, 0:3] = hat(dpG)
        E[0, :, 0:3] = E[0, :, 0:3] @ s.R[0].T            # frame 0: left perturbation in G
        E[:, 6:9, 3:6] = -RiT
        E[:, 0:3, 6:9] = Jri
        E[:, 6:9, 9:12] = RiT
        E[:, 3:6, 12:15] = -RiT
        E[:, 6:9, 12:15] = -RiT * T
        E[:, 3:6, 15:18] = RiT
        E[:, 0:3, 18:21] = -Jri @ np.swapaxes(Aq, 1, 2) @ so3_right_jacobian(-phi) @ self.JR
        E[:, 3:6, 18:21] = -self.Jvg
        E[:, 6:9, 18:21] = -self.Jpg
        E[:, 3:6, 21:24] = -self.Jva
        E[:, 6:9, 21:24] = -self.Jpa
        E = self.W @ E
        J = np.zeros((9 * Np + 6, self.nxe))
        ii = np.arange(Np)
        cols = np.concatenate([6 * ii[:, None] + np.arange(12), self.o_v + 3 * ii[:, None] + np.arange(6),
                               np.broadcast_to(self.o_b + np.arange(6), (Np, 6))], axis=1)     # (Np, 24)
        rows = 9 * ii[:, None] + np.arange(9)
        J[rows[:, :, None], cols[:, None, :]] = E
        J[9 * Np + np.arange(3), self.o_b + np.arange(3)] = 1.0 / self.cfg.bg_prior_sigma
        J[9 * Np + 3 + np.arange(3), self.o_b + 3 + np.arange(3)] = 1.0 / self.cfg.ba_prior_sigma
        return J

    def jacobian(self, s: _State) -> Array:
        """Dense Jacobian of :meth:`residuals` wrt the error parameters at ``s`` (for checks)."""
        Jp, Jf = self._image_blocks(s)
        o = self.obs
        n = len(o)
        J = np.zeros((self.m, self.nxe + 3 * self.F))
        rows = 2 * np.arange(n)[:, None] + np.arange(2)
        J[rows[:, :, None], (6 * o.k[:, None] + np.arange(6))[:, None, :]] = Jp
        J[rows[:, :, None], (self.nxe + 3 * o.f[:, None] + np.arange(3))[:, None, :]] = Jf
        J[self.n_img:, :self.nxe] = self._other_jacobian(s)
        return J[:, np.r_[self.free, self.nxe:self.nxe + 3 * self.F]]

    def robust_weights(self, r_img: Array) -> Array:
        """IRLS weight per observation of the robust loss on the whitened reprojection error norm."""
        c = self.cfg.robust_sigmas
        s = np.sum(r_img.reshape(-1, 2) ** 2, axis=1)
        if self.cfg.robust_loss == "cauchy":
            return 1.0 / (1.0 + s / c ** 2)
        nrm = np.sqrt(s)
        return np.where(nrm <= c, 1.0, c / np.maximum(nrm, 1e-12))

    def cost(self, r: Array) -> float:
        c = self.cfg.robust_sigmas
        s = np.sum(r[:self.n_img].reshape(-1, 2) ** 2, axis=1)
        if self.cfg.robust_loss == "cauchy":
            img = 0.5 * c ** 2 * np.log1p(s / c ** 2)
        else:
            nrm = np.sqrt(s)
            img = np.where(nrm <= c, 0.5 * s, c * nrm - 0.5 * c * c)
        return float(img.sum() + 0.5 * np.sum(r[self.n_img:] ** 2))

    def normal(self, s: _State, r: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Robustly weighted normal equations ``H dx = b`` (``b = -Jᵀ W r``) in blocks over the free
        non-feature columns ``x`` and the features: ``H_xx, H_xf (nx,F,3), H_ff (F,3,3), b_x, b_f``."""
        K, F = self.K, self.F
        Jp, Jf = self._image_blocks(s)
        w = self.robust_weights(r[:self.n_img])
        Z = np.concatenate([Jp, Jf, r[:self.n_img].reshape(-1, 2, 1)], axis=2)           # (n,2,10)
        ZZ = np.swapaxes(Z * w[:, None, None], 1, 2) @ Z
        Gk = self._by_k(ZZ[:, 0:6, :])
        Hpp, bp = Gk[:, :, 0:6], -Gk[:, :, 9]
        Hpf = self._by_kf(ZZ[:, 0:6, 6:9]).reshape(K, F, 6, 3)
        Gf = self._by_f(ZZ[:, 6:9, 6:10])
        Hff, bf = Gf[:, :, 0:3], -Gf[:, :, 3]
        Jo = self._other_jacobian(s)
        Hxx = Jo.T @ Jo
        bx = -(Jo.T @ r[self.n_img:])
        ik = 6 * np.arange(K)[:, None] + np.arange(6)
        Hxx[ik[:, :, None], ik[:, None, :]] += Hpp
        bx[ik] += bp
        Hxf = np.zeros((self.nxe, F, 3))
        Hxf[:self.o_v] = np.swapaxes(Hpf, 1, 2).reshape(self.o_v, F, 3)
        fr = self.free
        return Hxx[np.ix_(fr, fr)], Hxf[fr], Hff, bx[fr], bf

    def schur(self, H: tuple, lam: float) -> tuple[Array, Array]:
        """Solve ``(H + λ diag H) dx = b`` with the features (3x3 blocks) eliminated; also returns the
        Schur complement (the information of the non-feature parameters)."""
        Hxx, Hxf, Hff, bx, bf = H
        nx = self.nx
        S = Hxx + np.diag(np.diagonal(Hxx) * lam + 1e-12)
        Hf = Hff.copy()
        idx = np.arange(3)
        Hf[:, idx, idx] = Hff[:, idx, idx] * (1.0 + lam) + 1e-12
        Hff_inv = np.linalg.inv(Hf)
        HxfHi = np.swapaxes(np.swapaxes(Hxf, 0, 1) @ Hff_inv, 0, 1)        # (nx, F, 3)
        S = S - HxfHi.reshape(nx, -1) @ Hxf.reshape(nx, -1).T
        bxr = bx - HxfHi.reshape(nx, -1) @ bf.ravel()
        dx = np.linalg.solve(S, bxr)
        df = np.einsum("fij,fj->fi", Hff_inv, bf - (dx @ Hxf.reshape(nx, -1)).reshape(self.F, 3))
        return np.concatenate([dx, df.ravel()]), S

    def solve(self, s: _State, max_iter: int) -> tuple[_State, int, bool]:
        """Levenberg-Marquardt with robust (IRLS) weights and Nielsen's gain-ratio damping update; returns
        the state, the number of iterations (trial steps) and whether it converged.

        The damping starts nearly at Gauss-Newton (``λ = 1e-8`` times the diagonal): the problem has nearly
        flat directions (scale with tilt and ``b_a``, strongest with one camera) made of parameters whose
        diagonal entries are large, so any noticeable Marquardt damping shortens exactly those steps and the
        solver crawls (``λ = 1e-4`` took 8 steps on a stereo window, 3 from here); where the cost is curved
        along them a rejected step raises ``λ`` within a few trials. Converged: an accepted step decreased the
        cost by less than ``cfg.converge_abs`` (cost units are ½χ², so this is statistically nothing) or by a
        relative ``1e-6``, or the step became tiny, or no step decreases the cost any more (damping beyond
        ``1e8``)."""
        lam, nu = 1e-8, 2.0
        r = self.residuals(s)
        c = self.cost(r)
        H = self.normal(s, r)
        it = 0
        while it < max_iter:
            it += 1
            try:
                dx, _ = self.schur(H, lam)
            except np.linalg.LinAlgError:
                lam, nu = lam * nu, nu * 2.0
                continue
            s_new = self.retract(s, dx)
            r_new = self.residuals(s_new)
            c_new = self.cost(r_new)
            b = np.concatenate([H[3], H[4].ravel()])
            Hdx = self._hmul(H, dx)
            pred = float(dx @ b - 0.5 * dx @ Hdx)            # decrease predicted by the quadratic model
            if np.isfinite(c_new) and c_new < c and pred > 0:
                rho = (c - c_new) / pred
                dec = c - c_new
                s, r, c = s_new, r_new, c_new
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                if dec < self.cfg.converge_abs or dec < 1e-6 * c or np.max(np.abs(dx)) < 1e-9:
                    return s, it, True
                H = self.normal(s, r)
            else:
                lam, nu = lam * nu, nu * 2.0
                if lam > 1e8:
                    return s, it, True
        return s, it, False

    def _hmul(self, H: tuple, dx: Array) -> Array:
        """``H dx`` for the block normal matrix."""
        Hxx, Hxf, Hff, _, _ = H
        x, f = dx[:self.nx], dx[self.nx:].reshape(self.F, 3)
        hx = Hxx @ x + Hxf.reshape(self.nx, -1) @ f.ravel()
        hf = (x @ Hxf.reshape(self.nx, -1)).reshape(self.F, 3) + np.einsum("fij,fj->fi", Hff, f)
        return np.concatenate([hx, hf.ravel()])

    def information(self, s: _State, r: Array) -> Array:
        """Marginal information (features eliminated) of the non-feature parameters at ``s``."""
        return self.schur(self.normal(s, r), 0.0)[1]

    def output_map(self, s: _State) -> tuple[Array, Array]:
        """Linear maps from the free non-feature parameter errors and from the gauge ``[δψ, δt]`` to the output
        error vector over ``[ImuState (newest frame), PoseClone of every frame, oldest first]`` (the layout
        of :class:`backend.state.Columns` over these blocks)."""
        K = self.K
        R, p, v = s.R, s.p, s.v
        imu = ImuState(0, R[-1], p[-1], v[-1], s.bg, s.ba)
        clones = [PoseClone(k, R[k], p[k], R[k], p[k]) for k in range(K)]
        cols = Columns([imu, *clones])
        Te = np.zeros((cols.size, self.nxe))                 # from the extended columns
        Ug = np.zeros((cols.size, 4))
        ez = np.array([0.0, 0.0, 1.0])

        def pose_rows(k: int, rot: slice, pos: slice) -> None:
            Te[rot, 6 * k:6 * k + 3] = R[0].T if k == 0 else np.eye(3)   # frame 0: left δφ_G -> right R_0ᵀ δφ_G
            if k > 0:                                                  # frame 0's position is the gauge
                Te[pos, 6 * k + 3:6 * k + 6] = np.eye(3)
            Ug[rot, 0] = R[k].T @ ez              # global yaw (left, about G z) seen as a right perturbation
            Ug[pos, 0] = np.cross(ez, p[k])
            Ug[pos, 1:4] = np.eye(3)

        pose_rows(K - 1, cols.part(imu, ImuState.TH), cols.part(imu, ImuState.P))
        vs = cols.part(imu, ImuState.V)
        Te[vs, self.o_v + 3 * (K - 1):self.o_b] = np.eye(3)
        Ug[vs, 0] = np.cross(ez, v[K - 1])
        Te[cols.part(imu, ImuState.BG), self.o_b:self.o_b + 3] = np.eye(3)
        Te[cols.part(imu, ImuState.BA), self.o_b + 3:self.o_b + 6] = np.eye(3)
        for k, cl in enumerate(clones):        # clone error [δθ, δp] = the first two parts of the IMU's order
            pose_rows(k, cols.part(cl, ImuState.TH), cols.part(cl, ImuState.P))
        return Te[:, self.free], Ug


# ----------------------------------------------------------------------------------------------
def _refine(prob: _Problem, state: _State, obs: _Obs, feat_ids: NDArray[np.int64], cfg: DynamicInitConfig,
            figures: dict) -> tuple[_Problem, _State, NDArray[np.int64]] | str:
    """Levenberg-Marquardt, then the outliers dropped and refined again; back to the yaw-0 gauge. Outliers:
    observations beyond ``outlier_sigmas`` and whole tracks whose RMS error exceeds ``outlier_track_sigmas``
    times the window's own noise level (the robust scale of all errors: a sliding or drifting track is
    wrong by a little in every frame); features left with fewer than 3 observations go too. Returns the
    problem, the state and the feature ids, or the reason of a failure."""
    state, iters, converged = prob.solve(state, cfg.max_iterations)
    figures.update(iterations=iters, outliers=0, outlier_tracks=0)
    if not converged:
        return "not_converged"
    err = np.linalg.norm(prob.residuals(state)[:prob.n_img].reshape(-1, 2), axis=1)
    sigma = max(float(np.median(err)) / 1.1774, 0.05)            # per axis: the median of a 2-D norm is 1.1774σ
    n_f = np.bincount(obs.f, minlength=prob.F)
    rms_f = np.sqrt(np.bincount(obs.f, err ** 2, minlength=prob.F) / np.maximum(2 * n_f, 1))
    bad_track = rms_f > cfg.outlier_track_sigmas * sigma
    bad = (err > cfg.outlier_sigmas) | bad_track[obs.f]
    figures["noise_px"] = sigma * cfg.pixel_sigma
    if np.any(bad):
        figures["outliers"] = int(bad.sum())
        figures["outlier_tracks"] = int(bad_track.sum())
        keep = ~bad
        counts = np.bincount(obs.f[keep], minlength=prob.F)
        keep &= counts[obs.f] >= 3
        feat_keep = counts >= 3
        if feat_keep.sum() < cfg.min_features:
            return "few_inliers"
        obs = obs.subset(keep, np.cumsum(feat_keep) - 1)
        feat_ids = feat_ids[feat_keep]
        state = _State(state.R, state.p, state.v, state.bg, state.ba, state.P[feat_keep])
        prob = _Problem(obs, prob.pre, prob.rig, cfg, prob.K, int(feat_keep.sum()))
        state, it2, converged = prob.solve(state, cfg.max_iterations)
        figures["iterations"] = iters + it2
        if not converged:
            return "not_converged"
    # back to the gauge "first frame yaw 0" (the refinement moves the first frame in roll/pitch about G's
    # axes, which changes its heading slightly); residuals are invariant to a rotation about G z
    x_G = state.R[0] @ np.array([1.0, 0.0, 0.0])
    Rz = rot_z(-np.arctan2(x_G[1], x_G[0]))
    state = _State(Rz @ state.R, state.p @ Rz.T, state.v @ Rz.T, state.bg, state.ba, state.P @ Rz.T)
    return prob, state, feat_ids


def _covariance(prob: _Problem, state: _State, cfg: DynamicInitConfig) -> Array | None:
    """Joint covariance over ``[IMU (15), clones (6 each)]`` (module doc, step 8); ``None`` if singular."""
    Hm = prob.information(state, prob.residuals(state))
    try:
        L = np.linalg.cholesky(Hm + np.eye(Hm.shape[0]) * 1e-12 * np.mean(np.diagonal(Hm)))
    except np.linalg.LinAlgError:
        return None
    Linv = np.linalg.inv(L)
    Cx = Linv.T @ Linv
    Tm, Ug = prob.output_map(state)
    Sg = np.diag([cfg.gauge_sigma_yaw ** 2] + [cfg.gauge_sigma_p ** 2] * 3)
    C = cfg.cov_inflation * (Tm @ Cx @ Tm.T) + Ug @ Sg @ Ug.T
    # floors on the bias variances (the window says little about slow bias drift)
    for sl, s in ((ImuState.BG, cfg.min_sigma_bias[0]), (ImuState.BA, cfg.min_sigma_bias[1])):
        d = np.diagonal(C)[sl]
        C[sl, sl] += np.diag(np.maximum(s ** 2 - d, 0.0))
    return 0.5 * (C + C.T)


@dataclass
class _Window:
    """The window of one attempt: keyframes, their IMU-clock times, observations and the first figures."""

    frames: list[FrameTracks]
    t_img: NDArray[np.int64]
    span: float
    cam_ids: list[int]
    rig: _Rig
    feat_ids: NDArray[np.int64]
    obs: _Obs
    figures: dict
    imu: ImuData


def _window_imu(imu: ImuData, t0_ns: int, t1_ns: int) -> ImuData | None:
    """The readings covering ``[t0, t1]`` (one sample beyond each end), or ``None``. A gap of at most two
    sample periods at either end (a frame that arrived before the next IMU reading) is bridged by holding the
    nearest reading, as the estimator's propagation does."""
    t = np.asarray(imu.t_ns, dtype=np.int64)
    if t.shape[0] < 2:
        return None
    period = float(np.median(np.diff(t[-min(t.shape[0], 50):])))
    if t[0] - t0_ns > 2 * period or t1_ns - t[-1] > 2 * period:
        return None
    i0 = max(int(np.searchsorted(t, t0_ns, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(t, t1_ns, side="left")) + 1, t.shape[0])
    ts, w, a = t[i0:i1], imu.gyro[i0:i1], imu.accel[i0:i1]
    if ts[0] > t0_ns:
        ts, w, a = np.r_[t0_ns, ts], np.vstack([w[:1], w]), np.vstack([a[:1], a])
    if ts[-1] < t1_ns:
        ts, w, a = np.r_[ts, t1_ns], np.vstack([w, w[-1:]]), np.vstack([a, a[-1:]])
    return ImuData(ts.astype(np.int64), w, a)


def _prepare(imu: ImuData, tracks: list[FrameTracks], calib: Calibration, cfg: DynamicInitConfig,
             info: dict | None) -> tuple[_Window, list[Preintegrated]] | None:
    """Input checks, window, the cheap gates (too short, no IMU, static image) and the preintegration."""
    if not tracks:
        return _fail(info, "too_short", frames=0)
    t_cam = np.array([int(f.t_ns) for f in tracks], dtype=np.int64)
    if np.any(np.diff(t_cam) <= 0):
        bad = int(np.argmax(np.diff(t_cam) <= 0)) + 1
        raise InputError(f"frame timestamps must increase (frame {bad}: {t_cam[bad]} ns after {t_cam[bad - 1]} ns)",
                         field="tracks.t_ns")
    offset_ns = int(round(calib.time_offset_s * 1e9))
    cam_ids, rig = _rig(calib, cfg)
    win, key = _select_frames(tracks, cfg, len(cam_ids) > 1)
    t_all = np.array([int(f.t_ns) for f in win], dtype=np.int64) + offset_ns
    frames = [win[k] for k in key]
    t_img = t_all[key]
    span = (t_img[-1] - t_img[0]) * 1e-9
    if span < cfg.min_window_s * 0.999 or len(frames) < cfg.min_frames:
        return _fail(info, "too_short", window_s=float(span), frames=len(frames))
    imu = _window_imu(imu, int(t_img[0]), int(t_img[-1]))
    if imu is None:
        return _fail(info, "no_imu", window_s=float(span))
    feat_ids, obs = _gather(frames, cam_ids, cfg)
    n_feat = int(feat_ids.size)
    figures = {"window_s": float(span), "frames": len(frames), "features": n_feat, "observations": len(obs),
               "disparity_px": _disparity_px(obs, n_feat, rig.focal)}
    if figures["disparity_px"] < cfg.static_max_disparity_px:
        return _fail(info, "static", **figures)
    pre = _preintegrate_keyframes(imu, t_all, key, calib.imu)
    return _Window(frames, t_img, float(span), cam_ids, rig, feat_ids, obs, figures, imu), pre


def _motion_gates(imu: ImuData, w: _Window, pre: list[Preintegrated], cfg: DynamicInitConfig,
                  info: dict | None) -> tuple[Array, _Kin] | None:
    """Gyro bias from the images, then the parallax / excitation / feature-count gates."""
    bg, epi_rms = _gyro_bias(w.obs, pre, w.rig, cfg)
    R_0k, dv_0k, dp_0k = _chain(pre, bg)
    kin = _Kin((w.t_img - w.t_img[0]) * 1e-9, R_0k, dv_0k, dp_0k)
    m_imu = (imu.t_ns >= w.t_img[0]) & (imu.t_ns <= w.t_img[-1])
    a_w = imu.accel[m_imu]
    # excitation: std of the specific force rotated into I0 (gravity is constant there; what varies is the
    # kinematic acceleration, which makes the scale observable)
    kk = np.clip(np.searchsorted(w.t_img, imu.t_ns[m_imu], side="right") - 1, 0, len(w.frames) - 1)
    f = w.figures
    f.update(gyro_bias_images=bg.tolist(), epipolar_rms_px=epi_rms,
             parallax_deg=_parallax_deg(w.obs, int(w.feat_ids.size), R_0k, w.rig.R_IC),
             accel_std=float(np.max(np.std(a_w, axis=0))), gyro_std=float(np.max(np.std(imu.gyro[m_imu], axis=0))),
             accel_excitation=float(np.max(np.std(np.einsum("nij,nj->ni", R_0k[kk], a_w), axis=0))))
    if f["parallax_deg"] < cfg.min_parallax_deg:
        return _fail(info, "low_parallax", **f)
    if len(w.cam_ids) == 1 and f["accel_excitation"] < cfg.min_accel_excitation:
        return _fail(info, "low_excitation", **f)
    if w.feat_ids.size < cfg.min_features:
        return _fail(info, "few_features", **f)
    return bg, kin


def _initial_state(lin: dict, kin: _Kin, bg: Array) -> _State:
    """The linear solution in G: yaw 0 for the first frame, first frame at the origin."""
    g0, v0, t = lin["g0"], lin["v0"], kin.t[:, None]
    R_GI0 = gravity_aligned_rotation(-g0)
    p = (v0 * t + 0.5 * g0 * t ** 2 + kin.dp_0k) @ R_GI0.T
    v = (v0 + g0 * t + kin.dv_0k) @ R_GI0.T
    return _State(R_GI0 @ kin.R_0k, p, v, bg.copy(), np.zeros(3), lin["P"] @ R_GI0.T)


def _align(w: _Window, pre: list[Preintegrated], kin: _Kin, bg: Array, cfg: DynamicInitConfig,
           info: dict | None) -> tuple[_Obs, NDArray[np.int64], _State] | None:
    """Robust linear alignment and its gates; the initial state of the refinement."""
    f = w.figures
    obs, feat_ids, lin, rf = _robust_alignment(w.obs, w.feat_ids, kin, w.rig, cfg)
    f.update(rf)
    if feat_ids.size < cfg.min_features or not lin:
        return _fail(info, "few_inliers", **f)
    g_free, g0 = lin["g_free"], lin["g0"]
    g_res = float(np.degrees(np.arccos(np.clip(g_free @ g0 / (np.linalg.norm(g_free) * GRAVITY), -1, 1)))) \
        if np.all(np.isfinite(g_free)) else 180.0
    f.update(condition_number=lin["cond"], gravity_residual_deg=g_res,
             gravity_norm_free=float(np.linalg.norm(g_free)),
             reproj_rms_px_linear=float(np.sqrt(np.mean(lin["err"] ** 2)) * w.rig.focal))
    if not np.isfinite(lin["cond"]) or lin["cond"] > cfg.max_condition:
        return _fail(info, "ill_conditioned", **f)
    if g_res > cfg.max_gravity_residual_deg:
        return _fail(info, "gravity", **f)
    if cfg.refine and not f["reproj_rms_px_linear"] <= cfg.max_reproj_rms_px_linear:
        # a poor closed-form start (short mono window with little acceleration): the refinement can settle
        # in a wrong minimum with a plausible cost (seen: scale -58 %, NEES 330); wait for a longer window
        return _fail(info, "linear_alignment", **f)
    return obs, feat_ids, _initial_state(lin, kin, bg)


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
    prep = _prepare(imu, tracks, calib, cfg, info)
    if prep is None:
        return None
    w, pre = prep
    gates = _motion_gates(w.imu, w, pre, cfg, info)
    if gates is None:
        return None
    bg, kin = gates
    aligned = _align(w, pre, kin, bg, cfg, info)
    if aligned is None:
        return None
    obs, feat_ids, state = aligned
    f, K = w.figures, len(w.frames)
    prob = _Problem(obs, pre, w.rig, cfg, K, int(feat_ids.size))
    up_lin = state.R[0].T @ G_VEC
    if cfg.refine:
        out = _refine(prob, state, obs, feat_ids, cfg, f)
        if isinstance(out, str):
            return _fail(info, out, **f)
        prob, state, feat_ids = out
    r = prob.residuals(state)
    rms_px = float(np.sqrt(np.mean(r[:prob.n_img] ** 2)) * cfg.pixel_sigma)
    f.update(reproj_rms_px=rms_px, features=int(feat_ids.size), observations=len(prob.obs))
    if not np.isfinite(rms_px) or rms_px > cfg.max_reproj_rms_px:
        return _fail(info, "reprojection", **f)
    C = _covariance(prob, state, cfg)
    if C is None:
        return _fail(info, "ill_conditioned", **f)
    f["sigma_v"] = float(np.sqrt(max(np.linalg.eigvalsh(C[ImuState.V, ImuState.V])[-1], 0.0)))
    if f["sigma_v"] > (cfg.max_sigma_v_full if w.span >= cfg.window_s * 0.999 else cfg.max_sigma_v):
        # consistent but too uncertain to start a filter (mono, gentle accelerations: the scale, hence the
        # velocity, is still poorly determined): a longer window will do better, so wait while it grows
        return _fail(info, "uncertain", **f)
    f["gravity_refine_change_deg"] = float(np.degrees(np.arccos(np.clip(
        up_lin @ (state.R[0].T @ G_VEC) / GRAVITY ** 2, -1.0, 1.0))))
    return _result(w, state, feat_ids, C, f, t_start, info, int(round(calib.time_offset_s * 1e9)))


def _result(w: _Window, s: _State, feat_ids: NDArray[np.int64], C: Array, f: dict, t_start: float,
            info: dict | None, offset_ns: int) -> DynamicInitResult:
    f["time_s"] = time.perf_counter() - t_start
    f["reason"] = "ok"
    if info is not None:
        info.update(f)
    t = w.t_img
    K = len(t)
    win = [WindowFrame(int(t[k]), int(t[k] - offset_ns), s.R[k], s.p[k], s.v[k]) for k in range(K)]
    log.info("dynamic initialisation at t=%.3f s: %d frames, %d features, |v|=%.2f m/s, reprojection %.2f px, "
             "%.3f s", t[-1] * 1e-9, K, feat_ids.size, np.linalg.norm(s.v[-1]), f["reproj_rms_px"], f["time_s"])
    return DynamicInitResult(int(t[-1]), int(t[-1] - offset_ns), s.R[-1].copy(), s.p[-1].copy(), s.v[-1].copy(),
                             s.bg, s.ba, C[:15, :15].copy(), win, feat_ids, s.P, C, f)


def build_state(result: DynamicInitResult, max_clones: int | None = None) -> StateManager:
    """A :class:`backend.state.StateManager` holding the result's IMU state and the clones of its window.

    Keeps the newest ``max_clones`` frames (all by default; the newest one is the IMU pose itself), with
    their joint covariance (dropping older clones is exact marginalisation of a Gaussian). Clones are added
    oldest first, so ``sm.clones`` is in time order and keyed by the IMU-clock ``t_ns``.
    """
    K = len(result.frames)
    keep = list(range(K)) if max_clones is None else list(range(max(0, K - max_clones), K))
    imu = ImuState(result.t_ns, result.R_GI, result.p_IinG, result.v_IinG, result.bg, result.ba)
    clones = [PoseClone(f.t_ns, f.R_GI, f.p_IinG, f.R_GI, f.p_IinG) for f in result.frames]
    cols = Columns([imu, *clones])           # the layout of result.cov_joint
    kept = [imu] + [clones[k] for k in keep]
    idx = np.concatenate([np.arange(cols[b].start, cols[b].stop) for b in kept])
    return StateManager.from_joint(imu, kept[1:], result.cov_joint[np.ix_(idx, idx)])
