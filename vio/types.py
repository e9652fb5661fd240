"""Plain records that cross module boundaries (reader -> front end -> back end -> writers).

The front end and the back end share these and nothing else, so a user can feed the back end
their own feature tracks. All timestamps are int64 nanoseconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading in the IMU frame I: ``gyro`` [rad/s] (ω_m), ``accel`` [m/s²] (a_m, specific force)."""

    t_ns: int
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64]


@dataclass
class ImuData:
    """A block of IMU readings as arrays: ``t_ns (N,)``, ``gyro (N, 3)``, ``accel (N, 3)``."""

    t_ns: NDArray[np.int64]
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def __getitem__(self, i: int) -> ImuSample:
        return ImuSample(int(self.t_ns[i]), self.gyro[i], self.accel[i])

    def samples(self):
        for i in range(len(self)):
            yield self[i]


@dataclass
class CameraFrame:
    """Images taken at one instant by one or more cameras (``images[cam_id]``, uint8 grayscale).

    ``loaders`` allows lazy loading: ``image(cam_id)`` decodes on first use. ``paths`` records where
    each image came from (for error messages).
    """

    t_ns: int
    index: int = 0
    images: dict[int, NDArray[np.uint8]] = field(default_factory=dict)
    loaders: dict[int, Callable[[], NDArray[np.uint8]]] = field(default_factory=dict, repr=False)
    paths: dict[int, str] = field(default_factory=dict)

    @property
    def cam_ids(self) -> list[int]:
        return sorted(set(self.images) | set(self.loaders))

    def image(self, cam_id: int) -> NDArray[np.uint8]:
        img = self.images.get(cam_id)
        if img is None:
            img = self.loaders[cam_id]()
            self.images[cam_id] = img
        return img


@dataclass
class CameraTracks:
    """Features seen by one camera in one frame.

    ``ids (N,)`` feature ids (shared across cameras for stereo observations), ``uv (N, 2)`` pixel
    coordinates in the raw (distorted) image, ``xy (N, 2)`` undistorted normalised coordinates
    (``x = X/Z, y = Y/Z`` in the camera frame), ``ages (N,)`` frames the feature has been tracked.
    """

    cam_id: int
    ids: NDArray[np.int64]
    uv: NDArray[np.float64]
    xy: NDArray[np.float64]
    ages: NDArray[np.int64] | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class FrameTracks:
    """The front end's output for one frame: per-camera feature observations."""

    t_ns: int
    cameras: dict[int, CameraTracks]
    frame_index: int = 0

    @property
    def num_features(self) -> int:
        ids = [c.ids for c in self.cameras.values()]
        return int(np.unique(np.concatenate(ids)).size) if ids else 0


@dataclass
class Estimate:
    """The back end's estimate of the IMU state at ``t_ns``.

    ``quat_xyzw`` of ``R_GI``, ``p_IinG``, ``v_IinG``, gyro bias ``bg``, accelerometer bias ``ba``;
    ``cov_pose`` 6x6 over ``[δp (G), δθ (right, body)]`` as in ``covariance.csv``.
    """

    t_ns: int
    quat_xyzw: NDArray[np.float64]
    p_IinG: NDArray[np.float64]
    v_IinG: NDArray[np.float64]
    bg: NDArray[np.float64]
    ba: NDArray[np.float64]
    cov_pose: NDArray[np.float64] | None = None
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Event:
    """Something a run should report with its time: ``kind`` is a short word (``initialised``, ``reset``,
    ``imu_gap``, ``tracking_lost``, ``diverged``, ``not_initialised``, ``aligned``, ...), ``message`` the
    sentence for the user. The back end emits them, the pipeline writes them to ``events.csv``."""

    t_ns: int
    kind: str
    message: str
