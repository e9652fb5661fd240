"""Writer for ASL (EuRoC / TUM-VI) sequence folders.

Layout written::

    ROOT/mav0/body.yaml
    ROOT/mav0/imu0/data.csv, sensor.yaml                 (ω then a, like EuRoC)
    ROOT/mav0/cam{k}/data.csv, sensor.yaml, data/<t_ns>.png
    ROOT/mav0/state_groundtruth_estimate0/data.csv, sensor.yaml   (p, q_wxyz, v, bg, ba)

``sensor.yaml`` files use EuRoC's keys (``T_BS``, ``intrinsics``, ``distortion_model`` ...). Images are
written as they come (streaming); ``close()`` (or the context manager) flushes the CSV files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.camera import CameraModel
from vio.errors import InputError
from vio.imu import ImuNoise
from vio.trajectory import Trajectory, write_asl_groundtruth
from vio.types import ImuData

IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
CAM_HEADER = "#timestamp [ns],filename"

_DIST_NAMES = {"radtan": "radial-tangential", "equidistant": "equidistant", "none": "none"}


def _matrix_yaml(T: NDArray[np.float64]) -> str:
    rows = [", ".join(repr(float(v)) for v in row) for row in np.asarray(T, dtype=float)]
    return "T_BS:\n  cols: 4\n  rows: 4\n  data: [" + ",\n         ".join(rows) + "]\n"


def camera_sensor_yaml(camera: CameraModel, T_BC: NDArray[np.float64], rate_hz: float, comment: str = "") -> str:
    """EuRoC-style ``cam*/sensor.yaml`` text (``T_BS`` maps camera points into the body frame)."""
    dist = ", ".join(repr(float(v)) for v in camera.distortion)
    intr = ", ".join(repr(float(v)) for v in camera.intrinsics)
    return ("%YAML:1.0\nsensor_type: camera\n"
            f"comment: {comment or 'vio'}\n" + _matrix_yaml(T_BC) +
            f"rate_hz: {rate_hz:g}\nresolution: [{camera.width}, {camera.height}]\n"
            f"camera_model: {camera.model_name}\nintrinsics: [{intr}] #fu, fv, cu, cv\n"
            f"distortion_model: {_DIST_NAMES.get(camera.distortion_name, camera.distortion_name)}\n"
            f"distortion_coefficients: [{dist}]\n")


def imu_sensor_yaml(noise: ImuNoise, comment: str = "") -> str:
    return ("%YAML:1.0\nsensor_type: imu\n"
            f"comment: {comment or 'vio'}\n" + _matrix_yaml(np.eye(4)) +
            f"rate_hz: {noise.rate_hz:g}\n"
            f"gyroscope_noise_density: {noise.gyro_noise!r}\n"
            f"gyroscope_random_walk: {noise.gyro_walk!r}\n"
            f"accelerometer_noise_density: {noise.accel_noise!r}\n"
            f"accelerometer_random_walk: {noise.accel_walk!r}\n")


def write_imu_csv(path: str | Path, imu: ImuData) -> None:
    rows = [IMU_HEADER]
    for i in range(len(imu)):
        rows.append(",".join([str(int(imu.t_ns[i]))] + [repr(float(v)) for v in (*imu.gyro[i], *imu.accel[i])]))
    Path(path).write_text("\n".join(rows) + "\n")


class AslWriter:
    """Write an ASL sequence folder. Refuses to write into an existing ``mav0`` unless ``overwrite``."""

    def __init__(self, root: str | Path, overwrite: bool = False, image_ext: str = ".png") -> None:
        self.root = Path(root)
        self.mav0 = self.root / "mav0"
        if self.mav0.exists() and any(self.mav0.iterdir()) and not overwrite:
            raise InputError("already holds a sequence (mav0/); choose another folder or replace it (vio simulate "
                             "--force; overwrite=True)",
                             file=self.root)
        self.mav0.mkdir(parents=True, exist_ok=True)
        (self.mav0 / "body.yaml").write_text("%YAML:1.0\ncomment: 'written by vio'\n")
        self.image_ext = image_ext
        self._cam_csv: dict[int, object] = {}

    def write_imu(self, imu: ImuData, noise: ImuNoise) -> None:
        d = self.mav0 / "imu0"
        d.mkdir(exist_ok=True)
        write_imu_csv(d / "data.csv", imu)
        (d / "sensor.yaml").write_text(imu_sensor_yaml(noise))

    def write_camera_calibration(self, cam_id: int, camera: CameraModel, T_BC: NDArray[np.float64],
                                 rate_hz: float) -> None:
        d = self._cam_dir(cam_id)
        (d / "sensor.yaml").write_text(camera_sensor_yaml(camera, T_BC, rate_hz))

    def add_image(self, cam_id: int, t_ns: int, image: NDArray[np.uint8]) -> Path:
        """Write one image now and list it in ``cam{id}/data.csv``."""
        import cv2

        d = self._cam_dir(cam_id)
        name = f"{int(t_ns)}{self.image_ext}"
        path = d / "data" / name
        if not cv2.imwrite(str(path), image):
            raise InputError("could not write image", file=path)
        fh = self._cam_csv.get(cam_id)
        if fh is None:
            fh = open(d / "data.csv", "w")  # noqa: SIM115 - closed in close()
            fh.write(CAM_HEADER + "\n")
            self._cam_csv[cam_id] = fh
        fh.write(f"{int(t_ns)},{name}\n")
        return path

    def write_groundtruth(self, traj: Trajectory) -> None:
        d = self.mav0 / "state_groundtruth_estimate0"
        d.mkdir(exist_ok=True)
        write_asl_groundtruth(traj, d / "data.csv")
        (d / "sensor.yaml").write_text("%YAML:1.0\nsensor_type: visual-inertial\ncomment: ground truth\n"
                                       + _matrix_yaml(np.eye(4)))

    def _cam_dir(self, cam_id: int) -> Path:
        d = self.mav0 / f"cam{cam_id}"
        (d / "data").mkdir(parents=True, exist_ok=True)
        return d

    def close(self) -> None:
        for fh in self._cam_csv.values():
            fh.close()
        self._cam_csv.clear()

    def __enter__(self) -> AslWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
