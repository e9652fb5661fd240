"""Speed of the whole process: ``vio run`` on a stereo render, the same mono, and external tracks (mono).

    .venv/bin/python benchmarks/speed_bench.py [--work out/speed_bench] [--duration 40] [--runs 3]
                                               [--cores 1,2] [--cases stereo,mono,tracks] [--compare ROOT]

Makes the sequences it needs under ``--work`` once (reused while ``--duration`` stays the same):

* ``stereo``: ``vio simulate --trajectory ../shared/data/groundtruth/euroc_mav/V1_02_medium.txt --start 0
  --duration D --max-features 200`` (rendered 752x480 stereo at 20 Hz), run as it is (``vio run``);
* ``mono``: the same render, ``vio run --mono``;
* ``tracks``: the same trajectory ``--features-only --max-features 200 --mono``, run on its track file
  (``vio run --tracks tracks.csv``: the back end alone behind an external front end).

Each case runs ``--runs`` times on one core (``taskset -c 0``) and on two (``taskset -c 0,1``), cases and runs
alternated; the run with the median wall time is reported. Per run: the wall time of the whole process (start
to exit) and the real-time factor it gives (sequence duration / process wall time), the loop's real-time
factor (``summary.json``), the time outside the loop (start-up: imports, reading the sequence and the track
file; the end: closing the run directory, exit), the CPU time of the process (user + system, all threads), its
peak memory (``os.wait4``), the other processes' load meanwhile (cores kept busy by anything else, from
``/proc/stat``: a figure well above 0 means that the wall times were disturbed), and from ``timing.csv`` the
median and 95th percentile of the ms per frame of each stage (tracking, propagation, update, total). Then the
start-up of ``vio --help``.

``--compare ROOT`` runs the same with another checkout of vio (``PYTHONPATH=ROOT``), alternated with this one,
and prints both tables: on a shared machine only such interleaved figures compare two versions.

The byte-code cache is on for the runs (``PYTHONPYCACHEPREFIX`` under ``--work``, whatever
``PYTHONDONTWRITEBYTECODE`` says), as it is for an installed package: without it every start compiles vio's
modules again (about 1 s of CPU). The load average of the machine is printed with the tables: wall-clock
figures are only meaningful on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRAJECTORY = ROOT.parent / "shared" / "data" / "groundtruth" / "euroc_mav" / "V1_02_medium.txt"
STAGES = ("tracking", "propagation", "update", "total")
#: Targets (issue "speed"): whole-process real-time factor per case and number of cores.
TARGETS = {("stereo", 1): 3.0, ("stereo", 2): 5.0, ("mono", 1): 5.0, ("tracks", 1): 10.0, ("tracks", 2): 10.0}


@dataclass
class Run:
    wall_s: float
    cpu_s: float
    peak_mb: float
    others: float                   # other processes' load during the run [cores]
    summary: dict
    ms: dict[str, tuple[float, float]] = field(default_factory=dict)   # stage -> (median, p95)

    @property
    def rtf(self) -> float:
        return self.summary["duration_s"] / self.wall_s

    @property
    def outside_s(self) -> float:
        return self.wall_s - self.summary["wall_time_s"]


def _env(root: Path, work: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(root)
    env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    return env


def _busy_s() -> float:
    """CPU seconds the whole machine has been busy (all cores, all processes; ``/proc/stat``), or nan."""
    try:
        with open("/proc/stat") as fh:
            f = fh.readline().split()[1:]
    except OSError:
        return float("nan")
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in f[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _vio(root: Path, work: Path, args: list[str], cores: str | None = None, quiet: bool = True
         ) -> tuple[float, float, float, int, float]:
    """Run ``python -m vio ARGS`` (pinned to ``cores``): wall [s], CPU [s], peak memory [MB], exit code, and the
    other processes' load meanwhile (cores busy with something else, on average)."""
    cmd = [sys.executable, "-m", "vio", *args]
    if cores is not None:
        cmd = ["taskset", "-c", cores, *cmd]
    out = subprocess.DEVNULL if quiet else None
    busy0, t0 = _busy_s(), time.perf_counter()
    # cwd: ``python -m`` puts the working directory first on the path, before PYTHONPATH
    proc = subprocess.Popen(cmd, env=_env(root, work), stdout=out, stderr=out, cwd=root)
    _, status, ru = os.wait4(proc.pid, 0)
    wall, busy = time.perf_counter() - t0, _busy_s() - busy0
    proc.returncode = os.waitstatus_to_exitcode(status)
    cpu = ru.ru_utime + ru.ru_stime
    return wall, cpu, ru.ru_maxrss / 1024.0, proc.returncode, max(busy - cpu, 0.0) / wall


def make_sequences(work: Path, duration: float) -> dict[str, Path]:
    """The render and the features-only simulation under ``work`` (made once per duration)."""
    if not TRAJECTORY.is_file():
        sys.exit(f"the ground truth {TRAJECTORY} is missing (../shared/data)")
    common = ["--trajectory", str(TRAJECTORY), "--start", "0", "--duration", f"{duration:g}", "--max-features", "200",
              "--no-progress"]
    made = {}
    for name, extra in (("render", []), ("features", ["--features-only", "--mono"])):
        out = work / f"{name}_{duration:g}s"
        marker = out / "speed_bench.json"
        args = ["simulate", *common, *extra, "--out", str(out)]
        if not (marker.is_file() and json.loads(marker.read_text()) == args):
            print(f"making {out} ...", file=sys.stderr)
            wall, _, _, rc, _ = _vio(ROOT, work, [*args, "--force"], quiet=False)
            if rc != 0:
                sys.exit(f"vio simulate failed ({rc})")
            marker.write_text(json.dumps(args))
            print(f"  {wall:.0f} s", file=sys.stderr)
        made[name] = out
    return made


def case_args(case: str, seqs: dict[str, Path], out: Path) -> list[str]:
    base = ["run", "--out", str(out), "--force", "--no-progress"]
    if case == "stereo":
        return [*base, str(seqs["render"]), "--stereo"]
    if case == "mono":
        return [*base, str(seqs["render"]), "--mono"]
    feat = seqs["features"]
    return [*base, str(feat), "--tracks", str(feat / "tracks.csv")]


def read_run(out: Path, wall: float, cpu: float, peak: float, others: float) -> Run:
    summary = json.loads((out / "summary.json").read_text())
    t = np.genfromtxt(out / "timing.csv", delimiter=",", names=True)
    t = np.atleast_1d(t)
    ms = {s: (float(np.median(t[f"{s}_s"])) * 1e3, float(np.percentile(t[f"{s}_s"], 95)) * 1e3) for s in STAGES}
    return Run(wall, cpu, peak, others, summary, ms)


def measure(roots: dict[str, Path], work: Path, cases: list[str], cores: list[int], runs: int,
            seqs: dict[str, Path]) -> dict[tuple[str, str, int], list[Run]]:
    """Every (checkout, case, cores) ``runs`` times, alternated."""
    res: dict[tuple[str, str, int], list[Run]] = {}
    for r in range(runs):
        for case in cases:
            for n in cores:
                for label, root in roots.items():
                    out = work / "runs" / f"{label}_{case}_{n}"
                    pin = ",".join(map(str, range(n)))
                    wall, cpu, peak, rc, others = _vio(root, work, case_args(case, seqs, out), cores=pin)
                    if rc != 0:
                        sys.exit(f"{label}: vio run ({case}, {n} cores) failed with exit code {rc}: "
                                 f"{' '.join(case_args(case, seqs, out))}")
                    run = read_run(out, wall, cpu, peak, others)
                    res.setdefault((label, case, n), []).append(run)
                    print(f"  run {r + 1}/{runs} {label} {case} {n} core(s): {wall:.2f} s, {run.rtf:.2f}x, "
                          f"others' load {others:.2f}", file=sys.stderr)
    return res


def help_time(root: Path, work: Path, n: int = 5) -> float:
    return float(np.median([_vio(root, work, ["--help"])[0] for _ in range(n)]))


def table(label: str, res: dict[tuple[str, str, int], list[Run]], cases: list[str], cores: list[int]) -> str:
    head = ("| case | cores | frames | process wall s | real time (process) | target | real time (loop) "
            "| outside loop s | " + " | ".join(f"{s} ms med / p95" for s in STAGES)
            + " | p95 / median | CPU s | peak MB | others' load |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for case in cases:
        for n in cores:
            runs = res[(label, case, n)]
            r = sorted(runs, key=lambda x: x.wall_s)[len(runs) // 2]
            target = TARGETS.get((case, n))
            stages = " | ".join(f"{r.ms[s][0]:.2f} / {r.ms[s][1]:.2f}" for s in STAGES)
            ratio = r.ms["total"][1] / r.ms["total"][0] if r.ms["total"][0] > 0 else float("nan")
            lines.append(f"| {case} | {n} | {r.summary['frames']} | {r.wall_s:.2f} | {r.rtf:.2f}x | "
                         f"{f'>= {target:g}x' if target else ''} | {r.summary['real_time_factor']:.2f}x | "
                         f"{r.outside_s:.2f} | {stages} | {ratio:.2f} | {r.cpu_s:.2f} | {r.peak_mb:.0f} | "
                         f"{r.others:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "speed_bench", help="sequences and runs")
    ap.add_argument("--duration", type=float, default=40.0, help="seconds of the simulated sequences")
    ap.add_argument("--runs", type=int, default=3, help="runs of each case (the median run is reported)")
    ap.add_argument("--cores", default="1,2", help="comma-separated numbers of cores (taskset -c 0[,1])")
    ap.add_argument("--cases", default="stereo,mono,tracks", help="comma-separated: stereo, mono, tracks")
    ap.add_argument("--compare", type=Path, default=None, help="another checkout of vio, run alternately")
    args = ap.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    if any(c not in ("stereo", "mono", "tracks") for c in cases):
        sys.exit(f"--cases: stereo, mono or tracks, not {args.cases}")
    avail = len(os.sched_getaffinity(0))
    cores = [int(c) for c in args.cores.split(",") if c]
    if any(n < 1 or n > avail for n in cores):
        sys.exit(f"--cores: 1 .. {avail} on this machine")
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    seqs = make_sequences(work, args.duration)
    roots = {"this": ROOT}
    if args.compare is not None:
        roots["compare"] = args.compare.resolve()
    load0 = os.getloadavg()
    res = measure(roots, work, cases, cores, args.runs, seqs)
    helps = {label: help_time(root, work) for label, root in roots.items()}
    load1 = os.getloadavg()
    print(f"## vio run, whole process ({args.duration:g} s sequences, 20 Hz, 752x480, 200 features; median of "
          f"{args.runs} runs)\n")
    print(f"Load average before / after: {load0[0]:.2f} / {load1[0]:.2f} on {os.cpu_count()} cores.\n")
    for label, root in roots.items():
        print(f"### {label}: {root}\n")
        print(table(label, res, cases, cores))
        print(f"\n`vio --help`: {helps[label]:.2f} s (median of 5).\n")
    shutil.rmtree(work / "runs", ignore_errors=True)


if __name__ == "__main__":
    main()
