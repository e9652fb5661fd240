"""Online calibration: camera-IMU extrinsics, camera-IMU time offset and camera intrinsics in the state.

Each part is switchable (``EstimatorConfig.calib_*``) and becomes one block of the
:class:`~backend.state.StateManager`, so the MSCKF (and any other updater) estimates it jointly with the
poses, in OpenVINS's design (``ov_msckf`` ``calib_cam_extrinsics``, ``calib_cam_timeoffset``,
``calib_cam_intrinsics``):

* **Extrinsics** of camera ``c``: a :class:`~backend.state.PoseBlock` holding ``(R_CI, p_IinC)`` with the
  right perturbation ``R_CI = R̂_CI Exp(δθ)``, ``p_IinC = p̂_IinC + δp``. A point ``P_I`` in the IMU frame
  is ``P_C = R_CI P_I + p_IinC``, so ``∂P_C/∂δθ = −R_CI [P_I]×`` and ``∂P_C/∂δp = I``.
* **Time offset** ``t_d`` (``t_imu = t_cam + t_d``, :attr:`vio.calib.Calibration.time_offset_s`): a 1-dof
  :class:`~backend.state.VectorBlock`. The IMU is propagated to ``t_cam + t̂_d`` and cloned there; the true
  image instant is ``t_cam + t_d``, so the clone's error is ``δx_clone = δx_IMU + [ω̂; v̂] δt_d`` (body rate
  and velocity at the clone): the clone is augmented with that Jacobian (:meth:`OnlineCalibration.clone_jacobian`),
  and every later measurement of the clone constrains ``t_d`` through its correlation.
* **Intrinsics** of camera ``c``: a :class:`~backend.state.VectorBlock` ``[f_x, f_y, c_x, c_y, d_1..d_n]``
  (radial-tangential or equidistant distortion). With intrinsics calibrated the MSCKF works on raw pixel
  measurements: ``r = uv − π_K,d(P_C)``, every Jacobian left-multiplied by ``∂uv/∂xy`` (2x2) and the
  intrinsic columns from :func:`intrinsic_jacobian`.

The current values are written back (:meth:`OnlineCalibration.sync`) into the shared
:class:`~backend.msckf.Extrinsics` arrays (in place, so every holder sees them) and into the camera models.
"""

from __future__ import annotations

import copy

import numpy as np
from numpy.typing import NDArray

from backend.config import CalibConfig
from backend.state import Block, PoseBlock, StateManager, VectorBlock
from vio.camera import CameraModel
from vio.errors import ConfigError
from vio.geometry import rot_to_quat

Array = NDArray[np.float64]


def intrinsic_jacobian(cam: CameraModel, xy: Array) -> Array:
    """``∂uv/∂[f_x, f_y, c_x, c_y, d...]`` (..., 2, 4 + n_d) of ``uv = K d(xy)`` at undistorted ``xy``."""
    xy = np.asarray(xy, dtype=float)
    fx, fy = cam.intrinsics[:2]
    nd = cam.distortion.size
    J = np.zeros(xy.shape[:-1] + (2, 4 + nd))
    d = cam.distort(xy)
    J[..., 0, 0] = d[..., 0]
    J[..., 1, 1] = d[..., 1]
    J[..., 0, 2] = 1.0
    J[..., 1, 3] = 1.0
    if nd == 0:
        return J
    x, y = xy[..., 0], xy[..., 1]
    if cam.distortion_name == "radtan":
        r2 = x * x + y * y
        Jd = np.stack([np.stack([x * r2, x * r2 * r2, 2 * x * y, r2 + 2 * x * x], axis=-1),
                       np.stack([y * r2, y * r2 * r2, r2 + 2 * y * y, 2 * x * y], axis=-1)], axis=-2)
    elif cam.distortion_name == "equidistant":
        r = np.linalg.norm(xy, axis=-1)
        small = r < 1e-9
        rs = np.where(small, 1.0, r)
        th = np.arctan(rs)
        powers = np.stack([th ** 3, th ** 5, th ** 7, th ** 9], axis=-1) / rs[..., None]   # ∂(θ_d / r)/∂k_i
        powers = np.where(small[..., None], 0.0, powers)
        Jd = xy[..., :, None] * powers[..., None, :]
    else:
        raise ConfigError(f"online intrinsic calibration supports radtan and equidistant distortion, "
                          f"not '{cam.distortion_name}'")
    J[..., 0, 4:] = fx * Jd[..., 0, :]
    J[..., 1, 4:] = fy * Jd[..., 1, :]
    return J


class OnlineCalibration:
    """The calibration blocks of one estimator (see the module docstring).

    ``R_CI (C,3,3)`` and ``p_IinC (C,3)`` are the arrays of the estimator's
    :class:`~backend.msckf.Extrinsics` (updated in place); ``cameras`` the models in ``cam_ids`` order.
    """

    def __init__(self, options: CalibConfig, R_CI: Array, p_IinC: Array, cameras: list[CameraModel],
                 time_offset_s: float) -> None:
        self.options = options
        self.R_CI = R_CI
        self.p_IinC = p_IinC
        self.cameras = [copy.deepcopy(c) for c in cameras]
        C = len(cameras)
        self.ext_blocks: list[PoseBlock | None] = [PoseBlock(R_CI[c], p_IinC[c]) if options.extrinsics else None
                                                   for c in range(C)]
        self.intr_blocks: list[VectorBlock | None] = [None] * C
        if options.intrinsics:
            for c, cam in enumerate(self.cameras):
                if cam.model_name != "pinhole":
                    raise ConfigError(f"online intrinsic calibration needs a pinhole camera model, camera {c} is "
                                      f"'{cam.model_name}'")
                intrinsic_jacobian(cam, np.zeros((1, 2)))   # rejects unsupported distortion models early
                self.intr_blocks[c] = VectorBlock(np.concatenate([cam.intrinsics, cam.distortion]), f"intrinsics{c}")
        self.td = VectorBlock(np.array([float(time_offset_s)]), "time_offset") if options.time_offset else None
        self._td0 = float(time_offset_s)

    # ------------------------------------------------------------------------------------------
    @property
    def pixel_measurements(self) -> bool:
        """With intrinsics in the state the MSCKF uses raw pixel residuals."""
        return self.options.intrinsics

    @property
    def time_offset_s(self) -> float:
        return float(self.td.value[0]) if self.td is not None else self._td0

    def measurement_blocks(self) -> list[Block]:
        """The blocks that enter the measurement Jacobian (extrinsics and intrinsics), in column order."""
        return [b for c in range(len(self.cameras)) for b in (self.ext_blocks[c], self.intr_blocks[c])
                if b is not None]

    def columns(self) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
        """Column offsets (within :meth:`measurement_blocks`) of each camera's extrinsic and intrinsic block
        (−1: not estimated) and the total number of calibration columns."""
        C = len(self.cameras)
        ext_col = np.full(C, -1, dtype=np.int64)
        intr_col = np.full(C, -1, dtype=np.int64)
        n = 0
        for c in range(C):
            if self.ext_blocks[c] is not None:
                ext_col[c] = n
                n += 6
            if self.intr_blocks[c] is not None:
                intr_col[c] = n
                n += self.intr_blocks[c].size
        return ext_col, intr_col, n

    def add_to(self, sm: StateManager) -> None:
        """Append the blocks to a freshly started state with their prior covariances (uncorrelated)."""
        o = self.options
        for b in self.ext_blocks:
            if b is not None:
                sm.add_block(b, np.diag([o.sigma_ext_rot ** 2] * 3 + [o.sigma_ext_pos ** 2] * 3))
        for b in self.intr_blocks:
            if b is not None:
                nd = b.size - 4
                sig = [o.sigma_focal] * 2 + [o.sigma_center] * 2 + [o.sigma_distortion] * nd
                sm.add_block(b, np.diag(np.square(sig)))
        if self.td is not None:
            sm.add_block(self.td, np.array([[o.sigma_time_offset ** 2]]))

    def sync(self) -> None:
        """Copy the block values into the extrinsic arrays and the camera models."""
        for c, b in enumerate(self.ext_blocks):
            if b is not None:
                self.R_CI[c] = b.R
                self.p_IinC[c] = b.p
        for c, b in enumerate(self.intr_blocks):
            if b is not None:
                self.cameras[c].intrinsics = b.value[:4].copy()
                self.cameras[c].distortion = b.value[4:].copy()

    def reprojection_slack(self, sm: StateManager) -> float:
        """Extra triangulation reprojection tolerance [normalised units] for the extrinsics' uncertainty:
        ``3 √2 (σ_rot + σ_pos / 1 m)`` with the largest per-axis σ over the cameras (a relative rotation of
        two cameras of ``√2 σ`` moves a stereo feature's reprojection by about that much). Without it, a
        stereo start with a wrong relative rotation triangulates wrong depths and every feature fails the
        fixed gate once the device moves — the filter would go blind instead of correcting the extrinsics.
        """
        s_rot = s_pos = 0.0
        for b in self.ext_blocks:
            if b is not None and b.in_state:
                d = np.sqrt(np.diagonal(sm.cov([b])))
                s_rot, s_pos = max(s_rot, float(d[:3].max())), max(s_pos, float(d[3:].max()))
        return 3.0 * np.sqrt(2.0) * (s_rot + s_pos / 1.0)

    def clone_jacobian(self, omega_I: Array, v_IinG: Array) -> tuple[VectorBlock, Array] | None:
        """``(t_d block, ∂δx_clone/∂δt_d (6, 1))`` for :meth:`StateManager.clone_imu`, None without t_d."""
        if self.td is None or not self.td.in_state:
            return None
        return self.td, np.concatenate([omega_I, v_IinG]).reshape(6, 1)

    # ------------------------------------------------------------------------------------------
    def estimate(self, sm: StateManager | None = None) -> dict:
        """Current values (and standard deviations when ``sm`` is given) as plain Python types:
        ``time_offset_s``, per camera ``T_IC`` (4x4 list), ``q_IC_xyzw``, ``p_CinI``, ``intrinsics``,
        ``distortion`` and ``sigma_*``."""
        out: dict = {"time_offset_s": self.time_offset_s, "cameras": []}
        if sm is not None and self.td is not None and self.td.in_state:
            out["sigma_time_offset_s"] = float(np.sqrt(sm.cov([self.td])[0, 0]))
        for c, cam in enumerate(self.cameras):
            R_IC = self.R_CI[c].T
            p_CinI = -R_IC @ self.p_IinC[c]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R_IC, p_CinI
            rec = {"T_IC": T.tolist(), "q_IC_xyzw": rot_to_quat(R_IC).tolist(), "p_CinI": p_CinI.tolist(),
                   "intrinsics": cam.intrinsics.tolist(), "distortion": cam.distortion.tolist()}
            b = self.ext_blocks[c]
            if sm is not None and b is not None and b.in_state:
                s = np.sqrt(np.diagonal(sm.cov([b])))
                rec["sigma_rot_rad"], rec["sigma_p_IinC_m"] = s[:3].tolist(), s[3:].tolist()
            b = self.intr_blocks[c]
            if sm is not None and b is not None and b.in_state:
                rec["sigma_intrinsics"] = np.sqrt(np.diagonal(sm.cov([b]))).tolist()
            out["cameras"].append(rec)
        return out
