"""Small synthetic ASL folders for the I/O tests (written with vio.io.asl_writer.AslWriter)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vio.calib import EUROC_T_IC0, EUROC_T_IC1
from vio.camera import PinholeRadtan
from vio.imu import ImuNoise
from vio.io.asl_writer import AslWriter
from vio.trajectory import Trajectory
from vio.types import ImuData

T0 = 1_403_715_273_262_142_976
W, H = 64, 48


def small_camera(k: int = 0) -> PinholeRadtan:
    return PinholeRadtan(np.array([50.0 + k, 50.5, 31.5, 23.5]), W, H, np.array([-0.1, 0.01, 1e-4, -1e-4]))


def synth_image(i: int, k: int) -> np.ndarray:
    rng = np.random.default_rng(1000 * k + i)
    return rng.integers(0, 256, size=(H, W), dtype=np.uint8)


def make_asl(root: Path, n_frames: int = 6, cams: tuple[int, ...] = (0, 1), ext: str = ".png",
             imu_rate: float = 200.0, cam_rate: float = 20.0, groundtruth: bool = True) -> Path:
    """An ASL folder: ``n_frames`` frames per camera, IMU over the same interval, ground truth."""
    dt_cam = int(round(1e9 / cam_rate))
    dt_imu = int(round(1e9 / imu_rate))
    t_end = T0 + (n_frames - 1) * dt_cam
    t_imu = np.arange(T0, t_end + 1, dt_imu, dtype=np.int64)
    rng = np.random.default_rng(7)
    imu = ImuData(t_imu, rng.normal(0, 0.1, (len(t_imu), 3)), rng.normal(0, 0.1, (len(t_imu), 3)) + [0, 0, 9.81])
    with AslWriter(root, image_ext=ext) as w:
        w.write_imu(imu, ImuNoise())
        for k in cams:
            w.write_camera_calibration(k, small_camera(k), EUROC_T_IC0 if k == 0 else EUROC_T_IC1, cam_rate)
        for i in range(n_frames):
            for k in cams:
                w.add_image(k, T0 + i * dt_cam, synth_image(i, k))
        if groundtruth:
            n = n_frames
            q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
            w.write_groundtruth(Trajectory(T0 + dt_cam * np.arange(n), np.cumsum(np.ones((n, 3)) * 0.01, axis=0), q))
    return root


def mav0(root: Path) -> Path:
    return root / "mav0"
