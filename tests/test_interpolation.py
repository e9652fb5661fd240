"""Interpolation methods: exactness on polynomials, continuity, knots, range handling, SO(3) splines."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from vio.errors import OutOfRangeError, VioError
from vio.geometry import quat_from_rotvec, quat_to_rot, so3_exp, so3_log
from vio.motion.interpolation import METHODS, interpolate
from vio.motion.splines import (
    QUADRATIC_CLOSINGS,
    CubicSpline,
    QuadraticSpline,
    SO3CubicSpline,
    SO3QuadraticSpline,
)
from vio.trajectory import Trajectory

HAVE_BSPLINE = importlib.util.find_spec("vio.motion.bspline") is not None


def _methods():
    out = []
    for m in METHODS:
        marks = [] if m != "bspline" or HAVE_BSPLINE else [pytest.mark.skip(reason="vio.motion.bspline not there yet")]
        out.append(pytest.param(m, marks=marks))
    return out


def _uneven_times(rng, n=12, t0=1_403_715_524_907_140_000):
    dt = rng.uniform(0.03, 0.12, size=n - 1)
    return t0 + np.concatenate([[0], np.cumsum(np.round(dt * 1e9))]).astype(np.int64)


def _traj(t_ns, pos_fn, rotvec_fn):
    ts = (t_ns - t_ns[0]) * 1e-9
    return Trajectory(t_ns, pos_fn(ts), quat_from_rotvec(rotvec_fn(ts)))


def _rot_err_deg(q1, q2):
    return np.degrees(np.linalg.norm(so3_log(np.swapaxes(quat_to_rot(q1), -1, -2) @ quat_to_rot(q2)), axis=-1))


# ----------------------------------------------------------------------------------------------
# positions
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", _methods())
def test_line_and_constant_rotation_rate_reproduced_by_every_method(method, rng):
    t_ns = _uneven_times(rng, 15)
    v = np.array([0.3, -1.2, 0.7])
    w = np.array([0.2, -0.1, 0.4])               # constant angular rate about a fixed axis
    p0 = np.array([1.0, 2.0, 3.0])
    traj = _traj(t_ns, lambda s: p0 + s[:, None] * v, lambda s: s[:, None] * w)
    tq = np.sort(rng.integers(t_ns[1], t_ns[-2], size=200))
    out = interpolate(traj, tq, method)
    s = (tq - t_ns[0]) * 1e-9
    tol = 1e-6 if method == "bspline" else 1e-9
    np.testing.assert_allclose(out.positions_xyz, p0 + s[:, None] * v, atol=tol)
    assert np.max(_rot_err_deg(out.quat_xyzw, quat_from_rotvec(s[:, None] * w))) < (1e-4 if method == "bspline"
                                                                                    else 1e-7)


@pytest.mark.parametrize("method", ["linear", "quadratic", "cubic"])
def test_knots_hit_exactly(method, rng):
    t_ns = _uneven_times(rng, 20)
    traj = Trajectory(t_ns, rng.normal(size=(20, 3)), quat_from_rotvec(rng.normal(scale=0.8, size=(20, 3))))
    out = interpolate(traj, t_ns, method)
    np.testing.assert_allclose(out.positions_xyz, traj.positions_xyz, atol=1e-12)
    assert np.max(_rot_err_deg(out.quat_xyzw, traj.quat_xyzw)) < 1e-8


def test_quadratic_reproduces_a_quadratic_with_not_a_knot(rng):
    # not_a_knot (a_1 = a_2) holds for any parabola, so the spline is exact; min_curvature too (α ≡ const
    # is the curvature minimiser only approximately, so it is not tested for exactness).
    t = np.sort(rng.uniform(0, 5, 14))
    y = np.stack([0.5 * t**2 - t + 2, -1.5 * t**2 + 0.3 * t, 3 + 0 * t], axis=1)
    spl = QuadraticSpline(t, y, "not_a_knot")
    tq = rng.uniform(t[0], t[-1], 300)
    want = np.stack([0.5 * tq**2 - tq + 2, -1.5 * tq**2 + 0.3 * tq, 3 + 0 * tq], axis=1)
    np.testing.assert_allclose(spl(tq), want, atol=1e-9)
    np.testing.assert_allclose(spl(tq, 1)[:, 0], tq - 1, atol=1e-8)
    np.testing.assert_allclose(spl(tq, 2)[:, 1], -3.0, atol=1e-7)


def test_quadratic_first_linear_exact_only_when_its_condition_holds(rng):
    # The lecture's closing (first segment linear) is exact for a function that *is* linear on the first
    # segment and quadratic after (a C¹ "line then parabola"), and not exact for a general parabola.
    t = np.concatenate([[0.0, 1.0], np.sort(rng.uniform(1.05, 6, 10))])
    f = np.where(t <= 1.0, 2 * t, 2 * t + 0.7 * (t - 1.0) ** 2)
    spl = QuadraticSpline(t, f, "first_linear")
    tq = rng.uniform(0, t[-1], 200)
    np.testing.assert_allclose(spl(tq), np.where(tq <= 1.0, 2 * tq, 2 * tq + 0.7 * (tq - 1.0) ** 2), atol=1e-9)
    g = 0.5 * t**2
    assert np.max(np.abs(QuadraticSpline(t, g, "first_linear")(tq) - 0.5 * tq**2)) > 1e-3


def test_quadratic_matches_the_lectures_3k_linear_system(rng):
    # 2K end-point equations + (K-1) derivative continuity + a_1 = 0, solved directly.
    t = np.sort(rng.uniform(0, 3, 7))
    y = rng.normal(size=7)
    K = t.size - 1
    A = np.zeros((3 * K, 3 * K))
    rhs = np.zeros(3 * K)
    r = 0
    for k in range(K):                      # unknowns a_k, b_k, c_k at 3k, 3k+1, 3k+2
        for tt, yy in ((t[k], y[k]), (t[k + 1], y[k + 1])):
            A[r, 3 * k:3 * k + 3] = [tt * tt, tt, 1.0]
            rhs[r] = yy
            r += 1
    for k in range(K - 1):
        tk = t[k + 1]
        A[r, 3 * k:3 * k + 2] = [2 * tk, 1.0]
        A[r, 3 * k + 3:3 * k + 5] = [-2 * tk, -1.0]
        r += 1
    A[r, 0] = 1.0                           # the closing condition a_1 = 0
    coef = np.linalg.solve(A, rhs).reshape(K, 3)
    a, b, c = QuadraticSpline(t, y, "first_linear").coefficients_global()
    np.testing.assert_allclose(np.c_[a, b, c], coef, atol=1e-8)


@pytest.mark.parametrize("closing", QUADRATIC_CLOSINGS)
def test_quadratic_spline_is_c1_not_c2(closing, rng):
    t = np.cumsum(rng.uniform(0.2, 0.5, 15))
    y = rng.normal(size=(15, 2))
    spl = QuadraticSpline(t, y, closing)
    np.testing.assert_allclose(spl(t), y, atol=1e-12)
    eps = 1e-8
    inner = t[1:-1]
    left, right = spl(inner - eps), spl(inner + eps)
    np.testing.assert_allclose(left, right, atol=1e-5)                 # C⁰
    dl = (spl(inner) - spl(inner - eps)) / eps                         # one-sided slopes left and right
    dr = (spl(inner + eps) - spl(inner)) / eps
    np.testing.assert_allclose(dl, dr, atol=1e-4)                      # C¹, numerically
    np.testing.assert_allclose(spl(inner - 1e-12, 1), spl(inner + 1e-12, 1), atol=1e-8)
    assert np.max(np.abs(spl(inner - 1e-9, 2) - spl(inner + 1e-9, 2))) > 1e-3   # C² fails in general
    if closing == "first_linear":
        np.testing.assert_allclose(spl(t[0] + 1e-3, 2), 0.0, atol=1e-12)
    if closing == "last_linear":
        np.testing.assert_allclose(spl(t[-1] - 1e-3, 2), 0.0, atol=1e-12)


def test_min_curvature_removes_the_alternating_wiggle():
    # Samples of a smooth function: the lecture's closing leaves an undamped ± error; min_curvature does not.
    t = np.linspace(0, 10, 101)
    y = np.sin(t)
    tq = np.linspace(0.05, 9.95, 1000)
    err_first = np.max(np.abs(QuadraticSpline(t, y, "first_linear")(tq) - np.sin(tq)))
    err_min = np.max(np.abs(QuadraticSpline(t, y, "min_curvature")(tq) - np.sin(tq)))
    assert err_min < 0.2 * err_first
    assert err_min < 1e-3


@pytest.mark.parametrize("bc", ["not-a-knot", "natural"])
def test_cubic_spline(bc, rng):
    t = np.sort(rng.uniform(-2, 3, 11))
    y = 0.4 * t**3 - t**2 + 0.5 * t - 1.0
    spl = CubicSpline(t, y, bc)
    tq = rng.uniform(t[0], t[-1], 300)
    err = np.max(np.abs(spl(tq) - (0.4 * tq**3 - tq**2 + 0.5 * tq - 1.0)))
    if bc == "not-a-knot":
        assert err < 1e-9                                           # a cubic is reproduced exactly
    else:
        assert err > 1e-4                                           # natural forces y'' = 0 at the ends
        np.testing.assert_allclose(spl(t[[0, -1]], 2), 0.0, atol=1e-9)
    inner = t[1:-1]
    np.testing.assert_allclose(spl(inner - 1e-10, 2), spl(inner + 1e-10, 2), atol=1e-5)   # C²


def test_cubic_method_reproduces_a_cubic_trajectory(rng):
    t_ns = _uneven_times(rng, 12)
    def cub(s):
        return np.stack([s**3, -2 * s**3 + s, 0.5 * s**2], axis=1)
    traj = _traj(t_ns, cub, lambda s: np.zeros((s.size, 3)))
    tq = np.sort(rng.integers(t_ns[0], t_ns[-1], 100))
    out = interpolate(traj, tq, "cubic")
    np.testing.assert_allclose(out.positions_xyz, cub((tq - t_ns[0]) * 1e-9), atol=1e-9)


# ----------------------------------------------------------------------------------------------
# rotations
# ----------------------------------------------------------------------------------------------
def _random_rotations(rng, n):
    t = np.sort(rng.uniform(0, 4, n))
    q = quat_from_rotvec(np.cumsum(rng.normal(scale=0.5, size=(n, 3)), axis=0))
    return t, q


@pytest.mark.parametrize("closing", QUADRATIC_CLOSINGS)
def test_so3_quadratic_hits_knots_and_has_continuous_angular_rate(closing, rng):
    t, q = _random_rotations(rng, 12)
    spl = SO3QuadraticSpline(t, q, closing)
    assert np.max(_rot_err_deg(spl.quat(t), q)) < 1e-8
    inner = t[1:-1]
    np.testing.assert_allclose(spl.angular_velocity(inner - 1e-10), spl.angular_velocity(inner + 1e-10), atol=1e-6)
    if closing == "first_linear":                       # θ_1 is linear in u: constant rate on segment 1
        np.testing.assert_allclose(spl.a[0], 0.0, atol=1e-12)
    if closing == "last_linear":
        np.testing.assert_allclose(spl.a[-1], 0.0, atol=1e-9)
    if closing == "not_a_knot":
        np.testing.assert_allclose(spl.a[0], spl.a[1], atol=1e-9)
    # the analytic rate matches a numerical derivative, R(t+ε) ≈ R(t) Exp(ω ε)
    tq = rng.uniform(t[0], t[-1], 20)
    eps = 1e-6
    num = so3_log(np.swapaxes(spl.rotation(tq - eps), -1, -2) @ spl.rotation(tq + eps)) / (2 * eps)
    np.testing.assert_allclose(spl.angular_velocity(tq), num, atol=1e-5)


def test_so3_quadratic_reduces_to_the_scalar_spline_about_a_fixed_axis(rng):
    t = np.sort(rng.uniform(0, 4, 10))
    ang = rng.normal(size=10).cumsum() * 0.3
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for closing in QUADRATIC_CLOSINGS:
        spl = SO3QuadraticSpline(t, quat_from_rotvec(ang[:, None] * axis), closing)
        ref = QuadraticSpline(t, ang, closing)
        tq = rng.uniform(t[0], t[-1], 50)
        R_ref = so3_exp(ref(tq)[:, None] * axis)
        err = np.linalg.norm(so3_log(np.swapaxes(R_ref, -1, -2) @ spl.rotation(tq)), axis=1)
        assert np.max(err) < 1e-9, closing


def test_so3_cubic_rate_and_extrapolation(rng):
    t, q = _random_rotations(rng, 10)
    spl = SO3CubicSpline(t, q)
    assert np.max(_rot_err_deg(spl.quat(t), q)) < 1e-8
    tq = rng.uniform(t[0], t[-1], 10)
    eps = 1e-6
    num = so3_log(np.swapaxes(spl.rotation(tq - eps), -1, -2) @ spl.rotation(tq + eps)) / (2 * eps)
    np.testing.assert_allclose(spl.angular_velocity(tq), num, atol=1e-4)
    # beyond the last knot: constant angular rate
    w = spl.angular_velocity([t[-1]])[0]
    R_end = spl.rotation([t[-1]])[0]
    np.testing.assert_allclose(spl.rotation([t[-1] + 0.2])[0], R_end @ so3_exp(0.2 * w), atol=1e-9)


# ----------------------------------------------------------------------------------------------
# interface
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["linear", "quadratic", "cubic"])
def test_out_of_range_raises_unless_extrapolating(method, rng):
    t_ns = _uneven_times(rng, 8)
    traj = _traj(t_ns, lambda s: np.c_[s, 2 * s, 0 * s], lambda s: np.c_[0 * s, 0 * s, 0.3 * s])
    with pytest.raises(OutOfRangeError, match="outside the samples"):
        interpolate(traj, [t_ns[-1] + 1], method)
    with pytest.raises(OutOfRangeError):
        interpolate(traj, [t_ns[0] - 1], method)
    dt = 0.1
    out = interpolate(traj, [t_ns[-1] + int(dt * 1e9)], method, extrapolate=True)
    s_end = (t_ns[-1] - t_ns[0]) * 1e-9 + dt
    np.testing.assert_allclose(out.positions_xyz[0], [s_end, 2 * s_end, 0], atol=1e-8)
    assert _rot_err_deg(out.quat_xyzw, quat_from_rotvec([0, 0, 0.3 * s_end]))[0] < 1e-6


def test_options_and_errors(rng):
    t_ns = _uneven_times(rng, 8)
    traj = Trajectory(t_ns, rng.normal(size=(8, 3)), quat_from_rotvec(rng.normal(size=(8, 3))))
    a = interpolate(traj, t_ns[2:5] + 1000, "quadratic", closing="first_linear")
    b = interpolate(traj, t_ns[2:5] + 1000, "quadratic", closing="min_curvature")
    assert not np.allclose(a.positions_xyz, b.positions_xyz)
    c = interpolate(traj, t_ns[2:5] + 1000, "cubic", bc="natural")
    assert c.velocities is not None
    with pytest.raises(VioError, match="unknown interpolation method"):
        interpolate(traj, t_ns, "sinc")
    with pytest.raises(VioError, match="closing"):
        interpolate(traj, t_ns, "quadratic", closing="banana")
    with pytest.raises(VioError, match="boundary"):
        interpolate(traj, t_ns, "cubic", bc="clamped")
    with pytest.raises(VioError, match="at least two"):
        interpolate(traj.select(slice(0, 1)), t_ns[:1], "cubic")


def test_two_samples_give_the_line_for_every_spline():
    t_ns = np.array([0, 1_000_000_000], dtype=np.int64)
    traj = Trajectory(t_ns, [[0, 0, 0], [1, 2, 3]], quat_from_rotvec([[0, 0, 0], [0, 0, 1.0]]))
    for method in ("linear", "quadratic", "cubic"):
        out = interpolate(traj, [250_000_000], method)
        np.testing.assert_allclose(out.positions_xyz[0], [0.25, 0.5, 0.75], atol=1e-12)
        assert _rot_err_deg(out.quat_xyzw, quat_from_rotvec([0, 0, 0.25]))[0] < 1e-8


# ----------------------------------------------------------------------------------------------
# CLI: vio traj
# ----------------------------------------------------------------------------------------------
def test_cli_traj_resample_times_and_latency(tmp_path, rng, capsys):
    from vio.cli import main
    from vio.trajectory import read_tum, write_tum

    t_ns = 1_403_715_273_262_140_000 + np.arange(0, 40) * 50_000_000
    s = (t_ns - t_ns[0]) * 1e-9
    traj = Trajectory(t_ns, np.c_[s, s**2, 0 * s], quat_from_rotvec(np.c_[0 * s, 0 * s, 0.5 * s]))
    src = tmp_path / "in.txt"
    write_tum(traj, src)
    out = tmp_path / "out.txt"
    assert main(["traj", str(src), str(out), "--method", "quadratic", "--closing", "not_a_knot", "--rate", "100"]) == 0
    res = read_tum(out)
    assert len(res) == 1 + (t_ns[-1] - t_ns[0]) // 10_000_000
    sq = (res.t_ns - t_ns[0]) * 1e-9
    np.testing.assert_allclose(res.positions_xyz[:, 1], sq**2, atol=1e-6)     # file precision
    times = tmp_path / "times.txt"
    times.write_text("# t\n1403715273.3\n1403715275.0\n")
    assert main(["traj", str(src), str(out), "--times", str(times), "--method", "linear"]) == 0
    assert len(read_tum(out)) == 2
    times.write_text("1403715290.0\n")
    assert main(["traj", str(src), str(out), "--times", str(times)]) == 2         # outside: error
    assert "outside the samples" in capsys.readouterr().err
    assert main(["traj", str(src), str(out), "--times", str(times), "--extrapolate"]) == 0
    times.write_text("12x\n")
    assert main(["traj", str(src), str(out), "--times", str(times)]) == 2
    assert "line 1" in capsys.readouterr().err
    assert main(["traj", str(src), str(out), "--latency", "0.1", "--model", "ca"]) == 0
    lat = read_tum(out)
    np.testing.assert_array_equal(lat.t_ns, t_ns[2:] + 100_000_000)
    sl = (lat.t_ns - t_ns[0]) * 1e-9
    np.testing.assert_allclose(lat.positions_xyz[:, :2], np.c_[sl, sl**2], atol=1e-5)
    assert main(["traj", str(src), str(out)]) == 2                                # no times given
