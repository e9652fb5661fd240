"""Matplotlib figures of a run: the same views as the rerun recording, as one PNG for reports and the README.

:func:`plot_run` draws, from a run directory (see :mod:`vio.viz.run_dir`):

* top view (x-y) of the estimate with 3-sigma position ellipses and, when given, the reference (the estimate
  aligned into the reference frame);
* position error over time against its 3-sigma bound (with a reference) or the position sigma (without);
* NEES of position and rotation with the 95 % chi-square band (with a reference and covariances);
* tracks per frame (by filter status when feature_status.csv exists);
* per-stage timing per frame in milliseconds.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from vio.trajectory import Trajectory
from vio.viz.rerun_log import STATUS_COLORS
from vio.viz.run_dir import RunData, compare_to_reference, load_run

log = logging.getLogger(__name__)


def _rgb(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return (c[0] / 255, c[1] / 255, c[2] / 255)


def _ellipse_xy(P: np.ndarray, n_sigma: float = 3.0, n: int = 40) -> np.ndarray:
    vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)])
    return (vecs @ (n_sigma * np.sqrt(np.clip(vals, 0, None))[:, None] * circle)).T


def _rel_s(t_ns: np.ndarray, t0: int) -> np.ndarray:
    return (np.asarray(t_ns, dtype=np.int64) - t0) * 1e-9


def plot_run(run_dir: str | Path, reference: str | Path | Trajectory | None = None, out_png: str | Path | None = None,
             *, align: str = "posyaw", title: str | None = None, ellipse_every: int | None = None,
             dpi: int = 110) -> Any:
    """Draw the run's report figure (see the module docstring); save it to ``out_png`` when given.

    Returns the matplotlib ``Figure``. ``reference`` is a trajectory or a file/folder
    :func:`vio.trajectory.read_trajectory` reads; ``align`` as in :func:`vio.viz.run_dir.compare_to_reference`.
    """
    import matplotlib

    if out_png is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from scipy.stats import chi2

    from vio.trajectory import attach_covariances, read_trajectory

    data: RunData = load_run(run_dir)
    est = data.trajectory
    if est is not None and data.covariance is not None:
        est = attach_covariances(est, *data.covariance)
    ref: Trajectory | None
    if reference is None or isinstance(reference, Trajectory):
        ref = reference
    else:
        ref = read_trajectory(reference, duplicates="drop")
    comp = compare_to_reference(est, ref, align) if (est is not None and ref is not None) else None
    if comp is not None:
        est = comp.estimate
    times = data.frame_times()
    t0 = int(times[0]) if times.size else 0

    fig = plt.figure(figsize=(15, 8.5), dpi=dpi)
    gs = fig.add_gridspec(2, 3, width_ratios=[1.25, 1, 1])
    ax_top = fig.add_subplot(gs[:, 0])
    ax_err = fig.add_subplot(gs[0, 1])
    ax_nees = fig.add_subplot(gs[1, 1], sharex=ax_err)
    ax_trk = fig.add_subplot(gs[0, 2], sharex=ax_err)
    ax_tim = fig.add_subplot(gs[1, 2], sharex=ax_err)

    # -- top view ------------------------------------------------------------------------------
    if ref is not None:
        r = ref
        span = est.t_ns if est is not None and len(est) else times
        if len(span):  # the run's span (a sequence's ground truth may cover much more)
            cut = ref.time_slice(int(span[0]) - 10**9, int(span[-1]) + 10**9)
            r = cut if len(cut) >= 2 else ref
        ax_top.plot(r.positions_xyz[:, 0], r.positions_xyz[:, 1], "-", color=_rgb((80, 200, 80)), lw=1.5,
                    label=f"reference ({ref.name or 'reference'})")
    if est is not None and len(est):
        p = est.positions_xyz
        ax_top.plot(p[:, 0], p[:, 1], "-", color=_rgb((220, 60, 60)), lw=1.2,
                    label="estimate" + (f" ({comp.method}-aligned)" if comp is not None else ""))
        ax_top.plot(p[0, 0], p[0, 1], "o", color="k", ms=4, label="start")
        if est.covariances is not None:
            step = ellipse_every or max(1, len(est) // 25)
            first = True
            for i in range(0, len(est), step):
                P = est.covariances[i, :2, :2]
                if np.all(np.isfinite(P)):
                    e = _ellipse_xy(P) + p[i, :2]
                    ax_top.plot(e[:, 0], e[:, 1], "-", color=_rgb((220, 60, 60)), lw=0.6, alpha=0.6,
                                label="3σ position" if first else None)
                    first = False
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set_xlabel("x [m]")
    ax_top.set_ylabel("y [m]")
    ax_top.set_title("top view")
    ax_top.grid(alpha=0.3)
    if ax_top.get_legend_handles_labels()[0]:
        ax_top.legend(loc="best", fontsize=8)
    else:
        ax_top.text(0.5, 0.5, "no poses (the filter did not initialise?)", ha="center", va="center",
                    transform=ax_top.transAxes)

    # -- error / uncertainty -------------------------------------------------------------------
    if comp is not None:
        ts = _rel_s(comp.t_ns, t0)
        ax_err.plot(ts, np.linalg.norm(comp.err_pos, axis=1), color="C3", lw=1.2, label="|position error|")
        if est.covariances is not None:
            P = est.covariances[comp.est_index, :3, :3]
            sig = np.sqrt(np.clip(np.trace(P, axis1=1, axis2=2), 0, None))
            ax_err.plot(ts, 3 * sig, "--", color="C0", lw=1.0, label="3σ (√trace P_pos)")
        ax_err.set_title("position error vs. reference")
    elif est is not None and est.covariances is not None:
        ts = _rel_s(est.t_ns, t0)
        sig = np.sqrt(np.clip(np.diagonal(est.covariances[:, :3, :3], axis1=1, axis2=2), 0, None))
        for k, name in enumerate("xyz"):
            ax_err.plot(ts, sig[:, k], lw=1.0, label=f"σ{name}")
        ax_err.set_title("position uncertainty (no reference)")
    else:
        why = ("no poses in trajectory.txt" if est is None else
               "no reference and no covariance.csv" if ref is None else "estimate and reference do not overlap")
        ax_err.text(0.5, 0.5, why, ha="center", va="center", transform=ax_err.transAxes)
        ax_err.set_title("position error")
    ax_err.set_ylabel("m")
    ax_err.grid(alpha=0.3)
    if ax_err.get_legend_handles_labels()[0]:
        ax_err.legend(fontsize=8)

    # -- NEES ------------------------------------------------------------------------------------
    if comp is not None and comp.nees_pos is not None and np.isfinite(comp.nees_pos).any():
        ts = _rel_s(comp.t_ns, t0)
        for vals, name, col in ((comp.nees_pos, "position", "C1"), (comp.nees_rot, "rotation", "C4")):
            ax_nees.semilogy(ts, vals, lw=1.0, color=col, label=f"{name} (mean {np.nanmean(vals):.1f})")
        lo, hi = chi2.ppf([0.025, 0.975], 3)
        ax_nees.axhspan(lo, hi, color="0.85", zorder=0, label="95 % χ²(3)")
        ax_nees.axhline(3.0, color="0.4", lw=0.8, ls=":")
        ax_nees.set_title("NEES (3 dof each)")
        ax_nees.legend(fontsize=8)
    else:
        ax_nees.text(0.5, 0.5, "NEES needs a reference and covariance.csv", ha="center", va="center",
                     transform=ax_nees.transAxes)
        ax_nees.set_title("NEES")
    ax_nees.set_xlabel("time [s]")
    ax_nees.grid(alpha=0.3)

    # -- tracks per frame ------------------------------------------------------------------------
    drew = False
    if data.feature_status:
        st_t = np.array(sorted(data.feature_status), dtype=np.int64)
        names = [s for s in STATUS_COLORS if any(s in d.values() for d in data.feature_status.values())]
        counts = np.array([[sum(1 for v in data.feature_status[int(t)].values() if v == s) for s in names]
                           for t in st_t]).reshape(len(st_t), len(names))
        ax_trk.stackplot(_rel_s(st_t, t0), counts.T, labels=names, colors=[_rgb(STATUS_COLORS[s][1]) for s in names],
                         alpha=0.85)
        drew = True
    total_t, total = None, None
    if data.tracks:
        total_t = np.array(sorted(data.tracks), dtype=np.int64)
        total = np.array([len(np.unique(np.concatenate([ids for ids, _ in data.tracks[int(t)].values()])))
                          for t in total_t])
    elif data.timing is not None and "num_tracks" in data.timing:
        total_t, total = data.timing["t_ns"], data.timing["num_tracks"]
    if total is not None:
        ax_trk.plot(_rel_s(total_t, t0), total, color="k", lw=1.2, label="tracked features")
        drew = True
    if not drew:
        ax_trk.text(0.5, 0.5, "no tracks.csv / timing.csv", ha="center", va="center", transform=ax_trk.transAxes)
    else:
        ax_trk.legend(fontsize=7, ncol=2, loc="lower right", framealpha=0.9)
    ax_trk.set_title("tracks per frame" + (" (by filter status)" if data.feature_status else ""))
    ax_trk.grid(alpha=0.3)

    # -- timing ------------------------------------------------------------------------------------
    if data.timing is not None:
        tt = _rel_s(data.timing["t_ns"], t0)
        for c in [c for c in data.timing if c.endswith("_s")]:
            v = 1e3 * data.timing[c]
            lbl = f"{c[:-2]} (median {np.median(v):.1f} ms)"
            ax_tim.plot(tt, v, lw=1.0 if c != "total_s" else 1.6, color="k" if c == "total_s" else None, label=lbl)
        ax_tim.legend(fontsize=7)
    else:
        ax_tim.text(0.5, 0.5, "no timing.csv", ha="center", va="center", transform=ax_tim.transAxes)
    ax_tim.set_title("per-stage time per frame")
    ax_tim.set_ylabel("ms")
    ax_tim.set_xlabel("time [s]")
    ax_tim.grid(alpha=0.3)

    fig.suptitle(title or f"vio run: {Path(run_dir).name}", fontsize=12)
    fig.tight_layout()
    if out_png is not None:
        out_png = Path(out_png)
        out_png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out_png, dpi=dpi)
        plt.close(fig)
        log.info("wrote %s", out_png)
    return fig
