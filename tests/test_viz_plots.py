"""Matplotlib run report: panels present, estimate aligned onto the reference, PNG written."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from test_viz_rerun import write_run_dir  # noqa: E402

from vio.viz.plots import plot_run  # noqa: E402


def _line(ax, label_start: str):
    for ln in ax.get_lines():
        if ln.get_label().startswith(label_start):
            return np.c_[ln.get_xdata(), ln.get_ydata()]
    raise AssertionError(f"no line '{label_start}' in {[ln.get_label() for ln in ax.get_lines()]}")


def test_plot_run_with_reference(tmp_path: Path) -> None:
    ref_path, ref = write_run_dir(tmp_path / "run")
    out = tmp_path / "fig" / "run.png"
    fig = plot_run(tmp_path / "run", reference=ref_path, align="se3")
    axes = fig.axes
    assert [a.get_title() for a in axes] == ["top view", "position error vs. reference", "NEES (3 dof each)",
                                             "tracks per frame (by filter status)", "per-stage time per frame"]
    est_xy = _line(axes[0], "estimate (se3-aligned)")
    np.testing.assert_allclose(est_xy, ref.positions_xyz[:, :2], atol=1e-6)
    err = _line(axes[1], "|position error|")
    assert np.max(err[:, 1]) < 1e-6
    trk = _line(axes[3], "tracked features")
    assert trk[:, 1].tolist() == [5] * 12
    timing = _line(axes[4], "total")
    np.testing.assert_allclose(timing[:, 1], 16.0)
    plot_run(tmp_path / "run", reference=ref_path, out_png=out)
    assert out.stat().st_size > 20_000


def test_plot_run_without_reference_shows_sigma(tmp_path: Path) -> None:
    write_run_dir(tmp_path / "run")
    fig = plot_run(tmp_path / "run")
    assert fig.axes[1].get_title() == "position uncertainty (no reference)"
    sx = _line(fig.axes[1], "σx")
    np.testing.assert_allclose(sx[:, 1], 0.1)  # covariance.csv holds 1e-2 * I
    assert "needs a reference" in fig.axes[2].texts[0].get_text()


def test_plot_run_missing_files(tmp_path: Path) -> None:
    from vio.errors import InputError

    write_run_dir(tmp_path / "run", n=3)
    for name in ("tracks.csv", "feature_status.csv", "covariance.csv"):
        (tmp_path / "run" / name).unlink()
    fig = plot_run(tmp_path / "run")
    assert "no reference and no covariance" in fig.axes[1].texts[0].get_text()
    assert fig.axes[3].get_title() == "tracks per frame"
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        plot_run(tmp_path / "empty")
