"""Markdown tables of evaluation results: one run in detail, several runs side by side."""

from __future__ import annotations

from collections.abc import Sequence

from vio.eval.evaluate import EvalResult


def _f(x: float | None, fmt: str = ".4f") -> str:
    if x is None or x != x:  # None or NaN
        return "–"
    return format(x, fmt)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _nees_cell(res: EvalResult, which: str) -> str:
    if res.nees is None:
        return "–"
    d = res.nees.to_dict()[which]
    if d["mean"] is None:
        return "–"
    b = d["bounds95"]
    return f"{d['mean']:.2f} [{b[0]:.2f}, {b[1]:.2f}]"


def alignment_line(res: EvalResult) -> str:
    a = res.alignment
    if a.method == "none":
        return "none"
    s = f"{a.method} on {a.frames} poses (yaw {a.yaw_deg:.2f}°"
    if a.method == "sim3":
        s += f", scale {a.scale:.5f}"
    return s + ")"


def markdown_single(res: EvalResult) -> str:
    """Summary, RPE and NEES tables for one result."""
    d = res.to_dict()
    lines = [f"## Evaluation of `{res.name}`", "",
             f"- estimate: `{res.estimate_source}`; reference: `{res.reference_source}`",
             f"- association: {d['association']['method']} within {d['association_max_dt_s'] * 1e3:g} ms: "
             f"{d['counts']['matched']} of {d['counts']['estimate_poses']} estimate poses matched",
             f"- alignment: {alignment_line(res)}",
             f"- reference path {d['path_length_m']:.2f} m over {d['duration_s']:.1f} s"]
    lines += [f"- note: {n}" for n in res.notes]
    at, ar = res.ate_trans, res.ate_rot
    rows = [["ATE translation (m)", _f(at["rmse"]), _f(at["mean"]), _f(at["median"]), _f(at["std"]), _f(at["max"])],
            ["ATE rotation (deg)", _f(ar["rmse"], ".3f"), _f(ar["mean"], ".3f"), _f(ar["median"], ".3f"),
             _f(ar["std"], ".3f"), _f(ar["max"], ".3f")]]
    lines += ["", _table(["metric", "RMSE", "mean", "median", "std", "max"], rows), ""]
    extra = [["RPE translation, mean over distance segments (%)", _f(d["rpe_trans_pct"], ".3f")],
             ["RPE rotation, mean over distance segments (deg/m)", _f(d["rpe_rot_deg_per_m"], ".5f")]]
    if res.scale_error_pct is not None:
        extra.append(["scale error (estimate vs reference, %)", _f(res.scale_error_pct, ".3f")])
    if res.nees is not None:
        extra += [["NEES position (dof 3) [95 % bounds]", _nees_cell(res, "pos")],
                  ["NEES orientation (dof 3) [95 % bounds]", _nees_cell(res, "rot")],
                  ["NEES pose (dof 6) [95 % bounds]", _nees_cell(res, "pose")],
                  ["frames with covariance", str(res.nees.frames)]]
    lines += [_table(["summary", "value"], extra), ""]
    if res.rpe:
        rows = []
        for s in res.rpe:
            sd = s.to_dict()
            rows.append([s.kind, s.label, str(sd["pairs"]), _f(sd["trans_m"]["rmse"]),
                         _f(sd["trans_pct"]["mean"], ".3f"), _f(sd["rot_deg"]["rmse"], ".3f"),
                         _f(sd["rot_deg_per_m"]["mean"], ".5f"),
                         _f(sd["yaw_deg"]["rmse"], ".3f")])
        lines += [_table(["RPE", "delta", "pairs", "trans RMSE (m)", "trans mean (%)", "rot RMSE (deg)",
                          "rot mean (deg/m)", "yaw RMSE (deg)"], rows), ""]
    return "\n".join(lines)


COMPARE_HEADER = ["run", "matched", "alignment", "ATE RMSE (m)", "ATE mean (m)", "ATE max (m)", "ATE rot RMSE (deg)",
                  "RPE trans (%)", "RPE rot (deg/m)", "scale err (%)", "NEES pos", "NEES rot"]


def compare_rows(results: Sequence[EvalResult]) -> list[list[str]]:
    rows = []
    for r in results:
        d = r.to_dict()
        rows.append([r.name, f"{d['counts']['matched']}/{d['counts']['estimate_poses']}", alignment_line(r),
                     _f(d["ate_trans_rmse_m"]), _f(d["ate_trans_mean_m"]), _f(d["ate_trans_max_m"]),
                     _f(d["ate_rot_rmse_deg"], ".3f"), _f(d["rpe_trans_pct"], ".3f"), _f(d["rpe_rot_deg_per_m"], ".5f"),
                     _f(d["scale_error_pct"], ".3f"), _f(d["nees_pos"], ".2f"), _f(d["nees_rot"], ".2f")])
    return rows


def markdown_compare(results: Sequence[EvalResult], title: str = "Comparison") -> str:
    """One row per run."""
    lines = [f"## {title}", ""]
    if results:
        lines.append(f"reference: `{results[0].reference_source}`")
        lines.append("")
    lines.append(_table(COMPARE_HEADER, compare_rows(results)))
    notes = [f"- {r.name}: {n}" for r in results for n in r.notes]
    if notes:
        lines += [""] + notes
    return "\n".join(lines) + "\n"


def markdown(results: EvalResult | Sequence[EvalResult]) -> str:
    if isinstance(results, EvalResult):
        return markdown_single(results)
    if len(results) == 1:
        return markdown_single(results[0])
    return markdown_compare(results)


__all__ = ["COMPARE_HEADER", "compare_rows", "markdown", "markdown_compare", "markdown_single"]
