"""Plain records that cross module boundaries (reader -> front end -> back end -> writers).

The front end and the back end share these and nothing else, so a user can feed the back end
their own feature tracks. All timestamps are int64 nanoseconds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from vio.trajectory import Trajectory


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


def estimates_trajectory(estimates: Sequence[Estimate], t_ns: ArrayLike | None = None, *, velocities: bool = False,
                         nan_covariances: bool = False) -> Trajectory:
    """Estimates as a :class:`vio.trajectory.Trajectory`, at their own times or at ``t_ns``; with their pose
    covariances when every estimate has one (``nan_covariances``: also otherwise, NaN for those without)."""
    from vio.trajectory import Trajectory

    es = list(estimates)
    t = np.array([e.t_ns for e in es] if t_ns is None else t_ns, dtype=np.int64)
    traj = Trajectory(t, np.array([e.p_IinG for e in es]).reshape(-1, 3),
                      np.array([e.quat_xyzw for e in es]).reshape(-1, 4),
                      velocities=np.array([e.v_IinG for e in es]).reshape(-1, 3) if velocities else None)
    covs = [e.cov_pose for e in es]
    if es and all(c is not None for c in covs):
        traj.covariances = np.array(covs)
    elif es and nan_covariances:
        traj.covariances = np.array([np.full((6, 6), np.nan) if c is None else c for c in covs])
    return traj


@dataclass(frozen=True)
class Event:
    """Something a run should report with its time: ``kind`` is a short word (``initialised``, ``reset``,
    ``imu_gap`` (a reset), ``imu_bridged``, ``tracking_lost``, ``diverged``, ``not_initialised``, ``aligned``, ...),
    ``message`` the sentence for the user. The back end emits them, the pipeline writes them to ``events.csv``."""

    t_ns: int
    kind: str
    message: str


@dataclass(frozen=True, eq=False)
class FrameChange(Event):
    """The back end moved its world frame (e.g. an automatic alignment to the aiding frame, ``kind`` ``aligned``).

    The poses it gave at or after ``since_ns`` (camera clock; all when None) are, in the new frame,
    ``p' = R p + t``, ``R_GI' = R R_GI``; :meth:`apply` moves a trajectory of them (writers rewrite what they
    wrote, the pipeline its kept estimates). ``details``: figures of the change for ``summary.json``.
    """

    R: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    t: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    since_ns: int | None = None
    details: dict = field(default_factory=dict)

    @property
    def transform(self) -> NDArray[np.float64]:
        """``[[R, t], [0, 1]]`` (4x4): the old world frame into the new one."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def applies_to(self, t_ns: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which of the pose times ``t_ns`` this change moves."""
        t = np.asarray(t_ns, dtype=np.int64)
        return np.ones(t.shape, dtype=bool) if self.since_ns is None else t >= self.since_ns

    def apply(self, traj: Trajectory) -> Trajectory:
        """``traj`` with the poses this change applies to moved into the new frame
        (:meth:`vio.trajectory.Trajectory.transformed`: velocities and the covariances' position block rotate)."""
        m = self.applies_to(traj.t_ns)
        if m.all():
            return traj.transformed(self.transform)
        out = traj.select(np.arange(len(traj)))            # a copy
        moved = traj.select(m).transformed(self.transform)
        for name in ("positions_xyz", "quat_xyzw", "velocities", "covariances"):
            a = getattr(out, name)
            if a is not None:
                a[m] = getattr(moved, name)
        return out
