"""Motion constraints on a simulated ground vehicle: non-holonomic + planar and path matching reduce the drift
of IMU-only propagation; on a non-planar trajectory a gated constraint is refused."""

from __future__ import annotations

import numpy as np
import pytest

from backend.aiding import AidedEstimator, AidingConfig, PathPolyline
from backend.estimator import EstimatorConfig
from vio.geometry import quat_to_rot
from vio.motion.interpolation import interpolate
from vio.sim import SimConfig, make_sequence_in_memory
from vio.sim.aiding import ground_vehicle_trajectory
from vio.trajectory import Trajectory, write_tum
from vio.types import CameraTracks, FrameTracks

EMPTY = {0: CameraTracks(0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))}


def car_trajectory() -> Trajectory:
    return ground_vehicle_trajectory(24.0, still_s=2.5, height_m=0.4)


@pytest.fixture(scope="module")
def car(tmp_path_factory):
    path = tmp_path_factory.mktemp("car") / "car.txt"
    truth = car_trajectory()
    write_tum(truth, path)
    res = make_sequence_in_memory(SimConfig(trajectory=str(path), duration_s=22.0, stereo=False, seed=11))
    return res, truth


def run(res, aiding: AidingConfig, path=None, frame_dt_ns: int = 100_000_000):
    gt = res.groundtruth
    est = AidedEstimator(res.calibration, EstimatorConfig().with_changes({"zupt.enabled": False}), aiding, path=path)
    est.set_initial_pose(quat_to_rot(gt.quat_xyzw[0]), gt.positions_xyz[0], np.radians(0.5), 0.05)
    imu = res.imu
    j = 0
    t_out, p_out = [], []
    for t in range(int(gt.t_ns[0]), int(gt.t_ns[-1]), frame_dt_ns):
        while j < len(imu) and imu.t_ns[j] <= t:
            est.feed_imu(imu[j])
            j += 1
        e = est.feed_tracks(FrameTracks(t, EMPTY))
        if e is not None:
            t_out.append(t)
            p_out.append(e.p_IinG)
    t_out = np.array(t_out, dtype=np.int64)
    p = np.array(p_out)
    return (t_out - gt.t_ns[0]) * 1e-9, p, interpolate(gt, t_out).positions_xyz, est


@pytest.fixture(scope="module")
def baseline(car):
    return run(car[0], AidingConfig())


def test_truth_is_planar_and_nonholonomic(car):
    res, _ = car
    gt = res.groundtruth
    R = quat_to_rot(gt.quat_xyzw)
    vb = np.einsum("nji,nj->ni", R, gt.velocities)
    assert np.abs(vb[:, 1:]).max() < 0.05 and np.ptp(gt.positions_xyz[:, 2]) < 0.02
    assert vb[:, 0].max() > 3.0


def test_nonholonomic_and_planar_reduce_drift(car, baseline):
    t, p0, g, _ = baseline
    err0 = np.linalg.norm(p0 - g, axis=1)
    assert err0[-1] > 3.0                                        # IMU alone drifts
    _, p1, _, est = run(car[0], AidingConfig(nonholonomic=True, planar=True))
    err1 = np.linalg.norm(p1 - g, axis=1)
    assert err1[-1] < 0.25 * err0[-1]
    assert np.abs(p1[:, 2] - g[:, 2]).max() < 0.1                # height held
    assert est.aiding_stats["nhc"]["used"] == len(t) and est.aiding_stats["planar"]["used"] == len(t)
    # each alone helps too
    _, p2, _, _ = run(car[0], AidingConfig(nonholonomic=True))
    assert np.linalg.norm(p2[-1] - g[-1]) < 0.5 * err0[-1]
    _, p3, _, _ = run(car[0], AidingConfig(planar=True))
    assert np.abs(p3[:, 2] - g[:, 2]).max() < 0.1 < np.abs(p0[:, 2] - g[:, 2]).max()


def test_path_matching_leaves_one_dof(car, baseline):
    res, truth = car
    _, p0, g, _ = baseline
    path = PathPolyline(truth.positions_xyz[::20])             # a map polyline, one point every 0.2 s
    t, p, _, est = run(res, AidingConfig(nonholonomic=True, path_sigma=0.05), path=path.points)
    cross = np.array([np.linalg.norm(path.residual(x)[0]) for x in p])
    assert cross[t > 5].max() < 0.15                            # on the path
    err = np.linalg.norm(p - g, axis=1)
    assert err[-1] < 0.25 * np.linalg.norm(p0[-1] - g[-1])       # only the along-track error remains
    assert est.aiding_stats["path"]["used"] == len(t)


def test_gated_constraint_refuses_a_flying_trajectory():
    res = make_sequence_in_memory(SimConfig(trajectory="drone", duration_s=10.0, static_s=2.0, stereo=False, seed=2))
    _, _, _, est = run(res, AidingConfig(planar=True, planar_sigma=0.01, constraint_gating=True))
    st = est.aiding_stats["planar"]
    assert st["rejected"] > 0.3 * (st["used"] + st["rejected"])
