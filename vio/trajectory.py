"""The trajectory type and its file formats (TUM, EuRoC ASL ground truth, KITTI poses, ``covariance.csv``).

A :class:`Trajectory` holds body poses ``T_GI`` (IMU/body frame I in the world G):
``positions_xyz[k] = p_IinG`` and ``quat_xyzw[k]`` of ``R_GI`` at ``t_ns[k]`` (int64 nanoseconds).
Optional per-pose data: ``velocities`` (``v_IinG``), ``biases`` (``[bg, ba]``) and ``covariances``
(6x6 over ``[δp (in G), δθ (right perturbation, R = R̂ Exp(δθ))]``).

Quaternion order is converted here and only here: TUM and vio use ``xyzw``, ASL files ``wxyz``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError, InputError
from vio.files import read_text
from vio.geometry import make_transform, quat_normalize, quat_to_rot, quat_wxyz_to_xyzw, rot_to_quat

log = logging.getLogger(__name__)

#: Largest accepted deviation of a quaternion's norm from 1 in a file.
QUAT_NORM_TOLERANCE = 1e-2


@dataclass
class Trajectory:
    """Body poses over time; see the module docstring for frames and units."""

    t_ns: NDArray[np.int64]
    positions_xyz: NDArray[np.float64]
    quat_xyzw: NDArray[np.float64]
    velocities: NDArray[np.float64] | None = None
    biases: NDArray[np.float64] | None = None
    covariances: NDArray[np.float64] | None = None
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        n = self.t_ns.shape[0]
        self.positions_xyz = np.asarray(self.positions_xyz, dtype=float).reshape(n, 3)
        self.quat_xyzw = np.asarray(self.quat_xyzw, dtype=float).reshape(n, 4)
        for attr, shape in (("velocities", (n, 3)), ("biases", (n, 6)), ("covariances", (n, 6, 6))):
            val = getattr(self, attr)
            if val is not None:
                setattr(self, attr, np.asarray(val, dtype=float).reshape(shape))

    # -- basic access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> NDArray[np.float64]:
        """Timestamps in float seconds (loses sub-microsecond precision for epoch times)."""
        return self.t_ns.astype(np.float64) * 1e-9

    @property
    def rotations(self) -> NDArray[np.float64]:
        """``R_GI`` as ``(N, 3, 3)``."""
        return quat_to_rot(self.quat_xyzw)

    @property
    def transforms(self) -> NDArray[np.float64]:
        """``T_GI`` as ``(N, 4, 4)``."""
        return make_transform(self.rotations, self.positions_xyz)

    @property
    def duration_s(self) -> float:
        return float((self.t_ns[-1] - self.t_ns[0]) * 1e-9) if len(self) else 0.0

    def path_length(self) -> float:
        """Length of the position path in metres."""
        if len(self) < 2:
            return 0.0
        return float(np.sum(np.linalg.norm(np.diff(self.positions_xyz, axis=0), axis=1)))

    @classmethod
    def from_transforms(cls, t_ns: NDArray[np.int64], T_GI: NDArray[np.float64], **kw) -> Trajectory:
        T_GI = np.asarray(T_GI, dtype=float)
        return cls(t_ns, T_GI[:, :3, 3], rot_to_quat(T_GI[:, :3, :3]), **kw)

    def select(self, index) -> Trajectory:
        """A new trajectory with the poses at ``index`` (a slice, mask or index array)."""
        def pick(a):
            return None if a is None else a[index]

        return replace(self, t_ns=self.t_ns[index], positions_xyz=self.positions_xyz[index],
                       quat_xyzw=self.quat_xyzw[index], velocities=pick(self.velocities),
                       biases=pick(self.biases), covariances=pick(self.covariances))

    def time_slice(self, t0_ns: int | None = None, t1_ns: int | None = None) -> Trajectory:
        """Poses with ``t0_ns <= t <= t1_ns``."""
        m = np.ones(len(self), dtype=bool)
        if t0_ns is not None:
            m &= self.t_ns >= t0_ns
        if t1_ns is not None:
            m &= self.t_ns <= t1_ns
        return self.select(m)

    def transformed(self, T_AG: NDArray[np.float64], scale: float = 1.0) -> Trajectory:
        """Poses expressed in frame A: ``p_A = s R_AG p_G + t_AG``, ``R_AI = R_AG R_GI``."""
        T_AG = np.asarray(T_AG, dtype=float)
        R, t = T_AG[:3, :3], T_AG[:3, 3]
        pos = scale * self.positions_xyz @ R.T + t
        quat = rot_to_quat(R @ self.rotations)
        vel = None if self.velocities is None else scale * self.velocities @ R.T
        cov = None
        if self.covariances is not None:
            # δp rotates with R (and scales); δθ is in the body frame and is unchanged.
            J = np.eye(6)
            J[:3, :3] = scale * R
            cov = J @ self.covariances @ J.T
        return replace(self, positions_xyz=pos, quat_xyzw=quat, velocities=vel, covariances=cov)

    def check(self, source: str = "trajectory") -> None:
        """Raise :class:`InputError` when times are not strictly increasing or values not finite."""
        bad = np.flatnonzero(np.diff(self.t_ns) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise InputError(f"timestamps must increase strictly: pose {i} has t={self.t_ns[i]} ns "
                             f"after {self.t_ns[i - 1]} ns", file=source)
        for name in ("positions_xyz", "quat_xyzw"):
            a = getattr(self, name)
            if not np.all(np.isfinite(a)):
                i = int(np.flatnonzero(~np.all(np.isfinite(a.reshape(len(a), -1)), axis=1))[0])
                raise InputError(f"pose {i}: non-finite value", file=source, field=name)


# ----------------------------------------------------------------------------------------------
# parsing helpers
# ----------------------------------------------------------------------------------------------
def _data_lines(path: Path, delimiter: str | None) -> Iterator[tuple[int, list[str]]]:
    """Yield ``(line_number, fields)`` of the non-empty, non-comment lines of a text file."""
    for n, line in enumerate(read_text(path).splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        fields = [f.strip() for f in s.split(delimiter)] if delimiter else s.split()
        yield n, fields


def parse_time_seconds_to_ns(token: str) -> int:
    """Exact conversion of a decimal seconds string (``1403715273.262142976``, ``1.4e9``) to ns;
    :class:`InputError` (without a file: the caller's parser names it) when it is not a finite number."""
    try:
        d = Decimal(token)
    except InvalidOperation:
        raise InputError(f"'{token}' is not a number") from None
    if not d.is_finite():
        raise InputError(f"'{token}' is not finite")
    return int((d * 1_000_000_000).to_integral_value())


def format_ns_as_seconds(t_ns: int) -> str:
    """``1403715273262142976`` -> ``'1403715273.262142976'`` (exact)."""
    t = int(t_ns)
    sign = "-" if t < 0 else ""
    t = abs(t)
    return f"{sign}{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def _floats(fields: list[str], path: Path, line: int, names: list[str]) -> list[float]:
    try:  # fast path; the slow loop below only runs to name the bad field
        out = [float(tok) for tok in fields]
        if all(map(math.isfinite, out)):
            return out
    except ValueError:
        pass
    out = []
    for tok, name in zip(fields, names):
        try:
            v = float(tok)
        except ValueError:
            raise InputError(f"expected a number, found '{tok}'", file=path, line=line, field=name) from None
        if not np.isfinite(v):
            raise InputError(f"expected a finite number, found '{tok}'", file=path, line=line, field=name)
        out.append(v)
    return out


def _check_quats(q: NDArray[np.float64], lines: list[int], path: Path) -> NDArray[np.float64]:
    if len(q) == 0:
        return q
    n = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(n - 1.0) > QUAT_NORM_TOLERANCE)
    if bad.size:
        i = int(bad[0])
        raise InputError(f"quaternion norm {n[i]:.6f} is not 1 (tolerance {QUAT_NORM_TOLERANCE})",
                         file=path, line=lines[i], field="quaternion")
    return q  # kept as written (identical round trips); users normalise where they compute


def _check_times(t_ns: NDArray[np.int64], lines: list[int], path: Path, duplicates: str = "error"
                 ) -> NDArray[np.bool_] | None:
    """Raise on non-increasing times. With ``duplicates="drop"`` repeated timestamps are dropped
    (the first is kept, a warning counts them) and the mask of kept rows is returned."""
    keep = None
    if duplicates == "drop":
        dup = np.concatenate([[False], np.diff(t_ns) == 0])
        if dup.any():
            log.warning("%s: dropped %d poses with a repeated timestamp (first at line %d)", path,
                        int(dup.sum()), lines[int(np.flatnonzero(dup)[0])])
            keep = ~dup
            t_ns = t_ns[keep]
            lines = [ln for ln, k in zip(lines, keep) if k]
    elif duplicates == "keep":  # as evo does: repeated timestamps stay, decreasing ones still raise
        bad = np.flatnonzero(np.diff(t_ns) < 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise InputError(f"non-monotonic timestamp: {t_ns[i]} ns comes before {t_ns[i - 1]} ns "
                             f"(line {lines[i - 1]})", file=path, line=lines[i], field="timestamp")
        return None
    elif duplicates != "error":
        raise ConfigError(f"duplicates must be 'error', 'drop' or 'keep', not '{duplicates}'")
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate" if t_ns[i] == t_ns[i - 1] else "non-monotonic"
        raise InputError(f"{kind} timestamp: {t_ns[i]} ns does not come after {t_ns[i - 1]} ns "
                         f"(line {lines[i - 1]})", file=path, line=lines[i], field="timestamp")
    return keep


def _require_nonempty(n: int, path: Path) -> None:
    if n == 0:
        raise InputError("no poses in file (empty or only comments)", file=path)


# ----------------------------------------------------------------------------------------------
# TUM: "t[s] px py pz qx qy qz qw"
# ----------------------------------------------------------------------------------------------
_TUM_NAMES = ["timestamp", "px", "py", "pz", "qx", "qy", "qz", "qw"]


def read_tum(path: str | Path, duplicates: str = "error") -> Trajectory:
    """Read a TUM file (``t[s] px py pz qx qy qz qw``, space separated, ``#`` comments).

    Repeated timestamps raise, or are dropped with ``duplicates="drop"`` (some estimators write them),
    or are kept with ``duplicates="keep"`` (what evo does; the trajectory then fails :meth:`Trajectory.check`).
    """
    path = Path(path)
    t, vals, lines = [], [], []
    for n, f in _data_lines(path, None):
        if len(f) != 8:
            raise InputError(f"expected 8 columns (t px py pz qx qy qz qw), found {len(f)}", file=path, line=n)
        try:
            t.append(parse_time_seconds_to_ns(f[0]))
        except InputError as e:
            raise InputError(e.reason, file=path, line=n, field="timestamp") from None
        vals.append(_floats(f[1:], path, n, _TUM_NAMES[1:]))
        lines.append(n)
    _require_nonempty(len(t), path)
    t_ns = np.array(t, dtype=np.int64)
    keep = _check_times(t_ns, lines, path, duplicates)
    a = np.array(vals)
    q = _check_quats(a[:, 3:7], lines, path)
    traj = Trajectory(t_ns, a[:, 0:3], q, name=path.stem)
    return traj if keep is None else traj.select(keep)


def _fmt(x: float) -> str:
    return repr(float(x))


def write_tum(traj: Trajectory, path: str | Path, header: bool = True) -> None:
    """Write TUM format; times exact to the nanosecond, numbers in round-trip precision."""
    path = Path(path)
    rows = []
    if header:
        rows.append("# timestamp(s) tx ty tz qx qy qz qw")
    for i in range(len(traj)):
        p, q = traj.positions_xyz[i], traj.quat_xyzw[i]
        rows.append(" ".join([format_ns_as_seconds(traj.t_ns[i])] + [_fmt(v) for v in (*p, *q)]))
    path.write_text("\n".join(rows) + "\n")


def tum_line(t_ns: int, p: NDArray[np.float64], q_xyzw: NDArray[np.float64]) -> str:
    """One TUM line (for incremental writers)."""
    return " ".join([format_ns_as_seconds(t_ns)] + [_fmt(v) for v in (*p, *q_xyzw)])


# ----------------------------------------------------------------------------------------------
# EuRoC ASL ground truth: "t[ns],px,py,pz,qw,qx,qy,qz[,vx,vy,vz,bwx,bwy,bwz,bax,bay,baz]"
# ----------------------------------------------------------------------------------------------
_ASL_NAMES = ["timestamp", "px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz",
              "bwx", "bwy", "bwz", "bax", "bay", "baz"]


def read_asl_groundtruth(path: str | Path, duplicates: str = "error") -> Trajectory:
    """Read an ASL ground-truth CSV (``state_groundtruth_estimate0/data.csv``, pose ``qw`` first).

    Eight columns give poses; seventeen add velocity and biases (gyro then accelerometer).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "data.csv"
    t, vals, lines = [], [], []
    ncols = None
    for n, f in _data_lines(path, ","):
        if ncols is None:
            if len(f) not in (8, 17):
                raise InputError(f"expected 8 or 17 comma-separated columns (t,p,q_wxyz[,v,bg,ba]), "
                                 f"found {len(f)}", file=path, line=n)
            ncols = len(f)
        elif len(f) != ncols:
            raise InputError(f"expected {ncols} columns as on the first data line, found {len(f)}",
                             file=path, line=n)
        try:
            t.append(int(f[0]))
        except ValueError:
            raise InputError(f"expected an integer timestamp in ns, found '{f[0]}'", file=path, line=n,
                             field="timestamp") from None
        vals.append(_floats(f[1:], path, n, _ASL_NAMES[1:]))
        lines.append(n)
    _require_nonempty(len(t), path)
    t_ns = np.array(t, dtype=np.int64)
    keep = _check_times(t_ns, lines, path, duplicates)
    a = np.array(vals)

    q = _check_quats(quat_wxyz_to_xyzw(a[:, 3:7]), lines, path)
    vel = a[:, 7:10] if ncols == 17 else None
    bias = a[:, 10:16] if ncols == 17 else None
    name = path.parent.parent.parent.name if path.name == "data.csv" else path.stem
    traj = Trajectory(t_ns, a[:, 0:3], q, velocities=vel, biases=bias, name=name)
    return traj if keep is None else traj.select(keep)


def asl_groundtruth_header(with_state: bool) -> str:
    cols = ["#timestamp [ns]", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]", "q_RS_w []", "q_RS_x []",
            "q_RS_y []", "q_RS_z []"]
    if with_state:
        cols += ["v_RS_R_x [m s^-1]", "v_RS_R_y [m s^-1]", "v_RS_R_z [m s^-1]",
                 "b_w_RS_S_x [rad s^-1]", "b_w_RS_S_y [rad s^-1]", "b_w_RS_S_z [rad s^-1]",
                 "b_a_RS_S_x [m s^-2]", "b_a_RS_S_y [m s^-2]", "b_a_RS_S_z [m s^-2]"]
    return ",".join(cols)


def write_asl_groundtruth(traj: Trajectory, path: str | Path) -> None:
    """Write ASL ground truth; velocity and biases are written when the trajectory has both."""
    path = Path(path)
    with_state = traj.velocities is not None and traj.biases is not None
    rows = [asl_groundtruth_header(with_state)]
    for i in range(len(traj)):
        x, y, z, w = traj.quat_xyzw[i]
        vals = [*traj.positions_xyz[i], w, x, y, z]
        if with_state:
            vals += [*traj.velocities[i], *traj.biases[i]]
        rows.append(",".join([str(int(traj.t_ns[i]))] + [_fmt(v) for v in vals]))
    path.write_text("\n".join(rows) + "\n")


# ----------------------------------------------------------------------------------------------
# KITTI: 12 numbers per line, the row-major 3x4 matrix [R | t]; no timestamps in the file
# ----------------------------------------------------------------------------------------------
KITTI_PERIOD_NS = 100_000_000  # KITTI odometry is recorded at 10 Hz


def read_kitti(path: str | Path, times_path: str | Path | None = None) -> Trajectory:
    """Read KITTI poses. Times come from a KITTI ``times.txt`` (seconds, one per line) if given,
    otherwise pose k gets ``k * 0.1 s`` (the 10 Hz of KITTI odometry)."""
    path = Path(path)
    Ts, lines = [], []
    for n, f in _data_lines(path, None):
        if len(f) != 12:
            raise InputError(f"expected 12 columns (row-major 3x4 [R|t]), found {len(f)}", file=path, line=n)
        Ts.append(_floats(f, path, n, [f"r{i // 4}{i % 4}" for i in range(12)]))
        lines.append(n)
    _require_nonempty(len(Ts), path)
    M = np.array(Ts).reshape(-1, 3, 4)
    R = M[:, :, :3]
    err = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(err > QUAT_NORM_TOLERANCE)
    if bad.size:
        raise InputError(f"rotation part is not orthonormal (max |RRᵀ - I| = {err[bad[0]]:.3g})",
                         file=path, line=lines[int(bad[0])])
    if times_path is not None:
        tp = Path(times_path)
        t = []
        for n, f in _data_lines(tp, None):
            try:
                t.append(parse_time_seconds_to_ns(f[0]))
            except InputError as e:
                raise InputError(e.reason, file=tp, line=n) from None
        if len(t) != len(Ts):
            raise InputError(f"{len(t)} timestamps for {len(Ts)} poses in {path}", file=tp)
        t_ns = np.array(t, dtype=np.int64)
    else:
        t_ns = np.arange(len(Ts), dtype=np.int64) * KITTI_PERIOD_NS
    return Trajectory(t_ns, M[:, :, 3], rot_to_quat(R), name=path.stem)


def write_kitti(traj: Trajectory, path: str | Path) -> None:
    T = traj.transforms[:, :3, :]
    Path(path).write_text("\n".join(" ".join(_fmt(v) for v in row.ravel()) for row in T) + "\n")


# ----------------------------------------------------------------------------------------------
# format detection
# ----------------------------------------------------------------------------------------------
FORMATS = ("tum", "asl", "kitti")


def detect_format(path: str | Path) -> str:
    """Guess a trajectory file's format from its first data line (or a run/ASL directory)."""
    path = Path(path)
    if path.is_dir():
        if (path / "trajectory.txt").exists():
            return "tum"
        return "asl"
    for _, f in _data_lines(path, None):
        if "," in f[0] or len(f) == 1:
            return "asl"
        if len(f) == 12:
            return "kitti"
        return "tum"
    raise InputError("no data lines to detect the trajectory format from", file=path)


#: Recordings that are not trajectories (ROS 1 / ROS 2 bags).
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


def resolve_trajectory_path(path: str | Path) -> Path:
    """A run directory (``trajectory.txt``), an ASL sequence (``mav0/state_groundtruth_estimate0``),
    a reference directory or a file."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such file or directory", file=path)
    if path.suffix.lower() in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").is_file()):
        raise InputError("a ROS bag is a recording, not a trajectory: run vio on it (vio run BAG --out RUN) and "
                         "evaluate RUN, or give a trajectory file (TUM, ASL, KITTI)", file=path)
    if path.is_file():
        return path
    for cand in ("trajectory.txt", "mav0/state_groundtruth_estimate0/data.csv",
                 "state_groundtruth_estimate0/data.csv", "data.csv", "groundtruth.txt"):
        if (path / cand).is_file():
            return path / cand
    raise InputError("directory holds no trajectory (looked for trajectory.txt, "
                     "mav0/state_groundtruth_estimate0/data.csv, groundtruth.txt)", file=path)


def read_trajectory(path: str | Path, fmt: str = "auto", duplicates: str = "error") -> Trajectory:
    """Read a trajectory in any supported format (``auto`` detects it); see :func:`read_tum`
    for ``duplicates``."""
    path = resolve_trajectory_path(path)
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt == "tum":
        traj = read_tum(path, duplicates)
    elif fmt == "asl":
        traj = read_asl_groundtruth(path, duplicates)
    elif fmt == "kitti":
        traj = read_kitti(path)
    else:
        raise InputError(f"unknown trajectory format '{fmt}' (expected one of {', '.join(FORMATS)})")
    if traj.name in ("", "trajectory", "data") and path.parent.name:
        traj.name = path.parent.name
    # Run directories carry covariances beside the trajectory.
    cov = path.parent / "covariance.csv"
    if path.name == "trajectory.txt" and cov.is_file():
        traj = attach_covariances(traj, *read_covariance_csv(cov))
    return traj


def attach_covariances(traj: Trajectory, t_ns: NDArray[np.int64], cov: NDArray[np.float64]) -> Trajectory:
    """Attach per-pose 6x6 covariances matched by exact timestamp (poses without one get NaN)."""
    full = np.full((len(traj), 6, 6), np.nan)
    idx = np.searchsorted(traj.t_ns, t_ns)
    ok = (idx < len(traj)) & (traj.t_ns[np.minimum(idx, len(traj) - 1)] == t_ns)
    full[idx[ok]] = cov[ok]
    return replace(traj, covariances=full)


# ----------------------------------------------------------------------------------------------
# covariance.csv: per-frame 6x6 pose covariance over [δp (G), δθ (right, body)], beside a run's trajectory.
# One line per frame: t_ns then the 21 upper-triangle entries, row by row (c_00, c_01, ..., c_05, c_11, ..., c_55).
_IU6 = np.triu_indices(6)
COVARIANCE_HEADER = "#timestamp [ns]," + ",".join(f"c_{i}{j}" for i, j in zip(*_IU6))


def covariance_line(t_ns: int, cov: NDArray[np.float64]) -> str:
    return ",".join([str(int(t_ns))] + [repr(float(v)) for v in np.asarray(cov)[_IU6]])


def write_covariance_header(fh: TextIO) -> None:
    fh.write(COVARIANCE_HEADER + "\n")


def read_covariance_csv(path: str | Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Return ``(t_ns (N,), cov (N, 6, 6))``."""
    path = Path(path)
    t, rows = [], []
    text = read_text(path, "covariance file")
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split(",")
        if len(f) != 22:
            raise InputError(f"expected 22 columns (t_ns + 21 upper-triangle entries), found {len(f)}",
                             file=path, line=n)
        try:
            t.append(int(f[0]))
            rows.append([float(v) for v in f[1:]])
        except ValueError as e:
            raise InputError(f"non-numeric value ({e})", file=path, line=n) from None
    cov = np.zeros((len(rows), 6, 6))
    if rows:
        a = np.array(rows)
        cov[:, _IU6[0], _IU6[1]] = a
        cov[:, _IU6[1], _IU6[0]] = a
    return np.array(t, dtype=np.int64), cov


def write_trajectory(traj: Trajectory, path: str | Path, fmt: str = "tum") -> None:
    if fmt == "tum":
        write_tum(traj, path)
    elif fmt == "asl":
        write_asl_groundtruth(traj, path)
    elif fmt == "kitti":
        write_kitti(traj, path)
    else:
        raise InputError(f"unknown trajectory format '{fmt}' (expected one of {', '.join(FORMATS)})")


__all__ = [
    "Trajectory", "read_tum", "write_tum", "read_asl_groundtruth", "write_asl_groundtruth", "read_kitti",
    "write_kitti", "read_trajectory", "write_trajectory", "detect_format", "tum_line",
    "format_ns_as_seconds", "parse_time_seconds_to_ns", "quat_normalize", "COVARIANCE_HEADER", "covariance_line",
    "write_covariance_header", "read_covariance_csv", "attach_covariances",
]
