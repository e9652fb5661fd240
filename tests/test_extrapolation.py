"""Extrapolation models (cv / ca / constant angular rate) and constant-latency compensation."""

from __future__ import annotations

import numpy as np
import pytest

from vio.errors import VioError
from vio.geometry import quat_from_rotvec, quat_to_rot, so3_log
from vio.motion.extrapolation import (
    angular_rate_estimate,
    ca_process_noise,
    ca_transition,
    compensate_latency,
    cv_process_noise,
    cv_transition,
    extrapolate,
    predict_state,
    state_estimate,
    transition,
    velocity_estimate,
)
from vio.trajectory import Trajectory


def _rot_err(q1, q2):
    return np.linalg.norm(so3_log(np.swapaxes(quat_to_rot(q1), -1, -2) @ quat_to_rot(q2)), axis=-1)


def _traj(t_s, pos_fn, rotvec_fn, t0=1_000_000_000_000):
    t_ns = t0 + np.round(np.asarray(t_s) * 1e9).astype(np.int64)
    s = (t_ns - t0) * 1e-9
    return Trajectory(t_ns, pos_fn(s), quat_from_rotvec(rotvec_fn(s)))


def test_transition_matrices():
    A = cv_transition(0.1, 2)
    np.testing.assert_allclose(A @ [1, 2, 3, 4], [1.3, 2.4, 3, 4])
    B = ca_transition(0.5, 1)
    np.testing.assert_allclose(B, [[1, 0.5, 0.125], [0, 1, 0.5], [0, 0, 1]])
    # A(s) A(t) = A(s + t): the models are closed under composition
    np.testing.assert_allclose(ca_transition(0.2) @ ca_transition(0.3), ca_transition(0.5), atol=1e-15)
    np.testing.assert_allclose(transition("cv", 0.2) @ transition("cv", 0.3), cv_transition(0.5), atol=1e-15)
    with pytest.raises(VioError):
        transition("cj", 0.1)


def test_process_noise_matches_integrated_white_noise(rng):
    # Q of the cv model is the covariance of [∫∫w, ∫w] over Δt for white acceleration of density q.
    dt, q, n_sub, runs = 0.5, 2.0, 200, 20000
    h = dt / n_sub
    w = rng.normal(scale=np.sqrt(q / h), size=(runs, n_sub))
    v = np.cumsum(w * h, axis=1)
    p = np.sum(v * h, axis=1) - 0.5 * h * (v[:, -1])   # trapezoid-ish position integral
    emp = np.cov(np.stack([p, v[:, -1]]))
    np.testing.assert_allclose(emp, cv_process_noise(dt, q, 1), rtol=0.05)
    Q = ca_process_noise(0.3, 1.0, 2)
    assert Q.shape == (6, 6) and np.all(np.linalg.eigvalsh(Q) > 0)


def test_predict_state_equals_transition_matrix_product(rng):
    for model, k in (("cv", 6), ("ca", 9)):
        x = rng.normal(size=(5, k))
        dt = rng.uniform(0, 1, 5)
        want = np.stack([transition(model, h) @ xi for h, xi in zip(dt, x)])
        np.testing.assert_allclose(predict_state(x, dt, model), want, atol=1e-14)


def test_velocity_one_step_and_averaged(rng):
    t = np.cumsum(rng.uniform(0.05, 0.1, 10))
    p = np.stack([t, 2 * t, -t], axis=1) + rng.normal(scale=0.01, size=(10, 3))
    v1 = velocity_estimate(t, p, [9], 1)[0]
    np.testing.assert_allclose(v1, (p[9] - p[8]) / (t[9] - t[8]))
    v4 = velocity_estimate(t, p, [9], 4)[0]
    step_v = (p[6:10] - p[5:9]) / np.diff(t[5:10])[:, None]
    np.testing.assert_allclose(v4, np.average(step_v, axis=0, weights=np.diff(t[5:10])))   # time-weighted mean
    with pytest.raises(VioError, match="needs 5 samples"):
        velocity_estimate(t, p, [3], 4)


def test_ca_state_is_exact_for_a_parabola(rng):
    t = np.cumsum(rng.uniform(0.05, 0.1, 12))
    a = np.array([0.5, -1.0, 2.0])
    v0 = np.array([1.0, 0.0, -1.0])
    p = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    for steps in (1, 3):
        x = state_estimate(t, p, [11], "ca", steps)[0]
        np.testing.assert_allclose(x[:3], p[11], atol=1e-12)
        np.testing.assert_allclose(x[3:6], v0 + a * t[11], atol=1e-9)
        np.testing.assert_allclose(x[6:], a, atol=1e-8)


@pytest.mark.parametrize("steps", [1, 3])
def test_models_exact_on_their_own_motion(steps):
    t = np.arange(0, 2.0, 0.05)
    w = np.array([0.1, -0.3, 0.5])
    cv = _traj(t, lambda s: np.c_[s, -2 * s, 0.5 + 0 * s], lambda s: s[:, None] * w)
    ca = _traj(t, lambda s: np.c_[s**2, -2 * s, 0.3 * s**2 + s], lambda s: s[:, None] * w)
    tq = cv.t_ns[10:] + 123_456_789
    out = extrapolate(cv, tq, "cv", steps)
    s = (tq - cv.t_ns[0]) * 1e-9
    np.testing.assert_allclose(out.positions_xyz, np.c_[s, -2 * s, 0.5 + 0 * s], atol=1e-9)
    np.testing.assert_allclose(out.velocities, np.tile([1, -2, 0], (s.size, 1)), atol=1e-7)
    assert np.max(_rot_err(out.quat_xyzw, quat_from_rotvec(s[:, None] * w))) < 1e-9
    out = extrapolate(ca, tq, "ca", steps)
    np.testing.assert_allclose(out.positions_xyz, np.c_[s**2, -2 * s, 0.3 * s**2 + s], atol=1e-7)
    # cv is not exact on accelerated motion
    assert np.max(np.abs(extrapolate(ca, tq, "cv", steps).positions_xyz - np.c_[s**2, -2 * s, 0.3 * s**2 + s])) > 1e-3


def test_constant_rate_vs_hold_and_rate_estimate(rng):
    t = np.arange(0, 1.0, 0.1)
    w = np.array([0.0, 0.0, 1.0])
    tr = _traj(t, lambda s: np.zeros((s.size, 3)), lambda s: s[:, None] * w)
    np.testing.assert_allclose(angular_rate_estimate(t, quat_to_rot(tr.quat_xyzw), [5, 9], 2), [w, w], atol=1e-7)
    tq = [tr.t_ns[-1] + 200_000_000]
    held = extrapolate(tr, tq, rotation="hold")
    assert _rot_err(held.quat_xyzw, tr.quat_xyzw[-1:])[0] < 1e-12
    rate = extrapolate(tr, tq, rotation="constant_rate")
    assert _rot_err(rate.quat_xyzw, quat_from_rotvec([0, 0, 1.1]))[0] < 1e-6
    with pytest.raises(VioError, match="rotation model"):
        extrapolate(tr, tq, rotation="spin")


def test_uses_only_samples_available_at_query_time():
    t = np.arange(0, 1.0, 0.1)
    tr = _traj(t, lambda s: np.c_[s, 0 * s, 0 * s], lambda s: np.zeros((s.size, 3)))
    # a future sample that breaks the line must not change a query before it
    bent = Trajectory(tr.t_ns, tr.positions_xyz.copy(), tr.quat_xyzw)
    bent.positions_xyz[6:] += 5.0
    q = [tr.t_ns[5] + 50_000_000]
    np.testing.assert_allclose(extrapolate(bent, q).positions_xyz, extrapolate(tr, q).positions_xyz)
    # a query at a sample time returns that sample
    np.testing.assert_allclose(extrapolate(tr, tr.t_ns[3:]).positions_xyz, tr.positions_xyz[3:], atol=1e-12)
    with pytest.raises(VioError, match="needs 3 samples"):
        extrapolate(tr, [tr.t_ns[1]], "ca")


def test_constant_latency_compensation_beats_using_the_late_fix():
    # A circle at 1 rad/s, radius 2, fixes at 20 Hz arriving 100 ms late.
    t = np.arange(0, 5.0, 0.05)
    def circle(s):
        return np.c_[2 * np.cos(s), 2 * np.sin(s), 0 * s]
    fixes = _traj(t, circle, lambda s: np.c_[0 * s, 0 * s, s])
    d = 0.1
    now = fixes.t_ns[5:] + int(d * 1e9)
    s_now = (now - fixes.t_ns[0]) * 1e-9
    truth = circle(s_now)
    comp = compensate_latency(fixes, d, now_ns=now, model="ca", steps=1)
    late = fixes.positions_xyz[5:]                           # what one has without compensation
    err_comp = np.linalg.norm(comp.positions_xyz - truth, axis=1).max()
    err_late = np.linalg.norm(late - truth, axis=1).max()
    assert err_late > 0.19                                   # ≈ 2 m/s · 0.1 s
    assert err_comp < 0.02 * err_late
    rot = _rot_err(comp.quat_xyzw, quat_from_rotvec(np.c_[0 * s_now, 0 * s_now, s_now]))
    assert rot.max() < 1e-6
    # default now = arrival times; fixes stamped on arrival give the same poses
    default = compensate_latency(fixes, d, model="cv")
    np.testing.assert_array_equal(default.t_ns, fixes.t_ns[1:] + int(d * 1e9))
    arrived = Trajectory(fixes.t_ns + int(d * 1e9), fixes.positions_xyz, fixes.quat_xyzw)
    again = compensate_latency(arrived, d, now_ns=now, model="ca", stamped_on_arrival=True)
    np.testing.assert_allclose(again.positions_xyz, comp.positions_xyz, atol=1e-12)
    with pytest.raises(VioError, match="latency"):
        compensate_latency(fixes, -0.1)
