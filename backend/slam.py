"""SLAM features: long-lived landmarks in the EKF state, hybrid with the MSCKF.

The lecture's "EKF with feature points in the state", in OpenVINS's hybrid design:

* **Selection.** A feature whose track spans the whole window (it would be an MSCKF feature of the oldest
  clone, ``min_track`` distinct clones) becomes a SLAM landmark while there is room (``max_features``).
  ``selection="track_length"``: longest tracks first; ``"spread"``: greedy farthest-point choice in the
  newest image, away from the landmarks already in the state (better conditioned, see ``docs/backend.md``).
  With ``min_track`` shorter than the window, every feature of the newest frame is a candidate.
* **Parametrisation** (``parametrization``).
  ``"global"``: ``p_FinG`` (:class:`~backend.state.VectorBlock`, 3 dof, additive); FEJ: the landmark's
  first estimate (its initialised value) in the Jacobians, with the clones' first estimates.
  ``"anchored_inverse_depth"`` (OpenVINS ``ANCHORED_MSCKF_INVERSE_DEPTH``): ``(α, β, ρ)`` with
  ``p_FinA = [α, β, 1] / ρ`` in the first camera of an anchor clone (the newest clone at initialisation);
  Jacobians w.r.t. the observing clone, the anchor clone and ``θ``; FEJ: clones and anchor at their first
  estimates, ``θ`` at its current value (so far / low-parallax points are linearised where they are).
  Before the anchor clone is marginalised (it is the oldest of a full window) the landmark moves to the
  newest clone: ``θ' = g(θ, x_A, x_B)`` (same ``p_FinG``), covariance through
  :meth:`StateManager.reparametrize` with ``J = ∂θ'/∂[θ, x_A, x_B]`` (:func:`anchor_change`).
* **Initialisation** (OpenVINS ``StateHelper::initialize``). The feature's stacked observations over the
  window give ``r = H_x δx + H_f δf + n``. A QR of ``H_f`` (``Qᵀ H_f = [R_f; 0]``) splits the rows: the
  last ``2n - 3`` (the MSCKF null-space part) update the clones, χ²-gated like an MSCKF feature; the first
  three, ``r₁ = R_f δf + H_x1 δx + n₁`` with invertible ``R_f``, initialise the landmark after that update:
  ``P_ff = R_f⁻¹ (H_x1 P H_x1ᵀ + σ² I) R_f⁻ᵀ``, ``P_xf = −P H_x1ᵀ R_f⁻ᵀ``, ``f += R_f⁻¹ (r₁ − H_x1 δx)``.
  The same for both parametrisations (anchored: ``H_f = H_θ``, the anchor's columns join ``H_x``).
* **Update.** Each frame, every landmark seen in the new image (mono or stereo: 2 or 4 rows) is linearised
  at the newest clone (batched Jacobians); each passes a χ² gate at 95 % on its own rows, then one stacked
  :meth:`StateManager.update` over ``[clone, anchors, landmarks]``.
* **Marginalisation.** A landmark not seen in the new image, behind the camera, failing the gate
  ``max_fails`` frames in a row, or (``max_updates > 0``) updated ``max_updates`` times is marginalised
  (:meth:`StateManager.marginalize`); after the last, the rest of its track is a new MSCKF feature.
* **Track drift** (``drift_norm > 0``): KLT tracks drift over the surface (a slowly growing, temporally
  correlated error); each frame the landmarks get process noise (:meth:`SlamManager.add_drift`), so that
  old observations lose weight instead of being averaged as independent. The KLT front end of the pipeline
  turns this and ``max_updates`` on (``EstimatorConfig.for_klt_front_end``; ``docs/backend.md``, "SLAM with
  the real front end").

The feature database keeps no observations of SLAM ids, so a feature is never used twice.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from backend.config import MsckfConfig, SlamConfig
from backend.features import FeatureDatabase, FeatureObs
from backend.msckf import (
    Extrinsics,
    assemble,
    calib_columns,
    chi2_95,
    gate_and_weigh,
    measurement_jacobians,
    noise_jacobians,
    nullspace_project,
    robust_weights,
    stacked_update,
    to_pixel_domain,
    triangulate_features,
    whiten,
)
from backend.state import Block, Columns, PoseClone, StateManager, VectorBlock
from vio.geometry import hat, so3_log

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class SlamParams:
    max_features: int                   # landmarks in the state at most
    min_track: int                      # distinct clones a track needs to become a landmark
    sigma_norm: float                   # measurement std in normalised image coordinates
    chi2_multiplier: float = 1.0
    max_fails: int = 3                  # consecutive gate failures before marginalisation
    min_depth: float = 0.2
    max_depth: float = 60.0
    min_parallax_rad: float = float(np.deg2rad(0.3))
    max_reproj: float = 0.02
    use_fej: bool = True
    parametrization: str = "global"     # "global" (p_FinG) or "anchored_inverse_depth" ((α, β, ρ) in a clone)
    window_size: int = 0                # clones kept; anchors in the oldest clone move before it is dropped
    selection: str = "spread"           # which candidates first: "spread" (in the image) or "track_length"
    max_updates: int = 0                # accepted updates after which a landmark is marginalised; 0 = never
    drift_norm: float = 0.0             # track drift per sqrt(frame), normalised units: landmark random walk
    robust: str = "none"                # "none", "huber", "cauchy": reweighting after the χ² gate
    robust_iterations: int = 3
    robust_min_weight: float = 0.5
    robust_scale: str = "model"
    robust_threshold: float = 1.0
    focal_px: float | None = None       # the focal length that converted σ (None: each camera's own)
    noise_model: str = "pixel"          # as MsckfParams.noise_model (backend.msckf.noise_model)

    @classmethod
    def from_config(cls, c: SlamConfig, gates: MsckfConfig, focal_px: float, window_size: int,
                    use_fej: bool = True) -> SlamParams:
        """The ``backend.slam`` section in normalised units; triangulation gates, the χ² multiplier and the robust
        passes are the MSCKF's (``backend.msckf``); auto (-1) track-model values count as 0 here (see
        ``EstimatorConfig.for_klt_front_end``)."""
        return cls(max_features=c.max_features, min_track=c.min_track_length or window_size + 1,
                   sigma_norm=c.pixel_noise / focal_px, chi2_multiplier=gates.chi2_multiplier, max_fails=c.max_fails,
                   min_depth=gates.min_depth, max_depth=gates.max_depth,
                   min_parallax_rad=float(np.deg2rad(gates.min_parallax_deg)),
                   max_reproj=gates.max_reproj_px / focal_px, use_fej=use_fej, parametrization=c.parametrization,
                   window_size=window_size, selection=c.selection, max_updates=max(c.max_updates, 0),
                   drift_norm=max(c.track_drift_px, 0.0) / focal_px, robust=c.robust,
                   robust_iterations=gates.robust_iterations, robust_min_weight=gates.robust_min_weight,
                   robust_scale=gates.robust_scale, robust_threshold=gates.robust_threshold, focal_px=focal_px,
                   noise_model=gates.noise_model)

    def gate_options(self) -> tuple[float, str, int, float, bool, float]:
        """``(chi2_multiplier, robust, robust_iterations, robust_min_weight, scale, threshold)`` for
        :func:`gate_and_weigh`."""
        return (self.chi2_multiplier, self.robust, self.robust_iterations, self.robust_min_weight,
                self.robust_scale == "median", self.robust_threshold)


PARAMETRIZATIONS = ("global", "anchored_inverse_depth")


@dataclass
class Landmark:
    """One landmark. ``block.value`` is ``p_FinG`` (global) or ``(α, β, ρ)`` in the first camera of the
    ``anchor`` clone (anchored inverse depth, ``p_FinA = [α, β, 1] / ρ``)."""

    fid: int
    block: VectorBlock
    fails: int = 0
    updates: int = 0
    anchor: PoseClone | None = None


@dataclass
class SlamStats:
    initialized: int = 0
    updated: int = 0
    rejected: int = 0
    marginalized: int = 0
    lost_ids: list[int] = field(default_factory=list)


def landmark_jacobians(R_GI: Array, p_IinG: Array, R_CI: Array, p_IinC: Array, p_f: Array,
                       R_lin: Array | None = None, p_lin: Array | None = None, p_f_lin: Array | None = None
                       ) -> tuple[Array, Array, Array]:
    """Projection of the landmark ``p_f`` in one camera of one clone: ``z (2,)`` at the estimate and the
    Jacobian ``H_x (2, 6)`` w.r.t. the clone's ``[δθ, δp]`` and ``H_f (2, 3)`` w.r.t. ``p_f``, evaluated at
    the first estimates ``(R_lin, p_lin, p_f_lin)`` when given (FEJ)."""
    z, _, _, _ = measurement_jacobians(R_GI, p_IinG, R_CI, p_IinC, p_f)
    if R_lin is None:
        R_lin, p_lin = R_GI, p_IinG
    pf = p_f if p_f_lin is None else p_f_lin
    _, H_th, H_p, H_f = measurement_jacobians(R_lin, p_lin, R_CI, p_IinC, pf)
    return z, np.concatenate([H_th, H_p], axis=-1), H_f


def inverse_depth_point(theta: Array) -> tuple[Array, Array]:
    """``(α, β, ρ) (..., 3)`` -> the point ``p_FinA = [α, β, 1] / ρ`` and ``∂p_FinA/∂(α, β, ρ) (..., 3, 3)``."""
    a, b, rho = theta[..., 0], theta[..., 1], theta[..., 2]
    p_A = np.stack([a, b, np.ones_like(a)], axis=-1) / rho[..., None]
    J = np.zeros(theta.shape[:-1] + (3, 3))
    J[..., 0, 0] = J[..., 1, 1] = 1.0 / rho
    J[..., :, 2] = -p_A / rho[..., None]
    return p_A, J


def point_inverse_depth(p_A: Array) -> tuple[Array, Array]:
    """The inverse: ``p_FinA (..., 3)`` -> ``(α, β, ρ)`` and ``∂(α, β, ρ)/∂p_FinA (..., 3, 3)``."""
    x, y, zz = p_A[..., 0], p_A[..., 1], p_A[..., 2]
    theta = np.stack([x / zz, y / zz, 1.0 / zz], axis=-1)
    J = np.zeros(p_A.shape[:-1] + (3, 3))
    J[..., 0, 0] = J[..., 1, 1] = 1.0 / zz
    J[..., 0, 2] = -x / zz ** 2
    J[..., 1, 2] = -y / zz ** 2
    J[..., 2, 2] = -1.0 / zz ** 2
    return theta, J


def anchored_point(theta: Array, R_A: Array, p_A: Array, R_CI: Array, p_IinC: Array
                   ) -> tuple[Array, Array, Array]:
    """Global position of anchored inverse-depth landmarks, ``p_FinG = R_A (R_IC p_FinC + p_CinI) + p_A``
    (anchor IMU pose ``R_A, p_A``, anchor camera ``R_CI, p_IinC``), with ``∂p_FinG/∂(δθ_A, δp_A) (..., 3, 6)``
    (right-perturbed anchor orientation) and ``∂p_FinG/∂(α, β, ρ) (..., 3, 3)``."""
    p_FinC, J_c = inverse_depth_point(theta)
    R_IC = np.swapaxes(R_CI, -1, -2)
    v = np.einsum("...ij,...j->...i", R_IC, p_FinC - p_IinC)          # p_FinI = R_IC (p_FinC - p_IinC)
    p_FinG = np.einsum("...ij,...j->...i", R_A, v) + p_A
    H_th = -R_A @ hat(v)
    H_anchor = np.concatenate([H_th, np.broadcast_to(np.eye(3), H_th.shape)], axis=-1)
    return p_FinG, H_anchor, np.broadcast_to(R_A @ R_IC @ J_c, H_th.shape)


def anchored_landmark_jacobians(R_GI: Array, p_IinG: Array, R_CI: Array, p_IinC: Array, theta: Array,
                                R_A: Array, p_A: Array, R_CI_A: Array, p_IinC_A: Array,
                                lin: tuple[Array, Array, Array, Array] | None = None
                                ) -> tuple[Array, Array, Array, Array]:
    """Projection of anchored inverse-depth landmarks ``theta = (α, β, ρ)`` (anchor IMU pose ``R_A, p_A``,
    anchor camera ``R_CI_A, p_IinC_A``) in cameras ``(R_CI, p_IinC)`` of clones ``(R_GI, p_IinG)``, batched.

    Returns ``z (..., 2)`` at the estimate and ``H_x (..., 2, 6)`` (observing clone ``[δθ, δp]``), ``H_A
    (..., 2, 6)`` (anchor clone) and ``H_theta (..., 2, 3)``. With ``lin = (R_lin, p_lin, R_A_lin, p_A_lin)``
    (FEJ) the Jacobians are evaluated at the clones' first estimates, with the point ``p_FinG`` that the
    current ``theta`` gives from the anchor's first estimate — the same point for every clone, so that
    ``H [N_pos, N_yaw] = 0``. When the observing clone is the anchor, add ``H_x`` and ``H_A``.
    """
    p_f, _, _ = anchored_point(theta, R_A, p_A, R_CI_A, p_IinC_A)
    z, _, _, _ = measurement_jacobians(R_GI, p_IinG, R_CI, p_IinC, p_f)
    if lin is not None:
        R_GI, p_IinG, R_A, p_A = lin
    p_l, J_A, J_th = anchored_point(theta, R_A, p_A, R_CI_A, p_IinC_A)
    _, H_th, H_p, H_f = measurement_jacobians(R_GI, p_IinG, R_CI, p_IinC, p_l)
    return z, np.concatenate([H_th, H_p], axis=-1), H_f @ J_A, H_f @ J_th


def anchor_change(theta: Array, R_A: Array, p_A: Array, R_B: Array, p_B: Array, R_CI: Array, p_IinC: Array,
                  lin: tuple[Array, Array, Array, Array] | None = None) -> tuple[Array, Array]:
    """Move anchored landmarks ``theta (..., 3)`` from anchor IMU pose ``(R_A, p_A)`` to ``(R_B, p_B)`` (same
    camera ``R_CI, p_IinC``): the new ``theta'`` (same ``p_FinG``) and ``J = ∂θ'/∂[θ, x_A, x_B] (..., 3, 15)``
    with ``x = [δθ, δp]`` of each anchor clone, at the first estimates ``lin = (R_A, p_A, R_B, p_B)`` when given."""
    p_f, _, _ = anchored_point(theta, R_A, p_A, R_CI, p_IinC)
    P_B = np.einsum("...ij,...j->...i", R_CI @ np.swapaxes(R_B, -1, -2), p_f - p_B) + p_IinC
    theta_B, _ = point_inverse_depth(P_B)
    if lin is not None:
        R_A, p_A, R_B, p_B = lin
    p_l, J_A, J_th = anchored_point(theta, R_A, p_A, R_CI, p_IinC)
    R_CG = R_CI @ np.swapaxes(R_B, -1, -2)
    P_l = np.einsum("...ij,...j->...i", R_CG, p_l - p_B) + p_IinC
    _, J_inv = point_inverse_depth(P_l)
    J_B = np.concatenate(np.broadcast_arrays(R_CI @ hat(np.einsum("...ji,...j->...i", R_B, p_l - p_B)), -R_CG),
                         axis=-1)
    J = np.concatenate([J_inv @ R_CG @ J_th, J_inv @ R_CG @ J_A, J_inv @ J_B], axis=-1)
    return theta_B, J


class SlamManager:
    """The SLAM landmarks of one estimator (ids -> :class:`Landmark`)."""

    def __init__(self, params: SlamParams, ext: Extrinsics, cam_ids: list[int]) -> None:
        if params.parametrization not in PARAMETRIZATIONS:
            raise ValueError(f"unknown SLAM parametrization {params.parametrization!r}")
        self.params = params
        self.ext = ext
        self.cam_ids = list(cam_ids)
        self.landmarks: dict[int, Landmark] = {}
        self.total_initialized = 0
        self.total_marginalized = 0
        self.total_anchor_changes = 0
        #: Online camera-IMU extrinsic blocks (``backend/calibration.py``), one per camera or None; set by the
        #: estimator. With them, landmark updates and initialisations carry the extrinsic Jacobian columns
        #: (global parametrisation only).
        self.ext_blocks: list = []
        #: Diagnostics (off when None): set to a list and every landmark update appends
        #: ``(t_ns, fid, updates_before, nis, dof, accepted)``, every initialisation ``(t_ns, fid, -1, nis, dof, ok)``.
        self.diag: list | None = None

    def _ext(self) -> tuple[list, NDArray[np.int64]]:
        """The estimated extrinsic blocks and, per camera, the index of its block among them (−1: fixed)."""
        blocks = [b for b in self.ext_blocks if b is not None and b.in_state]
        pos = np.full(len(self.cam_ids), -1, dtype=np.int64)
        n = 0
        for c, b in enumerate(self.ext_blocks):
            if b is not None and b.in_state:
                pos[c] = n
                n += 1
        return blocks, pos

    @staticmethod
    def _ext_columns(He: Array, cam: NDArray[np.int64], pos: NDArray[np.int64], n_ext: int) -> Array:
        """Per-observation extrinsic Jacobians ``He (n, 2, 6)`` placed in the slot of each observation's camera:
        ``(n, 2, 6 n_ext)``."""
        col = np.where(pos >= 0, 6 * pos, -1)
        return calib_columns(He[:, None], {}, cam[:, None], np.ones((cam.size, 1), dtype=bool), col, col,
                             6 * n_ext)[:, 0]

    @property
    def anchored(self) -> bool:
        return self.params.parametrization == "anchored_inverse_depth"

    @property
    def ids(self) -> IntArray:
        return np.array(sorted(self.landmarks), dtype=np.int64)

    def positions(self, lms: list[Landmark] | None = None) -> Array:
        """``p_FinG (L, 3)`` of the given landmarks (default: all, in id order) at the current estimate."""
        if lms is None:
            lms = [self.landmarks[int(i)] for i in self.ids]
        if not lms:
            return np.zeros((0, 3))
        values = np.stack([lm.block.value for lm in lms])
        if not self.anchored:
            return values
        R_A = np.stack([lm.anchor.R for lm in lms])
        p_A = np.stack([lm.anchor.p for lm in lms])
        return anchored_point(values, R_A, p_A, self.ext.R_CI[0], self.ext.p_IinC[0])[0]

    def _marginalize(self, sm: StateManager, fid: int) -> None:
        lm = self.landmarks.pop(fid)
        sm.marginalize(lm.block)
        self.total_marginalized += 1

    def marginalize_all(self, sm: StateManager) -> None:
        for fid in list(self.landmarks):
            self._marginalize(sm, fid)

    def change_anchors(self, sm: StateManager, old: PoseClone, new: PoseClone) -> int:
        """Re-anchor every landmark anchored in clone ``old`` to clone ``new`` (before ``old`` is
        marginalised): the same ``p_FinG``, covariance ``J P Jᵀ`` through :meth:`StateManager.reparametrize`.
        Returns the number of landmarks moved."""
        lms = [lm for lm in self.landmarks.values() if lm.anchor is old]
        if not lms or old is new:
            return 0
        theta = np.stack([lm.block.value for lm in lms])
        lin = (old.R_fej, old.p_fej, new.R_fej, new.p_fej) if self.params.use_fej else None
        th_new, J = anchor_change(theta, old.R, old.p, new.R, new.p, self.ext.R_CI[0], self.ext.p_IinC[0], lin)
        for lm, th, Jl in zip(lms, th_new, J):
            sm.reparametrize(lm.block, Jl, [lm.block, old, new])
            lm.block.value = th
            lm.anchor = new
        self.total_anchor_changes += len(lms)
        return len(lms)

    def add_drift(self, sm: StateManager, clone: PoseClone) -> None:
        """Process noise of the landmarks for one frame: a KLT track drifts over the surface (a slowly
        growing, temporally correlated error, ~0.1 px per sqrt(frame) on rendered images; ``docs/backend.md``),
        so the tracked point is modelled as a random walk of ``drift_norm`` (normalised image units) per
        frame, i.e. ``drift_norm · range`` metres laterally; isotropic for ``p_FinG``, ``(drift_norm,
        drift_norm, drift_norm · ρ)`` for ``(α, β, ρ)``. Old observations then lose weight like in a window."""
        p = self.params
        lms = [self.landmarks[int(i)] for i in self.ids]
        if not lms:
            return
        if self.anchored:
            rho = np.stack([lm.block.value[2] for lm in lms])
            q = p.drift_norm ** 2 * np.stack([np.ones_like(rho), np.ones_like(rho), rho ** 2], axis=1)
        else:
            p_C = clone.p + clone.R @ (-self.ext.R_CI[0].T @ self.ext.p_IinC[0])
            rng = np.linalg.norm(self.positions(lms) - p_C, axis=1)
            q = np.repeat(((p.drift_norm * rng) ** 2)[:, None], 3, axis=1)
        sm.add_noise([lm.block for lm in lms], q.reshape(-1))

    # ------------------------------------------------------------------------------------------
    def update(self, sm: StateManager, t_ns: int, db: FeatureDatabase, status: dict[int, str]) -> SlamStats:
        """Update the landmarks with their observations in frame ``t_ns`` (the newest clone), marginalise
        the lost ones, and drop the SLAM ids from the feature database. Anchored landmarks whose anchor is
        the oldest clone of a full window (it is marginalised at the end of this frame) move to the newest
        clone first. Each landmark is χ²-gated on its own rows, then (``robust``) reweighted by its
        leave-one-out distance within the frame's stacked update."""
        st = SlamStats()
        if not self.landmarks:
            return st
        p = self.params
        clone = sm.clones[int(t_ns)]
        if self.anchored and p.window_size and len(sm.clones) > p.window_size:
            self.change_anchors(sm, next(iter(sm.clones.values())), clone)
        if p.drift_norm > 0:
            self.add_drift(sm, clone)
        li, ca, xy = self._take_observations(db, t_ns)
        lms, li, ca, xy = self._drop_unseen(sm, clone, li, ca, xy, st)
        if not lms:
            return st
        Hl, rl, n_obs, blocks_l = self._landmark_systems(clone, lms, li, ca, xy)
        # χ² gate of each landmark on its own rows (its blocks' marginal covariance)
        Psub = sm.cov_batch(blocks_l)                      # (L, D, D)
        S = Hl @ Psub @ np.swapaxes(Hl, 1, 2)
        S[:, np.arange(S.shape[1]), np.arange(S.shape[1])] += 1.0
        gamma = np.einsum("li,li->l", rl, np.linalg.solve(S, rl[..., None])[..., 0])
        gate = p.chi2_multiplier * chi2_95(2 * n_obs)
        w = (gamma <= gate).astype(float)
        acc = np.flatnonzero(w > 0)
        if acc.size:
            blocks, Ab = self._union_system(clone, [blocks_l[j] for j in acc], Hl[acc], rl[acc])
            if p.robust != "none" and acc.size > 1:
                w[acc] = robust_weights(Ab[..., :-1], Ab[..., -1], 2 * n_obs[acc], sm.cov(blocks),
                                        p.robust_threshold * gate[acc], p.robust, p.robust_iterations,
                                        p.robust_min_weight, p.robust_scale == "median")[0]
            if np.any(w[acc] > 0):
                stacked_update(sm, blocks, Ab, w[acc], t_ns)
        if self.diag is not None:
            self.diag.extend((int(t_ns), lm.fid, lm.updates, float(g), int(2 * n), bool(a))
                             for lm, g, n, a in zip(lms, gamma, n_obs, w > 0))
        for fid in self._count_outcomes(lms, w > 0, status, st):
            self._marginalize(sm, fid)
            st.marginalized += 1
            st.lost_ids.append(fid)
        return st

    def _take_observations(self, db: FeatureDatabase, t_ns: int) -> tuple[IntArray, IntArray, Array]:
        """The landmarks' observations in frame ``t_ns``: landmark index (into :attr:`ids`), camera index and
        normalised coordinates; the SLAM ids are removed from that frame of ``db`` (only it holds them)."""
        rec = db.frames.get(int(t_ns), {})
        ids = self.ids
        lm_i, cam_i, xy_l = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)], [np.zeros((0, 2))]
        for c, cam in enumerate(self.cam_ids):
            if cam not in rec or rec[cam][0].size == 0:
                continue
            fid, fxy = rec[cam]
            pos = np.minimum(np.searchsorted(fid, ids), fid.size - 1)
            hit = fid[pos] == ids
            lm_i.append(np.flatnonzero(hit))
            cam_i.append(np.full(int(hit.sum()), c))
            xy_l.append(fxy[pos[hit]])
        for cam, (fid, fxy) in list(rec.items()):
            if fid.size:
                keep = ~np.isin(fid, ids, assume_unique=True)
                rec[cam] = (fid[keep], fxy[keep])
        return np.concatenate(lm_i), np.concatenate(cam_i), np.concatenate(xy_l)

    def _drop_unseen(self, sm: StateManager, clone: PoseClone, li: IntArray, ca: IntArray, xy: Array,
                     st: SlamStats) -> tuple[list[Landmark], IntArray, IntArray, Array]:
        """Marginalise the landmarks not seen in the newest image or behind its camera; returns the others and
        their observations (landmark index now into that list)."""
        ids = self.ids
        all_lms = [self.landmarks[int(i)] for i in ids]
        pf = self.positions(all_lms)
        P_C = np.einsum("nij,nj->ni", self.ext.R_CI[ca] @ clone.R.T, pf[li] - clone.p) + self.ext.p_IinC[ca]
        drop = np.ones(ids.size, dtype=bool)
        drop[li] = False
        drop[li[P_C[:, 2] < 0.5 * self.params.min_depth]] = True
        for fid in ids[drop]:
            self._marginalize(sm, int(fid))
            st.marginalized += 1
            st.lost_ids.append(int(fid))
        live = np.flatnonzero(~drop)                       # indices into ids
        remap = np.full(ids.size, -1)
        remap[live] = np.arange(live.size)
        keep = ~drop[li]
        return [all_lms[i] for i in live], remap[li[keep]], ca[keep], xy[keep]

    def _observation_jacobians(self, clone: PoseClone, lms: list[Landmark], li: IntArray, ca: IntArray
                               ) -> tuple[Array, Array, list[Block]]:
        """Prediction ``z (n, 2)`` and Jacobian ``(n, 2, D)`` of each observation over its landmark's blocks
        ``[clone, anchor clone | landmark]`` (anchored) or ``[clone, landmark, extrinsics...]`` (global), and the
        estimated extrinsic blocks."""
        p = self.params
        R_CI, p_IinC = self.ext.R_CI[ca], self.ext.p_IinC[ca]
        if self.anchored:
            theta = np.stack([lm.block.value for lm in lms])[li]
            anchors = [lm.anchor for lm in lms]
            R_A = np.stack([a.R for a in anchors])[li]
            p_A = np.stack([a.p for a in anchors])[li]
            lin = None
            if p.use_fej:
                lin = (clone.R_fej, clone.p_fej, np.stack([a.R_fej for a in anchors])[li],
                       np.stack([a.p_fej for a in anchors])[li])
            z, Hx, HA, Hf = anchored_landmark_jacobians(clone.R, clone.p, R_CI, p_IinC, theta, R_A, p_A,
                                                        self.ext.R_CI[0], self.ext.p_IinC[0], lin)
            return z, np.concatenate([Hx, HA, Hf], axis=-1), []
        ext_blocks, ext_pos = self._ext()
        pf = self.positions(lms)[li]
        R_l, p_l = (clone.R_fej, clone.p_fej) if p.use_fej else (clone.R, clone.p)
        pf_l = np.stack([lm.block.fej for lm in lms])[li] if p.use_fej else pf
        z = measurement_jacobians(clone.R, clone.p, R_CI, p_IinC, pf)[0]
        _, H_th, H_p, Hf, *He = measurement_jacobians(R_l, p_l, R_CI, p_IinC, pf_l, with_extrinsic=bool(ext_blocks))
        H = np.concatenate([H_th, H_p, Hf], axis=-1)
        if ext_blocks:
            H = np.concatenate([H, self._ext_columns(He[0], ca, ext_pos, len(ext_blocks))], axis=-1)
        return z, H, ext_blocks

    def _landmark_systems(self, clone: PoseClone, lms: list[Landmark], li: IntArray, ca: IntArray, xy: Array
                          ) -> tuple[Array, Array, IntArray, list[list[Block]]]:
        """Whitened padded per-landmark systems ``H (L, 2C, D)``, ``r (L, 2C)`` (zero rows where a camera is
        missing), the observation counts and each landmark's blocks (an anchor equal to the clone repeats its
        columns: they add up, in the gate as in the stacked update)."""
        z, Hobs, ext_blocks = self._observation_jacobians(clone, lms, li, ca)
        L, C, D = len(lms), len(self.cam_ids), Hobs.shape[-1]
        order = np.lexsort((ca, li))
        li, ca, z, Hobs, xy = li[order], ca[order], z[order], Hobs[order], xy[order]
        slot = np.arange(li.size) - np.searchsorted(li, np.arange(L))[li]   # rank within its landmark
        res = xy - z
        if self.ext.cameras is not None and self.params.noise_model == "pixel":   # backend.msckf.noise_jacobians
            Jn = noise_jacobians(self.ext.cameras, xy, ca, None, self.params.focal_px)
            Hobs, res = Jn @ Hobs, np.einsum("nij,nj->ni", Jn, res)
        Hl = np.zeros((L, C, 2, D))
        rl = np.zeros((L, C, 2))
        Hl[li, slot] = Hobs
        rl[li, slot] = res
        sigma = self.params.sigma_norm
        blocks_l = [[clone, lm.anchor, lm.block] if self.anchored else [clone, lm.block, *ext_blocks] for lm in lms]
        return Hl.reshape(L, 2 * C, D) / sigma, rl.reshape(L, 2 * C) / sigma, np.bincount(li, minlength=L), blocks_l

    @staticmethod
    def _union_system(clone: PoseClone, blocks_l: list[list[Block]], Hl: Array, rl: Array
                      ) -> tuple[list[Block], Array]:
        """The landmarks' systems over the union of their blocks ``[clone, anchors, landmarks, extrinsics]``:
        the blocks and ``[H | r] (L, n, Σ sizes + 1)``."""
        cols = Columns([clone, *dict.fromkeys(b for bl in blocks_l for b in bl[1:] if b is not clone)])
        gcol = np.stack([np.concatenate([np.arange(cols[b].start, cols[b].stop) for b in bl]) for bl in blocks_l])
        nb, n, D = Hl.shape
        Ab = np.zeros((nb, n, cols.size + 1))
        jj, rr = np.arange(nb)[:, None], np.arange(n)[None, :]
        for c in range(D):             # for one local column the target columns differ per landmark
            Ab[jj, rr, gcol[:, c:c + 1]] += Hl[:, :, c]
        Ab[..., -1] = rl
        return cols.blocks, Ab

    def _count_outcomes(self, lms: list[Landmark], accept: NDArray[np.bool_], status: dict[int, str],
                        st: SlamStats) -> list[int]:
        """Update counters and statuses; returns the ids to marginalise (failed ``max_fails`` times in a row, or
        retired after ``max_updates``: the rest of the track becomes a new MSCKF feature)."""
        p = self.params
        out = []
        for lm, a in zip(lms, accept):
            if a:
                lm.fails = 0
                lm.updates += 1
                status[lm.fid] = "slam"
                st.updated += 1
                if p.max_updates and lm.updates >= p.max_updates:
                    out.append(lm.fid)
            else:
                lm.fails += 1
                st.rejected += 1
                status[lm.fid] = "slam_rejected_chi2"
                if lm.fails >= p.max_fails:
                    out.append(lm.fid)
        return out

    # ------------------------------------------------------------------------------------------
    def candidates(self, db: FeatureDatabase, t_ns: int | None, cand: IntArray) -> IntArray:
        """Feature ids that may become landmarks now: ``cand`` (the estimator's features of the oldest
        clone) and, when ``min_track`` is shorter than the window, every feature of the newest frame."""
        p = self.params
        if t_ns is not None and p.window_size and p.min_track <= p.window_size:
            cand = np.union1d(cand, db.frame_ids(int(t_ns)))
        return np.setdiff1d(np.asarray(cand, dtype=np.int64), self.ids)

    def _spread_order(self, obs, newest: PoseClone, K: int, n: int) -> IntArray:
        """Greedy farthest-point choice of ``n`` candidates in the newest image (first camera): each next one
        is the candidate farthest from the landmarks already in the state and those chosen before it."""
        here = (obs.clone_idx == K - 1) & (obs.cam_idx == 0) & obs.mask
        has = here.any(axis=1)
        xy = np.where(has[:, None], obs.xy[np.arange(len(obs)), np.argmax(here, axis=1)], np.inf)
        if self.landmarks:
            pf = self.positions()
            P_C = (self.ext.R_CI[0] @ newest.R.T @ (pf - newest.p).T).T + self.ext.p_IinC[0]
            ref = P_C[:, :2] / np.maximum(P_C[:, 2:3], 1e-6)
            dmin = np.min(np.linalg.norm(xy[:, None] - ref[None], axis=-1), axis=1)
        else:
            dmin = np.full(len(obs), np.inf)
        dmin = np.where(has, dmin, -1.0)           # candidates not in the newest image come last
        order = []
        for _ in range(min(n, len(obs))):
            j = int(np.argmax(np.where(np.isposinf(dmin), 1e9, dmin)))
            order.append(j)
            dmin = np.minimum(dmin, np.linalg.norm(xy - xy[j], axis=1) if has[j] else dmin)
            dmin[j] = -np.inf
        return np.array(order, dtype=np.int64)

    def initialize(self, sm: StateManager, clones: list[PoseClone], db: FeatureDatabase, cand: IntArray,
                   status: dict[int, str], t_ns: int | None = None) -> IntArray:
        """Turn up to the free room of the candidate feature ids ``cand`` (long tracks; see
        :meth:`candidates`) into landmarks. Returns the ids that became landmarks (their observations are
        removed from ``db``). Anchored landmarks are anchored in the first camera of the newest clone.

        Steps: choose candidates, triangulate, build each one's whitened system over ``[landmark | clones |
        extrinsics]`` (the landmarks' track model over the window: white noise and drift), split it by a QR of
        the landmark columns, χ²-gate (and reweigh) the null-space rows; the first ``room`` that pass entirely
        update the clones with those rows and are initialised from their three invertible rows (see the module
        docstring)."""
        p = self.params
        none = np.zeros(0, dtype=np.int64)
        room = p.max_features - len(self.landmarks)
        if room <= 0 or np.size(cand) == 0:
            return none
        obs = self._init_candidates(db, clones, t_ns, cand, room)
        if obs is None:
            return none
        tri = triangulate_features(clones, obs, self.ext, p)
        if not np.any(tri.ok):
            return none
        obs = obs.subset(tri.ok)                            # keeps the priority order
        A, cols, values, ok = self._init_systems(clones, obs, tri.p_G[tri.ok])
        nullspace_project(A, 3)
        proj, n_rows = A[:, 3:, 3:], 2 * obs.mask.sum(axis=1) - 3
        gamma, w, _, _ = gate_and_weigh(proj, n_rows, sm.cov(cols.blocks), *p.gate_options())
        ok &= w == 1.0                                      # down-weighted ones are left to the MSCKF
        if self.diag is not None:
            self.diag.extend((int(t_ns or 0), int(f), -1, float(g), int(n), bool(o))
                             for f, g, n, o in zip(obs.ids, gamma, n_rows, ok))
        sel = np.flatnonzero(ok)[:room]
        if sel.size == 0:
            return none
        # 1. the null-space rows update the clones (exactly the MSCKF update of these features)
        xblocks = cols.blocks
        before = [(c.R.copy(), c.p.copy()) for c in xblocks]
        stacked_update(sm, xblocks, proj[sel], np.ones(sel.size), t_ns)
        dth = so3_log(np.stack([R0.T @ c.R for c, (R0, _) in zip(xblocks, before)]))
        dp = np.stack([c.p - p0 for c, (_, p0) in zip(xblocks, before)])
        dx = np.concatenate([dth, dp], axis=1).reshape(-1)
        # 2. the three invertible rows initialise each landmark (P_ff, P_xf), one after the other
        anchor = clones[-1]
        for j in sel:
            fid, top = int(obs.ids[j]), A[j, :3]
            Rf, Hx1, r1 = top[:, 0:3], top[:, 3:-1], top[:, -1]
            block = VectorBlock(values[j] + np.linalg.solve(Rf, r1 - Hx1 @ dx), name=f"slam_{fid}",
                                world_point=not self.anchored)
            sm.add_invertible(block, xblocks, Rf, Hx1, r1, 1.0)
            self.landmarks[fid] = Landmark(fid, block, anchor=anchor if self.anchored else None)
            status[fid] = "slam"
        ids = np.sort(obs.ids[sel])
        db.remove_features(ids)
        self.total_initialized += len(ids)
        return ids

    def _init_candidates(self, db: FeatureDatabase, clones: list[PoseClone], t_ns: int | None, cand: IntArray,
                         room: int) -> FeatureObs | None:
        """The observations of the candidates with tracks of ``min_track`` clones, at most ``2 room`` of them
        (some fail the checks) in priority order (``selection``); None when there are none."""
        p = self.params
        cand = self.candidates(db, t_ns, cand)
        if cand.size == 0:
            return None
        obs = db.gather(cand, [c.t_ns for c in clones], self.cam_ids)
        ok = obs.n_clones >= p.min_track
        if not np.any(ok):
            return None
        obs = obs.subset(ok)
        if len(obs) <= 2 * room:
            return obs
        if p.selection == "spread":
            order = self._spread_order(obs, clones[-1], len(clones), 2 * room)
        else:  # longest tracks first, then most observations
            order = np.lexsort((-obs.mask.sum(axis=1), -obs.n_clones))[:2 * room]
        return obs.take(order)

    def _init_systems(self, clones: list[PoseClone], obs: FeatureObs, p_f: Array
                      ) -> tuple[Array, Columns, Array, NDArray[np.bool_]]:
        """Whitened systems ``[H_f | H_x | r] (F, 2M, cols.size + 1)`` of the candidates (triangulated at ``p_f``)
        over ``cols`` = ``[clones, extrinsics]`` after the three landmark columns (``p_FinG``, or ``(α, β, ρ)``
        in the newest clone's first camera), the landmark values, and which candidates are usable (anchored:
        in front of the anchor camera)."""
        p, ext = self.params, self.ext
        F, M = obs.mask.shape
        ci, cc = obs.clone_idx, obs.cam_idx
        R_GI = np.stack([c.R for c in clones])[ci]
        p_I = np.stack([c.p for c in clones])[ci]
        R_l = np.stack([c.R_fej for c in clones])[ci] if p.use_fej else R_GI
        p_l = np.stack([c.p_fej for c in clones])[ci] if p.use_fej else p_I
        ok = np.ones(F, dtype=bool)
        if self.anchored:
            anchor = clones[-1]
            cols = Columns(list(clones), lead=3)
            P_FinA = (p_f - anchor.p) @ anchor.R @ ext.R_CI[0].T + ext.p_IinC[0]
            ok = P_FinA[:, 2] >= 0.5 * p.min_depth
            values, _ = point_inverse_depth(np.where(ok[:, None], P_FinA, 1.0))
            lin = (R_l, p_l, anchor.R_fej, anchor.p_fej) if p.use_fej else None
            z, Hx, HA, Hf = anchored_landmark_jacobians(R_GI, p_I, ext.R_CI[cc], ext.p_IinC[cc], values[:, None],
                                                        anchor.R, anchor.p, ext.R_CI[0], ext.p_IinC[0], lin)
            A = assemble(cols, clones, obs, Hf, Hx, obs.xy - z)
            A[..., cols[anchor]] += HA * obs.mask[..., None, None]
        else:
            ext_blocks, ext_pos = self._ext()
            cols = Columns(list(clones) + ext_blocks, lead=3)
            values = p_f
            z = measurement_jacobians(R_GI, p_I, ext.R_CI[cc], ext.p_IinC[cc], p_f[:, None])[0]
            _, H_th, H_p, Hf, *He = measurement_jacobians(R_l, p_l, ext.R_CI[cc], ext.p_IinC[cc], p_f[:, None],
                                                          with_extrinsic=bool(ext_blocks))
            Hx = np.concatenate([H_th, H_p], axis=-1)
            H_cal = None
            if ext_blocks:
                col = np.where(ext_pos >= 0, 6 * ext_pos, -1)
                H_cal = calib_columns(He[0], {}, cc, obs.mask, col, col, 6 * len(ext_blocks))
            A = assemble(cols, clones, obs, Hf, Hx, obs.xy - z, H_cal)
        to_pixel_domain(A, ext, obs.xy, cc, obs.mask, p.focal_px, p.noise_model)
        whiten(A, p.sigma_norm, obs.ages(), obs.mask, p.drift_norm)
        return A.reshape(F, 2 * M, -1), cols, values, ok
