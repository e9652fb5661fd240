"""vio bench: matrix expansion, per-task records, skip on rerun, failures kept, 2-worker Dask clusters."""

from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest
import yaml

from vio.errors import ConfigError
from vio.eval.batch import (
    TASK_KINDS,
    BenchTask,
    load_matrix,
    record_path,
    register_task_kind,
    run_bench,
)
from vio.geometry import quat_from_rotvec, so3_exp
from vio.trajectory import Trajectory, write_tum


def make_data(tmp_path, rng):
    """Two sequences with ground truth; estimates per config and seed, noise grows with the config."""
    noise = {"good": 0.01, "bad": 0.1}
    for seq in ("A", "B"):
        n = 300
        t = np.arange(n, dtype=np.int64) * 50_000_000
        pos = np.cumsum(rng.normal(size=(n, 3)) * 0.1, axis=0)
        q = quat_from_rotvec(np.cumsum(rng.normal(size=(n, 3)) * 0.02, axis=0))
        gt = Trajectory(t, pos, q)
        write_tum(gt, tmp_path / f"{seq}_gt.txt")
        for cfg, sig in noise.items():
            for seed in range(2):
                r = np.random.default_rng(seed)
                T = np.eye(4)
                T[:3, :3] = so3_exp(r.normal(size=3))
                est = Trajectory(t, pos + r.normal(size=pos.shape) * sig, q).transformed(T)
                write_tum(est, tmp_path / f"{seq}_{cfg}_{seed}.txt")
    matrix = {"kind": "eval", "name": "synthetic", "options": {"align": "se3", "rpe_time_deltas_s": [1.0]},
              "sequences": {"A": {"reference": "A_gt.txt"}, "B": {"reference": "B_gt.txt"}},
              "configs": {"good": {"estimate": "{sequence}_{config}_{seed}.txt"},
                          "bad": {"estimate": "{sequence}_{config}_{seed}.txt"}},
              "seeds": 2}
    path = tmp_path / "matrix.yaml"
    path.write_text(yaml.safe_dump(matrix))
    return path


def test_matrix_expansion_and_checks(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump({"kind": "eval", "sequences": ["s1", {"name": "s2", "reference": "x"}],
                                 "configs": {"c": {"estimate": "e"}}, "seeds": [3, 5]}))
    m = load_matrix(p)
    tasks = m.tasks()
    assert [t.task_id for t in tasks] == ["s1__c__s3", "s1__c__s5", "s2__c__s3", "s2__c__s5"]
    assert tasks[2].sequence_spec == {"reference": "x"}
    assert tasks[0].path("{sequence}/{seed}.txt") == tmp_path / "s1" / "3.txt"
    p.write_text(yaml.safe_dump({"kind": "eval", "sequences": ["s"], "sedes": 3}))
    with pytest.raises(ConfigError, match="unknown keys"):
        load_matrix(p)
    p.write_text(yaml.safe_dump({"kind": "eval", "sequences": ["s"], "seeds": "many"}))
    with pytest.raises(ConfigError, match="seeds"):
        load_matrix(p)
    p.write_text(yaml.safe_dump({"kind": "nope", "sequences": ["s"]}))
    with pytest.raises(ConfigError, match="unknown task kind"):
        run_bench(p, tmp_path / "out")


def test_eval_matrix_on_two_thread_workers_keeps_failures_and_skips_done(tmp_path, rng):
    path = make_data(tmp_path, rng)
    (tmp_path / "B_bad_1.txt").unlink()  # this task fails
    out = tmp_path / "out"
    s = run_bench(path, out, workers=2, processes=False)
    assert (s.ran, s.skipped, s.failed) == (8, 0, 1)
    recs = {r["task_id"]: r for r in s.records}
    assert recs["B__bad__s1"]["status"] == "failed" and "no such file" in recs["B__bad__s1"]["error"]
    ok = [r for r in recs.values() if r["status"] == "ok"]
    assert len(ok) == 7
    # the noise level is what the ATE sees (3D noise of sigma per axis -> RMSE ~ sigma * sqrt(3))
    for r in ok:
        sig = 0.01 if r["config"] == "good" else 0.1
        assert 0.8 * sig * np.sqrt(3) < r["result"]["ate_trans_rmse_m"] < 1.2 * sig * np.sqrt(3)
        assert json.loads((out / "eval" / f"{r['task_id']}.json").read_text())["alignment"]["method"] == "se3"
    md = (out / "summary.md").read_text()
    assert "| A | good | 2/2 |" in md and "| B | bad | 1/2 |" in md and "B__bad__s1" in md
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok", "failed"}
    # rerun: the done tasks are skipped, the failed one retried (and succeeds once its input exists)
    mtime = record_path(out, BenchTask("eval", "A", "good", 0)).stat().st_mtime_ns
    write_tum(Trajectory(*_read_first(tmp_path / "B_bad_0.txt")), tmp_path / "B_bad_1.txt")
    s2 = run_bench(path, out, workers=2, processes=False)
    assert (s2.ran, s2.skipped, s2.failed) == (1, 7, 0)
    assert record_path(out, BenchTask("eval", "A", "good", 0)).stat().st_mtime_ns == mtime
    s3 = run_bench(path, out, workers=2, processes=False)
    assert (s3.ran, s3.skipped) == (0, 8)


def _read_first(path):
    from vio.trajectory import read_tum

    t = read_tum(path)
    return t.t_ns, t.positions_xyz, t.quat_xyzw


def test_registered_custom_kind(tmp_path):
    @register_task_kind("square_test")
    def square(task: BenchTask, out_dir):
        if task.seed == 2:
            raise RuntimeError("seed 2 is cursed")
        return {"value": float(task.seed ** 2), "scale": task.config_spec["k"]}

    try:
        p = tmp_path / "m.yaml"
        p.write_text(yaml.safe_dump({"kind": "square_test", "sequences": ["x"], "configs": {"c": {"k": 2.5}},
                                     "seeds": 4}))
        s = run_bench(p, tmp_path / "o", workers=2, processes=False)
        vals = {r["seed"]: r.get("result", {}).get("value") for r in s.records}
        assert vals == {0: 0.0, 1: 1.0, 2: None, 3: 9.0}
        assert "cursed" in (tmp_path / "o" / "summary.md").read_text()
        assert "3.333 ± 4.9" in (tmp_path / "o" / "summary.md").read_text()  # mean/std of 0, 1, 9
    finally:
        TASK_KINDS.pop("square_test", None)


def test_builtin_run_kinds_are_named_not_imported():
    """The engine (vio.eval) names the pipeline's task kinds by module path: importing it loads neither the
    pipeline nor the simulator; resolving the kind imports vio.tasks."""
    import subprocess

    code = ("import sys, vio.eval.batch; "
            "print([m for m in ('vio.pipeline', 'vio.sim', 'vio.tasks') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)
    from vio.eval.batch import resolve_task_kind
    from vio.tasks import run_task, simulate_run_task

    assert resolve_task_kind("run") is run_task and resolve_task_kind("simulate_run") is simulate_run_task


def test_cli_bench_two_process_local_cluster(tmp_path, rng, capsys):
    """The default: a 2-worker LocalCluster of processes (takes ~10 s to start on this machine)."""
    from vio.cli import main

    path = make_data(tmp_path, rng)
    rc = main(["bench", str(path), "--workers", "2", "--out", str(tmp_path / "bench")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "8 ran, 0 skipped" in out
    recs = [json.loads(p.read_text()) for p in (tmp_path / "bench" / "tasks").glob("*.json")]
    assert len(recs) == 8 and all(r["status"] == "ok" for r in recs)
    import os

    pids = {r["pid"] for r in recs}
    assert os.getpid() not in pids and len(pids) == 2  # ran in both worker processes
    assert main(["bench", str(path), "--out", str(tmp_path / "bench"), "--collect"]) == 0


def test_run_kind_calls_pipeline_with_matrix_entries(tmp_path, monkeypatch):
    calls = []

    def fake_run_and_evaluate(sequence, config, seed, out_dir, reference=None, align="se3"):
        calls.append((sequence, config, seed, out_dir, reference, align))
        return {"ate_trans_rmse_m": 0.1 * seed, "frames": 10}

    import vio.tasks

    monkeypatch.setattr(vio.tasks, "run_and_evaluate", fake_run_and_evaluate)
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump({"kind": "run", "options": {"align": "posyaw"},
                                 "sequences": {"V1": {"path": "data/{sequence}", "reference": "gt/{sequence}.txt"}},
                                 "configs": {"fast": {"path": "cfg/fast.yaml"}, "default": {}}, "seeds": 2}))
    s = run_bench(p, tmp_path / "o", workers=2, processes=False)
    assert s.failed == 0 and len(calls) == 4
    by = {(c[1], c[2]): c for c in calls}
    seq, cfg, seed, out_dir, ref, align = by[(tmp_path / "cfg" / "fast.yaml", 1)]
    assert seq == tmp_path / "data" / "V1" and ref == tmp_path / "gt" / "V1.txt" and align == "posyaw"
    assert out_dir == (tmp_path / "o").resolve() / "runs" / "V1__fast__s1"
    assert by[(None, 0)][0] == tmp_path / "data" / "V1"
    rec = json.loads((tmp_path / "o" / "tasks" / "V1__fast__s1.json").read_text())
    assert rec["result"]["ate_trans_rmse_m"] == pytest.approx(0.1)
