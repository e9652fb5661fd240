"""Read a finished run directory for playback and plots, and align a reference to it for display.

A run directory (written by the pipeline) may hold: ``trajectory.txt`` (TUM, IMU pose per camera frame),
``trajectory_imu_rate.txt`` (TUM), ``covariance.csv`` (:func:`vio.trajectory.read_covariance_csv`), ``timing.csv``
(``t_ns,frame,<stage>_s...,num_tracks``), ``summary.json``, ``tracks.csv`` (``#timestamp [ns],cam_id,
feature_id,u,v``) and ``feature_status.csv`` (``t_ns,feature_id,status``). :func:`load_run` reads whatever
exists; a malformed file raises :class:`~vio.errors.InputError` naming file and line.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.trajectory import Trajectory

log = logging.getLogger(__name__)


@dataclass
class RunData:
    """What :func:`load_run` found. Missing files leave their field ``None`` / empty."""

    path: Path
    trajectory: Trajectory | None = None
    trajectory_imu_rate: Trajectory | None = None
    #: ``(t_ns (N,), cov (N, 6, 6))`` from covariance.csv
    covariance: tuple[NDArray[np.int64], NDArray[np.float64]] | None = None
    #: timing.csv columns by header name (``t_ns`` and ``frame`` as int64, the rest float)
    timing: dict[str, NDArray[Any]] | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    #: tracks.csv: t_ns -> cam_id -> (ids (N,), uv (N, 2))
    tracks: dict[int, dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]]] | None = None
    #: feature_status.csv: t_ns -> {feature_id: status}
    feature_status: dict[int, dict[int, str]] | None = None

    def frame_times(self) -> NDArray[np.int64]:
        """All frame timestamps known from any file, sorted."""
        parts = []
        if self.trajectory is not None:
            parts.append(self.trajectory.t_ns)
        if self.timing is not None and "t_ns" in self.timing:
            parts.append(self.timing["t_ns"])
        if self.tracks:
            parts.append(np.fromiter(self.tracks, dtype=np.int64))
        if self.feature_status:
            parts.append(np.fromiter(self.feature_status, dtype=np.int64))
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate(parts).astype(np.int64))

    @property
    def files(self) -> list[str]:
        return sorted(p.name for p in self.path.iterdir() if p.is_file())


def _rows(path: Path) -> tuple[list[str] | None, list[tuple[int, list[str]]]]:
    """``(header fields or None, [(line_number, fields)])`` of a comma-separated file."""
    header = None
    rows = []
    with path.open(newline="") as fh:
        for n, f in enumerate(csv.reader(fh), start=1):
            if not f or not "".join(f).strip():
                continue
            first = f[0].strip()
            if first.startswith("#") or (header is None and not rows and not _is_int(first)):
                header = [c.strip().lstrip("#").strip() for c in f]
                continue
            rows.append((n, [c.strip() for c in f]))
    return header, rows


def _is_int(s: str) -> bool:
    try:
        int(s)
    except ValueError:
        return False
    return True


def read_timing_csv(path: str | Path) -> dict[str, NDArray[Any]]:
    """timing.csv -> columns by name (header required: ``t_ns,frame,tracking_s,...``)."""
    path = Path(path)
    header, rows = _rows(path)
    if header is None:
        raise InputError("missing header line (t_ns,frame,...)", file=path, line=1)
    if "t_ns" not in header:
        raise InputError(f"header has no t_ns column: {','.join(header)}", file=path, line=1)
    cols: dict[str, list[float]] = {h: [] for h in header}
    for n, f in rows:
        if len(f) != len(header):
            raise InputError(f"expected {len(header)} columns, found {len(f)}", file=path, line=n)
        for h, v in zip(header, f):
            try:
                cols[h].append(int(v) if h in ("t_ns", "frame") else float(v))
            except ValueError:
                raise InputError(f"non-numeric value '{v}'", file=path, line=n, field=h) from None
    return {h: np.array(v, dtype=np.int64 if h in ("t_ns", "frame") else float) for h, v in cols.items()}


def read_tracks_csv(path: str | Path) -> dict[int, dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]]]:
    """The external track file (``#timestamp [ns],cam_id,feature_id,u,v``) grouped by time and camera."""
    path = Path(path)
    _, rows = _rows(path)
    acc: dict[int, dict[int, tuple[list[int], list[tuple[float, float]]]]] = {}
    names = ("timestamp", "cam_id", "feature_id", "u", "v")
    for n, f in rows:
        if len(f) != 5:
            raise InputError(f"expected 5 columns (timestamp [ns],cam_id,feature_id,u,v), found {len(f)}",
                             file=path, line=n)
        vals = []
        for i, (name, v) in enumerate(zip(names, f)):
            try:
                vals.append(int(v) if i < 3 else float(v))
            except ValueError:
                raise InputError(f"non-numeric value '{v}'", file=path, line=n, field=name) from None
        t, cam, fid, u, v = vals
        ids, uv = acc.setdefault(t, {}).setdefault(cam, ([], []))
        ids.append(fid)
        uv.append((u, v))
    return {t: {c: (np.array(i, dtype=np.int64), np.array(uv, dtype=float).reshape(-1, 2))
                for c, (i, uv) in cams.items()} for t, cams in acc.items()}


def read_feature_status_csv(path: str | Path) -> dict[int, dict[int, str]]:
    """feature_status.csv (``t_ns,feature_id,status``) -> ``{t_ns: {feature_id: status}}``."""
    path = Path(path)
    _, rows = _rows(path)
    out: dict[int, dict[int, str]] = {}
    for n, f in rows:
        if len(f) != 3:
            raise InputError(f"expected 3 columns (t_ns,feature_id,status), found {len(f)}", file=path, line=n)
        try:
            t, fid = int(f[0]), int(f[1])
        except ValueError:
            raise InputError("t_ns and feature_id must be integers", file=path, line=n) from None
        out.setdefault(t, {})[fid] = f[2]
    return out


def load_run(run_dir: str | Path) -> RunData:
    """Read every known file of a run directory that exists (see the module docstring)."""
    from vio.trajectory import read_covariance_csv, read_tum

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("not a run directory", file=run_dir)
    data = RunData(run_dir)

    def tum_or_none(p: Path) -> Trajectory | None:
        # a run that never initialised (or is still starting) has a header-only trajectory file
        if not any(ln.strip() and not ln.lstrip().startswith("#") for ln in p.read_text().splitlines()):
            return None
        return read_tum(p, duplicates="drop")

    if (p := run_dir / "trajectory.txt").is_file():
        data.trajectory = tum_or_none(p)
    if (p := run_dir / "trajectory_imu_rate.txt").is_file():
        data.trajectory_imu_rate = tum_or_none(p)
    if (p := run_dir / "covariance.csv").is_file():
        data.covariance = read_covariance_csv(p)
    if (p := run_dir / "timing.csv").is_file():
        data.timing = read_timing_csv(p)
    if (p := run_dir / "summary.json").is_file():
        try:
            data.summary = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise InputError(f"invalid JSON ({e.msg})", file=p, line=e.lineno) from None
    if (p := run_dir / "tracks.csv").is_file():
        data.tracks = read_tracks_csv(p)
    if (p := run_dir / "feature_status.csv").is_file():
        data.feature_status = read_feature_status_csv(p)
    if data.trajectory is None and data.timing is None and data.tracks is None:
        raise InputError("run directory holds none of trajectory.txt, timing.csv, tracks.csv", file=run_dir)
    return data


def nearest_index(t_sorted: NDArray[np.int64], t_ns: int, tol_ns: int) -> int | None:
    """Index of the entry of ``t_sorted`` nearest to ``t_ns`` if within ``tol_ns``."""
    if t_sorted.size == 0:
        return None
    i = int(np.searchsorted(t_sorted, t_ns))
    best = None
    for j in (i - 1, i):
        if 0 <= j < t_sorted.size and abs(int(t_sorted[j]) - t_ns) <= tol_ns:
            if best is None or abs(int(t_sorted[j]) - t_ns) < abs(int(t_sorted[best]) - t_ns):
                best = j
    return best


# ----------------------------------------------------------------------------------------------
# alignment of the estimate to a reference (for display), via vio.eval
# ----------------------------------------------------------------------------------------------
@dataclass
class Comparison:
    """The estimate expressed in the reference's frame and the per-pose errors against it."""

    estimate: Trajectory  # aligned (covariances rotated with it)
    method: str
    t_ns: NDArray[np.int64]  # times of the associated poses
    est_index: NDArray[np.int64]  # their indices into ``estimate``
    ref_at: Trajectory  # the reference at those times
    err_pos: NDArray[np.float64]  # p_ref - p_est (N, 3) in the reference frame
    err_rot: NDArray[np.float64]  # δθ with R_ref = R_est Exp(δθ) (N, 3)
    nees_pos: NDArray[np.float64] | None
    nees_rot: NDArray[np.float64] | None


def compare_to_reference(est: Trajectory, ref: Trajectory, align: str = "posyaw", max_dt_s: float = 0.02
                         ) -> Comparison | None:
    """Associate ``est`` with ``ref`` (interpolating the reference), align the estimate into the reference
    frame by ``align`` (``posyaw``, ``se3``, ``sim3``, ``none``) and compute errors and NEES. Returns None
    (and logs a warning) when they cannot be associated or aligned."""
    from vio.errors import VioError
    from vio.eval.align import align_posyaw, umeyama
    from vio.eval.associate import associate
    from vio.eval.metrics import nees, pose_errors_right
    from vio.geometry import make_transform

    if align not in ("posyaw", "se3", "sim3", "none"):
        raise InputError(f"unknown alignment '{align}' (posyaw, se3, sim3, none)")
    try:
        asc = associate(est, ref, max_dt_s=max_dt_s, method="interpolate")
        R, t, scale = np.eye(3), np.zeros(3), 1.0
        if align == "posyaw":
            R, t, scale = align_posyaw(asc.est.positions_xyz, asc.ref.positions_xyz)
        elif align in ("se3", "sim3"):
            R, t, scale = umeyama(asc.est.positions_xyz, asc.ref.positions_xyz, with_scale=align == "sim3")
    except VioError as e:
        log.warning("reference not compared: %s", e)
        return None
    est_al = est.transformed(make_transform(R, t), scale)
    est_m = est_al.select(asc.est_index)
    e = pose_errors_right(est_m, asc.ref)
    n = nees(est_m, asc.ref)
    return Comparison(est_al, align, est_m.t_ns, asc.est_index, asc.ref, e[:, :3], e[:, 3:],
                      None if n is None else n.pos, None if n is None else n.rot)
