"""End-to-end: simulate -> vio run -> evaluate; run-directory contract; failure handling."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from vio.cli import main
from vio.errors import InputError


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    from vio.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(SimConfig(trajectory="figure8", duration_s=7.0, seed=3, stereo=True, static_s=1.5), out)
    return out


@pytest.mark.slow
def test_run_stereo_end_to_end(sim_dir, tmp_path):
    from vio.eval import evaluate

    run_dir = tmp_path / "run"
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--config", "sim", "--no-progress"]) == 0
    for name in ("trajectory.txt", "trajectory_imu_rate.txt", "covariance.csv", "timing.csv", "summary.json",
                 "tracks.csv", "feature_status.csv", "events.csv"):
        assert (run_dir / name).is_file(), name
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "finished"
    assert s["frames"] == 141
    for key in ("duration_s", "wall_time_s", "real_time_factor", "frame_time_median_ms", "frame_time_p95_ms",
                "tracks_per_frame_mean", "config", "versions", "input_fingerprint"):
        assert s[key] is not None, key
    assert s["initialised_at_s"] is not None and s["initialised_at_s"] < 1.5
    timing = np.genfromtxt(run_dir / "timing.csv", delimiter=",", names=True)
    assert len(timing) == 141
    ev = evaluate(run_dir, sim_dir / "groundtruth.txt", align="se3")
    assert ev.ate_trans_rmse_m < 0.05
    assert ev.ate_rot_rmse_deg < 1.0
    d = ev.to_dict()
    assert d["nees_pos"] is not None
    # the IMU-rate output is denser than the per-frame one
    n_imu = sum(1 for line in open(run_dir / "trajectory_imu_rate.txt") if not line.startswith("#"))
    n_frames = sum(1 for line in open(run_dir / "trajectory.txt") if not line.startswith("#"))
    assert n_imu > 5 * n_frames
    # an existing run directory is not overwritten without --force
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--no-progress", "--duration", "1"]) == 2
    assert main(["run", str(sim_dir), "--out", str(run_dir), "--no-progress", "--duration", "1", "--force"]) == 0


@pytest.mark.slow
def test_python_api_streaming_and_interrupt(sim_dir, tmp_path, monkeypatch):
    import vio
    from vio.config import load_config
    from vio.io.sequence import open_sequence
    from vio.pipeline import Pipeline

    seq = open_sequence(sim_dir)
    cfg = load_config("sim").replace(pipeline={"progress": False, "duration_s": 3.0})
    res = vio.run(seq, cfg)
    assert res.summary["frames"] == 61
    traj = res.trajectory()
    assert len(traj) == res.summary["frames_with_estimate"] > 0
    # streaming form: feed events one by one
    pipe = Pipeline(seq.calib, cfg)
    n = 0
    for item in seq.events():
        r = pipe.feed(item)
        if r is not None:
            n += 1
            if n == 30:
                break
    assert pipe.initialised_at_ns is not None
    # an interrupted run keeps what it wrote
    calls = {"n": 0}
    orig = Pipeline.feed_frame

    def flaky(self, frame, *args):
        calls["n"] += 1
        if calls["n"] == 40:
            raise KeyboardInterrupt
        return orig(self, frame, *args)

    monkeypatch.setattr(Pipeline, "feed_frame", flaky)
    with pytest.raises(KeyboardInterrupt):
        vio.run(seq, cfg, tmp_path / "int")
    s = json.loads((tmp_path / "int" / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["frames"] == 39
    lines = [ln for ln in open(tmp_path / "int" / "trajectory.txt") if not ln.startswith("#")]
    assert len(lines) > 10


@pytest.mark.slow
def test_external_tracks(tmp_path):
    from vio.eval import evaluate
    from vio.sim import SimConfig, simulate

    seq = tmp_path / "feat"
    simulate(SimConfig(trajectory="handheld", duration_s=8.0, seed=1, features_only=True, static_s=1.5), seq)
    run_dir = tmp_path / "run"
    assert main(["run", str(seq), "--out", str(run_dir), "--tracks", str(seq / "tracks.csv"), "--no-progress"]) == 0
    ev = evaluate(run_dir, seq / "groundtruth.txt", align="se3")
    assert ev.ate_trans_rmse_m < 0.05


@pytest.mark.slow
def test_euroc_micro_static(tmp_path):
    """Real images, almost still: static initialisation succeeds, the estimate moves < 5 cm over 4.7 s."""
    import vio
    from vio.config import load_config

    seq = shared_path("euroc", "V1_01_easy_micro")
    res = vio.run(seq, load_config("euroc-stereo").replace(pipeline={"progress": False}), tmp_path / "run")
    assert res.summary["status"] == "finished"
    traj = res.trajectory()
    assert len(traj) > 50
    moved = np.linalg.norm(traj.positions_xyz - traj.positions_xyz[0], axis=1).max()
    assert moved < 0.05


def test_run_dir_refuses_foreign_directory(tmp_path):
    from vio.io.run_writer import RunWriter

    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(InputError, match="not empty"):
        RunWriter(tmp_path)
    with pytest.raises(InputError, match="not a vio run"):
        RunWriter(tmp_path, force=True)
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_cli_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("run", "demo", "eval", "simulate", "info", "config", "traj", "imu", "reference", "play", "bench"):
        assert cmd in out


# ----------------------------------------------------------------------------------------------
# the run directory writer
def _frame_tracks(rng, t_ns, n=50):
    from vio.types import CameraTracks, FrameTracks

    cams = {c: CameraTracks(c, np.sort(rng.choice(10**7, n, replace=False)).astype(np.int64),
                            rng.uniform(0, 752, (n, 2)), rng.normal(size=(n, 2))) for c in (0, 1)}
    return FrameTracks(t_ns, cams)


def _estimate(rng, t_ns):
    from vio.geometry import rot_to_quat, so3_exp
    from vio.types import Estimate

    A = rng.normal(size=(6, 6))
    return Estimate(t_ns, rot_to_quat(so3_exp(rng.normal(size=3))), rng.normal(size=3), rng.normal(size=3),
                    np.zeros(3), np.zeros(3), A @ A.T)


def test_writer_rows_are_the_line_formats(rng):
    """The vectorised rows are, to the byte, what the per-line formatters give (tum_line, covariance_line, and
    the track/status rows of the external track format)."""
    from vio.io.run_writer import covariance_rows, status_rows, track_rows, tum_rows
    from vio.trajectory import covariance_line, tum_line

    t = 1_403_715_273_262_142_976 + np.cumsum(rng.integers(1, 10**8, 20))
    p, q = rng.normal(size=(20, 3)) * 10.0 ** rng.integers(-8, 4, (20, 1)), rng.normal(size=(20, 4))
    assert tum_rows(t, p, q) == "".join(tum_line(a, b, c) + "\n" for a, b, c in zip(t, p, q))
    cov = rng.normal(size=(20, 6, 6))
    assert covariance_rows(t, cov) == "".join(covariance_line(a, c) + "\n" for a, c in zip(t, cov))
    ft = _frame_tracks(rng, int(t[0]))
    ft.cameras[1].uv[:3] = [[-0.0004, 0.0005], [751.9995, 1e-9], [0.0625, 12.3455]]      # rounding edge cases
    assert track_rows(ft) == "".join(f"{ft.t_ns},{c},{int(i)},{u:.3f},{v:.3f}\n" for c, ct in ft.cameras.items()
                                     for i, (u, v) in zip(ct.ids, ct.uv))
    st = {int(i): s for i, s in zip(ft.cameras[0].ids, rng.choice(["msckf", "lost", "tracked"], 50))}
    assert status_rows(ft.t_ns, st) == "".join(f"{ft.t_ns},{i},{s}\n" for i, s in st.items())
    assert tum_rows(t[:0], p[:0], q[:0]) == covariance_rows(t[:0], cov[:0]) == status_rows(1, {}) == ""


def test_writer_frame_change_moves_the_poses_written(tmp_path, rng):
    """apply_frame_change rewrites trajectory, IMU-rate and covariance files: the poses at or after since_ns
    moved by FrameChange.apply (Trajectory.transformed), the others untouched; then writing goes on."""
    from vio.geometry import so3_exp
    from vio.io.run_writer import RunWriter
    from vio.trajectory import read_covariance_csv, read_trajectory
    from vio.types import FrameChange

    w = RunWriter(tmp_path / "run", keep_poses=True)
    tm = {"tracking_s": 0.01, "propagation_s": 0.0, "update_s": 0.002, "total_s": 0.012}
    ts = [1_600_000_000_000_000_000 + k * 50_000_000 for k in range(10)]
    for k, t in enumerate(ts):
        w.write_imu_rate([_estimate(rng, t - 25_000_000)] if k else [])
        w.write_frame(t, k, _frame_tracks(rng, t), _estimate(rng, t), {}, tm)
    before = read_trajectory(tmp_path / "run" / "trajectory.txt")
    _, cov_before = read_covariance_csv(tmp_path / "run" / "covariance.csv")
    imu_before = read_trajectory(tmp_path / "run" / "trajectory_imu_rate.txt")
    ch = FrameChange(ts[-1], "aligned", "test", R=so3_exp([0, 0, 0.7]), t=np.array([1.0, -2.0, 0.5]), since_ns=ts[4])
    assert w.apply_frame_change(ch) == 6
    w.write_frame(ts[-1] + 50_000_000, 10, _frame_tracks(rng, ts[-1]), _estimate(rng, ts[-1] + 50_000_000), {}, tm)
    w.close()
    after = read_trajectory(tmp_path / "run" / "trajectory.txt")
    t_c, cov_after = read_covariance_csv(tmp_path / "run" / "covariance.csv")
    assert len(after) == 11 and len(t_c) == 11
    moved = before.time_slice(ts[4]).transformed(ch.transform)
    np.testing.assert_allclose(after.positions_xyz[4:10], moved.positions_xyz, atol=1e-12)
    np.testing.assert_allclose(np.abs(after.quat_xyzw[4:10] @ moved.quat_xyzw.T).diagonal(), 1.0, atol=1e-12)
    np.testing.assert_array_equal(after.positions_xyz[:4], before.positions_xyz[:4])
    np.testing.assert_allclose(cov_after[4:10, :3, :3], ch.R @ cov_before[4:, :3, :3] @ ch.R.T, atol=1e-12)
    np.testing.assert_allclose(cov_after[4:10, 3:, 3:], cov_before[4:, 3:, 3:], atol=1e-12)
    imu_after = read_trajectory(tmp_path / "run" / "trajectory_imu_rate.txt")
    m = imu_before.t_ns >= ts[4]
    np.testing.assert_allclose(imu_after.positions_xyz[m], imu_before.positions_xyz[m] @ ch.R.T + ch.t, atol=1e-12)
    np.testing.assert_array_equal(imu_after.positions_xyz[~m], imu_before.positions_xyz[~m])


def test_moved_estimates_use_the_same_transform(rng):
    from vio.pipeline.runner import moved_estimates
    from vio.types import FrameChange

    es = [_estimate(rng, 100 + k) for k in range(5)]
    ch = FrameChange(0, "aligned", "", R=np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), t=np.ones(3), since_ns=102)
    out = moved_estimates(es, ch)
    assert [e.t_ns for e in out] == [e.t_ns for e in es]
    np.testing.assert_array_equal(out[1].p_IinG, es[1].p_IinG)
    np.testing.assert_allclose(out[3].p_IinG, ch.R @ es[3].p_IinG + 1.0)
    np.testing.assert_allclose(out[3].v_IinG, ch.R @ es[3].v_IinG)
    np.testing.assert_allclose(out[3].cov_pose[:3, :3], ch.R @ es[3].cov_pose[:3, :3] @ ch.R.T)


def test_kalibr_camchain_round_trip(tmp_path):
    from vio.calib import Calibration, euroc_calibration
    from vio.io.calib import read_kalibr_camchain, write_kalibr_camchain

    e = euroc_calibration()
    cal = Calibration(e.cameras, e.T_IC, e.imu, 0.0042, e.camera_rate_hz)
    write_kalibr_camchain(tmp_path / "c.yaml", cal, tmp_path / "imu.yaml", comment="test")
    back = read_kalibr_camchain(tmp_path / "c.yaml", tmp_path / "imu.yaml")
    assert back.cam_ids == cal.cam_ids and back.time_offset_s == 0.0042 and back.imu == cal.imu
    for k in cal.cam_ids:
        np.testing.assert_allclose(back.T_IC[k], cal.T_IC[k], atol=1e-12)
        np.testing.assert_allclose(back.cameras[k].intrinsics, cal.cameras[k].intrinsics)
        np.testing.assert_allclose(back.cameras[k].distortion, cal.cameras[k].distortion)
    assert (tmp_path / "c.yaml").read_text().startswith("# test\n")


def test_pipeline_imports_neither_the_simulator_nor_the_evaluation():
    import subprocess
    import sys

    code = ("import sys, vio.pipeline, vio.io.run_writer; "
            "print(sorted({m.split('.')[1] for m in sys.modules if m.startswith(('vio.sim', 'vio.eval'))}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)


def test_prefetch_thread_gives_the_same_run(tmp_path, monkeypatch):
    """Images read and decoded ahead in a thread (pipeline.prefetch) or in the loop: the same tracks."""
    import vio
    import vio.io.prefetch
    from vio.config import load_config

    seq = shared_path("euroc", "V1_01_easy_moving")
    made = []
    orig = vio.io.prefetch.Prefetcher.__init__

    def spy(self, *a, **k):
        if k.get("name", "vio-prefetch") == "vio-prefetch":     # (not the front end's thread)
            made.append(k.get("depth"))
        orig(self, *a, **k)

    monkeypatch.setattr(vio.io.prefetch.Prefetcher, "__init__", spy)
    cfg = load_config(None).replace(pipeline={"progress": False})
    vio.run(seq, cfg, tmp_path / "a")
    vio.run(seq, cfg.replace(pipeline={"prefetch": 0}), tmp_path / "b")
    assert made == [4]
    a, b = ((tmp_path / d / "tracks.csv").read_text() for d in "ab")
    assert a == b and len(a.splitlines()) > 1000
