"""rerun logging: write short recordings, read them back with rerun's chunk API, check what is in them."""

from __future__ import annotations

import collections
import json
import time
from pathlib import Path

import numpy as np
import pytest

from vio.calib import Calibration
from vio.camera import Pinhole
from vio.errors import ConfigError, InputError
from vio.geometry import quat_from_rotvec, quat_multiply, quat_to_rot, rot_to_quat
from vio.trajectory import Trajectory, covariance_line, tum_line, write_covariance_header
from vio.types import CameraFrame, CameraTracks, Estimate, FrameTracks
from vio.viz import rerun_log
from vio.viz.rerun_log import STATUS_COLORS, RunLogger, ellipsoid_from_covariance

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

T0 = 1_403_715_273_262_142_976  # an EuRoC-like epoch time
DT = 50_000_000
W, H = 64, 48


def small_calib() -> Calibration:
    cams = {k: Pinhole([50.0, 50.0, 32.0, 24.0], W, H) for k in (0, 1)}
    T0c = np.eye(4)
    T1c = np.eye(4)
    T1c[:3, 3] = [0.1, 0.0, 0.0]
    return Calibration(cams, {0: T0c, 1: T1c})


def read_rrd(path: Path) -> dict[str, list]:
    """entity path -> list of (record batch as dict) for every non-static chunk, plus static ones under
    'static:<path>'."""
    store = RrdReader(path).stream().collect()
    out: dict[str, list] = collections.defaultdict(list)
    for ch in store.stream().to_chunks():
        key = ("static:" if ch.is_static else "") + ch.entity_path
        out[key].append(ch.to_record_batch().to_pydict())
    return out


def column(chunks: list[dict], name: str) -> list:
    vals = []
    for d in chunks:
        vals.extend(d[name])
    return vals


def sensor_ns(chunks: list[dict]) -> list[int]:
    return [int(t.value) for t in column(chunks, "sensor_time")]


def fake_frame(i: int, rng: np.random.Generator) -> tuple[CameraFrame, FrameTracks, Estimate, dict[int, str]]:
    t = T0 + i * DT
    frame = CameraFrame(t, i, {k: rng.integers(0, 255, (H, W), dtype=np.uint8) for k in (0, 1)})
    ids = np.arange(i, i + 6, dtype=np.int64)
    cams = {k: CameraTracks(k, ids, rng.random((6, 2)) * [W, H], rng.normal(size=(6, 2))) for k in (0, 1)}
    tracks = FrameTracks(t, cams, i)
    cov = np.diag([1e-2, 4e-2, 9e-2, 1e-4, 1e-4, 1e-4]) * (1 + i)
    est = Estimate(t, quat_from_rotvec([0, 0, 0.1 * i]), np.array([0.1 * i, 0.0, 0.0]),
                   np.array([1.0, 0.0, 0.0]), np.full(3, 1e-3), np.full(3, 2e-2), cov)
    status = {int(ids[0]): "msckf", int(ids[1]): "slam", int(ids[2]): "rejected_chi2"}
    if i > 0:
        status[i - 1] = "lost"  # the previous frame's first feature is no longer tracked
    return frame, tracks, est, status


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, int]:
    n = 7
    rng = np.random.default_rng(0)
    path = tmp_path / "run.rrd"
    lg = RunLogger(small_calib(), save=path, image_every=3, jpeg_quality=None)
    ref = Trajectory(T0 + np.arange(20) * DT // 2, np.c_[np.arange(20) * 0.05, np.zeros((20, 2))],
                     np.tile([0, 0, 0, 1.0], (20, 1)), name="gt")
    lg.log_reference(ref)
    lg.log_point_cloud(rng.normal(size=(30, 3)), rng.random((30, 3)))
    for i in range(n):
        frame, tracks, est, status = fake_frame(i, rng)
        lg.log_frame(frame, tracks, est, status, {"tracking_s": 0.01, "update_s": 0.002},
                     noise={"gyro_noise": 1e-3, "accel_noise": 0.02 + 0.001 * i, "pixel_noise_px": 1.0})
        lg.log_truth_at(frame.t_ns, 3.0 + i, 2.0)
        if i == 4:
            lg.log_landmarks([1, 2], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    lg.close()
    lg.close()  # twice is fine
    return path, n


def test_recording_entities_counts_and_timelines(recording: tuple[Path, int]) -> None:
    path, n = recording
    d = read_rrd(path)
    # static set-up: world frame, status legend, pinholes with the real intrinsics, extrinsics
    assert "static:/world" in d and "static:/" in d
    for k in (0, 1):
        pin = d[f"static:/world/body/cam{k}/image"][0]
        K = np.array(pin["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(K, small_calib().cameras[k].K)
        np.testing.assert_allclose(pin["Pinhole:resolution"][0][0], [W, H])
    np.testing.assert_allclose(d["static:/world/body/cam1"][0]["Transform3D:translation"][0][0], [0.1, 0, 0])
    # per-frame entities: one row per frame on both timelines
    for ent in ("/world/body", "/world/covariance", "/plots/velocity", "/plots/bias_gyro", "/plots/bias_accel",
                "/plots/tracks/total", "/plots/timing_ms/tracking", "/plots/nees", "/plots/sigma_pos"):
        assert len(column(d[ent], "frame")) == n, ent
    assert column(d["/world/body"], "frame") == list(range(n))
    assert sensor_ns(d["/world/body"]) == [T0 + i * DT for i in range(n)]
    # images rate-limited: frames 0, 3, 6
    for k in (0, 1):
        assert sorted(column(d[f"/world/body/cam{k}/image"], "frame")) == [0, 3, 6]
        assert sorted(column(d[f"/world/body/cam{k}/image/features"], "frame")) == [0, 3, 6]
    # timing in milliseconds, tracks per frame
    np.testing.assert_allclose(np.ravel(column(d["/plots/timing_ms/tracking"], "Scalars:scalars")), 10.0)
    assert np.ravel(column(d["/plots/tracks/total"], "Scalars:scalars")).tolist() == [6.0] * n
    assert np.ravel(column(d["/plots/tracks/msckf"], "Scalars:scalars")).tolist() == [1.0] * n
    # the noise the filter uses, per frame (identified and adapted)
    np.testing.assert_allclose(np.ravel(column(d["/plots/noise/accel_noise"], "Scalars:scalars")),
                               0.02 + 0.001 * np.arange(n))
    assert np.ravel(column(d["/plots/noise/pixel_noise_px"], "Scalars:scalars")).tolist() == [1.0] * n
    nees = np.array(column(d["/plots/nees"], "Scalars:scalars"))
    np.testing.assert_allclose(nees[:, 0], 3.0 + np.arange(n))
    # landmarks once, the reference as a static line plus a moving marker, the point cloud static
    assert len(column(d["/world/landmarks"], "Points3D:positions")[0]) == 2
    assert len(column(d["static:/world/reference/groundtruth"], "LineStrips3D:strips")[0][0]) == 20
    assert len(column(d["/world/reference/groundtruth/pose"], "Points3D:positions")) == 20
    assert len(column(d["static:/world/reference/points"], "Points3D:positions")[0]) == 30


def test_features_coloured_by_status(recording: tuple[Path, int]) -> None:
    path, _ = recording
    d = read_rrd(path)
    rows = sorted(zip(column(d["/world/body/cam0/image/features"], "frame"),
                      column(d["/world/body/cam0/image/features"], "Points2D:class_ids")))
    cid = {name: c for name, (c, _) in STATUS_COLORS.items()}
    f0 = rows[0][1]
    assert f0 == [cid["msckf"], cid["slam"], cid["rejected_chi2"], cid["tracked"], cid["tracked"], cid["tracked"]]
    # frame 3: feature 2 was lost -> drawn at its last position as an extra point
    f3 = rows[1][1]
    assert len(f3) == 7 and f3[-1] == cid["lost"]
    # the annotation context names every status
    ctx = d["static:/"][0]["AnnotationContext:context"][0][0]
    labels = {c["class_description"]["info"]["label"] for c in ctx}
    assert set(STATUS_COLORS) <= labels


def test_trajectory_grows_by_segments(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    path = tmp_path / "traj.rrd"
    n = rerun_log.SEGMENT_POINTS + 5
    with RunLogger(None, save=path) as lg:
        for i in range(n):
            _, _, est, _ = fake_frame(i, rng)
            lg.log_frame(None, None, est)
    d = read_rrd(path)
    seg0 = column(d["/world/trajectory/estimate/seg_0000"], "LineStrips3D:strips")
    seg1 = column(d["/world/trajectory/estimate/seg_0001"], "LineStrips3D:strips")
    # each frame re-logs only the current segment, which grows by one point per frame
    assert [len(s[0]) for s in seg0] == list(range(1, rerun_log.SEGMENT_POINTS + 1))
    assert [len(s[0]) for s in seg1] == list(range(2, 7))
    np.testing.assert_allclose(seg1[0][0][0], seg0[-1][0][-1])  # segments join up
    xs = [p[0] for p in seg0[-1][0]] + [p[0] for p in seg1[-1][0][1:]]
    np.testing.assert_allclose(xs, 0.1 * np.arange(n), rtol=1e-6)


def test_ellipsoid_is_three_sigma_of_covariance(rng: np.random.Generator) -> None:
    A = rng.normal(size=(3, 3))
    C = A @ A.T + 0.1 * np.eye(3)
    half, q = ellipsoid_from_covariance(C)
    R = quat_to_rot(q)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ np.diag((half / 3.0) ** 2) @ R.T, C, atol=1e-10)
    # a direction's 3-sigma extent: the point R (half * e_x) lies on the 3-sigma surface
    x = R @ (half * np.array([1.0, 0.0, 0.0]))
    assert x @ np.linalg.solve(C, x) == pytest.approx(9.0)


def test_ellipsoid_logged_from_estimate_covariance(recording: tuple[Path, int]) -> None:
    path, n = recording
    d = read_rrd(path)
    halves = column(d["/world/covariance"], "Ellipsoids3D:half_sizes")
    frames = column(d["/world/covariance"], "frame")
    for f, h in zip(frames, halves):
        np.testing.assert_allclose(sorted(h[0]), 3 * np.sqrt(np.array([1e-2, 4e-2, 9e-2]) * (1 + f)), rtol=1e-5)


def test_disabled_logger_does_nothing(tmp_path: Path) -> None:
    path = tmp_path / "none.rrd"
    lg = RunLogger(small_calib(), save=path, enabled=False)
    rng = np.random.default_rng(2)
    frame, tracks, est, status = fake_frame(0, rng)
    t = time.perf_counter()
    for _ in range(2000):
        lg.log_frame(frame, tracks, est, status, {"a_s": 1.0})
        lg.log_landmarks([1], [[0.0, 0.0, 0.0]])
        lg.log_truth_at(0, 1.0, 1.0)
    lg.log_reference(Trajectory([0, 1], np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1))))
    lg.log_point_cloud(np.zeros((3, 3)))
    lg.close()
    assert time.perf_counter() - t < 0.5  # ~µs per call
    assert lg.recording is None and lg.frames_logged == 0
    assert not path.exists()


def test_bad_image_every() -> None:
    with pytest.raises(ConfigError):
        RunLogger(None, enabled=False, image_every=0)


def test_simulated_clock_uses_duration_timeline(tmp_path: Path) -> None:
    path = tmp_path / "sim.rrd"
    with RunLogger(None, save=path) as lg:
        for i in range(3):
            lg.log_frame(None, None, None, None, {"total_s": 0.1}, t_ns=i * DT, frame_index=i)
    d = read_rrd(path)
    ts = column(d["/plots/timing_ms/total"], "sensor_time")
    assert [int(t.value) for t in ts] == [0, DT, 2 * DT]
    assert "Timedelta" in type(ts[0]).__name__


# ----------------------------------------------------------------------------------------------
# vio play
# ----------------------------------------------------------------------------------------------
def write_run_dir(root: Path, n: int = 12, yaw: float = 0.6, offset=(2.0, -1.0, 0.5)) -> tuple[Path, Trajectory]:
    """A fake finished run (estimate = reference seen in a frame rotated by ``yaw`` and shifted) and the
    reference in its own frame."""
    root.mkdir(parents=True, exist_ok=True)
    t = T0 + np.arange(n) * DT
    s = np.linspace(0, 2, n)
    p_ref = np.c_[np.cos(s), np.sin(2 * s), 0.1 * s]
    q_ref = np.array([quat_from_rotvec([0.0, 0.0, a]) for a in s])
    ref = Trajectory(t, p_ref, q_ref, name="ref")
    Rz = quat_to_rot(quat_from_rotvec([0, 0, yaw]))
    p_est = p_ref @ Rz.T + np.asarray(offset)
    q_est = np.array([quat_multiply(quat_from_rotvec([0, 0, yaw]), q) for q in q_ref])
    lines = ["# t px py pz qx qy qz qw"] + [tum_line(int(t[i]), p_est[i], q_est[i]) for i in range(n)]
    (root / "trajectory.txt").write_text("\n".join(lines) + "\n")
    with open(root / "covariance.csv", "w") as fh:
        write_covariance_header(fh)
        for i in range(n):
            fh.write(covariance_line(int(t[i]), np.eye(6) * 1e-2) + "\n")
    rows = ["t_ns,frame,tracking_s,propagation_s,update_s,total_s,num_tracks"]
    rows += [f"{t[i]},{i},0.01,0.001,0.005,0.016,{10 + i}" for i in range(n)]
    (root / "timing.csv").write_text("\n".join(rows) + "\n")
    trk = ["#timestamp [ns],cam_id,feature_id,u,v"]
    st = ["t_ns,feature_id,status"]
    for i in range(n):
        for j in range(5):
            trk.append(f"{t[i]},0,{i + j},{10 + j},{20 + j}")
        st.append(f"{t[i]},{i},msckf")
        st.append(f"{t[i]},{i + 1},rejected_chi2")
    (root / "tracks.csv").write_text("\n".join(trk) + "\n")
    (root / "feature_status.csv").write_text("\n".join(st) + "\n")
    (root / "summary.json").write_text(json.dumps({"sequence": str(root / "no_such_sequence"), "config": "test"}))
    ref_path = root.parent / "ref.txt"
    ref_lines = ["# t px py pz qx qy qz qw"] + [tum_line(int(t[i]), p_ref[i], q_ref[i]) for i in range(n)]
    ref_path.write_text("\n".join(ref_lines) + "\n")
    return ref_path, ref


def test_vio_play_writes_recording(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from vio.cli import main

    ref_path, ref = write_run_dir(tmp_path / "run")
    out = tmp_path / "play.rrd"
    assert main(["play", str(tmp_path / "run"), "--reference", str(ref_path), "--align", "se3",
                 "--save", str(out)]) == 0
    text = capsys.readouterr().out
    assert "played 12 frames" in text and "aligned by se3" in text and "not found" in text
    d = read_rrd(out)
    assert column(d["/world/body"], "frame") == list(range(12))
    # the estimate is shown in the reference frame: aligned poses equal the reference
    pos = np.array(column(d["/world/body"], "Transform3D:translation"))[:, 0]
    np.testing.assert_allclose(pos, ref.positions_xyz, atol=1e-5)
    assert np.ravel(column(d["/plots/tracks/total"], "Scalars:scalars")).tolist() == [5.0] * 12
    assert np.ravel(column(d["/plots/tracks/msckf"], "Scalars:scalars")).tolist() == [1.0] * 12
    assert len(column(d["/plots/timing_ms/update"], "frame")) == 12
    assert len(column(d["/world/covariance"], "frame")) == 12
    nees = np.array(column(d["/plots/nees"], "Scalars:scalars"))
    np.testing.assert_allclose(nees, 0.0, atol=1e-6)  # exact after alignment
    assert "/plots/velocity" not in d  # TUM files hold no velocity: nothing invented
    assert len(column(d["static:/world/reference/ref"], "LineStrips3D:strips")[0][0]) == 12


def test_vio_play_default_output_and_no_tracks(tmp_path: Path) -> None:
    from vio.cli import main

    write_run_dir(tmp_path / "run", n=4)
    (tmp_path / "run" / "tracks.csv").unlink()
    assert main(["play", str(tmp_path / "run"), "--max-frames", "3", "--plot", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 10_000
    d = read_rrd(tmp_path / "run" / "play.rrd")
    assert column(d["/world/body"], "frame") == [0, 1, 2]
    # without tracks.csv the count comes from timing.csv's num_tracks
    assert np.ravel(column(d["/plots/tracks/total"], "Scalars:scalars")).tolist() == [10.0, 11.0, 12.0]


def test_vio_play_with_sequence_images(tmp_path: Path) -> None:
    from vio.io.asl_writer import AslWriter
    from vio.viz.play import play_run

    _, ref = write_run_dir(tmp_path / "run", n=5)
    calib = small_calib()
    seq = tmp_path / "seq"
    with AslWriter(seq) as w:
        from vio.imu import ImuNoise
        from vio.types import ImuData

        ti = T0 - DT + np.arange(200) * 5_000_000
        w.write_imu(ImuData(ti, np.zeros((200, 3)), np.tile([0, 0, 9.81], (200, 1))), ImuNoise())
        for k in (0, 1):
            w.write_camera_calibration(k, calib.cameras[k], calib.T_IC[k], 20.0)
        for i in range(7):  # two frames more than the run: not played
            for k in (0, 1):
                w.add_image(k, int(T0 + i * DT), np.full((H, W), 30 * i, dtype=np.uint8))
    # no estimate for the first frame (before initialisation), but timing and tracks
    traj = tmp_path / "run" / "trajectory.txt"
    lines = traj.read_text().splitlines()
    traj.write_text("\n".join(lines[:1] + lines[2:]) + "\n")
    out = tmp_path / "p.rrd"
    res = play_run(tmp_path / "run", sequence=seq, save=out, image_every=2)
    assert res.images == 5 and res.frames == 5 and res.estimates == 4
    d = read_rrd(out)
    assert sorted(column(d["/world/body/cam1/image"], "frame")) == [0, 2, 4]
    assert column(d["/world/body"], "frame") == [1, 2, 3, 4]
    K = np.array(d["static:/world/body/cam0/image"][0]["Pinhole:image_from_camera"][0]).reshape(3, 3).T
    np.testing.assert_allclose(K, calib.cameras[0].K)


def test_run_dir_errors_name_file_and_line(tmp_path: Path) -> None:
    from vio.viz.run_dir import load_run

    write_run_dir(tmp_path / "run", n=3)
    p = tmp_path / "run" / "tracks.csv"
    p.write_text(p.read_text() + "123,0,x,1.0,2.0\n")
    with pytest.raises(InputError, match=r"tracks.csv.*line 17.*feature_id"):
        load_run(tmp_path / "run")
    p.unlink()
    p = tmp_path / "run" / "timing.csv"
    p.write_text(p.read_text() + "1,2,3\n")
    with pytest.raises(InputError, match=r"timing.csv.*line 5.*expected 7 columns"):
        load_run(tmp_path / "run")
    with pytest.raises(InputError, match="not a run directory"):
        load_run(tmp_path / "nothing")


def test_live_reference_aligned_to_first_estimate(tmp_path: Path) -> None:
    """The reference's pose at the first estimate is moved onto it by yaw + translation."""
    n = 10
    t = T0 + np.arange(n) * DT
    yaw = np.pi / 2
    R = quat_to_rot(quat_from_rotvec([0, 0, yaw]))
    p_g = np.c_[np.arange(n) * 0.1, np.zeros(n), np.zeros(n)]  # the truth in G
    # body x axis pointing up (as in the simulator): a yaw read off the body's own x axis would be meaningless
    R_GI = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    q_GI = rot_to_quat(R_GI)
    ref = Trajectory(t, p_g @ R.T + [5.0, 1.0, 0.0], np.tile(rot_to_quat(R @ R_GI), (n, 1)), name="gt")
    path = tmp_path / "live.rrd"
    with RunLogger(None, save=path) as lg:
        lg.log_reference(ref)  # before any estimate: waits
        lg.log_reference(ref, name="raw", align="none")
        for i in range(2, 5):
            est = Estimate(int(t[i]), q_GI, p_g[i], np.zeros(3), np.zeros(3), np.zeros(3))
            lg.log_frame(None, None, est)
    d = read_rrd(path)
    line = np.array(column(d["static:/world/reference/groundtruth"], "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(line, p_g, atol=1e-6)
    raw = np.array(column(d["static:/world/reference/raw"], "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(raw, ref.positions_xyz, atol=1e-6)
    assert "aligned to the first estimate" in column(d["/log"], "TextLog:text")[0][0]


def test_reference_without_estimates_is_logged_on_close(tmp_path: Path) -> None:
    path = tmp_path / "noest.rrd"
    ref = Trajectory(T0 + np.arange(3) * DT, np.eye(3), np.tile([0, 0, 0, 1.0], (3, 1)))
    with RunLogger(None, save=path) as lg:
        lg.log_reference(ref)
    d = read_rrd(path)
    np.testing.assert_allclose(column(d["static:/world/reference/groundtruth"], "LineStrips3D:strips")[0][0],
                               np.eye(3), atol=1e-7)
    with pytest.raises(ConfigError):
        RunLogger(None, save=tmp_path / "x.rrd").log_reference(ref, align="bogus")


def test_recording_verifies_with_rerun_cli(recording: tuple[Path, int]) -> None:
    """rerun's own checker loads and interprets every chunk (what the viewer will do)."""
    import subprocess

    from vio.viz.screenshot import _rerun_binary

    try:
        exe = _rerun_binary()
    except RuntimeError:
        pytest.skip("no rerun CLI binary")
    path, _ = recording
    r = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "verified without error" in (r.stdout + r.stderr)


def test_vio_play_run_that_never_initialised(tmp_path: Path) -> None:
    """Header-only trajectory/covariance files (no estimate yet): tracks and timing still play."""
    from vio.viz.play import play_run

    write_run_dir(tmp_path / "run", n=4)
    (tmp_path / "run" / "trajectory.txt").write_text("# t px py pz qx qy qz qw\n")
    with open(tmp_path / "run" / "covariance.csv", "w") as fh:
        write_covariance_header(fh)
    res = play_run(tmp_path / "run", save=tmp_path / "p.rrd")
    assert res.frames == 4 and res.estimates == 0 and res.with_tracks == 4
    d = read_rrd(tmp_path / "p.rrd")
    assert "/world/body" not in d
    assert len(column(d["/plots/tracks/total"], "frame")) == 4


@pytest.mark.slow
def test_unreachable_viewer_does_not_fail_the_run(caplog: pytest.LogCaptureFixture) -> None:
    """Streaming to a viewer that is not there: close() warns instead of raising (takes ~12 s)."""
    import socket

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    lg = RunLogger(None, connect=f"rerun+http://127.0.0.1:{port}/proxy")
    for i in range(3):
        lg.log_frame(None, None, None, None, {"a_s": 0.1}, t_ns=i)
    with caplog.at_level("WARNING", logger="vio.viz.rerun_log"):
        lg.close()
    assert any("could not deliver" in r.message for r in caplog.records)


def test_live_nees_against_first_pose_aligned_reference(tmp_path: Path) -> None:
    """With a reference and covariances the logger logs the NEES itself; log_truth_at takes over."""
    n = 25
    t = T0 + np.arange(n) * DT
    p_true = np.c_[np.arange(n) * 0.1, np.sin(np.arange(n) * 0.3), np.zeros(n)]
    ref = Trajectory(t, p_true, np.tile([0, 0, 0, 1.0], (n, 1)), name="gt")
    P = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4])
    err = np.array([0.0, 0.2, 0.0])  # position error from frame 1 on; NEES = 0.2² / 0.01 = 4
    path = tmp_path / "nees.rrd"
    with RunLogger(None, save=path) as lg:
        lg.log_reference(ref)
        for i in range(n):
            p = p_true[i] + (err if i > 0 else 0.0)
            lg.log_frame(None, None, Estimate(int(t[i]), np.array([0, 0, 0, 1.0]), p, np.zeros(3), np.zeros(3),
                                              np.zeros(3), P))
            if i >= 20:
                lg.log_truth_at(int(t[i]), 99.0, 98.0)
    d = read_rrd(path)
    frames = column(d["/plots/nees"], "frame")
    vals = np.array(column(d["/plots/nees"], "Scalars:scalars"))
    order = np.argsort(frames, kind="stable")
    frames, vals = np.array(frames)[order], vals[order]
    assert frames.tolist() == list(range(n))  # one value per frame, none doubled
    np.testing.assert_allclose(vals[0], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(vals[1:20, 0], 4.0, rtol=1e-6)
    np.testing.assert_allclose(vals[1:20, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(vals[20:], [[99.0, 98.0]] * 5)


def test_default_blueprint_is_in_the_file(recording: tuple[Path, int]) -> None:
    """3D view, one 2D view per camera and seven time-series views."""
    path, _ = recording
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    paths = {c.entity_path for c in reader.stream(store=bp).to_chunks()}
    views = [p for p in paths if p.startswith("/view/") and p.count("/") == 2]
    assert len(views) == 1 + 2 + 7
    assert "/time_panel" in paths
