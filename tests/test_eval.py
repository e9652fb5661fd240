"""Evaluation: alignments recover known transforms, association, ATE/RPE/NEES on constructed cases, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from vio.errors import InputError
from vio.eval import AlignmentError, align_posyaw, associate, evaluate, fit_alignment, umeyama
from vio.eval.associate import matching_indices
from vio.eval.metrics import (
    accumulated_distances,
    pairs_by_distance,
    pairs_by_frames,
    pairs_by_time,
    pose_errors_right,
)
from vio.geometry import make_transform, quat_from_rotvec, quat_multiply, rot_z, so3_exp, yaw_of
from vio.trajectory import COVARIANCE_HEADER, Trajectory, covariance_line, write_tum


def random_rotation(rng) -> np.ndarray:
    return so3_exp(rng.normal(size=3) * 1.5)


def random_trajectory(rng, n: int = 400, dt_ns: int = 50_000_000) -> Trajectory:
    pos = np.cumsum(rng.normal(size=(n, 3)) * 0.1, axis=0)
    q = quat_from_rotvec(np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0))
    return Trajectory(np.arange(n, dtype=np.int64) * dt_ns + 1_000_000_000, pos, q, name="rand")


def level_trajectory(rng, n: int = 400, dt_ns: int = 50_000_000) -> Trajectory:
    """A device that flies around near level (roll and pitch within a few degrees), yawing freely."""
    pos = np.cumsum(rng.normal(size=(n, 3)) * [0.05, 0.05, 0.01], axis=0)
    rv = np.zeros((n, 3))
    rv[:, :2] = 0.05 * np.sin(np.arange(n)[:, None] * [0.01, 0.013])
    rv[:, 2] = np.cumsum(rng.normal(size=n) * 0.02)
    q = quat_multiply(quat_from_rotvec(rv * [0, 0, 1]), quat_from_rotvec(rv * [1, 1, 0]))
    return Trajectory(np.arange(n, dtype=np.int64) * dt_ns + 1_000_000_000, pos, q, name="level")


# -- alignment ---------------------------------------------------------------------------------
def test_known_sim3_is_recovered_exactly(rng):
    est = random_trajectory(rng)
    R, t, s = random_rotation(rng), rng.normal(size=3) * 10, 0.37
    ref = est.transformed(make_transform(R, t), s)
    R_, t_, s_ = umeyama(est.positions_xyz, ref.positions_xyz, with_scale=True)
    np.testing.assert_allclose(R_, R, atol=1e-12)
    np.testing.assert_allclose(t_, t, atol=1e-10)
    assert s_ == pytest.approx(s, rel=1e-12)
    res = evaluate(est, ref, align="sim3")
    assert res.ate_trans_rmse_m < 1e-10
    assert res.ate_rot_rmse_deg < 1e-6
    assert res.alignment.scale == pytest.approx(s, rel=1e-12)
    assert res.scale_error_pct == pytest.approx(100 * (1 / s - 1), rel=1e-9)
    for st in res.rpe:
        assert np.max(st.trans_m) < 1e-9 and np.max(st.rot_deg) < 1e-6


def test_se3_alignment_does_not_fix_scale(rng):
    est = random_trajectory(rng)
    ref = est.transformed(make_transform(random_rotation(rng), rng.normal(size=3)), 0.5)
    assert evaluate(est, ref, align="se3").ate_trans_rmse_m > 0.05
    assert evaluate(est, ref, align="sim3").ate_trans_rmse_m < 1e-10


def test_posyaw_recovers_yaw_and_translation(rng):
    est = random_trajectory(rng)
    R, t = rot_z(2.5), np.array([3.0, -4.0, 1.5])
    ref = est.transformed(make_transform(R, t))
    R_, t_, s_ = align_posyaw(est.positions_xyz, ref.positions_xyz)
    np.testing.assert_allclose(R_, R, atol=1e-12)
    np.testing.assert_allclose(t_, t, atol=1e-10)
    assert s_ == 1.0
    res = evaluate(est, ref, align="posyaw")
    assert res.alignment.yaw_deg == pytest.approx(np.degrees(2.5), abs=1e-9)
    assert res.ate_trans_rmse_m < 1e-10 and res.ate_rot_rmse_deg < 1e-6


def test_posyaw_cannot_absorb_roll(rng):
    est = random_trajectory(rng)
    ref = est.transformed(make_transform(so3_exp([0.2, 0.0, 1.0]), np.zeros(3)))
    assert evaluate(est, ref, align="posyaw").ate_trans_rmse_m > 0.01
    assert evaluate(est, ref, align="se3").ate_trans_rmse_m < 1e-10


def test_posyaw_is_the_least_squares_optimum(rng):
    est = random_trajectory(rng, 200)
    ref = est.transformed(make_transform(rot_z(-1.0), [1, 2, 3]))
    noisy = ref.positions_xyz + rng.normal(size=ref.positions_xyz.shape) * 0.2
    R, t, _ = align_posyaw(est.positions_xyz, noisy)

    def cost(yaw):
        Ry = rot_z(yaw)
        x = est.positions_xyz @ Ry.T
        tt = noisy.mean(0) - x.mean(0)
        return np.sum((x + tt - noisy) ** 2)

    yaw = yaw_of(R)
    c0 = cost(yaw)
    assert c0 == pytest.approx(np.sum((est.positions_xyz @ R.T + t - noisy) ** 2), rel=1e-12)
    for d in (1e-3, -1e-3, 0.1, -0.1):
        assert cost(yaw + d) > c0


def test_posyaw_with_scale(rng):
    est = random_trajectory(rng)
    ref = est.transformed(make_transform(rot_z(0.7), [1, 0, -2]), 2.0)
    R, t, s = align_posyaw(est.positions_xyz, ref.positions_xyz, with_scale=True)
    assert s == pytest.approx(2.0, rel=1e-12)
    np.testing.assert_allclose(R, rot_z(0.7), atol=1e-12)


def test_alignment_on_first_frames(rng):
    est = random_trajectory(rng)
    ref = est.transformed(make_transform(random_rotation(rng), [1, 2, 3]))
    # corrupt the second half of the reference: alignment on the first 100 frames is unaffected
    pos = ref.positions_xyz.copy()
    pos[200:] += 5.0
    ref2 = Trajectory(ref.t_ns, pos, ref.quat_xyzw)
    res = evaluate(est, ref2, align="se3", align_frames=100)
    assert res.alignment.frames == 100
    assert np.max(res.trans_err_m[:200]) < 1e-10
    assert res.trans_err_m[250] == pytest.approx(np.sqrt(75.0), rel=1e-9)


def test_alignment_degenerate_and_unknown():
    x = np.outer(np.arange(10.0), [1, 0, 0])
    with pytest.raises(AlignmentError):
        umeyama(x, x)
    with pytest.raises(AlignmentError):
        fit_alignment(x, x, "affine")
    with pytest.raises(AlignmentError):
        align_posyaw(np.outer(np.arange(5.0), [0, 0, 1]), np.outer(np.arange(5.0), [0, 0, 1]))
    a = fit_alignment(x, x + 1, "none")
    assert a.method == "none" and np.allclose(a.rotation, np.eye(3)) and a.scale == 1.0


# -- association --------------------------------------------------------------------------------
def test_matching_indices_brute_force(rng):
    t_long = np.cumsum(rng.integers(3_000_000, 7_000_000, size=500)).astype(np.int64)
    t_short = np.sort(rng.integers(int(t_long[0]) - 50_000_000, int(t_long[-1]) + 50_000_000, size=120))
    tol = 2_000_000
    i_s, i_l = matching_indices(t_short, t_long, tol)
    exp_s, exp_l = [], []
    for k, t in enumerate(t_short):
        d = np.abs(t_long - t)
        j = int(np.argmin(d))  # argmin takes the first (earlier) on ties, as evo
        if d[j] <= tol:
            exp_s.append(k)
            exp_l.append(j)
    assert i_s.tolist() == exp_s and i_l.tolist() == exp_l
    assert 0 < len(exp_s) < len(t_short)


def test_association_tolerance_and_tie():
    ref = Trajectory(np.array([0, 10, 20, 30]) * 1_000_000, np.zeros((4, 3)), np.tile([0, 0, 0, 1.0], (4, 1)))
    est = Trajectory(np.array([5, 14, 27, 45]) * 1_000_000, np.zeros((4, 3)), np.tile([0, 0, 0, 1.0], (4, 1)))
    a = associate(est, ref, max_dt_s=0.005)
    assert a.est_index.tolist() == [0, 1, 2]
    assert a.ref_index.tolist() == [0, 1, 3]  # 5 ms is a tie between 0 and 10: the earlier wins
    assert associate(est, ref, max_dt_s=0.0035).est_index.tolist() == [2]
    with pytest.raises(Exception, match="no matching timestamps"):
        associate(est, ref, max_dt_s=0.001)


def test_interpolated_association_is_exact_for_linear_motion():
    t_ref = np.arange(0, 101) * 10_000_000  # 100 Hz, 1 s
    s = t_ref * 1e-9
    pos = np.stack([s, 2 * s, -s], axis=1)
    q = quat_from_rotvec(np.outer(s, [0, 0, 0.5]))  # constant rate about one axis: slerp is exact
    ref = Trajectory(t_ref, pos, q, name="ref")
    t_est = np.arange(1, 40) * 23_000_000 + 3_000_000
    se = t_est * 1e-9
    est = Trajectory(t_est, np.stack([se, 2 * se, -se], axis=1), quat_from_rotvec(np.outer(se, [0, 0, 0.5])))
    r_int = evaluate(est, ref, align="none", association="interpolate")
    r_near = evaluate(est, ref, align="none", association="nearest")
    assert r_int.ate_trans_rmse_m < 1e-12 and r_int.ate_rot_rmse_deg < 1e-9
    assert r_near.ate_trans_rmse_m > 1e-3
    assert r_int.to_dict()["association"]["method"] == "interpolate:linear"


# -- RPE ------------------------------------------------------------------------------------------
def test_pairs_by_distance_matches_kitti_devkit_loop(rng):
    est = random_trajectory(rng, 300)
    dist = accumulated_distances(est.positions_xyz)
    for length in (0.5, 3.0, 10.0):
        i, j = pairs_by_distance(dist, length, step=3)
        exp = []
        for first in range(0, len(dist), 3):  # devkit: lastFrameFromSegmentLength
            last = next((k for k in range(first, len(dist)) if dist[k] > dist[first] + length), -1)
            if last != -1:
                exp.append((first, last))
        assert list(zip(i.tolist(), j.tolist())) == exp


def test_pairs_by_frames_and_time():
    i, j = pairs_by_frames(10, 3)
    assert list(zip(i, j)) == [(0, 3), (3, 6), (6, 9)]
    i, j = pairs_by_frames(10, 3, all_pairs=True)
    assert list(zip(i, j)) == [(k, k + 3) for k in range(7)]
    t = np.array([0, 100, 200, 310, 400, 520]) * 1_000_000
    i, j = pairs_by_time(t, 0.2, rel_tol=0.1)
    assert list(zip(i, j)) == [(0, 2), (1, 3), (2, 4), (3, 5)]


def straight_line(n=201, speed=1.0, yaw_rate=0.0, scale=1.0):
    t = np.arange(n) * 100_000_000
    s = t * 1e-9
    pos = np.stack([scale * speed * s, np.zeros(n), np.zeros(n)], axis=1)
    q = quat_from_rotvec(np.outer(s * yaw_rate, [0, 0, 1.0]))
    return Trajectory(t, pos, q)


def test_rpe_of_scale_drift_and_yaw_drift():
    ref = straight_line()
    est = straight_line(scale=1.02)
    res = evaluate(est, ref, align="none", rpe_time_deltas_s=[2.0])
    for st in res.rpe:
        np.testing.assert_allclose(st.trans_pct, 2.0, rtol=1e-9)
        assert np.max(st.rot_deg) < 1e-9
    assert res.to_dict()["rpe_trans_pct"] == pytest.approx(2.0, rel=1e-9)
    d = res.to_dict()["rpe"]["distance"]
    assert [s["fraction"] for s in d] == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert d[0]["delta"] == pytest.approx(2.0)  # 10 % of 20 m
    est = straight_line(yaw_rate=0.01)
    res = evaluate(est, ref, align="none", rpe_time_deltas_s=[2.0], rpe_fractions=None)
    (tset,) = [s for s in res.rpe if s.kind == "time"]
    dt = (ref.t_ns[tset.j] - ref.t_ns[tset.i]) * 1e-9  # 2 s, within 10 % near the end
    assert np.all(np.abs(dt - 2.0) <= 0.2) and np.count_nonzero(dt == 2.0) > 170
    np.testing.assert_allclose(tset.yaw_deg, np.degrees(0.01 * dt), rtol=1e-9)
    np.testing.assert_allclose(tset.rot_deg, np.degrees(0.01 * dt), rtol=1e-9)
    np.testing.assert_allclose(tset.rot_deg_per_m, np.degrees(0.01 * dt) / dt, rtol=1e-9)


def test_rpe_given_metres():
    res = evaluate(straight_line(), straight_line(), align="none", rpe_distances_m=[1.0, 5.0])
    d = res.to_dict()["rpe"]["distance"]
    assert [s["delta"] for s in d] == [1.0, 5.0]
    assert "fraction" not in d[0]
    assert d[0]["pairs"] > 150


# -- NEES -----------------------------------------------------------------------------------------
def perturbed_with_covariance(rng, truth: Trajectory, sig=(0.05, 0.2, 0.01, 0.002, 0.03, 0.001)):
    """An estimate whose errors are drawn from its own (anisotropic, correlated) covariances."""
    n = len(truth)
    A = rng.normal(size=(n, 6, 6)) * np.array(sig)[None, :, None]
    P = A @ np.swapaxes(A, 1, 2) + 1e-8 * np.eye(6)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, 6)))
    # p_true = p_est + δp, R_true = R_est Exp(δθ)
    pos = truth.positions_xyz - e[:, :3]
    q = quat_multiply(truth.quat_xyzw, quat_from_rotvec(-e[:, 3:]))
    return Trajectory(truth.t_ns, pos, q, covariances=P, name="est"), e


def test_nees_is_consistent_for_correct_covariances(rng):
    truth = random_trajectory(rng, 3000)
    est, e = perturbed_with_covariance(rng, truth)
    np.testing.assert_allclose(pose_errors_right(est, truth), e, atol=1e-12)
    res = evaluate(est, truth, align="none")
    d = res.to_dict()
    for key, dof in (("pos", 3), ("rot", 3), ("pose", 6)):
        lo, hi = d["nees"][key]["bounds95"]
        assert lo < d[f"nees_{key}"] < hi, key
        assert lo < dof < hi
    assert d["counts"]["with_covariance"] == 3000
    # over-confident covariances are detected
    bad = Trajectory(est.t_ns, est.positions_xyz, est.quat_xyzw, covariances=est.covariances / 4)
    assert evaluate(bad, truth, align="none").to_dict()["nees_pos"] > 10


def test_nees_after_alignment_rotates_position_covariance(rng):
    truth = random_trajectory(rng, 3000)
    # small position noise, so that the alignment itself is accurate to well below the rotation noise
    est, _ = perturbed_with_covariance(rng, truth, (0.005, 0.02, 0.001, 0.02, 0.05, 0.01))
    base = evaluate(est, truth, align="none").to_dict()
    # the estimate lives in another world frame; SE(3) alignment brings it (and its covariance) back
    T = make_transform(random_rotation(rng), [5, -3, 2])
    est_other = est.transformed(np.linalg.inv(T))
    res = evaluate(est_other, truth, align="se3", nees_gauge="alignment").to_dict()
    np.testing.assert_allclose(res["alignment"]["rotation"], T[:3, :3], atol=1e-3)
    assert res["nees_pos"] == pytest.approx(base["nees_pos"], rel=0.05)
    assert res["nees_rot"] == pytest.approx(base["nees_rot"], rel=0.05)


def drifting_filter(rng, truth: Trajectory, q_pos=1e-4, q_yaw=1e-6, roll_pitch=0.01):
    """What a VIO filter gives: position and yaw errors that start at zero in its own gauge (a yawed, shifted
    frame) and random-walk, with the covariance growing to match; roll and pitch errors with a constant one."""
    n = len(truth)
    steps = rng.normal(size=(n, 4)) * np.sqrt([q_pos, q_pos, q_pos, q_yaw])
    steps[0] = 0.0
    walk = np.cumsum(steps, axis=0)
    k = np.arange(n, dtype=float)
    e = np.zeros((n, 6))
    e[:, :3] = walk[:, :3]
    e[:, 3:5] = rng.normal(size=(n, 2)) * roll_pitch
    e[:, 5] = walk[:, 3]
    P = np.zeros((n, 6, 6))
    P[:, [0, 1, 2], [0, 1, 2]] = np.maximum(k, 1e-3)[:, None] * q_pos
    P[:, [3, 4], [3, 4]] = roll_pitch ** 2
    P[:, 5, 5] = np.maximum(k, 1e-3) * q_yaw
    pos = truth.positions_xyz - e[:, :3]
    # small angles in the body frame; the yaw error about body z ~ about gravity for a near-level body
    q = quat_multiply(truth.quat_xyzw, quat_from_rotvec(-e[:, 3:]))
    est = Trajectory(truth.t_ns, pos, q, covariances=P, name="filter")
    return est.transformed(make_transform(rot_z(0.7), [3.0, -2.0, 0.5]))


def test_nees_in_the_filter_gauge(rng):
    """A consistent drifting filter has NEES ~3 in its gauge; a trajectory-wide alignment moves the drift onto
    the first poses, where the covariance is tiny, and calls the same filter overconfident."""
    truth = level_trajectory(rng, 2000)
    est = drifting_filter(rng, truth)
    res = evaluate(est, truth, align="posyaw").to_dict()
    assert res["nees_gauge"] == "first_pose"
    lo, hi = 1.5, 6.0              # errors are correlated in time: wider than the frame-independent bounds
    assert lo < res["nees_pos"] < hi and lo < res["nees_rot"] < hi, (res["nees_pos"], res["nees_rot"])
    wide = evaluate(est, truth, align="posyaw", nees_gauge="alignment").to_dict()
    assert wide["nees_gauge"] == "alignment" and wide["nees_pos"] > 3 * hi
    overconfident = Trajectory(est.t_ns, est.positions_xyz, est.quat_xyzw, covariances=est.covariances / 10)
    assert evaluate(overconfident, truth, align="posyaw").to_dict()["nees_pos"] > 3 * hi
    with pytest.raises(InputError, match="nees_gauge"):
        evaluate(est, truth, nees_gauge="last_pose")


def test_nees_skips_frames_without_covariance(rng):
    truth = random_trajectory(rng, 200)
    est, _ = perturbed_with_covariance(rng, truth)
    P = est.covariances.copy()
    P[::2] = np.nan
    est2 = Trajectory(est.t_ns, est.positions_xyz, est.quat_xyzw, covariances=P)
    d = evaluate(est2, truth, align="none").to_dict()
    assert d["counts"]["with_covariance"] == 100
    assert d["nees"]["pos"]["frames"] == 100
    assert evaluate(random_trajectory(rng, 50), random_trajectory(rng, 50), align="se3").to_dict()[
        "nees_pos"] is None


# -- files and CLI --------------------------------------------------------------------------------
def write_run_dir(path, est: Trajectory) -> None:
    path.mkdir(parents=True, exist_ok=True)
    write_tum(est, path / "trajectory.txt")
    with open(path / "covariance.csv", "w") as fh:
        fh.write(COVARIANCE_HEADER + "\n")
        for t, P in zip(est.t_ns, est.covariances):
            fh.write(covariance_line(int(t), P) + "\n")


REQUIRED_KEYS = {"ate_trans_rmse_m", "ate_trans_mean_m", "ate_trans_median_m", "ate_trans_max_m", "ate_trans_std_m",
                 "ate_rot_rmse_deg", "rpe", "nees_pos", "nees_rot", "alignment", "counts", "association_max_dt_s",
                 "scale_error_pct", "schema"}


def test_cli_eval_run_dir_posyaw_json_and_plots(tmp_path, rng):
    from vio.cli import main

    truth = level_trajectory(rng, 600)
    est = drifting_filter(rng, truth)  # a filter in its own gauge: yawed by 0.7 rad and shifted
    write_run_dir(tmp_path / "run", est)
    write_tum(truth, tmp_path / "groundtruth.txt")
    rc = main(["eval", str(tmp_path / "run"), str(tmp_path / "groundtruth.txt"), "--align", "posyaw",
               "--json", str(tmp_path / "e.json"), "--plot", str(tmp_path / "p"), "--markdown", str(tmp_path / "e.md")])
    assert rc == 0
    d = json.loads((tmp_path / "e.json").read_text())
    assert REQUIRED_KEYS <= d.keys()
    assert d["alignment"]["method"] == "posyaw"
    assert d["alignment"]["yaw_deg"] == pytest.approx(-np.degrees(0.7), abs=5.0)  # less the yaw drift
    assert set(d["alignment"]) >= {"rotation", "translation", "scale", "frames"}
    assert d["nees_pos"] is not None and 1.0 < d["nees_pos"] < 6.0 and d["nees_gauge"] == "first_pose"
    assert d["counts"]["matched"] == 600 and d["association_max_dt_s"] == 0.01
    for name in ("top_view", "error_over_time", "rpe_box", "nees"):
        png = tmp_path / "p" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "ATE translation" in (tmp_path / "e.md").read_text()


def test_cli_compare_and_nonmetric_reference(tmp_path, rng, capsys):
    from vio.cli import main

    truth = random_trajectory(rng, 300)
    refdir = tmp_path / "ref"
    refdir.mkdir()
    write_tum(truth, refdir / "trajectory.txt")
    (refdir / "report.json").write_text(json.dumps({"metric_scale": False}))
    runs = []
    for k, s in enumerate((0.5, 2.0)):
        est = truth.transformed(make_transform(random_rotation(rng), rng.normal(size=3)), s)
        write_tum(est, tmp_path / f"run{k}.txt")
        runs.append(str(tmp_path / f"run{k}.txt"))
    rc = main(["eval", "--compare", *runs, "--ref", str(refdir), "--json", str(tmp_path / "c.json"),
               "--plot", str(tmp_path / "cp")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| run0 |" in out and "| run1 |" in out and "metric_scale=false" in out
    d = json.loads((tmp_path / "c.json").read_text())
    assert [r["alignment"]["method"] for r in d] == ["sim3", "sim3"]
    assert all(r["ate_trans_rmse_m"] < 1e-9 for r in d)
    assert d[0]["scale_error_pct"] == pytest.approx(-50.0, rel=1e-9)
    assert (tmp_path / "cp" / "top_view.png").is_file()


def test_cli_errors(tmp_path):
    from vio.cli import main

    assert main(["eval", str(tmp_path / "missing.txt"), str(tmp_path / "gt.txt")]) == 2
    assert main(["eval", "--compare", "a"]) == 2
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 x 0 0 0 1\n")
    with pytest.raises(InputError, match="line 2"):
        evaluate(bad, bad)


def test_cli_interpolate_flag(tmp_path):
    from vio.cli import main

    write_tum(straight_line(), tmp_path / "gt.txt")
    est = straight_line(n=50)
    est = Trajectory(est.t_ns + 30_000_000, est.positions_xyz + [0.03, 0, 0], est.quat_xyzw)  # 30 ms later
    write_tum(est, tmp_path / "est.txt")
    args = ["eval", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--align", "none", "--max-dt", "0.05"]
    assert main(args + ["--interpolate", "--json", str(tmp_path / "i.json")]) == 0
    assert main(args + ["--json", str(tmp_path / "n.json")]) == 0
    di, dn = (json.loads((tmp_path / f).read_text()) for f in ("i.json", "n.json"))
    assert di["association"]["method"] == "interpolate:linear" and dn["association"]["method"] == "nearest"
    assert di["ate_trans_rmse_m"] < 1e-9 < 0.02 < dn["ate_trans_rmse_m"]


@settings(max_examples=40, deadline=None)
@given(hs.integers(0, 2**32 - 1), hs.floats(0.05, 20.0), hs.integers(5, 60))
def test_sim3_recovery_property(seed, scale, n):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10, size=3)
    R, t = random_rotation(rng), rng.normal(size=3) * 100
    y = scale * x @ R.T + t
    R_, t_, s_ = umeyama(x, y, with_scale=True)
    assert s_ == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(R_, R, atol=1e-9)
    np.testing.assert_allclose(scale * x @ R_.T + t_, y, atol=1e-8 * (1 + np.abs(y).max()))


def test_association_walks_the_shorter_trajectory():
    """A 100 Hz estimate against a 10 Hz reference: one pair per reference pose (evo's rule)."""
    ref = straight_line(n=21)  # 10 Hz, 2 s
    t = np.arange(0, 201) * 10_000_000 + 2_000_000  # 100 Hz, 2 ms after the reference ticks
    s = t * 1e-9
    est = Trajectory(t, np.stack([s, 0 * s, 0 * s], axis=1), np.tile([0, 0, 0, 1.0], (t.size, 1)))
    a = associate(est, ref, max_dt_s=0.005)
    assert a.ref_index.tolist() == list(range(21))
    assert a.est_index.tolist() == list(range(0, 201, 10))
    with pytest.raises(Exception, match="no matching timestamps"):  # none within 1.5 ms
        associate(est, ref, max_dt_s=0.0015)
    np.testing.assert_array_equal(a.dt_ns, -2_000_000)


def test_rpe_yaw_drift_with_body_x_vertical():
    """Heading drift is the twist about world z, also when the body x axis points up (Euler yaw is not)."""
    from vio.eval.metrics import rpe
    from vio.geometry import rot_to_quat, so3_exp
    from vio.trajectory import Trajectory

    n = 50
    t = np.arange(n, dtype=np.int64) * 100_000_000
    pos = np.column_stack([np.linspace(0, 5, n), np.zeros(n), np.zeros(n)])
    body = so3_exp([0.0, -np.pi / 2, 0.0])          # body x axis along world z
    wiggle = so3_exp(np.column_stack([0.3 * np.sin(np.arange(n)), np.zeros(n), np.zeros(n)]))
    R_ref = body @ wiggle
    drift = so3_exp(np.column_stack([np.zeros(n), np.zeros(n), np.radians(0.1) * np.arange(n)]))
    ref = Trajectory(t, pos, rot_to_quat(R_ref))
    est = Trajectory(t, pos, rot_to_quat(drift @ R_ref))
    (s,) = [x for x in rpe(est, ref, distances_m=None, distance_fractions=None, time_deltas_s=(),
                           frame_deltas=(10,)) if x.kind == "frames"]
    assert np.allclose(s.yaw_deg, 1.0, atol=1e-9)
