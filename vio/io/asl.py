"""Reader for ASL sequence folders (EuRoC MAV, TUM-VI; the layout :mod:`vio.io.asl_writer` writes).

Layout read::

    ROOT/mav0/imu0/data.csv                       t[ns], ω_xyz [rad/s], a_xyz [m/s²]   (required)
    ROOT/mav0/cam{k}/data.csv + data/<file>       t[ns], filename                      (one per camera)
    ROOT/mav0/cam{k}/sensor.yaml, imu0/sensor.yaml                                      (calibration; or a
    Kalibr *camchain*.yaml in mav0/, ROOT/ or ROOT/dso/ (TUM-VI) when a sensor.yaml is missing)
    ROOT/mav0/state_groundtruth_estimate0/data.csv or mocap0/data.csv                   (optional)

``ROOT`` may also be the ``mav0`` folder itself. See :mod:`vio.io.sequence_base` for the policies.
"""

from __future__ import annotations

import functools
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.errors import InputError
from vio.files import load_numbers, read_text
from vio.io.images import CorruptImageError, file_image_check, read_image_file
from vio.io.sequence_base import Sequence, SkipReport, check_imu, drop_duplicate_times, match_stereo, report_unmatched
from vio.trajectory import Trajectory, read_asl_groundtruth, read_trajectory
from vio.types import CameraFrame, ImuData

log = logging.getLogger(__name__)

IMU_COLUMNS = ["timestamp", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]


def _data_lines(text: str) -> list[tuple[int, str]]:
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s and not s.startswith("#") and not s.startswith("%"):
            out.append((n, s))
    return out


def _parse_int(tok: str, path: Path, line: int, name: str) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise InputError(f"expected an integer timestamp in ns, found '{tok}'", file=path, line=line,
                         field=name) from None
    if not -(2**63) <= v < 2**63:
        raise InputError(f"timestamp {tok} does not fit in int64 ns", file=path, line=line, field=name)
    return v


def _scan_numeric_csv(path: Path, text: str, names: list[str]) -> None:
    """Slow pass naming the first bad line; only runs when the numpy fast path failed."""
    ncols = len(names)
    for n, s in _data_lines(text):
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != ncols:
            raise InputError(f"expected {ncols} comma-separated columns ({', '.join(names)}), found {len(fields)}",
                             file=path, line=n)
        _parse_int(fields[0], path, n, names[0])
        for tok, name in zip(fields[1:], names[1:]):
            try:
                float(tok)
            except ValueError:
                raise InputError(f"expected a number, found '{tok}'", file=path, line=n, field=name) from None


def read_imu_csv(path: str | Path, max_gap_s: float | None = None, duplicates: str = "error"
                 ) -> tuple[ImuData, list[tuple[int, float]]]:
    """``imu0/data.csv`` -> (ImuData, gaps). Validates columns, numbers, finiteness and time order
    (``duplicates="drop"`` drops samples repeating the previous timestamp instead of raising).

    Fast path: one ``np.loadtxt`` call; on failure a line-by-line pass names the bad line."""
    path = Path(path)
    if path.is_dir():
        path = path / "data.csv"
    text = read_text(path, "IMU file")
    data_lines = None
    if not text.strip():
        raise InputError("empty file (expected a header line and IMU samples t[ns],ω_xyz,a_xyz)", file=path)
    dtype = np.dtype([("t", np.int64), ("v", np.float64, 6)])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = load_numbers(text, delimiter=",", comments=("#", "%"), dtype=dtype, ndmin=1)
    except (ValueError, OverflowError) as e:
        _scan_numeric_csv(path, text, IMU_COLUMNS)
        raise InputError(f"cannot parse IMU samples: {e}", file=path) from None
    if a.shape[0] == 0:
        raise InputError("no IMU samples (the file holds only a header or comments)", file=path)
    imu = ImuData(a["t"].copy(), a["v"][:, :3].copy(), a["v"][:, 3:].copy())
    if duplicates not in ("error", "drop"):
        raise InputError(f"imu_duplicates must be 'error' or 'drop', not {duplicates!r}", field="imu_duplicates")
    ok = np.isfinite(a["v"]).all() and (np.diff(imu.t_ns) > 0).all()
    if not ok or max_gap_s is not None:
        data_lines = np.array([n for n, _ in _data_lines(text)], dtype=np.int64)
    if duplicates == "drop":
        imu, data_lines = drop_duplicate_times(imu, str(path), data_lines)
    gaps = check_imu(imu, str(path), data_lines, max_gap_s)
    return imu, gaps


def read_camera_csv(path: str | Path) -> tuple[NDArray[np.int64], list[str], list[int]]:
    """``cam{k}/data.csv`` -> (times, file names, line numbers)."""
    path = Path(path)
    text = read_text(path, "camera list")
    if not text.strip():
        raise InputError("empty file (expected a header line and rows t[ns],filename)", file=path)
    t, names, lines = [], [], []
    for n, s in _data_lines(text):
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 2:
            raise InputError(f"expected 2 comma-separated columns (timestamp, filename), found {len(fields)}",
                             file=path, line=n)
        t.append(_parse_int(fields[0], path, n, "timestamp"))
        if not fields[1]:
            raise InputError("empty filename", file=path, line=n, field="filename")
        names.append(fields[1])
        lines.append(n)
    if not t:
        raise InputError("no images listed (the file holds only a header or comments)", file=path)
    ta = np.array(t, dtype=np.int64)
    d = np.diff(ta)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate" if d[i - 1] == 0 else "non-monotonic"
        raise InputError(f"{kind} timestamp: {ta[i]} ns does not come after {ta[i - 1]} ns "
                         "(expected strictly increasing times)", file=path, line=lines[i], field="timestamp")
    return ta, names, lines


def load_checked_image(path: str, cam_id: int, t_ns: int, size: tuple[int, int],
                       skipped: SkipReport | None = None) -> NDArray[np.uint8]:
    """Decode one image and check its size (a picklable ``CameraFrame`` loader when wrapped in a partial).

    A corrupt image is added to ``skipped`` and raises :class:`CorruptImageError`."""
    try:
        img = read_image_file(path)
    except CorruptImageError as e:
        if skipped is not None:
            skipped.add(t_ns, cam_id, path, e.reason)
        raise
    if (img.shape[1], img.shape[0]) != tuple(size):
        reason = _size_problem((img.shape[1], img.shape[0]), size, cam_id)
        if skipped is not None:
            skipped.add(t_ns, cam_id, path, reason)
        raise CorruptImageError(reason, file=path)
    return img


def _size_problem(size: tuple[int, int], want: tuple[int, int], cam_id: int) -> str:
    return f"image is {size[0]}x{size[1]} but the calibration of cam{cam_id} says {want[0]}x{want[1]}"


def find_mav0(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise InputError("sequence folder not found", file=p)
    if (p / "mav0").is_dir():
        return p / "mav0"
    if p.is_dir() and ((p / "imu0").is_dir() or any(p.glob("cam*"))):
        return p
    raise InputError("not an ASL sequence folder (expected ROOT/mav0/imu0 and ROOT/mav0/cam0)", file=p)


class AslSequence(Sequence):
    """An ASL folder opened by :func:`vio.io.sequence.open_sequence`."""

    format = "asl"

    def __init__(self, path: str | Path, cameras: list[int] | None = None, *,
                 calib: Calibration | str | Path | None = None, imu_calib: str | Path | None = None,
                 groundtruth: str | Path | Trajectory | bool | None = None, stereo_tolerance_ns: int = 0,
                 missing_images: str = "error", max_imu_gap_s: float | None = None,
                 imu_duplicates: str = "error", check_image_size: bool = True, **unknown: Any) -> None:
        if unknown:
            raise InputError(f"unknown option(s) for an ASL folder: {', '.join(sorted(unknown))}", file=path)
        if missing_images not in ("error", "skip"):
            raise InputError(f"missing_images must be 'error' or 'skip', not {missing_images!r}",
                             field="missing_images")
        root = Path(path)
        mav0 = find_mav0(root)
        found = sorted(int(p.name[3:]) for p in mav0.glob("cam*")
                       if p.name[3:].isdigit() and (p / "data.csv").exists())
        cam_ids = found if cameras is None else [int(k) for k in cameras]
        if not cam_ids:
            raise InputError("no camera found (expected mav0/cam0/data.csv)", file=mav0)
        for k in cam_ids:
            if k not in found:
                raise InputError(f"camera {k} requested but not found (cameras with data.csv: {found})",
                                 file=mav0 / f"cam{k}" / "data.csv")
        calib_obj = _load_calib(calib, imu_calib, mav0, cam_ids)

        imu, gaps = read_imu_csv(mav0 / "imu0" / "data.csv", max_imu_gap_s, imu_duplicates)

        times, self._names, self._dirs, self._lines = {}, {}, {}, {}
        for k in cam_ids:
            csv = mav0 / f"cam{k}" / "data.csv"
            t, names, lines = read_camera_csv(csv)
            times[k], self._names[k], self._lines[k] = t, names, lines
            self._dirs[k] = str(mav0 / f"cam{k}" / "data")
        frame_t, idx, unmatched = match_stereo(times, stereo_tolerance_ns)
        report_unmatched(unmatched, {k: len(t) for k, t in times.items()}, len(frame_t))
        self._idx = idx
        self._cam_csv = {k: str(mav0 / f"cam{k}" / "data.csv") for k in cam_ids}

        gt = None
        if isinstance(groundtruth, Trajectory):
            gt = groundtruth
        elif groundtruth is False:
            gt = None
        elif groundtruth is not None and groundtruth is not True:
            gt = read_trajectory(groundtruth)
        else:
            for name in ("state_groundtruth_estimate0", "mocap0"):  # (leica0 is position-only)
                f = mav0 / name / "data.csv"
                if f.exists():
                    gt = read_asl_groundtruth(f)
                    break
        super().__init__(root, calib_obj, cam_ids, imu, frame_t, gt, unmatched, gaps)
        self._mav0 = mav0
        self._check_size = bool(check_image_size)

        keep = self._check_files(missing_images)
        if keep is not None:
            self.frame_times_ns = self.frame_times_ns[keep]
            self._idx = {k: v[keep] for k, v in self._idx.items()}
        if check_image_size and self.num_frames:
            self._check_sizes()

    # ------------------------------------------------------------------------------------------
    def _path(self, k: int, j: int) -> str:
        return os.path.join(self._dirs[k], self._names[k][j])

    def _check_files(self, policy: str) -> NDArray[np.bool_] | None:
        keep = np.ones(self.num_frames, dtype=bool)
        exists = os.path.exists
        for k in self.cam_ids:
            for i, j in enumerate(self._idx[k]):
                p = self._path(k, int(j))
                if not exists(p):
                    if policy == "error":
                        raise InputError(f"image {p} is listed but does not exist (to skip such frames: "
                                         "--missing-images skip; missing_images='skip')", file=self._cam_csv[k],
                                         line=self._lines[k][int(j)], field="filename")
                    keep[i] = False
                    self.skipped.add(int(self.frame_times_ns[i]), k, p, "image listed but missing")
        return None if keep.all() else keep

    def _check_sizes(self) -> None:
        for k in self.cam_ids:
            cam = self.calib.cameras[k]
            p = self._path(k, int(self._idx[k][0]))
            _, size, _ = file_image_check(p)
            if size is None:
                try:
                    img = read_image_file(p)
                except CorruptImageError:
                    continue  # the frame will be skipped while streaming
                size = (img.shape[1], img.shape[0])
            if size != (cam.width, cam.height):
                raise InputError(f"image is {size[0]}x{size[1]} but the calibration of cam{k} says "
                                 f"{cam.width}x{cam.height} (resolution in cam{k}/sensor.yaml)", file=p)

    def _loader(self, k: int, path: str, t_ns: int):
        cam = self.calib.cameras[k]
        return functools.partial(load_checked_image, path, k, t_ns, (cam.width, cam.height), self.skipped)

    def _frame(self, i: int) -> CameraFrame | None:
        t = int(self.frame_times_ns[i])
        f = CameraFrame(t_ns=t, index=i)
        for k in self.cam_ids:
            p = self._path(k, int(self._idx[k][i]))
            problem = self._file_problem(k, p)
            if problem:
                self.skipped.add(t, k, p, problem)
                return None
            f.loaders[k] = self._loader(k, p, t)
            f.paths[k] = p
        return f

    def _file_problem(self, k: int, path: str) -> str | None:
        """What the cheap check (header and trailer, no decoding) finds wrong with an image file, or None."""
        _, size, problem = file_image_check(path)
        cam = self.calib.cameras[k]
        if problem is None and self._check_size and size is not None and size != (cam.width, cam.height):
            problem = _size_problem(size, (cam.width, cam.height), k)
        return problem

    def scan_images(self) -> int:
        """Run the cheap check of every frame's images now (what streaming does frame by frame): unusable
        files are counted in ``skipped``. Returns the number of frames that would be skipped."""
        before = self.skipped.count
        bad = 0
        for i in range(self.num_frames):
            t = int(self.frame_times_ns[i])
            for k in self.cam_ids:
                p = self._path(k, int(self._idx[k][i]))
                problem = self._file_problem(k, p)
                if problem:
                    self.skipped.add(t, k, p, problem)
                    bad += 1
                    break
        log.debug("%s: image scan: %d new skipped frame(s)", self.path, self.skipped.count - before)
        return bad

    def image_path(self, i: int, cam_id: int) -> str:
        """Path of frame ``i``'s image of camera ``cam_id``."""
        return self._path(cam_id, int(self._idx[cam_id][i]))

    def info(self) -> dict[str, Any]:
        out = super().info()
        for k in self.cam_ids:
            c = out["cameras"][f"cam{k}"]
            c["listed"] = len(self._names[k])
            c["folder"] = self._dirs[k]
        return out


def _load_calib(calib: Calibration | str | Path | None, imu_calib: str | Path | None, mav0: Path,
                cam_ids: list[int]) -> Calibration:
    from vio.io.calib import load_yaml, read_calibration, read_euroc_calibration

    if calib is None:
        chains = [p for d in (mav0, mav0.parent, mav0.parent / "dso") for p in sorted(d.glob("*camchain*.yaml"))]
        if chains and not all((mav0 / f"cam{k}" / "sensor.yaml").exists() for k in cam_ids):
            log.info("no cam*/sensor.yaml: using the Kalibr calibration %s", chains[0])
            c = read_calibration(chains[0], imu_calib, cam_ids)  # TUM-VI keeps it in dso/camchain.yaml
        else:
            c = read_euroc_calibration(mav0, cam_ids)
            # sensor.yaml has no camera-IMU time offset; a Kalibr camchain beside it may (vio simulate writes one)
            for chain in chains:
                cam0 = (load_yaml(chain) or {}).get("cam0")
                if isinstance(cam0, dict) and "timeshift_cam_imu" in cam0:
                    c.time_offset_s = float(cam0["timeshift_cam_imu"])
                    if c.time_offset_s:
                        log.info("camera-IMU time offset %.3f ms from %s", c.time_offset_s * 1e3, chain)
                    break
    elif isinstance(calib, Calibration):
        c = calib
    else:
        c = read_calibration(calib, imu_calib, cam_ids)
    missing = [k for k in cam_ids if k not in c.cameras]
    if missing:
        raise InputError(f"no calibration for camera(s) {missing} (calibration has {c.cam_ids})", file=mav0)
    return c.restrict(cam_ids)
