"""Aiding measurements (GNSS-like position fixes, UWB/WiFi ranges to known anchors) and their CSV files.

The records live here, beside their file formats, so that the simulator (:mod:`vio.sim.aiding`), the
readers and the back end (:mod:`backend.aiding`) share them without depending on each other.

Layout beside ``imu0`` in an ASL folder (all times int64 ns on the IMU clock, positions in ``G`` [m])::

    mav0/gnss0/data.csv     #timestamp [ns],p_x [m],p_y [m],p_z [m],cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,
                            arrival_timestamp [ns]
    mav0/gnss0/sensor.yaml  sensor_type: gnss, p_AinI: [x, y, z]   (antenna in the IMU frame)
    mav0/uwb0/data.csv      #timestamp [ns],anchor_id,range [m],sigma [m],arrival_timestamp [ns]
    mav0/uwb0/anchors.csv   #anchor_id,p_x [m],p_y [m],p_z [m]
    mav0/uwb0/sensor.yaml   sensor_type: uwb, p_AinI: [x, y, z]    (tag in the IMU frame)

``timestamp`` is when the quantity was measured, ``arrival_timestamp`` when it reached the estimator
(``>= timestamp``; latency = the difference). Rows are sorted by ``timestamp``. Covariances are in
m² (upper triangle, row major); ``sigma`` is a standard deviation. Readers raise
:class:`vio.errors.InputError` naming the file, the line and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError
from vio.files import read_text

Array = NDArray[np.float64]

GNSS_HEADER = ("#timestamp [ns],p_x [m],p_y [m],p_z [m],cov_xx [m^2],cov_xy [m^2],cov_xz [m^2],cov_yy [m^2],"
               "cov_yz [m^2],cov_zz [m^2],arrival_timestamp [ns]")
UWB_HEADER = "#timestamp [ns],anchor_id,range [m],sigma [m],arrival_timestamp [ns]"
ANCHORS_HEADER = "#anchor_id,p_x [m],p_y [m],p_z [m]"
_GNSS_FIELDS = ["timestamp", "p_x", "p_y", "p_z", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz",
                "arrival_timestamp"]
_UWB_FIELDS = ["timestamp", "anchor_id", "range", "sigma", "arrival_timestamp"]
_ANCHOR_FIELDS = ["anchor_id", "p_x", "p_y", "p_z"]


@dataclass(frozen=True)
class PositionFix:
    """A GNSS-like fix of the antenna position ``p_AinG = p_IinG + R_GI p_AinI`` with covariance ``cov`` (3x3, m²).

    ``t_ns``: time of validity; ``arrival_ns``: when it reached the estimator (None: at ``t_ns``).
    """

    t_ns: int
    p_G: Array
    cov: Array
    arrival_ns: int | None = None

    @property
    def arrival(self) -> int:
        return int(self.t_ns if self.arrival_ns is None else self.arrival_ns)


@dataclass(frozen=True)
class RangeMeasurement:
    """A range ``||p_IinG + R_GI p_AinI - anchor|| + n``, ``n ~ N(0, sigma²)``, to anchor ``anchor_id``."""

    t_ns: int
    anchor_id: int
    range_m: float
    sigma_m: float
    arrival_ns: int | None = None

    @property
    def arrival(self) -> int:
        return int(self.t_ns if self.arrival_ns is None else self.arrival_ns)


@dataclass
class AidingData:
    """Everything an ASL folder holds about aiding (empty lists when a stream is absent)."""

    fixes: list[PositionFix] = field(default_factory=list)
    ranges: list[RangeMeasurement] = field(default_factory=list)
    anchors: dict[int, Array] = field(default_factory=dict)
    gnss_lever_arm: Array = field(default_factory=lambda: np.zeros(3))
    uwb_lever_arm: Array = field(default_factory=lambda: np.zeros(3))



def by_arrival(*streams: list) -> list:
    """Merge measurement lists (fixes, ranges) into arrival order (what a live system sees); ties by
    measurement time."""
    merged = [m for s in streams for m in s]
    return sorted(merged, key=lambda m: (m.arrival, m.t_ns))

# ----------------------------------------------------------------------------------------------
def _rows(path: Path, n_fields: int, names: list[str]):
    for lineno, raw in enumerate(read_text(path).splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [s.strip() for s in line.split(",")]
        if len(parts) != n_fields:
            raise InputError(f"expected {n_fields} comma-separated fields ({', '.join(names)}), got {len(parts)}",
                             file=path, line=lineno)
        yield lineno, parts


def _int(tok: str, path: Path, line: int, name: str) -> int:
    try:
        return int(tok)
    except ValueError:
        raise InputError(f"expected an integer, got {tok!r}", file=path, line=line, field=name) from None


def _float(tok: str, path: Path, line: int, name: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise InputError(f"expected a number, got {tok!r}", file=path, line=line, field=name) from None
    if not math.isfinite(v):
        raise InputError(f"expected a finite number, got {tok!r}", file=path, line=line, field=name)
    return v


def _times(parts: list[str], i_t: int, i_arr: int, path: Path, line: int, prev: int | None) -> tuple[int, int]:
    t = _int(parts[i_t], path, line, "timestamp")
    arr = _int(parts[i_arr], path, line, "arrival_timestamp")
    if arr < t:
        raise InputError(f"arrival {arr} is before the measurement time {t}", file=path, line=line,
                         field="arrival_timestamp")
    if prev is not None and t < prev:
        raise InputError(f"timestamps must not decrease ({t} after {prev})", file=path, line=line, field="timestamp")
    return t, arr


def read_gnss_csv(path: str | Path) -> list[PositionFix]:
    """Position fixes from ``gnss0/data.csv`` (format in the module docstring)."""
    path = Path(path)
    out: list[PositionFix] = []
    prev = None
    for line, parts in _rows(path, len(_GNSS_FIELDS), _GNSS_FIELDS):
        t, arr = _times(parts, 0, 10, path, line, prev)
        v = [_float(parts[i], path, line, _GNSS_FIELDS[i]) for i in range(1, 10)]
        xx, xy, xz, yy, yz, zz = v[3:]
        cov = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        for i, name in ((0, "cov_xx"), (1, "cov_yy"), (2, "cov_zz")):
            if cov[i, i] <= 0:
                raise InputError("variance must be positive", file=path, line=line, field=name)
        if np.linalg.eigvalsh(cov)[0] <= 0:
            raise InputError("covariance is not positive definite", file=path, line=line, field="cov_xy")
        out.append(PositionFix(t, np.array(v[:3]), cov, arr))
        prev = t
    return out


def write_gnss_csv(path: str | Path, fixes: list[PositionFix]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [GNSS_HEADER]
    for f in sorted(fixes, key=lambda x: x.t_ns):
        c = f.cov
        vals = [*f.p_G, c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]]
        rows.append(f"{int(f.t_ns)}," + ",".join(f"{x:.9g}" for x in vals) + f",{f.arrival}")
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def read_uwb_csv(path: str | Path, anchors: dict[int, Array] | None = None) -> list[RangeMeasurement]:
    """Ranges from ``uwb0/data.csv``; with ``anchors`` every ``anchor_id`` must be known."""
    path = Path(path)
    out: list[RangeMeasurement] = []
    prev = None
    for line, parts in _rows(path, len(_UWB_FIELDS), _UWB_FIELDS):
        t, arr = _times(parts, 0, 4, path, line, prev)
        aid = _int(parts[1], path, line, "anchor_id")
        if anchors is not None and aid not in anchors:
            raise InputError(f"anchor {aid} is not in anchors.csv", file=path, line=line, field="anchor_id")
        rng = _float(parts[2], path, line, "range")
        if rng < 0:
            raise InputError("a range cannot be negative", file=path, line=line, field="range")
        sig = _float(parts[3], path, line, "sigma")
        if sig <= 0:
            raise InputError("sigma must be positive", file=path, line=line, field="sigma")
        out.append(RangeMeasurement(t, aid, rng, sig, arr))
        prev = t
    return out


def write_uwb_csv(path: str | Path, ranges: list[RangeMeasurement]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [UWB_HEADER]
    for r in sorted(ranges, key=lambda x: x.t_ns):
        rows.append(f"{int(r.t_ns)},{int(r.anchor_id)},{r.range_m:.9g},{r.sigma_m:.9g},{r.arrival}")
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def read_anchors_csv(path: str | Path) -> dict[int, Array]:
    path = Path(path)
    out: dict[int, Array] = {}
    for line, parts in _rows(path, len(_ANCHOR_FIELDS), _ANCHOR_FIELDS):
        aid = _int(parts[0], path, line, "anchor_id")
        if aid in out:
            raise InputError(f"anchor {aid} is listed twice", file=path, line=line, field="anchor_id")
        out[aid] = np.array([_float(parts[i], path, line, _ANCHOR_FIELDS[i]) for i in range(1, 4)])
    if not out:
        raise InputError("no anchors", file=path)
    return out


def write_anchors_csv(path: str | Path, anchors: dict[int, Array]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [ANCHORS_HEADER] + [f"{int(k)},{v[0]:.9g},{v[1]:.9g},{v[2]:.9g}" for k, v in sorted(anchors.items())]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def _write_sensor_yaml(path: Path, kind: str, lever: Array, comment: str) -> None:
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    d = {"sensor_type": kind, "comment": comment, "p_AinI": [float(x) for x in np.asarray(lever, float)]}
    path.write_text(yaml.safe_dump(d, sort_keys=False), encoding="utf-8")


def _read_lever(path: Path) -> Array:
    if not path.is_file():
        return np.zeros(3)
    import yaml

    try:
        d = yaml.safe_load(read_text(path)) or {}
    except yaml.YAMLError as e:
        raise InputError(f"not valid YAML: {e}", file=path) from None
    v = d.get("p_AinI", [0.0, 0.0, 0.0]) if isinstance(d, dict) else None
    try:
        arr = np.asarray(v, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"expected a list of 3 numbers, got {v!r}", file=path, field="p_AinI") from None
    if not np.all(np.isfinite(arr)):
        raise InputError("expected finite numbers", file=path, field="p_AinI")
    return arr


def _mav0(root: str | Path) -> Path:
    root = Path(root)
    return root if root.name == "mav0" else root / "mav0"


def write_aiding(root: str | Path, data: AidingData) -> None:
    """Write the streams that ``data`` holds into ``root/mav0/gnss0`` and ``root/mav0/uwb0``."""
    m = _mav0(root)
    if data.fixes:
        write_gnss_csv(m / "gnss0" / "data.csv", data.fixes)
        _write_sensor_yaml(m / "gnss0" / "sensor.yaml", "gnss", data.gnss_lever_arm,
                           "position fixes of the antenna in G; p_AinI: antenna position in the IMU frame [m]")
    if data.ranges or data.anchors:
        write_uwb_csv(m / "uwb0" / "data.csv", data.ranges)
        write_anchors_csv(m / "uwb0" / "anchors.csv", data.anchors)
        _write_sensor_yaml(m / "uwb0" / "sensor.yaml", "uwb", data.uwb_lever_arm,
                           "ranges from the tag to anchors (anchors.csv, in G); p_AinI: tag in the IMU frame [m]")


def read_aiding(root: str | Path) -> AidingData:
    """Read ``gnss0`` and ``uwb0`` if present (an absent stream gives an empty list)."""
    m = _mav0(root)
    out = AidingData()
    g = m / "gnss0" / "data.csv"
    if g.is_file():
        out.fixes = read_gnss_csv(g)
        out.gnss_lever_arm = _read_lever(m / "gnss0" / "sensor.yaml")
    u = m / "uwb0" / "data.csv"
    if u.is_file():
        out.anchors = read_anchors_csv(m / "uwb0" / "anchors.csv")
        out.ranges = read_uwb_csv(u, out.anchors)
        out.uwb_lever_arm = _read_lever(m / "uwb0" / "sensor.yaml")
    return out
