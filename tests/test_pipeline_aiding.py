"""Aiding from the product: `vio simulate --gnss/--uwb` writes the CSVs, `vio run` uses them (automatic frame
alignment, no ground truth), the config section is typed, `use_aiding: false` ignores the data."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from vio.config import from_dict, load_config
from vio.errors import ConfigError
from vio.eval import evaluate
from vio.eval.align import align_posyaw
from vio.geometry import yaw_of
from vio.io.aiding import read_aiding
from vio.motion.interpolation import interpolate
from vio.trajectory import read_trajectory

SIM = ["--features-only", "--mono", "--camera-rate", "10", "--max-features", "60", "--no-progress", "--seed", "3"]
GNSS = ["--gnss", "--gnss-sigma", "0.1", "--gnss-rate", "2", "--gnss-latency", "0.2"]
UWB = ["--uwb", "--anchors", "6"]


def _simulate(out, *extra: str, seconds: float = 30.0) -> None:
    from vio.cli import main

    assert main(["simulate", *SIM, "--duration", str(seconds), *extra, "--out", str(out)]) == 0


def _run(seq, out, *extra: str) -> dict:
    from vio.cli import main

    assert main(["run", str(seq), "--tracks", str(seq / "tracks.csv"), "--out", str(out), "--no-progress",
                 *extra]) == 0
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("aid")
    gnss, uwb = root / "gnss", root / "uwb"
    _simulate(gnss, *GNSS)
    _simulate(uwb, *UWB)
    plain = root / "plain"                      # the same sequence without aiding files
    shutil.copytree(uwb, plain)
    shutil.rmtree(plain / "mav0" / "uwb0")
    off = root / "off.yaml"
    off.write_text("pipeline:\n  use_aiding: false\n")
    return {"root": root, "gnss": gnss, "uwb": uwb, "plain": plain, "off": off}


def test_simulate_writes_aiding(tmp_path):
    """What `vio simulate --gnss/--uwb` writes, on 10 s sequences (the 30 s ones of ``seqs`` serve the slow runs)."""
    _simulate(tmp_path / "gnss", *GNSS, seconds=10.0)
    _simulate(tmp_path / "uwb", *UWB, seconds=10.0)
    g = read_aiding(tmp_path / "gnss")
    assert len(g.fixes) == 21 and not g.ranges                  # 2 Hz over 10 s
    lat = np.array([f.arrival - f.t_ns for f in g.fixes]) * 1e-9
    assert np.allclose(lat, 0.2)
    assert np.allclose(np.sqrt(np.diag(g.fixes[0].cov)), [0.1, 0.1, 0.2])
    u = read_aiding(tmp_path / "uwb")
    assert len(u.anchors) == 6 and len(u.ranges) > 80 and not u.fixes   # 10 Hz, a few out of range


def _ate(run, seq, align):
    return evaluate(run, seq / "groundtruth.txt", align=align).to_dict()["ate_trans_rmse_m"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gnss", "uwb"])
def test_aided_run_is_in_the_aiding_frame(seqs, kind):
    seq = seqs[kind]
    root = seqs["root"]
    s_aid = _run(seq, root / f"run_{kind}")
    s_vio = _run(seq, root / f"run_{kind}_off", "--config", str(seqs["off"]))
    # the measurements were used (counts in summary.json), and the frame was aligned once
    key = "fix" if kind == "gnss" else "range"
    st = s_aid["aiding"]
    assert st[key]["used"] > (30 if kind == "gnss" else 150), st
    assert st["alignment"]["alignments"] == 1 and st["alignment"]["buffered"] >= 10
    (al,) = s_aid["aiding_alignment"]
    assert (al["t_ns"] - 1.6e18) * 1e-9 < 15.0, al           # aligned within the first 15 s
    assert "aiding" not in s_vio and s_vio["config"]["pipeline"]["use_aiding"] is False

    # unaided: its own gauge (large error without alignment); aided: in the world frame without any alignment
    ate_vio_none, ate_vio_posyaw = _ate(root / f"run_{kind}_off", seq, "none"), _ate(root / f"run_{kind}_off", seq,
                                                                                   "posyaw")
    ate_aid = _ate(root / f"run_{kind}", seq, "none")
    assert ate_vio_none > 1.0
    assert ate_aid < 0.15, (ate_aid, ate_vio_posyaw)
    # what the aided run adds to the drift is at most the frame fit's own uncertainty (translation σ, plus margin)
    assert ate_aid < 3.0 * ate_vio_posyaw + max(0.05, al["sigma_p_m"]), (ate_aid, ate_vio_posyaw, al["sigma_p_m"])

    # the fitted yaw agrees with the truth's (the unaided run aligned to the ground truth) within 3 sigma
    gt = read_trajectory(seq / "groundtruth.txt")
    est = read_trajectory(root / f"run_{kind}_off" / "trajectory.txt")
    R, _t, _s = align_posyaw(est.positions_xyz, interpolate(gt, est.t_ns, "linear").positions_xyz)
    yaw_true = np.degrees(yaw_of(R))
    assert abs((al["yaw_deg"] - yaw_true + 180) % 360 - 180) < 3 * al["sigma_yaw_deg"] + 0.5, (al, yaw_true)

    # the poses written before the alignment were rewritten in the aiding frame too
    aid = read_trajectory(root / f"run_{kind}" / "trajectory.txt")
    early = aid.t_ns < al["t_ns"]
    assert early.sum() > 20
    err = np.linalg.norm(aid.positions_xyz - interpolate(gt, aid.t_ns, "linear").positions_xyz, axis=1)
    assert err[early].max() < 0.5
    n_cov = sum(1 for ln in (root / f"run_{kind}" / "covariance.csv").read_text().splitlines()
                if not ln.startswith("#"))
    assert n_cov == len(aid)


@pytest.mark.slow
def test_without_aiding_data_nothing_changes(seqs):
    root = seqs["root"]
    s_plain = _run(seqs["plain"], root / "run_plain")
    s_off = _run(seqs["uwb"], root / "run_uwb_off2", "--config", str(seqs["off"]))
    assert "aiding" not in s_plain and "aiding_alignment" not in s_plain
    # same tracks and IMU: the sequence without aiding files and use_aiding=false give the same trajectory
    a = (root / "run_plain" / "trajectory.txt").read_text()
    b = (root / "run_uwb_off2" / "trajectory.txt").read_text()
    assert a == b
    assert "aiding" not in s_off


def test_aiding_config_section():
    cfg = load_config(None)
    assert cfg.pipeline.use_aiding is True and cfg.aiding.auto_align is True
    d = cfg.to_dict()
    assert "aiding" in d and d["aiding"]["gnss_lever_arm"] == [0.0, 0.0, 0.0]
    c2 = from_dict({"aiding": {"gate_prob": 0.99, "align_min_points": 20}})
    assert c2.aiding.gate_prob == 0.99 and c2.aiding.align_min_points == 20
    assert from_dict(c2.to_dict()).aiding == c2.aiding
    assert cfg.replace(aiding={"planar": True}).aiding.planar is True
    with pytest.raises(ConfigError, match="aiding.*unknown key.*gate_probability"):
        from_dict({"aiding": {"gate_probability": 0.9}})
    with pytest.raises(ConfigError, match="aiding.gating"):
        from_dict({"aiding": {"gating": "yes"}})
    with pytest.raises(ConfigError, match="gate_prob"):
        from_dict({"aiding": {"gate_prob": 1.5}})
    with pytest.raises(ConfigError, match="use_aiding"):
        from_dict({"pipeline": {"use_aiding": 1}})


def test_frame_aligner_recovers_yaw_and_translation():
    """Synthetic: the filter's poses are the truth in a gauge rotated by 30° and shifted; noisy fixes (5 %
    outliers) and ranges in G. The fit recovers the transform within its stated sigmas; short paths wait."""
    from backend.aiding import AidingConfig, FrameAligner
    from vio.geometry import rot_to_quat, so3_exp
    from vio.io.aiding import PositionFix, RangeMeasurement
    from vio.types import Estimate

    rng = np.random.default_rng(5)
    t = np.arange(0, 40, 0.1)
    p_G = np.stack([3 * np.sin(0.3 * t), 2 * np.sin(0.6 * t), 1.0 + 0.2 * np.sin(0.5 * t)], axis=1)
    yaw, off = np.radians(30.0), np.array([2.0, -1.0, 0.5])
    Rz = so3_exp([0, 0, yaw])
    p_gauge = (p_G - off) @ Rz                        # p_G = Rz p_gauge + off
    t_ns = (t * 1e9).astype(np.int64)
    for kind in ("fix", "range"):
        al = FrameAligner(AidingConfig(), anchors={0: np.array([6.0, 5, 0.3]), 1: np.array([-6.0, 5, 3]),
                                                   2: np.array([-6.0, -5, 0.3]), 3: np.array([6.0, -5, 3])})
        fit = None
        for k in range(len(t)):
            al.add_estimate(Estimate(int(t_ns[k]), rot_to_quat(np.eye(3)), p_gauge[k], np.zeros(3), np.zeros(3),
                                     np.zeros(3)))
            if kind == "fix" and k % 5 == 0:
                z = p_G[k] + rng.normal(0, 0.1, 3) + (rng.normal(0, 20, 3) if rng.random() < 0.05 else 0)
                al.add(PositionFix(int(t_ns[k]), z, np.eye(3) * 0.01))
            if kind == "range":
                a = k % 4
                r = np.linalg.norm(p_G[k] - al.anchors[a]) + rng.normal(0, 0.05)
                al.add(RangeMeasurement(int(t_ns[k]), a, float(r), 0.05))
            if k == 15:
                assert al.try_fit() is None           # 1.5 s: not enough path / points yet
            if k > 15 and k % 5 == 0 and fit is None:
                fit = al.try_fit()
        assert fit is not None, al.last_reason
        assert fit.path_m >= 3.0 and fit.points >= 10
        err_yaw = abs(np.degrees(np.arctan2(fit.R_z[1, 0], fit.R_z[0, 0])) - 30.0)
        assert err_yaw < 3 * np.degrees(fit.sigma_yaw_rad) and np.degrees(fit.sigma_yaw_rad) < 5.0, (kind, fit)
        # the mapped gauge positions match G within the stated translation sigma (+ yaw lever)
        mapped = p_gauge @ fit.R_z.T + fit.t
        assert np.linalg.norm(mapped - p_G, axis=1).mean() < 3 * fit.sigma_p + 0.1, (kind, fit)


@pytest.mark.slow
def test_realigned_after_a_reset(tmp_path, monkeypatch):
    """A filter reset mid-run (a divergence forced at 15 s) starts a new gauge: the aligner fits the aiding
    frame again, and the poses of the new segment (also those written before its alignment) end up in the
    aiding frame."""
    from backend.aiding import AidedEstimator
    from vio.cli import main
    from vio.errors import EstimationError

    seq = tmp_path / "uwb"   # stereo: the reset happens in motion; mono figure-8 lacks excitation for a dynamic start
    assert main(["simulate", *[a for a in SIM if a != "--mono"], "--uwb", "--anchors", "6", "--out", str(seq)]) == 0
    orig = AidedEstimator.feed_tracks
    state = {"fired": False}

    def feed_tracks(self, tracks):
        if not state["fired"] and self.initialized and tracks.t_ns >= 1_600_000_015_000_000_000:
            state["fired"] = True
            raise EstimationError("forced by the test", t_ns=tracks.t_ns)
        return orig(self, tracks)

    monkeypatch.setattr(AidedEstimator, "feed_tracks", feed_tracks)
    s = _run(seq, tmp_path / "run")
    assert state["fired"] and s["resets"] == 1
    kinds = [e["kind"] for e in s["events"]]
    assert kinds.count("aligned") == 2 and kinds.count("initialised") == 2, kinds
    t_reset = next(e["t_ns"] for e in s["events"] if e["kind"] == "reset")
    gt = read_trajectory(seq / "groundtruth.txt")
    est = read_trajectory(tmp_path / "run" / "trajectory.txt")
    err = np.linalg.norm(est.positions_xyz - interpolate(gt, est.t_ns, "linear").positions_xyz, axis=1)
    before, after = est.t_ns < t_reset, est.t_ns > t_reset
    assert before.sum() > 50 and after.sum() > 50
    assert np.sqrt(np.mean(err[after] ** 2)) < 0.3, np.sqrt(np.mean(err[after] ** 2))
    assert np.sqrt(np.mean(err[before] ** 2)) < 0.3


@pytest.mark.slow
def test_alignment_moves_the_poses_already_written(tmp_path):
    """Until the automatic alignment the aided filter only buffers the ranges, so its poses are the unaided
    filter's; the alignment (an ``aligned`` event) moves the poses already written by the fit, and a run
    without aiding gives, before that time, exactly the aided poses mapped back."""
    from vio.cli import main
    from vio.geometry import so3_exp
    from vio.trajectory import read_covariance_csv

    seq = tmp_path / "uwb"
    short = [a if a != "30" else "11" for a in SIM]
    assert main(["simulate", *short, "--uwb", "--anchors", "6", "--out", str(seq)]) == 0
    off = tmp_path / "off.yaml"
    off.write_text("pipeline:\n  use_aiding: false\n")
    s = _run(seq, tmp_path / "aid")
    _run(seq, tmp_path / "off", "--config", str(off))
    (al,) = s["aiding_alignment"]
    assert [e["kind"] for e in s["events"]].count("aligned") == 1 and s["aiding"]["alignment"]["buffered"] >= 10
    R, t = so3_exp([0.0, 0.0, np.radians(al["yaw_deg"])]), np.array(al["t"])
    for name in ("trajectory.txt", "trajectory_imu_rate.txt"):
        a, b = read_trajectory(tmp_path / "aid" / name), read_trajectory(tmp_path / "off" / name)
        early = a.t_ns < al["t_ns"]
        assert early.sum() > 20 and np.array_equal(a.t_ns[early], b.t_ns[: early.sum()])
        np.testing.assert_allclose(a.positions_xyz[early], b.positions_xyz[: early.sum()] @ R.T + t, atol=1e-9)
        assert np.abs(a.positions_xyz[early] - b.positions_xyz[: early.sum()]).max() > 0.1   # really moved
    (ta, ca), (_, cb) = (read_covariance_csv(tmp_path / d / "covariance.csv") for d in ("aid", "off"))
    k = int(np.sum(ta < al["t_ns"]))
    np.testing.assert_allclose(ca[:k, :3, :3], R @ cb[:k, :3, :3] @ R.T, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(ca[:k, 3:, 3:], cb[:k, 3:, 3:], rtol=1e-9, atol=1e-15)
