"""SE(3) cumulative cubic B-spline: analytic derivatives vs numerical ones, fitting, range handling."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from vio.errors import OutOfRangeError
from vio.geometry import quat_to_rot, so3_exp, so3_log
from vio.imu import G_VEC
from vio.motion.bspline import SE3BSpline, basis, interpolate_bspline
from vio.trajectory import Trajectory, read_trajectory

T0 = 1_403_715_524_907_140_000  # an epoch-like time, as in EuRoC


def int_linspace(a: int, b: int, n: int) -> np.ndarray:
    return a + (np.arange(n, dtype=np.int64) * ((b - a) // (n - 1)))


def random_spline(rng: np.random.Generator, n: int = 12, dt_ns: int = 100_000_000) -> SE3BSpline:
    R = [np.eye(3)]
    for _ in range(n - 1):
        R.append(R[-1] @ so3_exp(rng.normal(0, 0.3, 3)))
    p = np.cumsum(rng.normal(0, 0.2, (n, 3)), axis=0)
    return SE3BSpline.from_control_points(np.array(R), p, T0, dt_ns)


def test_basis_partition_of_unity_and_cumulative() -> None:
    u = np.linspace(0, 1, 11)
    B = basis(u)
    assert np.allclose(B.sum(axis=1), 1.0)
    C = basis(u, cumulative=True)
    assert np.allclose(C[:, 0], 1.0)
    assert np.allclose(C[:, 1], B[:, 1:].sum(axis=1))
    assert np.allclose(basis(u, 1).sum(axis=1), 0.0)


def test_derivatives_match_numerical(rng) -> None:
    s = random_spline(rng)
    t = int_linspace(s.t_min_ns + 10_000_000, s.t_max_ns - 10_000_000, 37)
    h = 20_000  # 20 µs
    hs = h * 1e-9
    _, p = s.pose(t)
    _, pp = s.pose(t + h)
    _, pm = s.pose(t - h)
    assert np.allclose(s.velocity(t), (pp - pm) / (2 * hs), atol=1e-6)
    assert np.allclose(s.acceleration(t), (s.velocity(t + h) - s.velocity(t - h)) / (2 * hs), atol=1e-5)
    assert np.allclose(s.jerk(t), (s.acceleration(t + h) - s.acceleration(t - h)) / (2 * hs), atol=1e-3)
    Rp, _ = s.pose(t + h)
    Rm, _ = s.pose(t - h)
    w_num = so3_log(np.swapaxes(Rm, -1, -2) @ Rp) / (2 * hs)
    w = s.angular_velocity_body(t)
    assert np.allclose(w, w_num, atol=1e-5)
    wd_num = (s.angular_velocity_body(t + h) - s.angular_velocity_body(t - h)) / (2 * hs)
    assert np.allclose(s.angular_acceleration_body(t), wd_num, atol=1e-4)
    # world-frame angular velocity and kinematics() are consistent
    R, _ = s.pose(t)
    assert np.allclose(s.angular_velocity_world(t), np.einsum("nij,nj->ni", R, w))
    k = s.kinematics(t)
    assert np.allclose(k["omega_dot_I"], s.angular_acceleration_body(t))
    assert np.allclose(k["a_G"], s.acceleration(t))


def test_c2_continuity_across_knots(rng) -> None:
    s = random_spline(rng)
    knots = s.t0_ns + s.dt_ns * np.arange(1, s.num_control_points - 3)
    for f in (s.acceleration, s.angular_acceleration_body):
        a = f(knots - 1)
        b = f(knots + 1)
        assert np.max(np.abs(a - b)) < 1e-5


def test_fit_recovers_a_spline(rng) -> None:
    s = random_spline(rng, n=20)
    t = s.sample_times(200.0)
    tr = s.to_trajectory(t)
    f = SE3BSpline.fit(tr, knot_dt_s=0.1, accel_sigma=1e3, ang_accel_sigma=1e3)
    tq = int_linspace(s.t_min_ns, s.t_max_ns, 200)
    R0, p0 = s.pose(tq)
    R1, p1 = f.pose(tq)
    assert np.max(np.linalg.norm(p0 - p1, axis=1)) < 2e-4
    assert np.max(np.linalg.norm(so3_log(np.swapaxes(R0, -1, -2) @ R1), axis=1)) < 2e-4
    # derivatives of the fit agree too (what the IMU synthesis uses)
    tin = tq[10:-10]
    assert np.max(np.abs(s.angular_velocity_body(tin) - f.angular_velocity_body(tin))) < 0.01
    assert np.max(np.abs(s.acceleration(tin) - f.acceleration(tin))) < 0.02


def test_fit_euroc_groundtruth() -> None:
    tr = read_trajectory(shared_path("groundtruth", "euroc_mav", "V1_02_medium.txt"))
    tr = tr.time_slice(int(tr.t_ns[0]), int(tr.t_ns[0] + 20e9))
    s = SE3BSpline.fit(tr, knot_dt_s=0.1)
    R, p = s.pose(tr.t_ns)
    err_p = np.linalg.norm(p - tr.positions_xyz, axis=1)
    err_r = np.linalg.norm(so3_log(np.swapaxes(R, -1, -2) @ tr.rotations), axis=1)
    assert np.sqrt(np.mean(err_p**2)) < 2e-3
    assert np.degrees(np.sqrt(np.mean(err_r**2))) < 0.2
    acc = np.linalg.norm(s.acceleration(tr.t_ns), axis=1)
    assert acc.max() < 15.0    # realistic for a MAV; noise differentiation would give hundreds of m/s²


def test_specific_force_at_rest() -> None:
    R = np.repeat(quat_to_rot(np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9]))[None], 6, 0)
    s = SE3BSpline.from_control_points(R, np.ones((6, 3)), 0, 50_000_000)
    t = s.sample_times(100.0)
    f = s.specific_force(t)
    assert np.allclose(f, (R[0].T @ -G_VEC)[None], atol=1e-12)
    assert np.allclose(s.angular_velocity_body(t), 0.0, atol=1e-12)


def test_range_and_interpolate_bspline(rng) -> None:
    s = random_spline(rng)
    with pytest.raises(OutOfRangeError):
        s.pose([s.t_max_ns + 1])
    s.pose([s.t_max_ns + 1], extrapolate=True)
    t = s.sample_times(100.0)
    tr = s.to_trajectory(t)
    q = t[5:-5:7] + 3_000_000
    out = interpolate_bspline(tr, q)
    assert isinstance(out, Trajectory) and out.velocities is not None
    _, p = s.pose(q)
    assert np.max(np.linalg.norm(out.positions_xyz - p, axis=1)) < 1e-4
    with pytest.raises(OutOfRangeError):
        interpolate_bspline(tr, [t[-1] + 10_000_000])


def test_too_few_control_points() -> None:
    from vio.errors import VioError

    with pytest.raises(VioError):
        SE3BSpline.from_control_points(np.repeat(np.eye(3)[None], 3, 0), np.zeros((3, 3)), 0, 1)
