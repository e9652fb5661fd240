"""Zero-velocity update (ZUPT): detect a standstill and hold the state still (OpenVINS ``UpdaterZeroVelocity``).

**Detector** (per frame, over the IMU readings since the previous frame and the image disparity):

* IMU, ``imu_test="chi2"`` (default): the zero-motion residual of the window means,
  ``r = [ω̄_m − b̂_g ; ā_m − b̂_a + R̂_GIᵀ g]`` (6 rows, true value 0), with noise
  ``R = noise_multiplier · diag(σ_g,d², σ_a,d²) / n`` (``σ_d`` the per-sample white noise, ``n`` readings)
  and the state's uncertainty, ``S = H P Hᵀ + R``; still when ``rᵀ S⁻¹ r < chi2_multiplier · χ²₀.₉₅(6)``.
  ``imu_test="statistic"``: the older test, :func:`backend.init.imu_still_statistic` (``rᵀ R⁻¹ r / 6``
  without ``P``) below ``imu_threshold``. Hysteresis: while the previous frame was still, the IMU
  threshold is ``release_multiplier`` times wider (otherwise the 5 % tail of the χ² would break a
  standstill every 20 frames).
* images: the median feature displacement over the last ``disparity_frames`` frames below
  ``max_disparity_px`` (computed by the estimator, passed in).
* ``detector`` combines them: ``"both"`` (IMU and images, default), ``"imu"``, ``"disparity"``, or
  ``"either"`` (as OpenVINS: a small disparity overrides a failed IMU test).

**Update** (one stacked EKF update of the IMU state and two clones, χ²-gated at 95 % with
``chi2_multiplier`` as a last guard against false detections):

* ``v = 0`` with ``σ_v`` (always);
* with ``hold`` (default): zero motion between a reference clone and the new clone,
  ``Log(R_refᵀ R_new) = 0`` (``σ_hold_theta``) and ``p_new − p_ref = 0`` (``σ_hold_p``); ``H`` on
  ``[δθ, δp]`` of the two clones: ``[−J_r⁻¹(φ) ΔRᵀ, 0 ; 0, −I]`` and ``[J_r⁻¹(φ), 0 ; 0, I]`` with
  ``ΔR = R_refᵀ R_new``, ``φ = Log ΔR`` (FEJ values when ``use_fej``). The reference is the previous
  clone (``hold_to="previous"``, default) or the *anchor*, the newest clone before the first still frame
  of this standstill (``hold_to="anchor"``: one relative constraint repeated every frame). After the
  update, a previous clone that was itself made during the standstill is marginalised (and its frame
  dropped from the feature database): clones without parallax do not pile up in the window, which keeps
  the clones from before the stop for the MSCKF updates of the features tracked through it (OpenVINS
  does not clone while stationary). Not in the standstill right after a static initialisation (no motion
  seen yet): there every clone is a still one, nothing is to be protected, and the window slides as usual
  (long stereo tracks of the still start can then become SLAM landmarks). With ``skip_msckf`` the
  features lost while held are dropped instead of being used in an MSCKF update;
* with ``imu_update`` (off by default): the IMU residual above as a measurement (FEJ rotation when
  ``use_fej``; ``H`` = the residual's Jacobian: ``−I`` on ``δb_g`` and ``δb_a``, ``[R̂ᵀ g]×`` on ``δθ``).
  OpenVINS uses it *instead of* propagating while still; here the estimator has already propagated with
  the same readings before the ZUPT, so their noise is used twice (as process noise and as measurement
  noise) — on the benchmark it does not lower the drift (``docs/zupt.md``).

The rows only involve differences of clone poses, the velocity and gravity, so the global position and
yaw stay unobservable (tested: ``H N = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from backend.config import ZuptConfig
from backend.features import FeatureDatabase
from backend.init import imu_still_statistic
from backend.msckf import chi2_95
from backend.state import Columns, ImuState, PoseClone, StateManager
from vio.geometry import hat, so3_log, so3_right_jacobian_inv
from vio.imu import ImuNoise

Array = NDArray[np.float64]

@dataclass
class ZuptDecision:
    still: bool
    imu_still: bool
    disparity_still: bool
    imu_chi2: float                     # rᵀ S⁻¹ r (chi2 test) or the statistic
    imu_threshold: float
    disparity_px: float
    info: dict = field(default_factory=dict)


def imu_zero_motion_residual(gyro: Array, accel: Array, imu: ImuState, noise: ImuNoise, g: Array,
                             noise_multiplier: float = 1.0, use_fej: bool = True) -> tuple[Array, Array, Array]:
    """Zero-motion residual ``h = [ω̄_m − b_g ; ā_m − b_a + R_GIᵀ g]`` (true value 0) from the means of a
    window of readings: ``(H = ∂h/∂δx (6x15 over the IMU error [δθ, δp, δv, δbg, δba]), h (6), R (6, diagonal))``."""
    n = gyro.shape[0]
    d = noise.discrete()
    R_GI = imu.R
    R_lin = imu.R_fej if use_fej else imu.R
    r = np.concatenate([gyro.mean(axis=0) - imu.bg, accel.mean(axis=0) - imu.ba + R_GI.T @ g])
    H = np.zeros((6, 15))
    H[0:3, ImuState.BG] = -np.eye(3)
    H[3:6, ImuState.TH] = hat(R_lin.T @ g)     # R = R̂ Exp(δθ): Rᵀg ≈ R̂ᵀg + [R̂ᵀg]× δθ
    H[3:6, ImuState.BA] = -np.eye(3)
    R = noise_multiplier * np.r_[np.full(3, d["gyro_noise"] ** 2), np.full(3, d["accel_noise"] ** 2)] / max(n, 1)
    return H, r, R


def zero_motion_pose_residual(prev: PoseClone, new: PoseClone, use_fej: bool = True) -> tuple[Array, Array]:
    """Zero motion between two clones, ``h = [Log(R_prevᵀ R_new) ; p_new − p_prev]`` (true value 0):
    ``(H = ∂h/∂δx (6x12 over [δθ_prev, δp_prev, δθ_new, δp_new]), r = −h (the EKF residual))``."""
    dR = prev.R.T @ new.R
    phi = so3_log(dR)
    dR_lin = prev.R_fej.T @ new.R_fej if use_fej else dR
    Jinv = so3_right_jacobian_inv(so3_log(dR_lin))
    H = np.zeros((6, 12))
    H[0:3, 0:3] = -Jinv @ dR_lin.T
    H[0:3, 6:9] = Jinv
    H[3:6, 3:6] = -np.eye(3)
    H[3:6, 9:12] = np.eye(3)
    r = -np.concatenate([phi, new.p - prev.p])
    return H, r


class ZeroVelocityUpdater:
    """Detects a standstill and updates the state (module docstring); one per estimator."""

    def __init__(self, params: ZuptConfig, noise: ImuNoise, g: Array, use_fej: bool = True) -> None:
        params.validate()
        self.params = params
        self.use_fej = bool(use_fej)
        self.noise = noise
        self.g = np.asarray(g, dtype=float)
        #: time of the newest clone if it was made during a standstill (it may be marginalised next frame)
        self.held_t_ns: int | None = None
        #: the clone the standstill is held to (the newest clone before the first still frame)
        self.anchor_t_ns: int | None = None
        self.last: ZuptDecision | None = None
        self.n_updates = 0
        self.n_rejected = 0
        #: a frame was detected as moving since the start (before that every clone is a still one, so
        #: there are no pre-stop clones to protect and the window slides as usual)
        self.seen_motion = False

    def reset(self) -> None:
        self.held_t_ns = None
        self.anchor_t_ns = None

    # -----------------------------------------------------------------------------------------
    def detect(self, sm: StateManager, gyro: Array, accel: Array, disparity_px: float) -> ZuptDecision:
        p = self.params
        imu = sm.imu
        if gyro.shape[0] == 0:
            return ZuptDecision(False, False, False, np.inf, np.inf, disparity_px)
        if p.imu_test == "chi2":
            H, r, R = imu_zero_motion_residual(gyro, accel, imu, self.noise, self.g, p.noise_multiplier, self.use_fej)
            S = H @ sm.cov([imu]) @ H.T + np.diag(R)
            stat = float(r @ np.linalg.solve(S, r))
            thr = float(p.chi2_multiplier * chi2_95(np.array([6]))[0])
        else:
            noise = self.noise.scaled(np.sqrt(p.noise_multiplier))
            stat = imu_still_statistic(gyro, accel, imu.R, imu.bg, imu.ba, noise, self.g)
            thr = p.imu_threshold
        if self.held_t_ns is not None:
            thr *= p.release_multiplier  # hysteresis: a 5 % tail of the χ² does not break a standstill
        imu_ok = stat < thr
        disp_ok = disparity_px < p.max_disparity_px
        still = {"both": imu_ok and disp_ok, "imu": imu_ok, "disparity": disp_ok,
                 "either": imu_ok or disp_ok}[p.detector]
        return ZuptDecision(bool(still), bool(imu_ok), bool(disp_ok), stat, thr, disparity_px)

    def update(self, sm: StateManager, db: FeatureDatabase | None, t_prev: int, t_ns: int, gyro: Array,
               accel: Array) -> bool:
        """The stacked zero-velocity update at frame ``t_ns`` (the new clone ``t_ns`` exists); True if applied."""
        p = self.params
        imu = sm.imu
        blocks: list = [imu]
        rows_H: list[Array] = []
        rows_r: list[Array] = []
        rows_R: list[Array] = []
        prev = sm.clones.get(int(t_prev))
        new = sm.clones.get(int(t_ns))
        anchor = sm.clones.get(self.anchor_t_ns) if self.anchor_t_ns is not None and p.hold_to == "anchor" else None
        if anchor is None:
            anchor = prev
        hold = p.hold and anchor is not None and new is not None
        if hold:
            blocks += [anchor, new]
        cols = Columns(blocks)
        Hv = np.zeros((3, cols.size))
        Hv[:, cols.part(imu, ImuState.V)] = np.eye(3)
        rows_H.append(Hv)
        rows_r.append(-imu.v)
        rows_R.append(np.full(3, p.sigma_v ** 2))
        if p.imu_update and gyro.shape[0]:
            H, r, R = imu_zero_motion_residual(gyro, accel, imu, self.noise, self.g, p.noise_multiplier, self.use_fej)
            Hf = np.zeros((6, cols.size))
            Hf[:, cols[imu]] = H
            rows_H.append(Hf)
            rows_r.append(-r)       # measurement 0, prediction r
            rows_R.append(R)
        if hold:
            H, r = zero_motion_pose_residual(anchor, new, self.use_fej)
            Hh = np.zeros((6, cols.size))
            Hh[:, cols.span([anchor, new])] = H
            rows_H.append(Hh)
            rows_r.append(r)
            rows_R.append(np.r_[np.full(3, p.sigma_hold_theta ** 2), np.full(3, p.sigma_hold_p ** 2)])
        H = np.vstack(rows_H)
        r = np.concatenate(rows_r)
        gate = float(p.chi2_multiplier * chi2_95(np.array([r.size]))[0])
        ok = sm.update(blocks, H, r, np.concatenate(rows_R), chi2_threshold=gate, t_ns=t_ns)
        if not ok:
            self.n_rejected += 1
            self.reset()
            return False
        self.n_updates += 1
        if (hold and self.seen_motion and self.held_t_ns == int(t_prev)
                and (p.hold_to == "previous" or prev is not anchor) and len(sm.clones) > 2):
            # the previous clone was made during this standstill: no parallax, drop it
            sm.marginalize(prev)
            if db is not None:
                db.remove_frame(int(t_prev))
        if hold:
            self.anchor_t_ns = anchor.t_ns
        if p.skip_msckf and db is not None:
            # no MSCKF update while held: the features lost now were seen from clones with little or no
            # parallax (a smooth stop) and bias the pose; they are dropped
            lost = np.setdiff1d(db.all_ids(), db.frame_ids(int(t_ns)), assume_unique=True)
            db.remove_features(lost)
        self.held_t_ns = int(t_ns)
        return True

    def try_update(self, sm: StateManager, db: FeatureDatabase | None, t_prev: int, t_ns: int, gyro: Array,
                   accel: Array, disparity_px: float) -> bool:
        """Detect, then update when still. Returns whether the update was applied."""
        self.last = dec = self.detect(sm, gyro, accel, disparity_px)
        if not dec.still:
            self.seen_motion = True
            self.reset()
            return False
        return self.update(sm, db, t_prev, t_ns, gyro, accel)
