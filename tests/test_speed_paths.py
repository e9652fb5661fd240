"""The fast paths give the results of the plain ones: batched IMU-rate prediction, the shared IMU intervals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from backend.config import EstimatorConfig
from backend.estimator import Estimator
from backend.propagation import ImuBuffer
from vio.calib import euroc_calibration
from vio.errors import VioError
from vio.geometry import so3_exp
from vio.types import ImuSample


def _bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=float).view(np.int64)


def _assert_bit_equal(a, b) -> None:
    np.testing.assert_array_equal(_bits(a), _bits(b))


def _buffer(rng: np.random.Generator, n: int = 60, t0: int = 1_000_000_000) -> ImuBuffer:
    buf = ImuBuffer(capacity=16)            # grows while filled
    t = t0 + np.cumsum(rng.integers(4_000_000, 6_000_000, n))
    for k in range(n):
        buf.append(int(t[k]), rng.normal(0, 1, 3), rng.normal(0, 3, 3))
    return buf


def _queries(rng: np.random.Generator, buf: ImuBuffer, t0: int) -> np.ndarray:
    """End times after ``t0``: on readings, between readings, beyond the last one; unsorted, with repeats."""
    t = buf.t[:buf.n]
    on = t[t > t0][::3]
    between = t[t > t0][:-1] + rng.integers(1, 4_000_000, (t > t0).sum() - 1)
    beyond = np.array([t[-1] + 1, t[-1] + 7_000_000])
    q = np.concatenate([on, between[::4], beyond, on[:2]])
    return rng.permutation(q)


@pytest.mark.parametrize("t0_on_reading", [True, False])
def test_shared_intervals_are_the_single_ones(rng, t0_on_reading):
    buf = _buffer(rng)
    t0 = int(buf.t[10]) + (0 if t0_on_reading else 1_234_567)
    ends = _queries(rng, buf, t0)
    dt, w, a, start = buf.intervals(t0, ends)
    m = dt.shape[0] - ends.shape[0]
    for j, t1 in enumerate(ends.tolist()):
        dt1, w1, a1 = buf.interval(t0, t1)
        rows = np.r_[np.arange(start[j]), m + j]
        _assert_bit_equal(dt[rows], dt1)
        _assert_bit_equal(w[rows], w1)
        _assert_bit_equal(a[rows], a1)


def _estimator(rng: np.random.Generator, time_offset_s: float = 0.0, imu_intrinsics: bool = False):
    calib = replace(euroc_calibration(False), time_offset_s=time_offset_s)
    cfg = EstimatorConfig()
    if imu_intrinsics:
        def near(m: np.ndarray) -> tuple[float, ...]:   # away from the identity, so that the correction matters
            return tuple((m + np.tril(rng.normal(0, 0.01, (3, 3)))).ravel().tolist())

        cfg = cfg.with_changes({"calib.imu_intrinsics": True, "calib.g_sensitivity": True,
                                "calib.imu_init_T_g": near(np.eye(3)), "calib.imu_init_T_a": near(np.eye(3)),
                                "calib.imu_init_T_s": tuple(rng.normal(0, 1e-3, 9).tolist())})
    est = Estimator(calib, cfg)
    t = 2_000_000_000 + 5_000_000 * np.arange(80)
    for tk in t.tolist():
        est.feed_imu(ImuSample(tk, rng.normal(0, 0.5, 3), np.array([0, 0, 9.81]) + rng.normal(0, 2, 3)))
    est.initialize(int(t[30]) + 2_100_000, so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), rng.normal(0, 1, 3),
                   rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3))
    assert (est.intrinsics is not None) == imu_intrinsics
    return est, t


@pytest.mark.parametrize("time_offset_s", [0.0, 0.0031, -0.0125])
def test_predict_many_is_predict_to_the_bit(rng, time_offset_s):
    est, t = _estimator(rng, time_offset_s)
    # IMU-rate times (on readings), between readings, before the state's time, beyond the last reading
    q = np.concatenate([t[25:], t[28:60:5] + 1_700_000, [t[-1] + 9_000_000]])
    q = rng.permutation(q)
    t_out, quat, p, v = est.predict_many(q)
    for k, tk in enumerate(q.tolist()):
        e = est.predict(tk)
        assert t_out[k] == e.t_ns
        _assert_bit_equal(quat[k], e.quat_xyzw)
        _assert_bit_equal(p[k], e.p_IinG)
        _assert_bit_equal(v[k], e.v_IinG)
    assert len(est.predict_many(np.zeros(0, dtype=np.int64))[0]) == 0


def test_predict_many_with_imu_intrinsics(rng):
    """With the IMU intrinsics the readings are corrected in one matrix product (rows may round differently)."""
    est, t = _estimator(rng, 0.002, imu_intrinsics=True)
    q = np.concatenate([t[31:], t[33:70:7] + 2_300_000])
    _, quat, p, v = est.predict_many(q)
    for k, tk in enumerate(q.tolist()):
        e = est.predict(tk)
        np.testing.assert_allclose(quat[k], e.quat_xyzw, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p[k], e.p_IinG, rtol=0, atol=1e-12)
        np.testing.assert_allclose(v[k], e.v_IinG, rtol=0, atol=1e-12)


def test_pipeline_predict_many_before_initialisation():
    from vio.config import load_config
    from vio.pipeline import Pipeline

    pipe = Pipeline(euroc_calibration(False), load_config(None), tracks_source=[])
    assert pipe.predict_many([1, 2, 3]) == []


def test_chi2_quantiles_are_scipy_stats_to_the_bit():
    from scipy.stats import chi2 as scipy_chi2

    from vio.stats import chi2

    dof = np.arange(-1, 1100)
    for p in (0.0, 0.025, 0.5, 0.95, 0.975, 0.999, 1.0, 1.5, -0.1):
        _assert_bit_equal(chi2.ppf(p, dof), scipy_chi2.ppf(p, dof))
    _assert_bit_equal(chi2.ppf(np.array([0.1, 0.9]), np.arange(1, 9)[:, None]),
                      scipy_chi2.ppf(np.array([0.1, 0.9]), np.arange(1, 9)[:, None]))
    assert chi2.ppf(0.95, 3) == scipy_chi2.ppf(0.95, 3) and np.ndim(chi2.ppf(0.95, 3)) == 0


def test_starting_a_run_imports_no_heavy_module():
    """What ``vio run`` imports before its first frame: no scipy.stats, matplotlib, rerun, open3d, pycolmap,
    dask, rosbags; OpenCV only with the front end."""
    import subprocess
    import sys

    code = ("import sys; from vio.cli import build_parser; build_parser(); "
            "import vio.pipeline, vio.io.sequence, vio.io.tracks, backend.estimator, backend.msckf; "
            "from vio.pipeline import Pipeline; from vio.calib import euroc_calibration; "
            "Pipeline(euroc_calibration(False), tracks_source=[]); "
            "heavy = ('scipy.stats', 'matplotlib', 'rerun', 'open3d', 'pycolmap', 'dask', 'rosbags', 'cv2'); "
            "print(sorted({m for m in sys.modules if m.split('.')[0] in heavy or m.startswith(heavy)}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random rotations, the four branches of Shepperd's method (near 180° about each axis), exact ones."""
    from vio.geometry import quat_to_rot

    q = rng.normal(0, 1, (n, 4))
    q[: n // 4, :3] *= 1e-3                               # near the identity (w largest)
    for k in range(3):                                    # near 180° about x, y, z
        sl = slice((k + 1) * n // 8 + n // 4, (k + 2) * n // 8 + n // 4)
        q[sl] *= 1e-3
        q[sl, k] = 1.0
    R = quat_to_rot(q)
    exact = np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
                      [[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], -np.eye(3), np.zeros((3, 3)) + 0.0])
    return np.concatenate([R, exact[:-2]])


def test_one_rotation_to_quaternion_is_the_batch_one_to_the_bit(rng):
    from vio.geometry import rot_to_quat

    R = _rotations(rng, 4000)
    Q = rot_to_quat(R)
    for k in range(len(R)):
        _assert_bit_equal(rot_to_quat(R[k]), Q[k])
    for n in (0, 1, 5, 16, 17):                         # a few at once (one by one) and the vectorised form
        _assert_bit_equal(rot_to_quat(R[:n]), Q[:n])
        assert rot_to_quat(R[:n]).shape == (n, 4)
    _assert_bit_equal(rot_to_quat(R[:12].reshape(3, 4, 3, 3)), Q[:12].reshape(3, 4, 4))
    assert rot_to_quat(R[0].tolist()).shape == (4,)
    # not rotations: the same result (NaN where the batch gives NaN) or the same error
    odd = [np.zeros((3, 3)), -1e300 * np.eye(3), np.full((3, 3), np.nan), np.diag([np.inf, 1, 1]),
           np.diag([1e-320, 0, 0]) - np.eye(3), rng.normal(0, 1e3, (3, 3))]
    for M in odd:
        with np.errstate(all="ignore"):
            try:
                batch = rot_to_quat(M[None])[0]
            except VioError as e:
                with pytest.raises(VioError, match=str(e)):
                    rot_to_quat(M)
                continue
            np.testing.assert_array_equal(rot_to_quat(M), batch)


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-4, 1e-3, 1.0, 3.0])
def test_one_rotation_vector_is_the_batch_one_to_the_bit(rng, scale):
    """so3_exp and J_r of one vector (the float path of the angle terms) against a batch; a batch with only
    large angles (the closed-form path) against one with a small angle in it (both branches evaluated)."""
    from vio.geometry import so3_right_jacobian

    phi = rng.normal(0, 1, (500, 3)) * scale
    E, J = so3_exp(phi), so3_right_jacobian(phi)
    for k in range(len(phi)):
        _assert_bit_equal(so3_exp(phi[k]), E[k])
        _assert_bit_equal(so3_right_jacobian(phi[k]), J[k])
    mixed = np.concatenate([phi, np.zeros((1, 3))])       # the zero vector takes the series
    _assert_bit_equal(so3_exp(mixed)[:-1], E)
    _assert_bit_equal(so3_right_jacobian(mixed)[:-1], J)
    _assert_bit_equal(so3_exp(np.zeros(3)), np.eye(3))


# -- whole runs: the fast paths give the same run directory ---------------------------------------------------
_SAME = ("trajectory.txt", "trajectory_imu_rate.txt", "covariance.csv", "tracks.csv", "feature_status.csv",
         "events.csv")


def _same_run_dirs(a, b) -> None:
    for name in _SAME:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


@pytest.fixture(scope="module")
def features_dir(tmp_path_factory):
    from vio.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("feat") / "seq"
    simulate(SimConfig(trajectory="handheld", duration_s=5.0, seed=4, stereo=False, features_only=True,
                       static_s=1.5), out)
    return out


def test_imu_rate_output_in_one_pass_is_the_per_sample_one(features_dir, tmp_path, monkeypatch):
    """The run's IMU-rate poses from Pipeline.predict_many, and from predict() sample by sample: the same bytes."""
    import vio
    from vio.config import load_config
    from vio.pipeline import Pipeline

    cfg = load_config(None).replace(pipeline={"progress": False})
    tracks = features_dir / "tracks.csv"
    vio.run(features_dir, cfg, tmp_path / "batched", tracks_file=tracks)
    monkeypatch.setattr(Pipeline, "predict_many",
                        lambda self, ts: [e for e in map(self.predict, ts) if e is not None])
    vio.run(features_dir, cfg, tmp_path / "per_sample", tracks_file=tracks)
    _same_run_dirs(tmp_path / "batched", tmp_path / "per_sample")
    assert len((tmp_path / "batched" / "trajectory_imu_rate.txt").read_text().splitlines()) > 500


def test_tracking_ahead_in_a_thread_gives_the_same_run(tmp_path, monkeypatch):
    """The front end in the loop (one core) or two frames ahead in a thread (two cores): the same run."""
    from conftest import shared_path

    import vio
    import vio.pipeline.runner as runner
    from vio.config import load_config

    seq = shared_path("euroc", "V1_01_easy_moving")
    cfg = load_config(None).replace(pipeline={"progress": False})
    ahead = []
    orig = vio.pipeline.Pipeline.track_ahead

    def spy(self, *a, **k):
        ahead.append(1)
        return orig(self, *a, **k)

    monkeypatch.setattr(vio.pipeline.Pipeline, "track_ahead", spy)
    for cores in (1, 2):
        monkeypatch.setattr(runner, "_cores", lambda c=cores: c)
        vio.run(seq, cfg, tmp_path / f"cores{cores}")
    assert ahead == [1]
    _same_run_dirs(tmp_path / "cores1", tmp_path / "cores2")
    assert len((tmp_path / "cores1" / "tracks.csv").read_text().splitlines()) > 1000


def test_a_front_end_error_ahead_stops_the_run_where_it_would_in_the_loop(tmp_path, monkeypatch):
    from conftest import shared_path

    import vio
    import vio.pipeline.runner as runner
    from frontend.tracker import Tracker
    from vio.config import load_config

    seq = shared_path("euroc", "V1_01_easy_moving")
    cfg = load_config(None).replace(pipeline={"progress": False})
    orig = Tracker.track

    def track(self, frame, gyro=None):
        if frame.index == 4:
            raise RuntimeError("tracker failed")
        return orig(self, frame, gyro)

    monkeypatch.setattr(Tracker, "track", track)
    for cores in (1, 2):
        monkeypatch.setattr(runner, "_cores", lambda c=cores: c)
        with pytest.raises(RuntimeError, match="tracker failed"):
            vio.run(seq, cfg, tmp_path / f"cores{cores}")
    _same_run_dirs(tmp_path / "cores1", tmp_path / "cores2")


def test_track_ahead_needs_the_front_end_and_takes_over_its_input():
    from vio.config import load_config
    from vio.pipeline import Pipeline
    from vio.types import CameraFrame

    with pytest.raises(ValueError, match="external tracks"):
        Pipeline(euroc_calibration(False), load_config(None), tracks_source=[]).track_ahead([])
    pipe = Pipeline(euroc_calibration(False), load_config(None))
    with pipe.track_ahead([]) as items:
        assert list(items) == []
    with pytest.raises(ValueError, match="give feed_frame the frame's tracks"):
        pipe.feed_frame(CameraFrame(0, 0, {}))
