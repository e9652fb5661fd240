"""Batch runs (``vio bench``): a matrix of sequences x configs x seeds on Dask distributed.

A matrix YAML::

    kind: eval                  # a registered task kind (see TASK_KINDS) or "package.module:function"
    name: orb-vs-gt             # optional title of the tables
    options: {align: se3}       # passed to the task kind (for "eval": keyword arguments of evaluate())
    sequences:                  # a mapping name -> spec (or a list of names)
      V102: {reference: ../data/V102_groundtruth.csv}
    configs:                    # a mapping name -> spec (or a list of names); a spec's "options" override
      orb: {estimate: "runs/{sequence}_{config}_{seed}.txt"}
    seeds: 3                    # a count (0..N-1) or a list

Relative paths are relative to the matrix file. Every task writes ``OUT/tasks/<task_id>.json`` itself
(atomically, on the worker), so an interrupted or partly failed batch keeps what finished, and a rerun
skips the tasks whose record says ``ok``. :func:`collect` turns the records into one table
(``OUT/summary.md`` and ``OUT/summary.csv``), with mean and std over seeds per sequence and config.

Task kinds are functions ``fn(task: BenchTask, out_dir: Path) -> dict`` (a flat dict of figures)
registered with :func:`register_task_kind`; built in: ``eval`` (this module), ``run`` (``vio.tasks.run_and_evaluate``)
and ``simulate_run`` (simulate with the task's seed, then run and evaluate), which live above the pipeline and the
simulator in :mod:`vio.tasks` and are named here by module path (:data:`BUILTIN_KINDS`), so that the evaluation
imports neither.
"""

from __future__ import annotations

import csv
import importlib
import json
import logging
import os
import re
import socket
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import ConfigError, InputError, VioError
from vio.io.jsonio import json_default

log = logging.getLogger(__name__)

TaskFn = Callable[["BenchTask", Path], dict]
TASK_KINDS: dict[str, TaskFn] = {}
#: Built-in kinds defined above this module, imported on demand (also on the workers).
BUILTIN_KINDS = {"run": "vio.tasks:run_task", "simulate_run": "vio.tasks:simulate_run_task"}
MATRIX_KEYS = {"kind", "name", "options", "sequences", "configs", "seeds"}
#: Figures shown first in the tables (others follow in alphabetical order).
PREFERRED = ("ate_trans_rmse_m", "ate_rot_rmse_deg", "rpe_trans_pct", "rpe_rot_deg_per_m", "scale_error_pct",
             "nees_pos", "nees_rot", "matched", "real_time_factor", "frame_time_median_ms")


def register_task_kind(name: str) -> Callable[[TaskFn], TaskFn]:
    """Decorator: make ``fn(task, out_dir) -> dict`` available as ``kind: name`` in matrices."""
    def deco(fn: TaskFn) -> TaskFn:
        TASK_KINDS[name] = fn
        return fn
    return deco


def resolve_task_kind(kind: str) -> TaskFn:
    """A registered kind, or ``"package.module:function"`` imported on demand (also on the workers)."""
    if kind in TASK_KINDS:
        return TASK_KINDS[kind]
    kind = BUILTIN_KINDS.get(kind, kind)
    if ":" in kind:
        mod, _, fn = kind.partition(":")
        try:
            return getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"task kind '{kind}': cannot import {fn} from {mod} ({e})") from None
    raise ConfigError(f"unknown task kind '{kind}' (registered: {', '.join(sorted([*TASK_KINDS, *BUILTIN_KINDS]))}; "
                      f"or give 'package.module:function')")


@dataclass(frozen=True)
class BenchTask:
    """One cell of the matrix: plain data, so it travels to Dask workers by pickle."""

    kind: str
    sequence: str
    config: str
    seed: int
    sequence_spec: dict = field(default_factory=dict)
    config_spec: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    base_dir: str = "."

    @property
    def task_id(self) -> str:
        raw = f"{self.sequence}__{self.config}__s{self.seed}"
        return re.sub(r"[^A-Za-z0-9_.+-]", "_", raw)

    def path(self, value: str | os.PathLike) -> Path:
        """A path from the matrix, with ``{sequence}``, ``{config}``, ``{seed}`` filled in and relative
        to the matrix file."""
        p = Path(str(value).format(sequence=self.sequence, config=self.config, seed=self.seed))
        return p if p.is_absolute() else Path(self.base_dir) / p

    def merged_options(self) -> dict:
        return {**self.options, **self.sequence_spec.get("options", {}), **self.config_spec.get("options", {})}


@dataclass
class Matrix:
    kind: str
    sequences: dict[str, dict]
    configs: dict[str, dict]
    seeds: list[int]
    options: dict
    name: str
    base_dir: str

    def tasks(self) -> list[BenchTask]:
        return [BenchTask(self.kind, s, c, seed, self.sequences[s], self.configs[c], self.options, self.base_dir)
                for s in self.sequences for c in self.configs for seed in self.seeds]


def _named(value: Any, what: str, path: Path) -> dict[str, dict]:
    if value is None:
        return {"default": {}}
    if isinstance(value, list):
        out = {}
        for v in value:
            if isinstance(v, str):
                out[v] = {}
            elif isinstance(v, dict) and "name" in v:
                out[str(v["name"])] = {k: x for k, x in v.items() if k != "name"}
            else:
                raise ConfigError(f"{path}: '{what}' entries must be names or mappings with a 'name'")
        return out
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if v is not None and not isinstance(v, dict):
                raise ConfigError(f"{path}: {what}.{k} must be a mapping (got {type(v).__name__})")
            out[str(k)] = dict(v or {})
        return out
    raise ConfigError(f"{path}: '{what}' must be a list or a mapping")


def load_matrix(path: str | Path) -> Matrix:
    """Read and check a matrix YAML (unknown top-level keys are rejected)."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError("matrix file not found", file=path) from None
    except yaml.YAMLError as e:
        raise InputError(f"not valid YAML ({e})", file=path) from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a matrix must be a mapping")
    unknown = set(data) - MATRIX_KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)} (allowed: {sorted(MATRIX_KEYS)})")
    kind = data.get("kind")
    if not isinstance(kind, str):
        raise ConfigError(f"{path}: 'kind' (the task kind, e.g. eval or run) is required")
    seeds = data.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = list(range(seeds))
    if not isinstance(seeds, list) or not all(isinstance(s, int) for s in seeds) or not seeds:
        raise ConfigError(f"{path}: 'seeds' must be a positive count or a list of integers")
    options = data.get("options") or {}
    if not isinstance(options, dict):
        raise ConfigError(f"{path}: 'options' must be a mapping")
    sequences = _named(data.get("sequences"), "sequences", path)
    if not data.get("sequences"):
        raise ConfigError(f"{path}: 'sequences' is required")
    return Matrix(kind, sequences, _named(data.get("configs"), "configs", path), list(seeds), options,
                  str(data.get("name") or path.stem), str(path.parent.resolve()))


# -- records ----------------------------------------------------------------------------------------
def record_path(out_dir: str | Path, task: BenchTask) -> Path:
    return Path(out_dir) / "tasks" / f"{task.task_id}.json"


def _write_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=json_default) + "\n")
    os.replace(tmp, path)


def read_record(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_done(out_dir: str | Path, task: BenchTask) -> bool:
    rec = read_record(record_path(out_dir, task))
    return rec is not None and rec.get("status") == "ok"


def execute_task(task: BenchTask, out_dir: str) -> dict:
    """Run one task (on a worker), write its record and return it. Errors become ``failed`` records."""
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"task_id": task.task_id, "kind": task.kind, "sequence": task.sequence,
                           "config": task.config, "seed": task.seed, "host": socket.gethostname(), "pid": os.getpid()}
    try:
        fn = resolve_task_kind(task.kind)
        result = fn(task, Path(out_dir))
        if not isinstance(result, dict):
            raise VioError(f"task kind '{task.kind}' returned {type(result).__name__}, expected a dict")
        rec.update(status="ok", result=result)
    except Exception as e:  # a failed task must not take the batch down
        rec.update(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    rec["elapsed_s"] = time.perf_counter() - t0
    rec["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    rec["task"] = asdict(task)
    _write_atomic(record_path(out_dir, task), rec)
    return rec


# -- built-in task kinds -------------------------------------------------------------------------
FLAT_KEYS = ("ate_trans_rmse_m", "ate_trans_mean_m", "ate_trans_median_m", "ate_trans_max_m", "ate_rot_rmse_deg",
             "rpe_trans_pct", "rpe_rot_deg_per_m", "scale", "scale_error_pct", "nees_pos", "nees_rot", "nees_pose")


@register_task_kind("eval")
def eval_task(task: BenchTask, out_dir: Path) -> dict:
    """Evaluate an existing estimate (``configs.<c>.estimate``, a path template) against the sequence's
    ``reference``; options are keyword arguments of :func:`vio.eval.evaluate`."""
    from vio.eval.evaluate import evaluate

    est = task.config_spec.get("estimate", task.sequence_spec.get("estimate"))
    ref = task.sequence_spec.get("reference")
    if est is None or ref is None:
        raise ConfigError(f"task {task.task_id}: kind 'eval' needs configs.<name>.estimate (a path template) "
                          "and sequences.<name>.reference")
    res = evaluate(task.path(est), task.path(ref), name=task.task_id, **task.merged_options())
    d = res.to_dict()
    out = {k: d[k] for k in FLAT_KEYS}
    out["matched"] = d["counts"]["matched"]
    out["alignment"] = d["alignment"]["method"]
    detail = Path(out_dir) / "eval" / f"{task.task_id}.json"
    _write_atomic(detail, d)
    out["eval_json"] = str(detail)
    return out


# -- running ----------------------------------------------------------------------------------------
@dataclass
class BenchSummary:
    records: list[dict]
    ran: int
    skipped: int
    failed: int
    markdown_path: Path
    csv_path: Path


def _client(scheduler: str | None, workers: int, processes: bool, host: str = "127.0.0.1"):
    """A client of ``scheduler``, or of a new local cluster whose scheduler, workers and dashboard listen on
    ``host`` only (this machine unless another address is given) on free ports."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        log.info("connecting to the Dask scheduler at %s", scheduler)
        return Client(scheduler), None
    h = f"[{host}]" if ":" in host else host
    # thread workers talk in-process (no socket); process workers over TCP on ``host``
    where = {"host": host} if processes else {}
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                           dashboard_address=f"{h}:0", worker_dashboard_address=f"{h}:0", **where)
    client = Client(cluster)
    log.info("local Dask cluster: %d %s on %s, dashboard %s", workers, "processes" if processes else "threads",
             host, dashboard_url(cluster, host))
    return client, cluster


def dashboard_url(cluster: Any, host: str) -> str:
    """The dashboard address that works (Dask names the machine's address for in-process clusters)."""
    h = "127.0.0.1" if host in ("0.0.0.0", "::") else (f"[{host}]" if ":" in host else host)
    return f"http://{h}:{cluster.scheduler.http_server.port}/status"


def run_bench(matrix: Matrix | str | Path, out_dir: str | Path, *, scheduler: str | None = None, workers: int = 2,
              processes: bool = True, rerun_failed: bool = True, progress: Callable[[dict], None] | None = None,
              host: str = "127.0.0.1") -> BenchSummary:
    """Run the matrix's unfinished tasks on Dask (a new LocalCluster listening on ``host``, or ``scheduler``)
    and collect."""
    m = matrix if isinstance(matrix, Matrix) else load_matrix(matrix)
    resolve_task_kind(m.kind)  # fail early on an unknown kind
    out = Path(out_dir).resolve()
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    tasks = m.tasks()
    todo = []
    for t in tasks:
        rec = read_record(record_path(out, t))
        if rec is not None and (rec.get("status") == "ok" or (not rerun_failed and rec.get("status") == "failed")):
            continue
        todo.append(t)
    skipped = len(tasks) - len(todo)
    log.info("%d tasks, %d already done, %d to run", len(tasks), skipped, len(todo))
    failed = 0
    if todo:
        from dask.distributed import as_completed

        if not log.isEnabledFor(logging.DEBUG):  # Dask logs every worker start and stop at INFO
            logging.getLogger("distributed").setLevel(logging.WARNING)

        client, cluster = _client(scheduler, workers, processes, host)
        try:
            futures = {client.submit(execute_task, t, str(out), key=f"vio-bench-{t.task_id}-{time.time_ns()}",
                                     pure=False): t for t in todo}
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    rec = fut.result()
                except Exception as e:  # the worker died: record it here
                    rec = {"task_id": t.task_id, "kind": t.kind, "sequence": t.sequence, "config": t.config,
                           "seed": t.seed, "status": "failed", "error": f"worker lost: {type(e).__name__}: {e}",
                           "task": asdict(t)}
                    _write_atomic(record_path(out, t), rec)
                failed += rec.get("status") != "ok"
                if progress is not None:
                    progress(rec)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    records = [r for r in (read_record(record_path(out, t)) for t in tasks) if r is not None]
    md, cs = write_tables(records, out, m.name)
    return BenchSummary(records, len(todo), skipped, failed, md, cs)


# -- tables ---------------------------------------------------------------------------------------------
def _scalar_keys(records: list[dict]) -> list[str]:
    keys: set[str] = set()
    for r in records:
        for k, v in (r.get("result") or {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) or v is None:
                keys.add(k)
    pref = [k for k in PREFERRED if k in keys]
    return pref + sorted(keys - set(pref))


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def aggregate(records: list[dict]) -> list[dict]:
    """Mean and sample std (ddof 1) over seeds of every numeric figure, per (sequence, config), of the
    ``ok`` records."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        groups.setdefault((r["sequence"], r["config"]), []).append(r)
    keys = _scalar_keys(records)
    rows = []
    for (s, c), rs in groups.items():
        ok = [r for r in rs if r.get("status") == "ok"]
        row: dict[str, Any] = {"sequence": s, "config": c, "runs": len(rs), "ok": len(ok)}
        for k in keys:
            vals = [r["result"][k] for r in ok if isinstance(r["result"].get(k), (int, float))]
            row[k] = (float(np.mean(vals)), float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0) if vals else None
        rows.append(row)
    return rows


def _table_keys(records: list[dict]) -> list[str]:
    """The preferred figures that some record has a value for (all figures when none of them)."""
    keys = _scalar_keys(records)
    has = {k for r in records for k, v in (r.get("result") or {}).items() if v is not None}
    pref = [k for k in PREFERRED if k in keys and k in has]
    return pref or [k for k in keys if k in has]


def markdown_table(records: list[dict], title: str = "Benchmark") -> str:
    """Per (sequence, config) mean ± std, then one row per task (the main figures; the CSV has all)."""
    keys = _table_keys(records)
    lines = [f"## {title}", "", "Mean ± sample std over seeds (ok tasks):", ""]
    head = ["sequence", "config", "ok/runs"] + keys
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in aggregate(records):
        cells = [row["sequence"], row["config"], f"{row['ok']}/{row['runs']}"]
        cells += ["–" if row[k] is None else f"{row[k][0]:.4g} ± {row[k][1]:.2g}" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Per task:", ""]
    head = ["task", "status", "elapsed (s)"] + keys
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(records, key=lambda r: r["task_id"]):
        res = r.get("result") or {}
        cells = [r["task_id"], r.get("status", "?"), _fmt(r.get("elapsed_s"))] + [_fmt(res.get(k)) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in records if r.get("status") != "ok"]
    if failed:
        lines += ["", "Failures:", ""] + [f"- `{r['task_id']}`: {r.get('error', '?')}" for r in failed]
    return "\n".join(lines) + "\n"


def write_tables(records: list[dict], out_dir: str | Path, title: str = "Benchmark") -> tuple[Path, Path]:
    """``summary.md`` and ``summary.csv`` (one row per task) in ``out_dir``."""
    out = Path(out_dir)
    md = out / "summary.md"
    md.write_text(markdown_table(records, title))
    cs = out / "summary.csv"
    keys = _scalar_keys(records)
    with open(cs, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["task_id", "sequence", "config", "seed", "status", "elapsed_s"] + keys + ["error"])
        for r in sorted(records, key=lambda r: r["task_id"]):
            res = r.get("result") or {}
            w.writerow([r["task_id"], r["sequence"], r["config"], r["seed"], r.get("status"), r.get("elapsed_s")]
                       + [res.get(k) for k in keys] + [r.get("error", "")])
    return md, cs


def collect(out_dir: str | Path, title: str = "Benchmark") -> tuple[list[dict], Path, Path]:
    """Tables from whatever records ``OUT/tasks/`` holds (e.g. after an interrupted batch)."""
    recs = [r for r in (read_record(p) for p in sorted((Path(out_dir) / "tasks").glob("*.json"))) if r]
    md, cs = write_tables(recs, out_dir, title)
    return recs, md, cs


__all__ = ["BenchSummary", "BenchTask", "Matrix", "TASK_KINDS", "aggregate", "collect", "execute_task",
           "load_matrix", "markdown_table", "register_task_kind", "resolve_task_kind", "run_bench", "write_tables"]
