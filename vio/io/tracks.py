"""The external track file: feature observations per frame, one per line (CSV, ASL style).

Pixel form (default)::

    #timestamp [ns],cam_id,feature_id,u,v
    1403715273262142976,0,17,312.5310,208.0042
    1403715273262142976,1,17,290.1183,207.6620

``u, v`` are pixel coordinates of the raw (distorted) image. The normalised form
(``normalized=True``) has the header ``#timestamp [ns],cam_id,feature_id,x,y`` with undistorted
normalised coordinates ``x = X/Z, y = Y/Z``. Rows of one frame share the timestamp and are contiguous,
timestamps never decrease, and a stereo observation is a second row with the same ``feature_id`` and
another ``cam_id``. Reading computes the missing form (xy from uv or uv from xy) with the camera models
of the calibration, and the ages (the number of frames the feature has been seen in so far).
"""

from __future__ import annotations

import io
import logging
import math
import warnings
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError
from vio.files import load_numbers
from vio.types import CameraTracks, FrameTracks

log = logging.getLogger(__name__)

HEADER_PIXELS = "#timestamp [ns],cam_id,feature_id,u,v"
HEADER_NORMALIZED = "#timestamp [ns],cam_id,feature_id,x,y"
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


class TrackWriter:
    """Incremental writer: ``with TrackWriter(path) as w: w.write(frame_tracks)`` (one call per frame)."""

    def __init__(self, path: str | Path, normalized: bool = False) -> None:
        self.path = Path(path)
        self.normalized = bool(normalized)
        self.rows = 0
        self._fh = open(self.path, "w")  # noqa: SIM115 - closed by close()/__exit__
        self._fh.write((HEADER_NORMALIZED if self.normalized else HEADER_PIXELS) + "\n")
        self._last_t: int | None = None

    def write(self, frame: FrameTracks) -> None:
        t = int(frame.t_ns)
        if self._last_t is not None and t < self._last_t:
            raise InputError(f"frame time {t} ns is before the previous frame ({self._last_t} ns)", file=self.path)
        self._last_t = t
        fmt = "{},{},{},{:.10f},{:.10f}\n" if self.normalized else "{},{},{},{:.4f},{:.4f}\n"
        lines = []
        for cam_id in sorted(frame.cameras):
            ct = frame.cameras[cam_id]
            vals = ct.xy if self.normalized else ct.uv
            vals = np.asarray(vals, dtype=float).reshape(-1, 2)
            lines.extend(fmt.format(t, int(cam_id), int(i), a, b) for i, (a, b) in zip(ct.ids.tolist(), vals.tolist()))
        self._fh.writelines(lines)
        self.rows += len(lines)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> TrackWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def write_tracks(path: str | Path, frames: Iterable[FrameTracks], normalized: bool = False) -> int:
    """Write all ``frames`` to ``path``; returns the number of observation rows."""
    with TrackWriter(path, normalized) as w:
        for f in frames:
            w.write(f)
        return w.rows


def _header_columns(line: str) -> list[str]:
    return [c.strip().lower() for c in line.lstrip("#").split(",")]


def _decimals(tok: str) -> int:
    tok = tok.strip()
    return len(tok) - tok.index(".") - 1 if "." in tok else 0


def _parse_row(parts: list[str], path: Path, lineno: int, calib: Calibration, coord: tuple[str, str]
               ) -> tuple[int, int, int, float, float]:
    """One data row -> (t, cam_id, feature_id, a, b); InputError naming the line and field."""
    if len(parts) != 5:
        raise InputError(f"expected 5 comma-separated values (timestamp [ns], cam_id, feature_id, "
                         f"{coord[0]}, {coord[1]}), got {len(parts)}", file=path, line=lineno)
    try:
        t = int(parts[0])
    except ValueError:
        raise InputError(f"timestamp must be an integer number of nanoseconds, got '{parts[0].strip()}'",
                         file=path, line=lineno, field="timestamp") from None
    if not _INT64_MIN <= t <= _INT64_MAX:
        raise InputError(f"timestamp {t} is outside the range of int64 nanoseconds", file=path, line=lineno,
                         field="timestamp")
    try:
        cam = int(parts[1])
    except ValueError:
        raise InputError(f"cam_id must be an integer, got '{parts[1].strip()}'", file=path, line=lineno,
                         field="cam_id") from None
    if cam not in calib.cameras:
        raise InputError(f"camera {cam} is not in the calibration (cameras: "
                         f"{', '.join(map(str, calib.cam_ids))})", file=path, line=lineno, field="cam_id")
    try:
        fid = int(parts[2])
    except ValueError:
        raise InputError(f"feature_id must be an integer, got '{parts[2].strip()}'", file=path,
                         line=lineno, field="feature_id") from None
    if fid < 0:
        raise InputError(f"feature_id must be >= 0, got {fid}", file=path, line=lineno, field="feature_id")
    if fid > _INT64_MAX:
        raise InputError(f"feature_id {fid} is outside the range of int64", file=path, line=lineno,
                         field="feature_id")
    vals = []
    for k, name in ((3, coord[0]), (4, coord[1])):
        try:
            v = float(parts[k])
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise InputError(f"{name} must be a finite number, got '{parts[k].strip()}'", file=path,
                             line=lineno, field=name)
        vals.append(v)
    return t, cam, fid, vals[0], vals[1]


def _check_header(line: str, path: Path, lineno: int, normalized: bool) -> None:
    cols = _header_columns(line)
    if len(cols) != 5:
        return
    names = tuple(c.split()[0] if c else c for c in cols[3:])
    if names == ("x", "y") and not normalized:
        raise InputError("the header names normalised coordinates (x, y), but pixels (u, v) were expected: read "
                         "the file as normalised (vio run --tracks-normalized; normalized=True)", file=path,
                         line=lineno)
    if names == ("u", "v") and normalized:
        raise InputError("the header names pixel coordinates (u, v), but normalised coordinates (x, y) were "
                         "expected: read the file as pixels (vio run without --tracks-normalized; "
                         "normalized=False)", file=path, line=lineno)


def read_tracks(path: str | Path, calib: Calibration, normalized: bool = False) -> list[FrameTracks]:
    """Read a track file; every problem raises :class:`InputError` naming the file, line and field.

    ``normalized``: the file holds ``x, y`` (undistorted normalised) instead of ``u, v`` (pixels). A file
    without any observation row is an error. A last line without a line end is taken as cut by an
    interrupted writer when it does not parse or its coordinates have fewer decimals than the row before:
    it is dropped with a warning.

    A file as :class:`TrackWriter` writes it (a header, then plain numbers, every line ended, no error) is
    parsed in one vectorised pass; any other file line by line, which gives the same result or names the
    first bad line.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("track file not found", file=path)
    rows = _parse_plain(path, calib, normalized)
    if rows is None:
        rows = _parse_lines(path, calib, normalized)
    return _frames(*rows)


#: The bytes a plain data row may hold (digits, separators, sign, decimal point).
_PLAIN = np.zeros(256, dtype=bool)
_PLAIN[np.frombuffer(b"0123456789,.-\n", dtype=np.uint8)] = True
_ROW_DTYPE = np.dtype([("t", "i8"), ("cam", "i8"), ("fid", "i8"), ("a", "f8"), ("b", "f8")])

_Rows = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64],
              NDArray[np.int64]]


def _parse_plain(path: Path, calib: Calibration, normalized: bool) -> _Rows | None:
    """The rows of a plain file (see :func:`read_tracks`) with their coordinates, or None when the file is not
    plain or has a problem: then :func:`_parse_lines` reads it (and names the problem)."""
    raw = path.read_bytes()
    if not raw.endswith(b"\n"):
        return None
    skip = 0
    if raw.startswith(b"#"):                        # the header
        skip = raw.index(b"\n") + 1
        _check_header(raw[:skip].decode("utf-8", errors="replace").strip(), path, 1, normalized)
    body = np.frombuffer(raw, dtype=np.uint8, offset=skip)
    if body.size == 0 or not _PLAIN[body].all():
        return None
    n_lines = int(np.count_nonzero(body == ord("\n")))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # only blank lines: the line-by-line pass says what is wrong
            rows = np.loadtxt(io.StringIO(raw[skip:].decode("ascii")), delimiter=",", dtype=_ROW_DTYPE, ndmin=1)
    except (ValueError, OverflowError):
        return None
    if rows.shape[0] != n_lines:                    # blank lines
        return None
    t, cam, fid, a, b = (rows[k] for k in _ROW_DTYPE.names)
    if (np.any(t[1:] < t[:-1]) or np.any(fid < 0) or not np.all(np.isin(cam, list(calib.cameras)))
            or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)))):
        return None
    order = np.lexsort((fid, cam, t))               # a feature twice in a camera at one time
    ts, cs, fs = t[order], cam[order], fid[order]
    if np.any((ts[1:] == ts[:-1]) & (cs[1:] == cs[:-1]) & (fs[1:] == fs[:-1])):
        return None
    lines = np.arange(t.shape[0], dtype=np.int64) + (2 if skip else 1)
    return _coordinates(path, calib, normalized, t, cam, fid, np.stack([a, b], axis=1), lines)


def _parse_lines(path: Path, calib: Calibration, normalized: bool) -> _Rows:
    """The rows of any track file, line by line; the first problem raises :class:`InputError`."""
    coord = ("x", "y") if normalized else ("u", "v")
    t_list: list[int] = []
    cam_list: list[int] = []
    id_list: list[int] = []
    a_list: list[float] = []
    b_list: list[float] = []
    line_list: list[int] = []
    seen_frame: set[tuple[int, int]] = set()
    last_t: int | None = None
    prev_decimals: tuple[int, int] | None = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith("#"):
                if not t_list:  # the header (a comment between data rows is skipped)
                    _check_header(line, path, lineno, normalized)
                continue
            parts = line.split(",")
            cut = not raw.endswith("\n")  # only the last line can lack its line end
            try:
                t, cam, fid, a, b = _parse_row(parts, path, lineno, calib, coord)
            except InputError as e:
                if not cut:
                    raise
                log.warning("%s: last line %d is cut (no line end) and dropped: %s", path, lineno, e.reason)
                break
            decimals = (_decimals(parts[3]), _decimals(parts[4]))
            if cut and prev_decimals is not None and (decimals[0] < prev_decimals[0]
                                                      or decimals[1] < prev_decimals[1]):
                log.warning("%s: last line %d is cut (no line end, %s has fewer decimals than the line before) "
                            "and dropped", path, lineno, coord[1] if decimals[1] < prev_decimals[1] else coord[0])
                break
            prev_decimals = decimals
            if last_t is not None and t < last_t:
                raise InputError(f"timestamp {t} is before the previous row's ({last_t}); rows must be in time "
                                 "order", file=path, line=lineno, field="timestamp")
            if last_t is None or t != last_t:
                seen_frame.clear()
            key = (cam, fid)
            if key in seen_frame:
                raise InputError(f"feature {fid} appears twice in camera {cam} at t={t}", file=path, line=lineno,
                                 field="feature_id")
            seen_frame.add(key)
            last_t = t
            t_list.append(t)
            cam_list.append(cam)
            id_list.append(fid)
            a_list.append(a)
            b_list.append(b)
            line_list.append(lineno)

    if not t_list:
        raise InputError(f"no observations (expected a header line and rows timestamp [ns],cam_id,feature_id,"
                         f"{coord[0]},{coord[1]})", file=path)
    ab = np.stack([np.array(a_list), np.array(b_list)], axis=1)
    return _coordinates(path, calib, normalized, np.array(t_list, dtype=np.int64), np.array(cam_list, dtype=np.int64),
                        np.array(id_list, dtype=np.int64), ab, np.array(line_list, dtype=np.int64))


def _coordinates(path: Path, calib: Calibration, normalized: bool, t_arr: NDArray[np.int64],
                 cam_arr: NDArray[np.int64], id_arr: NDArray[np.int64], ab: NDArray[np.float64],
                 lines: NDArray[np.int64]) -> _Rows:
    """The rows with both forms of their coordinates, ``(t, cam, id, uv, xy, lines)``; an :class:`InputError`
    names the first row outside the image or that the camera model cannot map."""
    uv = np.empty_like(ab)
    xy = np.empty_like(ab)
    for cam_id in np.unique(cam_arr):
        m = cam_arr == cam_id
        cam = calib.cameras[int(cam_id)]
        if normalized:
            xy[m] = ab[m]
            with np.errstate(all="ignore"):
                uv[m] = cam.normalized_to_pixel(ab[m])
            bad = ~np.all(np.isfinite(uv[m]), axis=1)
            if np.any(bad):
                raise InputError("the point cannot be projected with the camera model", file=path,
                                 line=int(lines[m][bad][0]), field="x")
        else:
            p = ab[m]
            out = ((p[:, 0] < -1.0) | (p[:, 0] > cam.width) | (p[:, 1] < -1.0) | (p[:, 1] > cam.height))
            if np.any(out):
                k = int(np.flatnonzero(out)[0])
                raise InputError(f"pixel ({p[k, 0]:g}, {p[k, 1]:g}) is outside the {cam.width}x{cam.height} image "
                                 f"of camera {int(cam_id)}", file=path, line=int(lines[m][k]), field="u")
            uv[m] = p
            with np.errstate(all="ignore"):
                try:
                    xy[m] = cam.pixel_to_normalized(p)
                except np.linalg.LinAlgError:
                    xy[m] = np.nan
            bad = ~np.all(np.isfinite(xy[m]), axis=1)
            if np.any(bad):
                raise InputError("the pixel cannot be undistorted with the camera model", file=path,
                                 line=int(lines[m][bad][0]), field="u")
    return t_arr, cam_arr, id_arr, uv, xy, lines


def _frames(t_arr: NDArray[np.int64], cam_arr: NDArray[np.int64], id_arr: NDArray[np.int64],
            uv: NDArray[np.float64], xy: NDArray[np.float64], lines: NDArray[np.int64]) -> list[FrameTracks]:
    """Frames (contiguous runs of equal timestamps) of the rows, per camera in file order, with the ages: the
    number of frames so far (this one included) in which the feature was seen by any camera."""
    n = t_arr.shape[0]
    new_frame = np.r_[True, t_arr[1:] != t_arr[:-1]]
    frame = np.cumsum(new_frame) - 1
    by_id = np.lexsort((frame, id_arr))                 # by id, then frame
    fid, fr = id_arr[by_id], frame[by_id]
    first_of_id = np.r_[True, fid[1:] != fid[:-1]]
    seen = np.cumsum(first_of_id | np.r_[True, fr[1:] != fr[:-1]])   # counts distinct (id, frame) pairs
    group = np.maximum.accumulate(np.where(first_of_id, np.arange(n), 0))
    ages = np.empty(n, dtype=np.int64)
    ages[by_id] = seen - seen[group] + 1
    order = np.lexsort((cam_arr, frame))                # by frame, then camera, rows in file order
    f_o, c_o = frame[order], cam_arr[order]
    cuts = np.flatnonzero(np.r_[True, (f_o[1:] != f_o[:-1]) | (c_o[1:] != c_o[:-1]), True])
    ids_o, uv_o, xy_o, ages_o = id_arr[order], uv[order], xy[order], ages[order]
    t_first = t_arr[np.flatnonzero(new_frame)].tolist()
    frames = [FrameTracks(int(t), {}, frame_index=k) for k, t in enumerate(t_first)]
    for s, e in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
        cam_id = int(c_o[s])
        frames[int(f_o[s])].cameras[cam_id] = CameraTracks(cam_id, ids_o[s:e].copy(), uv_o[s:e].copy(),
                                                           xy_o[s:e].copy(), ages_o[s:e].copy())
    return frames


def check_track_times(path: str | Path, frame_times_ns: np.ndarray) -> int:
    """How many of ``frame_times_ns`` have rows in the track file (rows match a frame on its exact timestamp).

    Reads the timestamp column only (fast). An :class:`InputError` when no frame matches (tracks of another
    sequence, or another clock); a warning when fewer than half do. When the column cannot be read this
    way the check is left to :func:`read_tracks` (which names the bad line) and -1 is returned."""
    path = Path(path)
    if not path.is_file():
        raise InputError("track file not found", file=path)
    try:
        text = path.read_bytes().decode("ascii")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: read_tracks says so
            t = load_numbers(text, delimiter=",", usecols=0, dtype=np.int64, comments="#", ndmin=1)
    except (ValueError, OverflowError, UnicodeDecodeError, OSError):
        return -1
    frames = np.asarray(frame_times_ns, dtype=np.int64)
    if t.size == 0 or frames.size == 0:
        return -1
    times = np.unique(t)
    matched = int(np.count_nonzero(np.isin(frames, times)))
    if matched == 0:
        raise InputError(f"no track timestamp is the time of a frame of the sequence (tracks {times[0]} .. "
                         f"{times[-1]} ns, frames {frames[0]} .. {frames[-1]} ns): tracks of another sequence?",
                         file=path, field="timestamp")
    if matched < 0.5 * frames.size:
        log.warning("%s: only %d of the sequence's %d frames have tracks; the others get none (IMU only)", path,
                    matched, frames.size)
    return matched
