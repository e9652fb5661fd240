"""``evaluate(estimate, reference, ...)``: association, alignment and all metrics in one call.

The result (:class:`EvalResult`) keeps the arrays for plots and gives a JSON dictionary with stable
keys (:meth:`EvalResult.to_dict`, schema ``vio.eval/1``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.eval.align import METHODS, Alignment, fit_alignment, truth_in_gauge
from vio.eval.associate import Association, associate
from vio.eval.metrics import Nees, RpeSet, ate_errors, error_stats, nees, rpe
from vio.trajectory import Trajectory, read_trajectory, resolve_trajectory_path

log = logging.getLogger(__name__)

SCHEMA = "vio.eval/1"
DEFAULT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
ALIGN_CHOICES = ("auto",) + METHODS


def load_reference(path: str | Path, duplicates: str = "keep") -> tuple[Trajectory, bool | None]:
    """Read a reference trajectory; the second value is ``report.json``'s ``metric_scale`` when the
    trajectory lies in a ``vio reference`` directory (None when there is no such report)."""
    path = Path(path)
    traj = read_trajectory(path, duplicates=duplicates)
    resolved = resolve_trajectory_path(path)
    report = resolved.parent / "report.json"
    metric = None
    if report.is_file():
        try:
            data = json.loads(report.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"cannot read the reference report ({e})", file=report) from None
        if isinstance(data, dict) and "metric_scale" in data:
            if not isinstance(data["metric_scale"], bool):
                raise InputError("expected true or false", file=report, field="metric_scale")
            metric = data["metric_scale"]
    return traj, metric


def load_estimate(path: str | Path, duplicates: str = "keep") -> Trajectory:
    """Read an estimate (a file or a run directory with ``trajectory.txt`` and ``covariance.csv``)."""
    return read_trajectory(path, duplicates=duplicates)


@dataclass
class EvalResult:
    """Everything one evaluation produced; :meth:`to_dict` is the stable JSON form."""

    name: str
    estimate_source: str
    reference_source: str
    alignment: Alignment
    association: Association
    est_aligned: Trajectory  # associated estimate poses, in the reference frame
    ref_matched: Trajectory  # reference poses at the same times
    ref_full: Trajectory  # the whole reference (for the top view)
    trans_err_m: NDArray[np.float64]
    rot_err_deg: NDArray[np.float64]
    rpe: list[RpeSet]
    nees: Nees | None
    estimate_poses: int
    reference_poses: int
    metric_reference: bool | None = None
    notes: list[str] = field(default_factory=list)
    nees_gauge: str = "first_pose"  # or "alignment", "none" (see evaluate)

    # -- summary numbers ---------------------------------------------------------------------------
    @property
    def ate_trans(self) -> dict[str, float]:
        return error_stats(self.trans_err_m)

    @property
    def ate_rot(self) -> dict[str, float]:
        return error_stats(self.rot_err_deg)

    @property
    def ate_trans_rmse_m(self) -> float:
        return self.ate_trans["rmse"]

    @property
    def ate_rot_rmse_deg(self) -> float:
        return self.ate_rot["rmse"]

    @property
    def scale_error_pct(self) -> float | None:
        """For scale-estimating alignments: how much larger the estimate is than the reference (%)."""
        if self.alignment.method != "sim3":
            return None
        return 100.0 * (1.0 / self.alignment.scale - 1.0)

    def rpe_mean(self, kind: str, metric: str) -> float | None:
        """Mean of ``metric`` (``trans_pct``, ``rot_deg_per_m``, ...) over all pairs of all sets of
        ``kind`` (the KITTI average for ``distance``)."""
        vals = [getattr(s, metric) for s in self.rpe if s.kind == kind]
        vals = [v for v in vals if v.size]
        return float(np.concatenate(vals).mean()) if vals else None

    @property
    def t_rel_s(self) -> NDArray[np.float64]:
        t = self.est_aligned.t_ns
        return (t - t[0]).astype(float) * 1e-9 if t.size else np.zeros(0)

    def to_dict(self) -> dict:
        at, ar = self.ate_trans, self.ate_rot
        d: dict = {"schema": SCHEMA, "name": self.name, "estimate": self.estimate_source,
                   "reference": self.reference_source}
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            d[f"ate_trans_{k}_m"] = at[k]
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            d[f"ate_rot_{k}_deg"] = ar[k]
        d["scale"] = float(self.alignment.scale)
        d["scale_error_pct"] = self.scale_error_pct
        nd = self.nees.to_dict() if self.nees is not None else None
        d["nees_pos"] = nd["pos"]["mean"] if nd else None
        d["nees_rot"] = nd["rot"]["mean"] if nd else None
        d["nees_pose"] = nd["pose"]["mean"] if nd else None
        d["nees"] = nd
        d["nees_gauge"] = self.nees_gauge
        d["rpe_trans_pct"] = self.rpe_mean("distance", "trans_pct")
        d["rpe_rot_deg_per_m"] = self.rpe_mean("distance", "rot_deg_per_m")
        d["rpe"] = {kind: [s.to_dict() for s in self.rpe if s.kind == kind] for kind in ("distance", "time", "frames")}
        d["alignment"] = self.alignment.to_dict()
        d["association"] = self.association.to_dict()
        d["association_max_dt_s"] = self.association.max_dt_ns * 1e-9
        d["counts"] = {"estimate_poses": self.estimate_poses, "reference_poses": self.reference_poses,
                       "matched": len(self.est_aligned), "aligned_frames": self.alignment.frames,
                       "with_covariance": self.nees.frames if self.nees is not None else 0}
        d["path_length_m"] = self.ref_matched.path_length()
        d["duration_s"] = self.ref_matched.duration_s
        d["metric_reference"] = self.metric_reference
        d["notes"] = list(self.notes)
        return _jsonable(d)

    def write_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")


def _jsonable(x):
    """NaN/inf become None so the JSON is strict."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def reference_gravity_aligned(path: str | Path) -> bool | None:
    """``report.json``'s ``gravity.aligned`` beside a ``vio reference`` trajectory (None when absent)."""
    report = resolve_trajectory_path(path).parent / "report.json"
    if not report.is_file():
        return None
    try:
        data = json.loads(report.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    grav = data.get("gravity") if isinstance(data, dict) else None
    aligned = grav.get("aligned") if isinstance(grav, dict) else None
    return aligned if isinstance(aligned, bool) else None


def _resolve_alignment(requested: str, metric: bool | None, notes: list[str], gravity: bool | None = None) -> str:
    if requested not in ALIGN_CHOICES:
        raise InputError(f"unknown alignment '{requested}' (choose from {', '.join(ALIGN_CHOICES)})")
    if metric is False:
        if requested in ("auto", "se3", "posyaw"):
            notes.append(f"reference has no metric scale (report.json metric_scale=false): "
                         f"used sim3 alignment{'' if requested == 'auto' else f' instead of {requested}'}")
            log.warning(notes[-1])
            return "sim3"
        if requested == "none":
            notes.append("reference has no metric scale but no alignment was asked for: errors are not metric")
            log.warning(notes[-1])
    if requested == "auto" and gravity is False:
        notes.append("reference is not gravity-aligned (report.json gravity.aligned=false): used se3 alignment")
        log.info(notes[-1])
        return "se3"
    return "posyaw" if requested == "auto" else requested


#: How NEES is computed (see :func:`evaluate`).
NEES_GAUGES = ("first_pose", "alignment")


def evaluate(estimate: Trajectory | str | Path, reference: Trajectory | str | Path, *,
             align: str = "auto", align_frames: int | None = None, max_dt_s: float = 0.01,
             association: str = "nearest", rpe_distances_m: Sequence[float] | None = None,
             rpe_fractions: Sequence[float] | None = DEFAULT_FRACTIONS, rpe_distance_step: int = 1,
             rpe_time_deltas_s: Sequence[float] = (1.0,), rpe_frame_deltas: Sequence[int] = (1,),
             rpe_all_pairs: bool = False, metric_reference: bool | None = None,
             duplicates: str = "keep", nees_gauge: str = "first_pose", name: str | None = None) -> EvalResult:
    """Evaluate an estimate against a reference.

    ``estimate``/``reference`` are trajectories or paths (TUM/ASL/KITTI files, run directories with
    ``covariance.csv``, ``vio reference`` directories whose ``report.json`` says ``metric_scale``).
    ``align``: ``auto`` (posyaw, or sim3 for a non-metric reference), ``se3``, ``sim3``,
    ``posyaw``, ``none``; on the first ``align_frames`` associated poses (all when None).
    ``association``: ``nearest`` or ``interpolate[:METHOD]`` with tolerance ``max_dt_s``.
    RPE segments: ``rpe_distances_m`` metres, else ``rpe_fractions`` of the reference path length;
    plus time deltas and frame deltas (``rpe_all_pairs`` as evo's ``--all_pairs``).
    ``metric_reference=False`` forces the non-metric handling for a trajectory passed directly.
    ``nees_gauge``: ``first_pose`` (default) computes NEES in the estimator's gauge, the reference moved by the yaw
    and translation that put its first pose onto the estimate's (:func:`vio.eval.align.truth_in_gauge`: a
    filter's covariance is relative to its first pose); ``alignment`` after the ATE alignment (covariances that
    are absolute in the aligned frame). With ``align="none"`` the estimate is in the reference frame and NEES is
    computed as it is.
    """
    if nees_gauge not in NEES_GAUGES:
        raise InputError(f"nees_gauge must be one of {', '.join(NEES_GAUGES)}, not {nees_gauge!r}", field="nees_gauge")
    notes: list[str] = []
    if isinstance(estimate, Trajectory):
        est, est_src = estimate, estimate.name or "estimate"
    else:
        est, est_src = load_estimate(estimate, duplicates), str(estimate)
    gravity = None
    if isinstance(reference, Trajectory):
        ref, ref_src, metric = reference, reference.name or "reference", None
    else:
        ref, metric = load_reference(reference, duplicates)
        ref_src = str(reference)
        gravity = reference_gravity_aligned(reference)
    if metric_reference is not None:
        metric = metric_reference
    if len(est) == 0 or len(ref) == 0:
        raise InputError("empty trajectory", file=est_src if len(est) == 0 else ref_src)
    dup = int(np.count_nonzero(np.diff(est.t_ns) == 0))
    if dup:
        notes.append(f"estimate has {dup} repeated timestamps; kept (as evo does)")
    method = _resolve_alignment(align, metric, notes, gravity)
    assoc = associate(est, ref, max_dt_s, association)
    al = fit_alignment(assoc.est.positions_xyz, assoc.ref.positions_xyz, method, align_frames)
    est_al = al.apply(assoc.est)
    trans, rot = ate_errors(est_al, assoc.ref)
    sets = rpe(est_al, assoc.ref, distances_m=rpe_distances_m, distance_fractions=rpe_fractions,
               distance_step=rpe_distance_step, time_deltas_s=rpe_time_deltas_s, frame_deltas=rpe_frame_deltas,
               all_pairs=rpe_all_pairs)
    gauge = "none" if method == "none" else nees_gauge
    if gauge == "first_pose" and assoc.est.covariances is not None:
        ne = nees(assoc.est, truth_in_gauge(assoc.est, assoc.ref))
    else:
        ne = nees(est_al, assoc.ref)
    if ne is not None and ne.frames == 0:
        ne = None
    res = EvalResult(name or est.name or Path(est_src).stem, est_src, ref_src, al, assoc, est_al, assoc.ref, ref,
                     trans, rot, sets, ne, len(est), len(ref), metric, notes, gauge)
    log.info("%s: %d/%d poses matched, %s alignment, ATE %.4f m", res.name, len(est_al), len(est), method,
             res.ate_trans_rmse_m)
    return res


__all__ = ["EvalResult", "NEES_GAUGES", "SCHEMA", "evaluate", "load_estimate", "load_reference"]
