"""End-to-end references with pycolmap: a short simulated stereo sequence against its exact truth, and
the real EuRoC moving slice against Vicon. Slow (feature extraction + mapping)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

pytest.importorskip("pycolmap")
pytest.importorskip("open3d")

from vio.eval import evaluate  # noqa: E402
from vio.io.sequence import open_sequence  # noqa: E402
from vio.reference import KeyframeOptions, PairOptions, ReferenceOptions, build_reference  # noqa: E402
from vio.reference.colmap import ColmapOptions  # noqa: E402


def _check_outputs(ref_dir, report):
    for name in ("trajectory.txt", "points.ply", "report.json", "database.db", "sparse/images.bin",
                 "sparse/rigs.bin", "sparse/frames.bin", "sparse/points3D.bin"):
        assert (ref_dir / name).exists(), name
    on_disk = json.loads((ref_dir / "report.json").read_text())
    assert on_disk["status"] == "ok" and on_disk["frames_registered"] == report["frames_registered"]
    assert 0 < report["cloud"]["points_final"] <= report["cloud"]["points_inliers"] <= report["points"]


@pytest.mark.slow
def test_reference_of_a_simulated_stereo_sequence_meets_the_ate_bounds(tmp_path):
    from vio.sim.simulate import SimConfig, simulate

    sim = tmp_path / "sim"
    simulate(SimConfig(trajectory="figure8", duration_s=5.0, seed=1), sim)
    gt = open_sequence(sim).groundtruth
    ref = tmp_path / "ref"
    # every frame a keyframe (the mapping-only path; keyframes and localisation: the next test)
    opts = ReferenceOptions(every=4, keyframes=KeyframeOptions(flow_px=0), pairs=PairOptions(loop_keyframes=10),
                            colmap=ColmapOptions(max_features=1500))
    res = build_reference(sim, ref, opts)
    rep = res.report
    _check_outputs(ref, rep)
    assert rep["frames_given"] == 26
    assert rep["frames_registered"] >= 0.95 * rep["frames_given"]
    assert rep["metric_scale"] is True and rep["scale_source"] == "rig"
    assert abs(rep["baseline"]["model_scale"] - 1.0) < 1e-6  # the rig's baseline stayed fixed
    assert rep["mean_reprojection_error_px"] < 1.0
    assert rep["gravity"]["aligned"]
    sim3 = evaluate(ref / "trajectory.txt", gt, align="sim3")
    se3 = evaluate(ref / "trajectory.txt", gt, align="se3")
    assert sim3.ate_trans_rmse_m <= 0.01, sim3.ate_trans_rmse_m
    assert se3.ate_trans_rmse_m <= 0.02, se3.ate_trans_rmse_m
    assert abs(sim3.alignment.scale - 1.0) < 0.01  # metric without help
    # `vio eval RUN_DIR REF_DIR`: the truth playing the run; the reference is metric and gravity-aligned,
    # so the default position+yaw alignment is meaningful
    auto = evaluate(gt, ref)
    assert auto.metric_reference is True and auto.alignment.method == "posyaw"
    assert auto.ate_trans_rmse_m <= 0.03, auto.ate_trans_rmse_m

    # a second run with another frame selection reuses every feature and the matches it can
    opts.every = 8
    res2 = build_reference(sim, ref, opts)
    assert res2.report["cache"]["extraction"] == "reused" and res2.report["cache"]["extracted_images"] == 0
    assert res2.report["frames_registered"] >= 0.95 * res2.report["frames_given"]


@pytest.mark.slow
def test_keyframes_and_localised_frames_of_a_20hz_stereo_render_meet_the_ate_bounds(tmp_path):
    from vio.sim.simulate import SimConfig, simulate

    sim = tmp_path / "sim"
    simulate(SimConfig(trajectory="figure8", duration_s=3.0, seed=2), sim)
    gt = open_sequence(sim).groundtruth
    ref = tmp_path / "ref"
    res = build_reference(sim, ref, ReferenceOptions(colmap=ColmapOptions(max_features=1000)))
    rep = res.report
    _check_outputs(ref, rep)
    n = rep["frames_given"]
    assert n == 61
    # most frames are not keyframes: they come from the localisation, and so do most of the ATE's samples
    assert rep["keyframes"]["count"] <= n / 2 and rep["keyframes"]["registered"] == rep["keyframes"]["count"]
    assert rep["localized"]["frames"] >= 0.95 * (n - rep["keyframes"]["count"])
    assert rep["frames_registered"] >= 0.95 * n
    assert rep["localized"]["mean_reprojection_error_px"] < 1.0
    assert rep["localized"]["median_inliers"] >= 100
    sim3 = evaluate(ref / "trajectory.txt", gt, align="sim3")
    se3 = evaluate(ref / "trajectory.txt", gt, align="se3")
    assert sim3.ate_trans_rmse_m <= 0.01, sim3.ate_trans_rmse_m
    assert se3.ate_trans_rmse_m <= 0.02, se3.ate_trans_rmse_m
    assert abs(sim3.alignment.scale - 1.0) < 0.01
    assert {"keyframes", "extraction", "matching", "mapping", "localization"} <= set(rep["cpu_s"])


@pytest.mark.slow
def test_reference_of_the_real_moving_slice_matches_vicon(tmp_path):
    seq = shared_path("euroc", "V1_01_easy_moving")
    gt = open_sequence(seq).groundtruth
    ref = tmp_path / "ref"
    res = build_reference(seq, ref, ReferenceOptions(colmap=ColmapOptions(max_features=1500)))
    rep = res.report
    _check_outputs(ref, rep)
    assert rep["frames_given"] == 10 and rep["frames_registered"] == 10 and rep["images_registered"] == 20
    assert rep["mean_reprojection_error_px"] < 1.0 and rep["metric_scale"]
    se3 = evaluate(ref, gt, align="se3")
    assert se3.ate_trans_rmse_m < 0.01, se3.ate_trans_rmse_m
    sim3 = evaluate(ref, gt, align="sim3")
    assert abs(sim3.alignment.scale - 1.0) < 0.03
    # the body moved 0.18 m: the reference says so, in metres
    assert 0.12 < rep["motion"]["translation_extent"] < 0.25 and not rep["motion"]["degenerate"]
    np.testing.assert_array_equal(res.trajectory.t_ns, open_sequence(seq).frame_times_ns)
