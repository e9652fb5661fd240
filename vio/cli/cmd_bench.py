"""``vio bench``: a matrix of sequences x configs x seeds on Dask, collected into one table."""

from __future__ import annotations

import argparse

from vio.cli.common import LOOPBACK, bind_address, positive_int, warn_if_exposed

COMMAND = "bench"
HELP = "run a matrix of sequences x configs x seeds on Dask (local cluster or --scheduler) and tabulate"
DESCRIPTION = """Run the tasks of MATRIX.yaml (see docs/evaluation.md) on a Dask local cluster (processes) or an
existing scheduler. Each task writes OUT/tasks/<id>.json; a rerun skips finished tasks. The table lands in
OUT/summary.md and OUT/summary.csv. With --scheduler, OUT must be on a file system the workers share.
The local cluster (scheduler, workers, dashboard) listens on 127.0.0.1 only unless --dask-host says otherwise."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("matrix", metavar="MATRIX.yaml")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="an existing Dask scheduler")
    p.add_argument("--workers", type=positive_int, default=2, metavar="N", help="local cluster workers (default 2)")
    p.add_argument("--threads", action="store_true", help="local workers as threads instead of processes")
    p.add_argument("--dask-host", type=bind_address, default=None, metavar="ADDR",
                   help="local cluster: listen on ADDR instead of 127.0.0.1 (0.0.0.0: every interface), e.g. to "
                        "add workers from other machines; anyone on that network can then connect to it")
    p.add_argument("--out", metavar="DIR", help="output directory (default: bench-<matrix name> beside it)")
    p.add_argument("--skip-failed", action="store_true", help="do not retry tasks whose record says failed")
    p.add_argument("--collect", action="store_true", help="only rebuild the tables from OUT/tasks/")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from vio.errors import ConfigError
    from vio.eval.batch import collect, load_matrix, run_bench

    if args.dask_host is not None and args.scheduler:
        raise ConfigError("--dask-host is for the local cluster vio starts; with --scheduler it starts none")
    host = args.dask_host or LOOPBACK
    if not args.scheduler and not args.collect:
        warn_if_exposed(host, "--dask-host: the local Dask scheduler, workers and dashboard (they run any task "
                              "sent to them)")
    m = load_matrix(args.matrix)
    out = Path(args.out) if args.out else Path(args.matrix).resolve().parent / f"bench-{m.name}"
    if args.collect:
        recs, md, cs = collect(out, m.name)
        print(md.read_text())
        return 0 if all(r.get("status") == "ok" for r in recs) else 1

    def progress(rec: dict) -> None:
        status = rec.get("status")
        extra = rec.get("error", "") if status != "ok" else f"{rec.get('elapsed_s', 0):.2f} s"
        print(f"[{status}] {rec['task_id']} {extra}", flush=True)

    s = run_bench(m, out, scheduler=args.scheduler, workers=args.workers, processes=not args.threads,
                  rerun_failed=not args.skip_failed, progress=progress, host=host)
    print(s.markdown_path.read_text())
    print(f"{s.ran} ran, {s.skipped} skipped (done), {s.failed} failed; tables: {s.markdown_path}, {s.csv_path}")
    return 0 if all(r.get("status") == "ok" for r in s.records) else 1
