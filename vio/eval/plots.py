"""PNG plots of evaluation results (matplotlib, Agg backend): top view, error over time, RPE box
plot and, when the estimate has covariances, NEES over time. Each function takes one result or a
list of them (``--compare``) and returns the path it wrote."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vio.eval.evaluate import EvalResult


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _as_list(results: EvalResult | Sequence[EvalResult]) -> list[EvalResult]:
    return [results] if isinstance(results, EvalResult) else list(results)


def plot_top_view(results: EvalResult | Sequence[EvalResult], path: str | Path) -> Path:
    """x-y of the whole reference and of each aligned estimate."""
    plt = _plt()
    rs = _as_list(results)
    fig, ax = plt.subplots(figsize=(7, 6))
    ref = rs[0].ref_full
    ax.plot(ref.positions_xyz[:, 0], ref.positions_xyz[:, 1], "k--", lw=1.2, label=f"reference ({ref.name})")
    for r in rs:
        p = r.est_aligned.positions_xyz
        ax.plot(p[:, 0], p[:, 1], lw=1.0, label=f"{r.name} ({r.alignment.method}, ATE {r.ate_trans_rmse_m:.3f} m)")
        ax.plot(p[:1, 0], p[:1, 1], "o", ms=4, color=ax.lines[-1].get_color())
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("top view (estimate aligned to the reference)")
    return _save(fig, plt, path)


def plot_error_over_time(results: EvalResult | Sequence[EvalResult], path: str | Path) -> Path:
    """ATE translation (m) and rotation (deg) per pose over time."""
    plt = _plt()
    rs = _as_list(results)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for r in rs:
        t = r.t_rel_s
        a1.plot(t, r.trans_err_m, lw=0.9, label=r.name)
        a2.plot(t, r.rot_err_deg, lw=0.9, label=r.name)
    a1.set_ylabel("ATE translation [m]")
    a2.set_ylabel("ATE rotation [deg]")
    a2.set_xlabel("time since first matched pose [s]")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title("absolute error over time")
    return _save(fig, plt, path)


def plot_rpe_box(results: EvalResult | Sequence[EvalResult], path: str | Path, kind: str = "distance") -> Path:
    """Box plot of the RPE translation (%) per segment (``kind`` distance) or in metres (time/frames),
    runs side by side within each segment."""
    plt = _plt()
    rs = _as_list(results)
    labels = [s.label for s in rs[0].rpe if s.kind == kind]
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(labels) * len(rs)), 4.5))
    width = 0.8 / len(rs)
    handles = []
    for k, r in enumerate(rs):
        sets = [s for s in r.rpe if s.kind == kind]
        data = [(s.trans_pct if kind == "distance" else s.trans_m) for s in sets]
        data = [d if d.size else np.array([np.nan]) for d in data]
        pos = np.arange(len(data)) + (k - (len(rs) - 1) / 2) * width
        bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=False,
                        manage_ticks=False, medianprops={"color": "k"})
        color = f"C{k}"
        for b in bp["boxes"]:
            b.set_facecolor(color)
            b.set_alpha(0.6)
        handles.append(bp["boxes"][0] if bp["boxes"] else None)
    ax.set_xticks(np.arange(len(labels)))
    ax.set_xticklabels(labels)
    ax.set_xlabel({"distance": "segment length", "time": "time delta", "frames": "frame delta"}[kind])
    ax.set_ylabel("RPE translation [%]" if kind == "distance" else "RPE translation [m]")
    ax.grid(True, axis="y", alpha=0.3)
    if len(rs) > 1:
        ax.legend([h for h in handles if h is not None], [r.name for r, h in zip(rs, handles) if h is not None],
                  fontsize=8)
    ax.set_title(f"relative pose error by {kind}")
    return _save(fig, plt, path)


def plot_nees(results: EvalResult | Sequence[EvalResult], path: str | Path) -> Path | None:
    """Per-frame position and orientation NEES with their expected value 3 (log scale)."""
    rs = [r for r in _as_list(results) if r.nees is not None]
    if not rs:
        return None
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for r in rs:
        t = r.t_rel_s
        a1.semilogy(t, r.nees.pos, lw=0.8, label=f"{r.name} (mean {r.nees.to_dict()['pos']['mean']:.2f})")
        a2.semilogy(t, r.nees.rot, lw=0.8, label=f"{r.name} (mean {r.nees.to_dict()['rot']['mean']:.2f})")
    for a, name in ((a1, "position"), (a2, "orientation")):
        a.axhline(3.0, color="k", ls="--", lw=1)
        a.set_ylabel(f"NEES {name}")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    a2.set_xlabel("time since first matched pose [s]")
    a1.set_title("NEES (expected 3 per block)")
    return _save(fig, plt, path)


def _save(fig, plt, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(results: EvalResult | Sequence[EvalResult], out_dir: str | Path, prefix: str = "") -> list[Path]:
    """All plots into ``out_dir``: ``top_view.png``, ``error_over_time.png``, ``rpe_box.png``
    (and ``nees.png`` with covariances); returns the paths."""
    out = Path(out_dir)
    rs = _as_list(results)
    paths = [plot_top_view(rs, out / f"{prefix}top_view.png"),
             plot_error_over_time(rs, out / f"{prefix}error_over_time.png")]
    kind = next((k for k in ("distance", "time", "frames") if any(s.kind == k for s in rs[0].rpe)), None)
    if kind is not None:
        paths.append(plot_rpe_box(rs, out / f"{prefix}rpe_box.png", kind))
    p = plot_nees(rs, out / f"{prefix}nees.png")
    if p is not None:
        paths.append(p)
    return paths


__all__ = ["plot_error_over_time", "plot_nees", "plot_rpe_box", "plot_top_view", "write_plots"]
