"""A sequence replayed through an estimator as a live run feeds it, and its estimates collected.

:func:`replay` gives, for every frame, the IMU samples up to the frame's instant on the IMU clock (the stamp
plus ``imu_offset_ns``), then the aiding measurements that arrived by then, then the tracks, and yields each
:class:`Step` with the CPU and wall time of ``feed_tracks``. :func:`record` collects the estimates as a
:class:`vio.trajectory.Trajectory` (with covariances, :func:`vio.types.estimates_trajectory`) stamped at those
instants. :func:`run_synthetic` does both for a :class:`vio.sim.analytic.SyntheticSequence` and scores it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from backend.estimator import Estimator, EstimatorConfig
from vio.bench.score import Score, score
from vio.calib import Calibration
from vio.geometry import rot_to_quat
from vio.sim.analytic import SyntheticSequence
from vio.trajectory import Trajectory
from vio.types import Estimate, FrameTracks, ImuData, estimates_trajectory


@dataclass
class Step:
    """One frame of a replay: its index, the tracks given, the estimate returned (None before the filter
    initialises) and the CPU and wall seconds ``feed_tracks`` took."""

    index: int
    frame: FrameTracks
    estimate: Estimate | None
    cpu_s: float
    wall_s: float


def replay(est: Any, imu: ImuData, frames: Sequence[FrameTracks], *, imu_offset_ns: int = 0,
           aiding: Sequence[Any] = ()) -> Iterator[Step]:
    """Feed ``est`` (an :class:`backend.estimator.Estimator` or an ``AidedEstimator``) frame by frame (module
    docstring). ``aiding``: measurements in arrival order (:func:`vio.io.aiding.by_arrival`), given with
    ``est.feed_aiding`` once ``arrival`` is due."""
    t_imu, n = imu.t_ns, len(imu)
    j = mi = 0
    for k, fr in enumerate(frames):
        t = fr.t_ns + imu_offset_ns
        while j < n and t_imu[j] <= t:
            est.feed_imu(imu[j])
            j += 1
        while mi < len(aiding) and aiding[mi].arrival <= t:
            est.feed_aiding(aiding[mi])
            mi += 1
        c0, w0 = time.process_time(), time.perf_counter()
        e = est.feed_tracks(fr)
        yield Step(k, fr, e, time.process_time() - c0, time.perf_counter() - w0)


@dataclass
class Recorded:
    """What :func:`record` collected: ``frames`` (indices of the frames with an estimate), ``estimate`` (their
    poses and 6x6 covariances at the frames' IMU-clock instants), the CPU and wall seconds of every frame
    (``cpu_s``, ``wall_s``, with or without an estimate) and ``estimates`` (the :class:`Estimate` objects)."""

    frames: NDArray[np.int64]
    estimate: Trajectory
    cpu_s: NDArray[np.float64]
    wall_s: NDArray[np.float64]
    estimates: list[Estimate]


def record(est: Any, imu: ImuData, frames: Sequence[FrameTracks], *, imu_offset_ns: int = 0,
           aiding: Sequence[Any] = (), on_step: Callable[[Step], None] | None = None) -> Recorded:
    """:func:`replay` to the end; ``on_step`` sees every step (per-frame extras: flags, histories, checks)."""
    ks, ts, ests, cpu, wall = [], [], [], [], []
    for step in replay(est, imu, frames, imu_offset_ns=imu_offset_ns, aiding=aiding):
        cpu.append(step.cpu_s)
        wall.append(step.wall_s)
        if on_step is not None:
            on_step(step)
        if step.estimate is not None:
            ks.append(step.index)
            ts.append(step.frame.t_ns + imu_offset_ns)
            ests.append(step.estimate)
    return Recorded(np.asarray(ks, dtype=np.int64), estimates_trajectory(ests, ts, nan_covariances=True),
                    np.asarray(cpu), np.asarray(wall), ests)


def truth_trajectory(t_ns: NDArray[np.int64], R: NDArray[np.float64], p: NDArray[np.float64]) -> Trajectory:
    """True poses ``(R_GI, p_IinG)`` at ``t_ns`` as a trajectory."""
    return Trajectory(t_ns, p, rot_to_quat(R))


@dataclass
class RunResult:
    """:func:`run_synthetic`'s result: the frames with an estimate, their poses, covariances and back-end
    milliseconds, and the :class:`vio.bench.score.Score` against the truth."""

    frame_idx: NDArray[np.int64]
    R: NDArray[np.float64]
    p: NDArray[np.float64]
    cov_pose: NDArray[np.float64]
    ms_per_frame: NDArray[np.float64]
    score: Score

    @property
    def ate_m(self) -> float:
        return self.score.ate_m

    @property
    def ate_deg(self) -> float:
        return self.score.rot_deg

    @property
    def nees_p(self) -> NDArray[np.float64]:
        return self.score.nees.pos

    @property
    def nees_th(self) -> NDArray[np.float64]:
        return self.score.nees.rot


def run_synthetic(seq: SyntheticSequence, calib: Calibration, config: Any = None) -> RunResult:
    """Feed a :class:`SyntheticSequence` through :class:`backend.estimator.Estimator` (default configuration
    unless ``config``) and score it against the truth."""
    rec = record(Estimator(calib, config or EstimatorConfig()), seq.imu, seq.frames)
    k = rec.frames
    est = rec.estimate
    sc = score(est, truth_trajectory(est.t_ns, seq.truth_R[k], seq.truth_p[k]))
    return RunResult(k, est.rotations, est.positions_xyz, est.covariances, rec.wall_s[k] * 1e3, sc)
