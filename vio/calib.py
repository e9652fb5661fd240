"""Sensor-rig calibration shared by readers, simulator, front end and back end.

``T_IC[k]`` maps points of camera k into the IMU frame I (``p_I = R_IC p_C + p_CinI``); for EuRoC, whose
body frame is the IMU, it is ``cam{k}/sensor.yaml``'s ``T_BS``. ``time_offset_s`` is the camera-IMU
time offset: ``t_imu = t_cam + time_offset_s`` (Kalibr's ``timeshift_cam_imu``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vio.camera import CameraModel
from vio.imu import ImuNoise


@dataclass
class Calibration:
    cameras: dict[int, CameraModel]
    T_IC: dict[int, NDArray[np.float64]]
    imu: ImuNoise = field(default_factory=ImuNoise)
    time_offset_s: float = 0.0
    camera_rate_hz: float = 20.0

    @property
    def cam_ids(self) -> list[int]:
        return sorted(self.cameras)

    @property
    def is_stereo(self) -> bool:
        return len(self.cameras) >= 2

    def T_CI(self, cam_id: int) -> NDArray[np.float64]:
        from vio.geometry import transform_inverse

        return transform_inverse(self.T_IC[cam_id])

    def restrict(self, cam_ids: list[int]) -> Calibration:
        """The same rig with only the cameras ``cam_ids``."""
        return Calibration({k: self.cameras[k] for k in cam_ids}, {k: self.T_IC[k] for k in cam_ids}, self.imu,
                           self.time_offset_s, self.camera_rate_hz)

    def mono(self, cam_id: int = 0) -> Calibration:
        return self.restrict([cam_id])

    def summary(self) -> str:
        lines = [f"IMU: {self.imu.rate_hz:g} Hz, gyro noise {self.imu.gyro_noise:.4g} rad/s/√Hz, "
                 f"gyro walk {self.imu.gyro_walk:.4g}, accel noise {self.imu.accel_noise:.4g} m/s²/√Hz, "
                 f"accel walk {self.imu.accel_walk:.4g}"]
        for k in self.cam_ids:
            t = self.T_IC[k][:3, 3]
            lines.append(f"cam{k}: {self.cameras[k].summary()}; p_CinI = [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m")
        if self.time_offset_s:
            lines.append(f"time offset cam->imu: {self.time_offset_s * 1e3:.3f} ms")
        return "\n".join(lines)


#: EuRoC MAV extrinsics (``cam{k}/sensor.yaml`` T_BS).
EUROC_T_IC0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
EUROC_T_IC1 = np.array([
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0]])


def euroc_calibration(stereo: bool = True) -> Calibration:
    """The EuRoC MAV rig (cam0, cam1, ADIS16448): the simulator's default."""
    from vio.camera import euroc_camera

    cams = {0: euroc_camera(0)}
    T = {0: EUROC_T_IC0.copy()}
    if stereo:
        cams[1] = euroc_camera(1)
        T[1] = EUROC_T_IC1.copy()
    return Calibration(cams, T, ImuNoise())
