"""backend.state: the one owner of the covariance — its operations against their definitions."""

from __future__ import annotations

import numpy as np
import pytest

from backend.state import Columns, ImuState, PoseClone, StateManager, VectorBlock
from vio.errors import EstimationError
from vio.geometry import so3_exp


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


def _state(rng: np.random.Generator, n_clones: int = 2, landmark: bool = True) -> StateManager:
    imu = ImuState(0, so3_exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3), np.zeros(3), np.zeros(3))
    clones = [PoseClone(k + 1, so3_exp(rng.normal(size=3)), rng.normal(size=3), np.eye(3), np.zeros(3))
              for k in range(n_clones)]
    sm = StateManager.from_joint(imu, clones, _random_spd(rng, 15 + 6 * n_clones))
    sm.add_block(VectorBlock([0.01], "td"), np.eye(1) * 1e-4)
    if landmark:
        sm.add_block(VectorBlock(rng.normal(size=3), "lm", world_point=True), np.eye(3) * 0.1)
    return sm


def test_from_joint_keeps_the_joint_covariance_and_clone_order(rng):
    imu = ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    clones = [PoseClone(t, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3)) for t in (10, 20, 30)]
    P = _random_spd(rng, 33)
    sm = StateManager.from_joint(imu, clones, P)
    assert list(sm.clones) == [10, 20, 30]
    assert sm.oldest_clone is clones[0] and sm.newest_clone is clones[-1]
    np.testing.assert_allclose(sm.cov([clones[2], imu]), P[np.ix_(np.r_[27:33, 0:15], np.r_[27:33, 0:15])])
    with pytest.raises(EstimationError):
        StateManager.from_joint(imu, clones, P[:30, :30])


def test_columns_layout_parts_and_spans():
    imu = ImuState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    c1 = PoseClone(1, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    c2 = PoseClone(2, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    cols = Columns([c1, c2, imu], lead=3)
    assert cols.size == 3 + 27 and cols.state_size == 27
    assert cols[c2] == slice(9, 15) and cols.part(imu, ImuState.V) == slice(21, 24)
    assert cols.span([c1, c2]) == slice(3, 15)
    with pytest.raises(EstimationError):
        cols.span([c1, imu])


def test_cov_batch_and_add_noise(rng):
    sm = _state(rng)
    c1, c2 = sm.clones.values()
    lm = sm.blocks[-1]
    batch = sm.cov_batch([[c1, lm], [c2, lm]])
    np.testing.assert_array_equal(batch[1], sm.cov([c2, lm]))
    before = sm.P.copy()
    sm.add_noise([lm], np.array([1.0, 2.0, 3.0]))
    d = sm.P - before
    assert np.allclose(d[lm.slice, lm.slice], np.diag([1.0, 2.0, 3.0])) and np.count_nonzero(d) == 3


def test_add_invertible_equals_the_linear_map_of_the_joint_gaussian(rng):
    """f = H_f⁻¹ (r - H_x x - n): the added block's covariance and cross terms are those of that linear map."""
    sm = _state(rng, landmark=False)
    c1, c2 = sm.clones.values()
    Hf = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    Hx = rng.normal(size=(3, 12))
    R = 0.04
    P0 = sm.P.copy()
    sm.add_invertible(VectorBlock(np.zeros(3), "f"), [c1, c2], Hf, Hx, np.zeros(3), R)
    n = P0.shape[0]
    # joint of [state, noise] and the map to [state, f]
    idx = np.r_[c1.slice.start:c1.slice.stop, c2.slice.start:c2.slice.stop]
    M = np.zeros((n + 3, n + 3))
    M[:n, :n] = np.eye(n)
    Hf_inv = np.linalg.inv(Hf)
    M[n:, idx] = -Hf_inv @ Hx
    M[n:, n:] = -Hf_inv
    Pj = np.zeros((n + 3, n + 3))
    Pj[:n, :n] = P0
    Pj[n:, n:] = R * np.eye(3)
    np.testing.assert_allclose(sm.P, M @ Pj @ M.T, atol=1e-12)


def test_change_frame_moves_world_blocks_and_adds_the_gauge_uncertainty(rng):
    sm = _state(rng)
    imu, (c1, c2), td, lm = sm.imu, sm.clones.values(), sm.blocks[3], sm.blocks[4]
    R_z = so3_exp([0.0, 0.0, 0.7])
    t = np.array([1.0, -2.0, 0.5])
    p_imu, v_imu, R_c1, p_lm, td0 = imu.p.copy(), imu.v.copy(), c1.R.copy(), lm.value.copy(), td.value.copy()
    P0 = sm.P.copy()
    sm.change_frame(R_z, t)
    np.testing.assert_allclose(imu.p, R_z @ p_imu + t)
    np.testing.assert_allclose(imu.v, R_z @ v_imu)
    np.testing.assert_allclose(c1.R, R_z @ R_c1)
    np.testing.assert_allclose(lm.value, R_z @ p_lm + t)
    np.testing.assert_array_equal(td.value, td0)             # not a world quantity
    # without uncertainty: positions and velocities rotate, body-frame orientation errors do not
    np.testing.assert_allclose(sm.cov([imu])[ImuState.P, ImuState.P],
                               R_z @ P0[imu.slice, imu.slice][ImuState.P, ImuState.P] @ R_z.T, atol=1e-12)
    np.testing.assert_allclose(sm.cov([c2])[0:3, 0:3], P0[c2.slice, c2.slice][0:3, 0:3], atol=1e-12)
    # a yaw error about the pivot: sampled moves of the frame give that covariance (Monte Carlo)
    sm2 = _state(np.random.default_rng(7))
    P_before = sm2.P.copy()
    lm2 = sm2.blocks[4]
    sm2.change_frame(np.eye(3), np.zeros(3), pivot=np.zeros(3), sigma_yaw=0.05, sigma_p=0.2)
    added = sm2.cov([lm2]) - P_before[lm2.slice, lm2.slice]
    g = np.random.default_rng(1)
    d = []
    for _ in range(4000):
        psi, dt = g.normal(0, 0.05), g.normal(0, 0.2, size=3)
        d.append(so3_exp([0, 0, psi]) @ lm2.value + dt - lm2.value)
    np.testing.assert_allclose(added, np.cov(np.array(d).T), atol=0.01 * np.abs(added).max() + 3e-3)
