"""The benchmarks' harness (vio.bench): replay order, estimates as a trajectory, scoring, Markdown tables."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from vio.bench.runs import record, replay, truth_trajectory
from vio.bench.score import score
from vio.bench.table import markdown_table, table_header, table_row
from vio.eval.align import truth_in_gauge
from vio.geometry import make_transform, quat_from_rotvec, rot_to_quat, rot_z, so3_exp
from vio.trajectory import Trajectory
from vio.types import Estimate, FrameTracks, ImuData, estimates_trajectory


class _Recorder:
    """An estimator that logs what it is fed and returns an estimate from the third frame on."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []

    def feed_imu(self, s) -> None:
        self.calls.append(("imu", int(s.t_ns)))

    def feed_aiding(self, m) -> None:
        self.calls.append(("aiding", int(m.arrival)))

    def feed_tracks(self, fr: FrameTracks) -> Estimate | None:
        self.calls.append(("tracks", int(fr.t_ns)))
        n = sum(1 for c in self.calls if c[0] == "tracks")
        if n < 3:
            return None
        return Estimate(fr.t_ns, np.array([0.0, 0.0, 0.0, 1.0]), np.array([n, 0.0, 0.0]), np.zeros(3), np.zeros(3),
                        np.zeros(3), np.eye(6) * 0.01)


def test_replay_feeds_imu_then_aiding_then_tracks_on_the_imu_clock():
    t = np.arange(0, 100, 10, dtype=np.int64)
    imu = ImuData(t, np.zeros((10, 3)), np.zeros((10, 3)))
    frames = [FrameTracks(int(tf), {}, k) for k, tf in enumerate((15, 35, 55))]
    aiding = [SimpleNamespace(arrival=a) for a in (20, 40, 41, 90)]
    est = _Recorder()
    steps = list(replay(est, imu, frames, imu_offset_ns=5, aiding=aiding))
    assert [s.index for s in steps] == [0, 1, 2] and [s.estimate is None for s in steps] == [True, True, False]
    # frame instants on the IMU clock: 20, 40, 60
    assert est.calls == [("imu", 0), ("imu", 10), ("imu", 20), ("aiding", 20), ("tracks", 15),
                         ("imu", 30), ("imu", 40), ("aiding", 40), ("tracks", 35),
                         ("imu", 50), ("imu", 60), ("aiding", 41), ("tracks", 55)]
    rec = record(_Recorder(), imu, frames, imu_offset_ns=5)
    assert rec.frames.tolist() == [2] and rec.estimate.t_ns.tolist() == [60] and len(rec.cpu_s) == 3
    np.testing.assert_allclose(rec.estimate.covariances[0], np.eye(6) * 0.01)


def test_estimates_trajectory_times_and_covariances():
    q = np.array([0.0, 0.0, 0.0, 1.0])
    es = [Estimate(10, q, np.array([1.0, 2, 3]), np.array([0.1, 0, 0]), np.zeros(3), np.zeros(3), np.eye(6)),
          Estimate(20, q, np.array([4.0, 5, 6]), np.array([0.2, 0, 0]), np.zeros(3), np.zeros(3), None)]
    tr = estimates_trajectory(es)
    assert tr.t_ns.tolist() == [10, 20] and tr.velocities is None and tr.covariances is None
    tr = estimates_trajectory(es, [11, 21], velocities=True, nan_covariances=True)
    assert tr.t_ns.tolist() == [11, 21] and tr.velocities[1, 0] == 0.2
    assert np.all(tr.covariances[0] == np.eye(6)) and np.all(np.isnan(tr.covariances[1]))
    assert len(estimates_trajectory([])) == 0


def test_score_ate_after_se3_and_nees_in_the_gauge(rng):
    n = 400
    t = np.arange(n, dtype=np.int64) * 50_000_000
    truth = Trajectory(t, np.c_[np.cos(t * 1e-9), np.sin(2e-9 * t), 0.1 * t * 1e-9],
                       quat_from_rotvec(np.c_[0.1 * np.sin(t * 1e-9), np.zeros(n), 1e-9 * t]))
    # the filter's world: yaw and origin of its own (a gauge), the errors drawn from the covariance it reports
    T_gauge = make_transform(rot_z(0.8), [2.0, -1.0, 0.5])
    in_gauge = truth.transformed(T_gauge)
    sig_p, sig_t = 0.02, 0.01
    C = np.diag([sig_p ** 2] * 3 + [sig_t ** 2] * 3)
    e = rng.normal(size=(n, 6)) * np.sqrt(np.diag(C))
    e[0] = 0.0  # the gauge is fixed by the first pose
    R_est = np.einsum("nij,njk->nik", in_gauge.rotations, so3_exp(-e[:, 3:]))
    est = Trajectory(t, in_gauge.positions_xyz - e[:, :3], rot_to_quat(R_est),
                     covariances=np.broadcast_to(C, (n, 6, 6)))
    sc = score(est, truth)
    assert sc.ate_m == pytest.approx(sig_p * np.sqrt(3), rel=0.15)
    np.testing.assert_allclose(truth_in_gauge(est, truth).positions_xyz, in_gauge.positions_xyz, atol=1e-12)
    assert 2.5 < sc.nees_pos < 3.5 and 2.5 < sc.nees_rot < 3.5
    # a perfect estimate in another frame: zero ATE after the SE(3) alignment
    assert score(in_gauge, truth).ate_m < 1e-12
    with pytest.raises(Exception, match="same non-zero length"):
        score(est.select(slice(0, 3)), truth)
    R, p = truth.rotations, truth.positions_xyz
    np.testing.assert_allclose(truth_trajectory(t, R, p).rotations, R, atol=1e-12)


def test_markdown_tables():
    assert table_header(["a", "b"], "lr") == "| a | b |\n|---|---:|"
    assert table_row([1, "x", 2.5]) == "| 1 | x | 2.5 |"
    assert markdown_table(["a"], [[1], [2]]) == "| a |\n|---|\n| 1 |\n| 2 |"
