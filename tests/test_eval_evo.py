"""Agreement with evo (run as a library) on evo's own test trajectories: APE with SE(3) and Sim(3)
alignment and RPE by frame delta match to 1e-6 relative. Skips without evo or the shared data.

What evo does that we match: it keeps repeated timestamps (V102.txt has four; both poses of a pair
are associated with the same reference pose), it associates from the trajectory with fewer poses to
the nearest pose of the other within 10 ms. One difference is by design: vio compares times in exact
integer nanoseconds, evo in float seconds, so at an exact tie (fr2_desk has one) evo's choice is a
rounding artefact; there the metrics are compared on vio's association.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import shared_path

from vio.eval import evaluate, load_estimate, load_reference, rpe, umeyama

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import geometry as evo_geometry  # noqa: E402
from evo.core import sync as evo_sync  # noqa: E402
from evo.core.trajectory import PosePath3D, PoseTrajectory3D  # noqa: E402
from evo.tools import file_interface as evo_io  # noqa: E402

CASES = {"V102": ("V102.txt", "V102_groundtruth.csv"),
         "fr2_desk": ("fr2_desk_ORB.txt", "fr2_desk_groundtruth.txt"),
         "KITTI_00": ("KITTI_00_ORB.txt", "KITTI_00_gt.txt")}
REL = 1e-6
FRAME_DELTAS = (1, 10)


def evo_read(path):
    name = path.name
    if name.startswith("KITTI"):
        return evo_io.read_kitti_poses_file(path)
    if name.endswith(".csv"):
        return evo_io.read_euroc_csv_trajectory(path)
    return evo_io.read_tum_trajectory_file(path)


def to_evo(traj, like_path: bool):
    q_wxyz = np.roll(traj.quat_xyzw, 1, axis=1)
    if like_path:
        return PosePath3D(traj.positions_xyz.copy(), q_wxyz)
    return PoseTrajectory3D(traj.positions_xyz.copy(), q_wxyz, traj.t_ns * 1e-9)


def stats_close(vio_values: np.ndarray, evo_metric, what: str, min_abs: float = 1e-6) -> None:
    st = evo_metric.get_all_statistics()
    e = np.asarray(vio_values)
    mine = {"rmse": np.sqrt(np.mean(e * e)), "mean": e.mean(), "median": np.median(e), "std": e.std(), "max": e.max(),
            "min": e.min()}
    assert e.size == evo_metric.error.size, what
    for k in ("rmse", "mean", "median", "std", "max"):
        assert mine[k] == pytest.approx(st[k], rel=REL), f"{what} {k}"
    assert mine["min"] == pytest.approx(st["min"], rel=REL, abs=min_abs), f"{what} min"


# KITTI 00 (4541 poses) takes evo ~10 s per alignment method on this machine
@pytest.fixture(scope="module", params=[pytest.param(c, marks=pytest.mark.slow) if c.startswith("KITTI") else c
                                        for c in CASES])
def case(request):
    """Each file read once by vio (duplicates kept, as evo) and once by evo."""
    est_name, ref_name = CASES[request.param]
    d = shared_path("eval", "evo")
    est, ref = load_estimate(d / est_name, "keep"), load_reference(d / ref_name, "keep")[0]
    return request.param, est, ref, evo_read(d / est_name), evo_read(d / ref_name)


def check_against_evo(name, method, res, e, r):
    """Alignment, APE and RPE-by-frames of ``res`` against evo on the evo trajectories ``e``, ``r``."""
    e_al = copy.deepcopy(e)
    R, t, s = e_al.align(r, correct_scale=method == "sim3")
    np.testing.assert_allclose(res.alignment.rotation, R, atol=1e-9)
    np.testing.assert_allclose(res.alignment.translation, t, rtol=REL, atol=1e-9)
    assert res.alignment.scale == pytest.approx(s, rel=1e-9)

    ape_t = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape_t.process_data((r, e_al))
    stats_close(res.trans_err_m, ape_t, f"{name} {method} APE translation")
    assert res.ate_trans_rmse_m == pytest.approx(ape_t.get_statistic(evo_metrics.StatisticsType.rmse), rel=REL)
    ape_r = evo_metrics.APE(evo_metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((r, e_al))
    stats_close(res.rot_err_deg, ape_r, f"{name} {method} APE rotation")

    for all_pairs in (False, True):
        sets = {int(st.delta): st for st in rpe(res.est_aligned, res.ref_matched, distance_fractions=None,
                                                 frame_deltas=FRAME_DELTAS, all_pairs=all_pairs)}
        for delta in FRAME_DELTAS:
            for relation, values in ((evo_metrics.PoseRelation.translation_part, sets[delta].trans_m),
                                     (evo_metrics.PoseRelation.rotation_angle_deg, sets[delta].rot_deg)):
                m = evo_metrics.RPE(relation, delta, evo_metrics.Unit.frames, all_pairs=all_pairs)
                m.process_data((r, e_al))
                stats_close(values, m, f"{name} {method} RPE {relation.value} delta={delta} all_pairs={all_pairs}")


@pytest.mark.parametrize("method", ["se3", "sim3"])
def test_ape_and_rpe_agree_with_evo(case, method):
    name, est, ref, e_raw, r_raw = case
    res = evaluate(est, ref, align=method, max_dt_s=0.01, rpe_fractions=None, rpe_time_deltas_s=(),
                   rpe_frame_deltas=FRAME_DELTAS)
    if name.startswith("KITTI"):
        # No timestamps: evo pairs poses by index; vio's reader gives both files the same 10 Hz times.
        assert res.association.est_index.tolist() == list(range(e_raw.num_poses))
        # KITTI files hold rotation matrices orthonormal to ~6e-8 only. evo uses them as written, vio's
        # reader projects them onto SO(3); that moves relative translations by up to ~1e-5 relative. So the
        # strict comparison runs evo on the poses as vio read them, and the raw files are checked for
        # what rotations do not touch (alignment, APE translation).
        e_al = copy.deepcopy(e_raw)
        e_al.align(r_raw, correct_scale=method == "sim3")
        ape_t = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape_t.process_data((r_raw, e_al))
        stats_close(res.trans_err_m, ape_t, f"{name} {method} APE translation (raw files)")
        e, r = to_evo(res.association.est, True), to_evo(res.association.ref, True)
    else:
        # association: evo's indices (it walks the shorter trajectory, here the estimate)
        assert e_raw.num_poses < r_raw.num_poses
        ie, ir = evo_sync.matching_time_indices(e_raw.timestamps, r_raw.timestamps, 0.01)
        assert res.association.est_index.tolist() == ie
        differ = np.flatnonzero(np.asarray(ir) != res.association.ref_index)
        # only at exact ties in integer nanoseconds, which evo resolves by float rounding
        t_e = res.association.est.t_ns[differ]
        t_vio = res.ref_full.t_ns[res.association.ref_index[differ]]
        t_evo = res.ref_full.t_ns[np.asarray(ir)[differ]]
        np.testing.assert_array_equal(np.abs(t_vio - t_e), np.abs(t_evo - t_e))
        assert differ.size <= (1 if name == "fr2_desk" else 0)
        if differ.size == 0:
            r, e = evo_sync.associate_trajectories(r_raw, e_raw, max_diff=0.01)
        else:  # compare the metrics on vio's pairs
            e, r = to_evo(res.association.est, False), to_evo(res.association.ref, False)
        if name == "V102":
            assert np.count_nonzero(np.diff(res.association.est.t_ns) == 0) == 4  # duplicates kept, as evo
    check_against_evo(name, method, res, e, r)


def test_umeyama_matches_evo(rng):
    x = rng.normal(size=(100, 3)) * [3, 2, 1]
    y = 1.7 * x @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + rng.normal(size=(100, 3)) * 0.1
    for with_scale in (False, True):
        R, t, s = umeyama(x, y, with_scale)
        R2, t2, s2 = evo_geometry.umeyama_alignment(x.T, y.T, with_scale)
        np.testing.assert_allclose(R, R2, atol=1e-12)
        np.testing.assert_allclose(t, t2, atol=1e-12)
        assert s == pytest.approx(s2, rel=1e-12)
