"""Batch tasks that run the pipeline: :func:`run_and_evaluate`, and the ``vio bench`` task kinds ``run`` and
``simulate_run`` (the Dask engine, ``vio.eval.batch``, names them by module path).

They sit above the pipeline, the simulator and the evaluation, which do not import each other for them.
"""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path
from typing import Any

from vio.config import VioConfig
from vio.errors import ConfigError
from vio.eval.batch import BenchTask


def run_and_evaluate(sequence: str | Path, config: VioConfig | str | Path | None, seed: int | None,
                     out_dir: str | Path, reference: str | Path | None = None, align: str = "se3"
                     ) -> dict[str, Any]:
    """One batch task: run vio on ``sequence`` into ``out_dir`` and evaluate against ``reference``
    (default: the sequence's own ground truth). Returns a flat dict of figures (for ``vio bench``)."""
    from vio.eval import evaluate
    from vio.io.sequence import open_sequence
    from vio.pipeline import run

    seq = open_sequence(sequence)
    res = run(seq, config, out_dir, force=True)
    # A reference path goes to evaluate() as is, so a non-metric `vio reference` switches to Sim(3).
    ref = reference if reference is not None else seq.groundtruth
    out = {"sequence": str(sequence), "seed": seed, "frames": res.summary["frames"],
           "real_time_factor": res.summary["real_time_factor"],
           "frame_time_median_ms": res.summary["frame_time_median_ms"], "status": res.summary["status"]}
    if ref is None or not res.estimates:
        return out
    d = evaluate(res.trajectory(), ref, align=align).to_dict()
    for k in ("ate_trans_rmse_m", "ate_rot_rmse_deg", "nees_pos", "nees_rot"):
        out[k] = d.get(k)
    return out


def run_task(task: BenchTask, out_dir: Path) -> dict:
    """Task kind ``run``: run the estimator on the sequence (``sequences.<s>.path``) with the config
    (``configs.<c>.path``, or the defaults) and evaluate: :func:`run_and_evaluate`."""
    seq = task.sequence_spec.get("path")
    if seq is None:
        raise ConfigError(f"task {task.task_id}: kind 'run' needs sequences.<name>.path")
    cfg = task.config_spec.get("path")
    kwargs = dict(task.merged_options())
    if "reference" in task.sequence_spec:
        kwargs["reference"] = task.path(task.sequence_spec["reference"])
    run_dir = Path(out_dir) / "runs" / task.task_id
    out = dict(run_and_evaluate(task.path(seq), task.path(cfg) if cfg is not None else None, task.seed, run_dir,
                                **kwargs))
    out.setdefault("run_dir", str(run_dir))
    return out


def simulate_run_task(task: BenchTask, out_dir: Path) -> dict:
    """Task kind ``simulate_run``: simulate a sequence (``sequences.<s>``: ``trajectory``, ``start``,
    ``duration``, optional ``real_imu``, ``static``, ``features_only``), seeded by the task's seed, then run and
    evaluate it like ``run``.

    The simulated sequence goes to ``OUT/sims/<sequence>__s<seed>`` and is shared by the configs of the
    same sequence and seed (written under a temporary name, then renamed, so a concurrent task never
    reads half a sequence). ``configs.<c>``: ``path`` (preset or YAML) and ``cameras`` (mono/stereo).
    """
    from vio.config import PRESETS, load_config
    from vio.sim import SimConfig, simulate
    from vio.sim.trajectories import SHAPES

    spec = task.sequence_spec
    if "trajectory" not in spec:
        raise ConfigError(f"task {task.task_id}: kind 'simulate_run' needs sequences.<name>.trajectory")
    traj = str(spec["trajectory"])
    traj = traj if traj in SHAPES else str(task.path(traj))
    sim_dir = Path(out_dir) / "sims" / f"{task.sequence}__s{task.seed}"
    if not (sim_dir / "groundtruth.txt").is_file():
        tmp = sim_dir.with_name(sim_dir.name + f".tmp-{os.getpid()}-{socket.gethostname()}")
        shutil.rmtree(tmp, ignore_errors=True)
        cfg = SimConfig(trajectory=traj, start_s=float(spec.get("start", 0.0)),
                        duration_s=float(spec.get("duration", 60.0)), seed=int(task.seed),
                        real_imu=str(task.path(spec["real_imu"])) if spec.get("real_imu") else None,
                        static_s=float(spec.get("static", 0.0)), features_only=bool(spec.get("features_only", False)))
        simulate(cfg, tmp)
        try:
            tmp.rename(sim_dir)
        except OSError:  # another task finished the same sequence first
            shutil.rmtree(tmp, ignore_errors=True)
    cspec = task.config_spec
    preset = cspec.get("path")
    config = load_config(preset if preset is None or preset in PRESETS else task.path(preset))
    over = {"progress": False}
    if cspec.get("cameras"):
        over["cameras"] = cspec["cameras"]
    config = config.replace(pipeline=over)
    run_dir = Path(out_dir) / "runs" / task.task_id
    out = dict(run_and_evaluate(sim_dir, config, task.seed, run_dir, reference=sim_dir / "groundtruth.txt",
                                **task.merged_options()))
    out.setdefault("run_dir", str(run_dir))
    return out
