"""SLAM features: long-lived landmarks in the EKF state, hybrid with the MSCKF (issue 8, item 1).

The lecture's "EKF with feature points in the state", in OpenVINS's hybrid design:

* **Selection.** A feature whose track spans the whole window (it would be an MSCKF feature of the oldest
  clone, ``min_track`` distinct clones) becomes a SLAM landmark while there is room (``max_features``).
* **Parametrisation.** A global 3D position ``p_FinG`` (:class:`~backend.state.VectorBlock`, 3 dof,
  additive). Chosen over anchored inverse depth because it does not depend on a clone, so marginalising
  the oldest clone needs no anchor change. FEJ: the landmark's first estimate (its triangulated value)
  is used in the Jacobians, together with the clones' first estimates.
* **Initialisation** (OpenVINS ``StateHelper::initialize``). The feature's stacked observations over the
  window give ``r = H_x δx + H_f δf + n``. A QR of ``H_f`` (``Qᵀ H_f = [R_f; 0]``) splits the rows: the
  last ``2n - 3`` (the MSCKF null-space part) update the clones, χ²-gated like an MSCKF feature; the first
  three, ``r₁ = R_f δf + H_x1 δx + n₁`` with invertible ``R_f``, initialise the landmark after that update:
  ``P_ff = R_f⁻¹ (H_x1 P H_x1ᵀ + σ² I) R_f⁻ᵀ``, ``P_xf = −P H_x1ᵀ R_f⁻ᵀ``, ``f += R_f⁻¹ (r₁ − H_x1 δx)``.
* **Update.** Each frame, every landmark seen in the new image (mono or stereo: 2 or 4 rows) is linearised
  at the newest clone; each passes a χ² gate at 95 % on its own rows, then one stacked EKF update.
* **Marginalisation.** A landmark not seen in the new image, behind the camera, or failing the gate
  ``max_fails`` frames in a row is marginalised (:meth:`StateManager.marginalize`).

The feature database keeps no observations of SLAM ids, so a feature is never used twice.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from backend.features import FeatureDatabase
from backend.msckf import Extrinsics, chi2_95, compress, measurement_jacobians
from backend.state import PoseClone, StateManager, VectorBlock
from backend.triangulation import triangulate
from vio.geometry import so3_log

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


@dataclass
class Landmark:
    fid: int
    block: VectorBlock
    fails: int = 0
    updates: int = 0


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


class SlamManager:
    """The SLAM landmarks of one estimator (ids -> :class:`Landmark`)."""

    def __init__(self, params: SlamParams, ext: Extrinsics, cam_ids: list[int]) -> None:
        self.params = params
        self.ext = ext
        self.cam_ids = list(cam_ids)
        self.landmarks: dict[int, Landmark] = {}
        self.total_initialized = 0
        self.total_marginalized = 0

    @property
    def ids(self) -> IntArray:
        return np.array(sorted(self.landmarks), dtype=np.int64)

    def _marginalize(self, sm: StateManager, fid: int) -> None:
        lm = self.landmarks.pop(fid)
        sm.marginalize(lm.block)
        self.total_marginalized += 1

    def marginalize_all(self, sm: StateManager) -> None:
        for fid in list(self.landmarks):
            self._marginalize(sm, fid)

    # ------------------------------------------------------------------------------------------
    def update(self, sm: StateManager, t_ns: int, db: FeatureDatabase, status: dict[int, str]) -> SlamStats:
        """Update the landmarks with their observations in frame ``t_ns`` (the newest clone), marginalise
        the lost ones, and drop the SLAM ids from the feature database."""
        st = SlamStats()
        if not self.landmarks:
            return st
        p = self.params
        clone = sm.clones[int(t_ns)]
        rec = db.frames.get(int(t_ns), {})
        ids = self.ids
        lm_i, cam_i, xy_l = [], [], []
        for c, cam in enumerate(self.cam_ids):
            if cam not in rec:
                continue
            fid, fxy = rec[cam]
            if fid.size == 0:
                continue
            pos = np.minimum(np.searchsorted(fid, ids), fid.size - 1)
            hit = fid[pos] == ids
            lm_i.append(np.flatnonzero(hit))
            cam_i.append(np.full(int(hit.sum()), c))
            xy_l.append(fxy[pos[hit]])
        for cam, (fid, fxy) in list(rec.items()):       # only this frame holds SLAM ids (see initialize)
            if fid.size:
                keep = ~np.isin(fid, ids, assume_unique=True)
                rec[cam] = (fid[keep], fxy[keep])
        li = np.concatenate(lm_i) if lm_i else np.zeros(0, dtype=np.int64)
        ca = np.concatenate(cam_i) if cam_i else np.zeros(0, dtype=np.int64)
        xy = np.concatenate(xy_l) if xy_l else np.zeros((0, 2))
        # landmarks not seen now, or behind the camera: marginalise
        pf = np.stack([self.landmarks[int(i)].block.value for i in ids])
        R_CI, p_IinC = self.ext.R_CI[ca], self.ext.p_IinC[ca]
        P_C = np.einsum("nij,nj->ni", R_CI @ clone.R.T, pf[li] - clone.p) + p_IinC
        seen = np.zeros(ids.size, dtype=bool)
        seen[li] = True
        behind = np.zeros(ids.size, dtype=bool)
        behind[li[P_C[:, 2] < 0.5 * p.min_depth]] = True
        drop = ~seen | behind
        for fid in ids[drop]:
            self._marginalize(sm, int(fid))
            st.marginalized += 1
            st.lost_ids.append(int(fid))
        keep_obs = ~drop[li]
        if not np.any(keep_obs):
            return st
        live = np.flatnonzero(~drop)                       # indices into ids
        remap = np.full(ids.size, -1)
        remap[live] = np.arange(live.size)
        li, ca, xy, R_CI, p_IinC = remap[li[keep_obs]], ca[keep_obs], xy[keep_obs], R_CI[keep_obs], p_IinC[keep_obs]
        lms = [self.landmarks[int(ids[i])] for i in live]
        L, C = len(lms), len(self.cam_ids)
        pf = pf[live]
        if p.use_fej:
            fej = np.stack([lm.block.fej for lm in lms])
            z, Hx, Hf = landmark_jacobians(clone.R, clone.p, R_CI, p_IinC, pf[li], clone.R_fej, clone.p_fej, fej[li])
        else:
            z, Hx, Hf = landmark_jacobians(clone.R, clone.p, R_CI, p_IinC, pf[li])
        # padded per-landmark systems (L, 2C, 9): [H_clone | H_landmark], zero rows where a camera is missing
        order = np.lexsort((ca, li))
        li, ca, z, Hx, Hf, xy = li[order], ca[order], z[order], Hx[order], Hf[order], xy[order]
        first = np.searchsorted(li, np.arange(L))
        slot = np.arange(li.size) - first[li]            # rank of each observation within its landmark
        Hl = np.zeros((L, C, 2, 9))
        rl = np.zeros((L, C, 2))
        Hl[li, slot, :, 0:6] = Hx
        Hl[li, slot, :, 6:9] = Hf
        rl[li, slot] = xy - z
        Hl = Hl.reshape(L, 2 * C, 9)
        rl = rl.reshape(L, 2 * C)
        n_obs = np.bincount(li, minlength=L)
        sigma2 = p.sigma_norm ** 2
        cidx = np.arange(clone.offset, clone.offset + 6)
        idx = np.concatenate([np.broadcast_to(cidx, (L, 6)),
                              np.array([lm.block.offset for lm in lms])[:, None] + np.arange(3)], axis=1)
        Psub = sm.P[idx[:, :, None], idx[:, None, :]]     # (L, 9, 9)
        S = Hl @ Psub @ np.swapaxes(Hl, 1, 2)
        S[:, np.arange(2 * C), np.arange(2 * C)] += sigma2
        gamma = np.einsum("li,li->l", rl, np.linalg.solve(S, rl[..., None])[..., 0])
        accept = gamma <= p.chi2_multiplier * chi2_95(2 * n_obs)
        failed = []
        for j, lm in enumerate(lms):
            if accept[j]:
                lm.fails = 0
                lm.updates += 1
                status[lm.fid] = "slam"
            else:
                lm.fails += 1
                st.rejected += 1
                status[lm.fid] = "slam_rejected_chi2"
                if lm.fails >= p.max_fails:
                    failed.append(lm.fid)
        acc = np.flatnonzero(accept)
        if acc.size:
            nb = acc.size
            Hbig = np.zeros((nb, 2 * C, 6 + 3 * nb))
            Hbig[:, :, 0:6] = Hl[acc, :, 0:6]
            for j in range(3):
                Hbig[np.arange(nb), :, 6 + 3 * np.arange(nb) + j] = Hl[acc, :, 6 + j]
            rows = (np.arange(2 * C)[None, :] < 2 * n_obs[acc][:, None]).reshape(-1)
            sm.update([clone, *[lms[j].block for j in acc]], Hbig.reshape(nb * 2 * C, -1)[rows],
                      rl[acc].reshape(-1)[rows], sigma2, t_ns=t_ns)
            st.updated = nb
        for fid in failed:
            self._marginalize(sm, fid)
            st.marginalized += 1
            st.lost_ids.append(fid)
        return st

    # ------------------------------------------------------------------------------------------
    def initialize(self, sm: StateManager, clones: list[PoseClone], db: FeatureDatabase, cand: IntArray,
                   status: dict[int, str], t_ns: int | None = None) -> IntArray:
        """Turn up to the free room of the candidate feature ids ``cand`` (long tracks) into landmarks.
        Returns the ids that became landmarks (their observations are removed from ``db``)."""
        p = self.params
        room = p.max_features - len(self.landmarks)
        if room <= 0 or cand.size == 0:
            return np.zeros(0, dtype=np.int64)
        obs = db.gather(np.asarray(cand, dtype=np.int64), [c.t_ns for c in clones], self.cam_ids)
        ok = obs.n_clones >= p.min_track
        if not np.any(ok):
            return np.zeros(0, dtype=np.int64)
        obs = obs.subset(ok)
        if len(obs) > room:  # longest tracks first, then most observations
            order = np.lexsort((-obs.mask.sum(axis=1), -obs.n_clones))[:room]
            keep = np.zeros(len(obs), dtype=bool)
            keep[order] = True
            obs = obs.subset(keep)
        K = len(clones)
        ext = self.ext
        R_GI = np.stack([c.R for c in clones])
        p_I = np.stack([c.p for c in clones])
        R_IC = np.swapaxes(ext.R_CI, -1, -2)
        p_CinI = -np.einsum("cij,cj->ci", R_IC, ext.p_IinC)
        ci, cc, mask = obs.clone_idx, obs.cam_idx, obs.mask
        R_GC = (R_GI[:, None] @ R_IC[None])[ci, cc]
        p_CinG = (p_I[:, None] + np.einsum("kij,cj->kci", R_GI, p_CinI))[ci, cc]
        tri = triangulate(R_GC, p_CinG, obs.xy, mask, min_depth=p.min_depth, max_depth=p.max_depth,
                          min_parallax_rad=p.min_parallax_rad, max_reproj=p.max_reproj)
        if not np.any(tri.ok):
            return np.zeros(0, dtype=np.int64)
        sigma2 = p.sigma_norm ** 2
        P_cc = sm.cov(clones)
        R_fej = np.stack([c.R_fej for c in clones])
        p_fej = np.stack([c.p_fej for c in clones])
        tops, bottoms, new = [], [], []
        for f in np.flatnonzero(tri.ok):
            m = mask[f]
            k, c = ci[f][m], cc[f][m]
            pf = tri.p_G[f]
            if p.use_fej:
                z, Hx, Hf = landmark_jacobians(R_GI[k], p_I[k], ext.R_CI[c], ext.p_IinC[c], pf, R_fej[k], p_fej[k])
            else:
                z, Hx, Hf = landmark_jacobians(R_GI[k], p_I[k], ext.R_CI[c], ext.p_IinC[c], pf)
            n = int(m.sum())
            A = np.zeros((2 * n, 3 + 6 * K + 1))
            A[:, 0:3] = Hf.reshape(2 * n, 3)
            Ax = A[:, 3:3 + 6 * K].reshape(n, 2, K, 6)
            Ax[np.arange(n), :, k, :] = Hx
            A[:, -1] = (obs.xy[f][m] - z).reshape(-1)
            Q, _ = np.linalg.qr(A[:, 0:3], mode="complete")
            A = Q.T @ A
            Hb, rb = A[3:, 3:-1], A[3:, -1]
            S = Hb @ P_cc @ Hb.T + sigma2 * np.eye(Hb.shape[0])
            gamma = float(rb @ np.linalg.solve(S, rb))
            if gamma > p.chi2_multiplier * float(chi2_95(np.array([Hb.shape[0]]))[0]):
                continue  # left to the MSCKF, which gates it again
            tops.append(A[:3])
            bottoms.append(A[3:, 3:])
            new.append((int(obs.ids[f]), pf))
        if not new:
            return np.zeros(0, dtype=np.int64)
        # 1. the null-space rows update the clones (exactly the MSCKF update of these features)
        before = [(c.R.copy(), c.p.copy()) for c in clones]
        Ab = np.concatenate(bottoms, axis=0)
        if Ab.shape[0] > Ab.shape[1]:
            Ab = compress(Ab)
        sm.update(clones, Ab[:, :-1], Ab[:, -1], sigma2, t_ns=t_ns)
        dth = so3_log(np.stack([R0.T @ c.R for c, (R0, _) in zip(clones, before)]))
        dp = np.stack([c.p - p0 for c, (_, p0) in zip(clones, before)])
        dx = np.concatenate([dth, dp], axis=1).reshape(-1)
        # 2. the three invertible rows initialise each landmark (P_ff, P_xf), one after the other
        cidx = sm._index(clones)
        for (fid, pf), top in zip(new, tops):
            Rf, Hx1, r1 = top[:, 0:3], top[:, 3:-1], top[:, -1]
            Rf_inv = np.linalg.inv(Rf)
            PH = sm.P[:, cidx] @ Hx1.T                               # (dim, 3)
            P_ff = Rf_inv @ (Hx1 @ PH[cidx] + sigma2 * np.eye(3)) @ Rf_inv.T
            cross = -PH @ Rf_inv.T
            value = pf + Rf_inv @ (r1 - Hx1 @ dx)
            block = VectorBlock(value, name=f"slam_{fid}")
            sm.add_block(block, 0.5 * (P_ff + P_ff.T), cross)
            self.landmarks[fid] = Landmark(fid, block)
            status[fid] = "slam"
        ids = np.array(sorted(f for f, _ in new), dtype=np.int64)
        db.remove_features(ids)
        self.total_initialized += len(ids)
        return ids
