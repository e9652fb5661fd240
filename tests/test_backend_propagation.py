"""IMU propagation: Φ against numerical Jacobians, FEJ closed forms, noise growth of the analytic model."""

from __future__ import annotations

import numpy as np
import pytest

from backend.propagation import ImuBuffer, integrate_mean, propagate
from backend.state import ImuState, StateManager
from vio.geometry import numerical_jacobian, so3_exp, so3_log
from vio.imu import G_VEC, ImuNoise


def _state(rng: np.random.Generator) -> ImuState:
    return ImuState(0, so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), rng.normal(0, 1, 3),
                    rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3))


def _plus(x: ImuState, d: np.ndarray) -> ImuState:
    y = x.copy()
    y.apply(d)
    y.set_fej()
    return y


def _minus(a: ImuState, b: ImuState) -> np.ndarray:
    return np.concatenate([so3_log(b.R.T @ a.R), a.p - b.p, a.v - b.v, a.bg - b.bg, a.ba - b.ba])


def _run(x: ImuState, dt, w, a) -> ImuState:
    r = propagate(x, dt, w, a, ImuNoise())
    return ImuState(0, r.R, r.p, r.v, x.bg, x.ba)


@pytest.mark.parametrize("use_fej", [True, False])
def test_transition_matches_numerical(rng, use_fej):
    x = _state(rng)
    n = 10
    dt = np.full(n, 0.005)
    w = rng.normal(0, 1.0, (n, 3))
    a = rng.normal(0, 3.0, (n, 3)) - G_VEC
    Phi = propagate(x, dt, w, a, ImuNoise(), use_fej=use_fej).Phi
    x1 = _run(x, dt, w, a)
    num = numerical_jacobian(lambda d: _minus(_run(_plus(x, d), dt, w, a), x1), np.zeros(15), eps=1e-6)
    np.testing.assert_allclose(Phi, num, atol=1e-6)


def test_fej_uses_first_estimates(rng):
    """With first estimates that differ from the current ones, Φ keeps the null space (position, yaw)."""
    x = _state(rng)
    x.R_fej = x.R @ so3_exp(rng.normal(0, 0.05, 3))
    x.p_fej = x.p + rng.normal(0, 0.1, 3)
    x.v_fej = x.v + rng.normal(0, 0.1, 3)
    n = 8
    dt = np.full(n, 0.005)
    w = rng.normal(0, 1.0, (n, 3))
    a = rng.normal(0, 3.0, (n, 3)) - G_VEC
    r = propagate(x, dt, w, a, ImuNoise(), use_fej=True)
    g = G_VEC / np.linalg.norm(G_VEC)

    def null(R, p, v):
        from vio.geometry import hat
        N = np.zeros((15, 4))
        N[3:6, 0:3] = np.eye(3)
        N[0:3, 3] = R.T @ g
        N[3:6, 3] = -hat(p) @ g
        N[6:9, 3] = -hat(v) @ g
        return N

    N0 = null(x.R_fej, x.p_fej, x.v_fej)
    N1 = null(r.R, r.p, r.v)
    np.testing.assert_allclose(r.Phi @ N0, N1, atol=1e-9)


def test_integration_accuracy_constant_rates():
    """Constant body rate and specific force (closed-form motion): the mean integrator is accurate."""
    R0 = np.eye(3)
    w = np.array([0.0, 0.0, 0.5])
    f_I = -G_VEC  # hover: no acceleration in G if R stays... with rotation about z the gravity part stays
    n = 200
    dt = np.full(n, 0.005)
    R, p, v = integrate_mean(R0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), dt,
                             np.tile(w, (n, 1)), np.tile(f_I, (n, 1)))
    np.testing.assert_allclose(R, so3_exp(w * 1.0), atol=1e-12)
    np.testing.assert_allclose(v, 0, atol=1e-12)
    np.testing.assert_allclose(p, 0, atol=1e-12)


def test_static_covariance_growth_matches_analytic_model():
    """At rest, yaw and vertical velocity/position errors grow as the continuous model predicts."""
    noise = ImuNoise()
    P0 = np.zeros((15, 15))
    s_bg, s_ba = 1e-3, 2e-2
    P0[9:12, 9:12] = np.eye(3) * s_bg ** 2
    P0[12:15, 12:15] = np.eye(3) * s_ba ** 2
    imu = ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    sm = StateManager(imu, P0)
    buf = ImuBuffer()
    f = noise.rate_hz
    T = 10.0
    for k in range(int(T * f) + 1):
        buf.append(int(k * 1e9 / f), np.zeros(3), -G_VEC)
    t_prev = 0
    for k in range(1, int(T * 20) + 1):
        t = int(k * 0.05e9)
        dt, w, a = buf.interval(t_prev, t)
        r = propagate(sm.imu, dt, w, a, noise)
        sm.propagate(r.Phi, r.Q)
        sm.imu.R, sm.imu.p, sm.imu.v, sm.imu.t_ns = r.R, r.p, r.v, t
        sm.imu.set_fej()
        t_prev = t
    P = sm.P
    yaw = s_bg ** 2 * T ** 2 + noise.gyro_noise ** 2 * T + noise.gyro_walk ** 2 * T ** 3 / 3
    vz = s_ba ** 2 * T ** 2 + noise.accel_noise ** 2 * T + noise.accel_walk ** 2 * T ** 3 / 3
    pz = s_ba ** 2 * T ** 4 / 4 + noise.accel_noise ** 2 * T ** 3 / 3 + noise.accel_walk ** 2 * T ** 5 / 20
    assert P[2, 2] == pytest.approx(yaw, rel=0.01)
    assert P[8, 8] == pytest.approx(vz, rel=0.01)
    assert P[5, 5] == pytest.approx(pz, rel=0.01)
    np.linalg.cholesky(P)
    np.testing.assert_allclose(sm.imu.p, 0, atol=1e-9)


def test_buffer_interpolates_at_interval_ends():
    buf = ImuBuffer(capacity=4)
    for k in range(10):
        buf.append(k * 10, np.full(3, float(k)), np.full(3, 2.0 * k))
    dt, w, a = buf.interval(15, 42)
    np.testing.assert_allclose(dt.sum(), 27e-9)
    # mean readings: trapezoid over [15,20],[20,30],[30,40],[40,42]
    np.testing.assert_allclose(w[:, 0], [1.75, 2.5, 3.5, 4.1])
    np.testing.assert_allclose(a[:, 0], 2 * w[:, 0])


def _reference_propagate(imu, dt, w, a, noise, use_fej=True, g=G_VEC, intrinsics=None):
    """The propagation written out as one function, step by step (the form the vectorised one is checked
    against, to the bit)."""
    from vio.geometry import hat, so3_right_jacobian

    N = int(dt.shape[0])
    Phi, Q = np.eye(15), np.zeros((15, 15))
    if intrinsics is None:
        ah, wh = a - imu.ba, (w - imu.bg) * dt[:, None]
    else:
        wc, ah = intrinsics.correct(w, a, imu.bg, imu.ba)
        wh = wc * dt[:, None]
    half = so3_exp(0.5 * wh)
    dR = half @ half
    Jr, Jr_half = so3_right_jacobian(wh), so3_right_jacobian(0.5 * wh)
    b = np.einsum("nij,nj->ni", half, ah)
    Rk = np.empty((N + 1, 3, 3))
    Rk[0] = imu.R
    for k in range(N):
        Rk[k + 1] = Rk[k] @ dR[k]
    Rs = Rk[:-1]
    aG = np.einsum("nij,nj->ni", Rs, b) + g
    dt1 = dt[:, None]
    v_k = imu.v + np.vstack([np.zeros(3), np.cumsum(aG * dt1, axis=0)])
    p_end = imu.p + (v_k[:-1] * dt1 + 0.5 * aG * dt1 ** 2).sum(axis=0)
    F, G, eye, dtt = np.zeros((N, 15, 15)), np.zeros((N, 15, 12)), np.eye(3), dt[:, None, None]
    F[:, 0:3, 0:3] = np.swapaxes(dR, 1, 2)
    F[:, 0:3, 9:12] = -Jr * dtt
    RsB, Rh = Rs @ hat(b), Rs @ half
    dv_dbg = (Rh @ hat(ah) @ Jr_half) * (0.5 * dtt ** 2)
    F[:, 6:9, 0:3], F[:, 6:9, 6:9], F[:, 6:9, 9:12], F[:, 6:9, 12:15] = -RsB * dtt, eye, dv_dbg, -Rh * dtt
    F[:, 3:6, 0:3], F[:, 3:6, 3:6], F[:, 3:6, 6:9] = -0.5 * RsB * dtt ** 2, eye, eye * dtt
    F[:, 3:6, 9:12], F[:, 3:6, 12:15], F[:, 9:15, 9:15] = 0.5 * dv_dbg * dtt, -0.5 * Rh * dtt ** 2, np.eye(6)
    G[:, 0:3, 0:3], G[:, 3:6, 3:6], G[:, 6:9, 3:6] = -Jr * dtt, -0.5 * Rh * dtt ** 2, -Rh * dtt
    G[:, 9:12, 6:9], G[:, 12:15, 9:12] = eye, eye
    Phi_x = Ex = None
    if intrinsics is not None:
        Ex = intrinsics.chain_step_jacobians(F, G, w, a, imu.bg, imu.ba)
        Phi_x = np.zeros((15, intrinsics.size))
    qd = np.concatenate([np.full((N, 3), noise.gyro_noise ** 2) / dt1, np.full((N, 3), noise.accel_noise ** 2) / dt1,
                         noise.gyro_walk ** 2 * np.repeat(dt1, 3, 1), noise.accel_walk ** 2 * np.repeat(dt1, 3, 1)], 1)
    Qk = (G * qd[:, None, :]) @ np.swapaxes(G, 1, 2)
    for k in range(N):
        Phi = F[k] @ Phi
        Q = F[k] @ Q @ F[k].T + Qk[k]
        if Ex is not None:
            Phi_x = F[k] @ Phi_x + Ex[k]
    if use_fej:
        T = float(dt.sum())
        R0, p0, v0 = imu.R_fej, imu.p_fej, imu.v_fej
        Phi[0:3, 0:3] = Rk[-1].T @ R0
        Phi[6:9, 0:3] = -hat(v_k[-1] - v0 - g * T) @ R0
        Phi[3:6, 0:3] = -hat(p_end - p0 - v0 * T - 0.5 * g * T * T) @ R0
    return Rk[-1], p_end, v_k[-1], Phi, 0.5 * (Q + Q.T), Phi_x


@pytest.mark.parametrize("use_fej, with_intrinsics, n", [(True, False, 10), (False, False, 3), (True, True, 12),
                                                          (True, False, 1)])
def test_propagate_is_the_step_by_step_form_to_the_bit(rng, use_fej, with_intrinsics, n):
    from backend.config import CalibConfig
    from backend.imu_intrinsics import make_intrinsics

    x = _state(rng)
    x.R_fej = x.R @ so3_exp(rng.normal(0, 0.01, 3))
    dt = rng.uniform(0.004, 0.006, n)
    w, a = rng.normal(0, 1.0, (n, 3)), rng.normal(0, 3.0, (n, 3)) - G_VEC
    w[0] = x.bg            # a step without rotation
    intr = None
    if with_intrinsics:
        tri = tuple((np.eye(3) + np.tril(rng.normal(0, 0.01, (3, 3)))).ravel().tolist())
        intr = make_intrinsics(CalibConfig(imu_intrinsics=True, g_sensitivity=True, imu_init_T_g=tri,
                                           imu_init_T_a=tri, imu_init_T_s=tuple(rng.normal(0, 1e-3, 9).tolist())))
    r = propagate(x, dt, w, a, ImuNoise(), use_fej=use_fej, intrinsics=intr)
    ref = _reference_propagate(x, dt, w, a, ImuNoise(), use_fej=use_fej, intrinsics=intr)
    for got, want in zip((r.R, r.p, r.v, r.Phi, r.Q, r.Phi_x), ref):
        if want is None:
            assert got is None
        else:
            np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_mean_integration_is_the_step_by_step_recursion_to_the_bit(rng):
    """integrate_mean (running sums) against the recursion it stands for, step by step."""
    R0, p0, v0 = so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    bg, ba = rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)
    for n in (1, 2, 11, 40):
        dt = rng.uniform(0.001, 0.01, n)
        w, a = rng.normal(0, 1, (n, 3)), rng.normal(0, 3, (n, 3)) - G_VEC
        wh = (w - bg) * dt[:, None]
        dR, half = so3_exp(wh), so3_exp(0.5 * wh)
        b = np.einsum("nij,nj->ni", half, a - ba)
        R, p, v = R0, p0, v0
        for k in range(n):
            aG = R @ b[k] + G_VEC
            p = p + v * dt[k] + 0.5 * aG * dt[k] ** 2
            v = v + aG * dt[k]
            R = R @ dR[k]
        for got, want in zip(integrate_mean(R0, p0, v0, bg, ba, dt, w, a), (R, p, v)):
            np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def _reference_interval(t, w_m, a_m, t0, t1):
    """ImuBuffer.interval written out sample by sample (linear interpolation at the ends, held outside)."""
    def at(tq):
        k = int(np.searchsorted(t, tq, side="right"))
        if k == 0:
            return w_m[0], a_m[0]
        if k >= len(t):
            return w_m[-1], a_m[-1]
        s = (tq - t[k - 1]) / float(t[k] - t[k - 1])
        return (1 - s) * w_m[k - 1] + s * w_m[k], (1 - s) * a_m[k - 1] + s * a_m[k]

    inner = [k for k in range(len(t)) if t0 < t[k] < t1]
    nodes_t = [t0] + [int(t[k]) for k in inner] + [t1]
    (w0, a0), (w1, a1) = at(t0), at(t1)
    nodes_w = [w0] + [w_m[k] for k in inner] + [w1]
    nodes_a = [a0] + [a_m[k] for k in inner] + [a1]
    dt, w, a = [], [], []
    for k in range(len(nodes_t) - 1):
        if nodes_t[k + 1] > nodes_t[k]:
            dt.append((nodes_t[k + 1] - nodes_t[k]) * 1e-9)
            w.append(0.5 * (nodes_w[k + 1] + nodes_w[k]))
            a.append(0.5 * (nodes_a[k + 1] + nodes_a[k]))
    return np.array(dt), np.array(w).reshape(-1, 3), np.array(a).reshape(-1, 3)


def test_buffer_intervals_are_the_sample_by_sample_form_to_the_bit(rng):
    buf = ImuBuffer(capacity=8)                       # grows while filled
    t = 1_000 + np.cumsum(rng.integers(4_000_000, 6_000_000, 50))
    w_m, a_m = rng.normal(0, 1, (50, 3)), rng.normal(0, 3, (50, 3))
    for k in range(50):
        buf.append(int(t[k]), w_m[k], a_m[k])
    buf.append(int(t[-1]), w_m[0], a_m[0])            # a repeated time is ignored
    cases = [(int(t[3]), int(t[9])), (int(t[3]) + 7, int(t[9]) - 5), (0, int(t[2]) + 1),
             (int(t[-2]), int(t[-1]) + 10**7), (int(t[20]) + 1, int(t[20]) + 2), (int(t[5]), int(t[5]))]
    for t0, t1 in cases:
        got, want = buf.interval(t0, t1), _reference_interval(t, w_m, a_m, t0, t1)
        for x, y in zip(got, want):
            assert x.shape == y.shape
            np.testing.assert_array_equal(np.ascontiguousarray(x).view(np.int64), y.view(np.int64))
