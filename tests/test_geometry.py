import numpy as np
import pytest

from vio import geometry as g


def rand_rotvecs(rng, n=20):
    """Rotation vectors near 0, generic, and near π (the hard cases)."""
    out = []
    for scale in (1e-9, 1e-5, 0.3, 1.5, np.pi - 1e-4, np.pi - 1e-7):
        for _ in range(n // 6 + 1):
            d = rng.normal(size=3)
            out.append(d / np.linalg.norm(d) * scale)
    return np.array(out)


def test_hat_vee_roundtrip(rng):
    v = rng.normal(size=(5, 3))
    assert np.allclose(g.vee(g.hat(v)), v)
    assert np.allclose(g.hat(v[0]) @ v[1], np.cross(v[0], v[1]))


def test_exp_log_roundtrip(rng):
    for phi in rand_rotvecs(rng):
        R = g.so3_exp(phi)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        phi2 = g.so3_log(R)
        # near π, phi and -phi are the same rotation
        assert np.allclose(g.so3_exp(phi2), R, atol=1e-10)
        if np.linalg.norm(phi) < np.pi - 1e-3:
            assert np.allclose(phi2, phi, atol=1e-10)


def test_exp_matches_scipy(rng):
    from scipy.spatial.transform import Rotation

    phi = rng.normal(size=(10, 3))
    assert np.allclose(g.so3_exp(phi), Rotation.from_rotvec(phi).as_matrix())


def test_quaternion_roundtrip_and_scipy(rng):
    from scipy.spatial.transform import Rotation

    for phi in rand_rotvecs(rng):
        R = g.so3_exp(phi)
        q = g.rot_to_quat(R)
        assert q[3] >= 0
        assert np.allclose(g.quat_to_rot(q), R, atol=1e-12)
        qs = Rotation.from_matrix(R).as_quat()
        assert np.allclose(q, qs * np.sign(qs[3] if qs[3] != 0 else 1), atol=1e-9)
    q1, q2 = g.rot_to_quat(g.so3_exp(rng.normal(size=(2, 3))))
    assert np.allclose(g.quat_to_rot(g.quat_multiply(q1, q2)), g.quat_to_rot(q1) @ g.quat_to_rot(q2))
    assert np.allclose(g.quat_from_rotvec([0.1, 0.2, 0.3]), g.rot_to_quat(g.so3_exp([0.1, 0.2, 0.3])))
    assert np.allclose(g.quat_wxyz_to_xyzw(g.quat_xyzw_to_wxyz(q1)), q1)


def test_normalize():
    q = g.quat_normalize([0, 0, 0, -2.0])
    assert np.allclose(q, [0, 0, 0, 1])
    R = g.so3_exp([0.3, -0.2, 0.1]) + 1e-3
    Rn = g.normalize_rotation(R)
    assert np.allclose(Rn @ Rn.T, np.eye(3), atol=1e-12)


def so3_plus(R, d):
    return g.so3_boxplus(R, d)


def so3_minus(a, b):
    return g.so3_boxminus(a, b)


def test_right_left_jacobians_numerically(rng):
    for phi in rand_rotvecs(rng):
        # Exp(φ + d) ≈ Exp(φ) Exp(J_r d)  =>  J_r = ∂ Log(Exp(φ)ᵀ Exp(φ + d)) / ∂d
        Jr_num = g.numerical_jacobian(lambda p: g.so3_exp(p), phi, minus=so3_minus, dim=3)
        assert np.allclose(g.so3_right_jacobian(phi), Jr_num, atol=1e-6)
        Jl_num = g.numerical_jacobian(lambda p: g.so3_exp(p), phi, dim=3,
                                      minus=lambda a, b: g.so3_log(a @ b.T))
        assert np.allclose(g.so3_left_jacobian(phi), Jl_num, atol=1e-6)
        if np.linalg.norm(phi) < np.pi - 1e-3:
            # the inverse right Jacobian is the derivative of Log at R: Log(R Exp(d)) ≈ φ + J_r⁻¹ d
            R = g.so3_exp(phi)
            Jri_num = g.numerical_jacobian(lambda Rx: g.so3_log(Rx), R, plus=so3_plus, dim=3)
            assert np.allclose(g.so3_right_jacobian_inv(phi), Jri_num, atol=1e-5)
            assert np.allclose(g.so3_right_jacobian_inv(phi) @ g.so3_right_jacobian(phi), np.eye(3), atol=1e-9)
            assert np.allclose(g.so3_left_jacobian_inv(phi) @ g.so3_left_jacobian(phi), np.eye(3), atol=1e-9)


def test_boxplus_boxminus(rng):
    R1, R2 = g.so3_exp(rng.normal(size=(2, 3)))
    assert np.allclose(g.so3_boxplus(R2, g.so3_boxminus(R1, R2)), R1)
    T1 = g.se3_exp(rng.normal(size=6))
    T2 = g.se3_exp(rng.normal(size=6))
    assert np.allclose(g.se3_boxplus(T2, g.se3_boxminus(T1, T2)), T1)


def rand_xis(rng):
    out = []
    for phi in rand_rotvecs(rng, 12):
        out.append(np.concatenate([rng.normal(size=3), phi]))
    return np.array(out)


def test_se3_exp_log(rng):
    from scipy.linalg import expm

    for xi in rand_xis(rng):
        T = g.se3_exp(xi)
        assert np.allclose(T, expm(g.se3_hat(xi)), atol=1e-9)
        if np.linalg.norm(xi[3:]) < np.pi - 1e-3:
            assert np.allclose(g.se3_log(T), xi, atol=1e-8)
        assert np.allclose(g.se3_exp(g.se3_log(T)), T, atol=1e-8)
    assert np.allclose(g.se3_vee(g.se3_hat(xi)), xi)


def test_se3_jacobians_numerically(rng):
    for xi in rand_xis(rng):
        if np.linalg.norm(xi[3:]) > np.pi - 1e-3:
            xi = xi.copy()
            xi[3:] *= (np.pi - 1e-3) / np.linalg.norm(xi[3:])
        Jr_num = g.numerical_jacobian(g.se3_exp, xi, dim=6, minus=lambda a, b: g.se3_log(g.transform_inverse(b) @ a))
        assert np.allclose(g.se3_right_jacobian(xi), Jr_num, atol=1e-5)
        Jl_num = g.numerical_jacobian(g.se3_exp, xi, dim=6, minus=lambda a, b: g.se3_log(a @ g.transform_inverse(b)))
        assert np.allclose(g.se3_left_jacobian(xi), Jl_num, atol=1e-5)
        assert np.allclose(g.se3_left_jacobian_inv(xi) @ g.se3_left_jacobian(xi), np.eye(6), atol=1e-8)
        assert np.allclose(g.se3_right_jacobian_inv(xi) @ g.se3_right_jacobian(xi), np.eye(6), atol=1e-8)


def test_adjoint(rng):
    T = g.se3_exp(rng.normal(size=6))
    xi = rng.normal(size=6)
    assert np.allclose(T @ g.se3_exp(xi) @ g.transform_inverse(T), g.se3_exp(g.se3_adjoint(T) @ xi))


def test_batch_shapes(rng):
    phi = rng.normal(size=(4, 5, 3))
    assert g.so3_exp(phi).shape == (4, 5, 3, 3)
    assert g.so3_log(g.so3_exp(phi)).shape == (4, 5, 3)
    assert g.rot_to_quat(g.so3_exp(phi)).shape == (4, 5, 4)
    assert g.se3_exp(rng.normal(size=(7, 6))).shape == (7, 4, 4)


def test_slerp_endpoints(rng):
    q0, q1 = g.rot_to_quat(g.so3_exp(rng.normal(size=(2, 3))))
    assert np.allclose(g.quat_slerp(q0, q1, 0.0), q0)
    assert np.allclose(g.quat_to_rot(g.quat_slerp(q0, q1, 1.0)), g.quat_to_rot(q1))


def test_zero_quaternion_raises():
    with pytest.raises(g.VioError):
        g.quat_normalize([0, 0, 0, 0])


@pytest.mark.parametrize("s", [0.0, 0.3, 0.75, 1.0])
def test_interpolated_pose_jacobians(s):
    rng = np.random.default_rng(7)
    R0 = g.so3_exp(rng.normal(size=3))
    R1 = R0 @ g.so3_exp(rng.normal(size=3) * 0.4)
    p0, p1 = rng.normal(size=3), rng.normal(size=3)
    R, p, J0, J1 = g.interpolate_pose(R0, p0, R1, p1, s)
    np.testing.assert_allclose(p, (1 - s) * p0 + s * p1)
    q = g.quat_slerp(g.rot_to_quat(R0), g.rot_to_quat(R1), s)
    np.testing.assert_allclose(R, g.quat_to_rot(q), atol=1e-12)
    n0 = g.numerical_jacobian(lambda X: g.interpolate_pose(X, p0, R1, p1, s)[0], R0, plus=so3_plus, minus=so3_minus)
    n1 = g.numerical_jacobian(lambda X: g.interpolate_pose(R0, p0, X, p1, s)[0], R1, plus=so3_plus, minus=so3_minus)
    np.testing.assert_allclose(J0, n0, atol=1e-6)
    np.testing.assert_allclose(J1, n1, atol=1e-6)


def test_yaw_of_rot_z_and_the_twist_about_z(rng):
    psi = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(g.yaw_of(g.rot_z(psi)), psi, atol=1e-12)
    assert isinstance(g.yaw_of(g.rot_z(0.3)), float)
    # a tilt after the yaw does not change it to first order; the twist of the quaternion is the same number
    R = g.rot_z(psi) @ g.so3_exp(np.c_[rng.normal(size=(50, 2)) * 0.3, np.zeros(50)])
    q = g.rot_to_quat(R)
    twist = 2.0 * np.arctan2(q[:, 2], q[:, 3])
    np.testing.assert_allclose(np.cos(g.yaw_of(R) - twist), 1.0, atol=1e-12)
    # well defined with the body x axis vertical (the Euler yaw atan2(R10, R00) is not)
    R_up = g.rot_z(0.7) @ g.so3_exp([0.0, -np.pi / 2, 0.0])
    assert g.yaw_of(R_up) == pytest.approx(0.7, abs=1e-12)


def test_rotation_to_z(rng):
    for v in rng.normal(size=(20, 3)):
        R = g.rotation_to_z(v)
        np.testing.assert_allclose(R @ v / np.linalg.norm(v), [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        # the smallest such rotation: its axis is perpendicular to v and z
        phi = g.so3_log(R)
        assert abs(phi @ v) < 1e-9 and abs(phi[2]) < 1e-9
    np.testing.assert_allclose(g.rotation_to_z([0, 0, -1]) @ [0, 0, -1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(g.rotation_to_z([0, 0, 2]), np.eye(3), atol=1e-12)


def test_yaw_transform_moves_one_pose_onto_another(rng):
    R_b, p_b = g.so3_exp(rng.normal(size=3)), rng.normal(size=3)
    Rz_true, t_true = g.rot_z(1.1), np.array([0.5, -2.0, 0.3])
    R_a, p_a = Rz_true @ R_b, Rz_true @ p_b + t_true
    Rz, t = g.yaw_transform(R_a, p_a, R_b, p_b)
    np.testing.assert_allclose(Rz, Rz_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)


def test_align_posyaw_recovers_yaw_translation_and_scale(rng):
    x = rng.normal(size=(30, 3))
    y = 1.5 * x @ g.rot_z(-2.0).T + [1.0, 2.0, 3.0]
    R, t, s = g.align_posyaw(x, y, with_scale=True)
    np.testing.assert_allclose(R, g.rot_z(-2.0), atol=1e-12)
    np.testing.assert_allclose(t, [1.0, 2.0, 3.0], atol=1e-12)
    assert s == pytest.approx(1.5)
    with pytest.raises(g.AlignmentError):
        g.align_posyaw(np.zeros((5, 3)) + [0, 0, 1], np.zeros((5, 3)))
    with pytest.raises(g.AlignmentError):
        g.align_posyaw(x[:1], y[:1])
