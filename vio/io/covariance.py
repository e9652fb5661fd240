"""``covariance.csv``: per-frame 6x6 pose covariance over ``[δp (G), δθ (right, body)]``.

One line per frame: ``t_ns`` then the 21 upper-triangle entries, row by row
(``c_00, c_01, ..., c_05, c_11, ..., c_55``). Written incrementally by the pipeline.
"""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from vio.errors import InputError

_IU = np.triu_indices(6)
HEADER = "#timestamp [ns]," + ",".join(f"c_{i}{j}" for i, j in zip(*_IU))


def covariance_line(t_ns: int, cov: NDArray[np.float64]) -> str:
    return ",".join([str(int(t_ns))] + [repr(float(v)) for v in np.asarray(cov)[_IU]])


def write_covariance_header(fh: TextIO) -> None:
    fh.write(HEADER + "\n")


def read_covariance_csv(path: str | Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Return ``(t_ns (N,), cov (N, 6, 6))``."""
    path = Path(path)
    t, rows = [], []
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError("file not found", file=path) from None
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
        cov[:, _IU[0], _IU[1]] = a
        cov[:, _IU[1], _IU[0]] = a
    return np.array(t, dtype=np.int64), cov
