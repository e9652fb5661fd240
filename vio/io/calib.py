"""Calibration files -> :class:`vio.calib.Calibration`.

Two layouts are read, both with ``yaml.safe_load`` only:

* EuRoC / ASL ``mav0/cam{k}/sensor.yaml`` + ``mav0/imu0/sensor.yaml`` (OpenCV-style ``%YAML:1.0`` header and
  ``!!opencv-matrix`` tags are accepted). ``T_BS`` maps sensor points into the body frame, so
  ``T_IC = T_BS(imu)^-1 T_BS(cam)`` (EuRoC's body frame is the IMU, whose ``T_BS`` is the identity).
* Kalibr ``camchain.yaml`` (``T_cam_imu`` maps IMU points into the camera: ``T_IC = T_cam_imu^-1``;
  ``timeshift_cam_imu`` is the time offset, ``t_imu = t_cam + shift``) + ``imu.yaml`` (nested under ``imu0:`` or flat).

Every problem raises :class:`vio.errors.InputError` naming the file and the field.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vio.calib import Calibration
from vio.camera import CameraModel, make_camera
from vio.errors import InputError
from vio.files import read_text
from vio.imu import ImuNoise

log = logging.getLogger(__name__)

#: Largest accepted ``|R^T R - I|`` of a rotation block in a calibration file.
ROTATION_TOLERANCE = 1e-3

_OPENCV_TAG = re.compile(r"!!opencv-[a-z-]+")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping with the safe loader; OpenCV's ``%YAML:1.0`` directive and tags are tolerated."""
    import yaml

    path = Path(path)
    lines = read_text(path, "calibration file").splitlines()
    # OpenCV writes "%YAML:1.0", which is not a valid YAML directive: blank it (keeps line numbers).
    lines = ["" if ln.lstrip().startswith("%YAML") else _OPENCV_TAG.sub("", ln) for ln in lines]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise InputError(f"malformed YAML: {problem}", file=path,
                         line=None if mark is None else mark.line + 1) from None
    except (ValueError, TypeError, RecursionError) as e:  # e.g. huge exponents in timestamps
        raise InputError(f"malformed YAML: {e}", file=path) from None
    if data is None:
        raise InputError("empty YAML file (expected a mapping of calibration fields)", file=path)
    if not isinstance(data, dict):
        raise InputError(f"expected a YAML mapping of calibration fields, found a {type(data).__name__}",
                         file=path)
    return data


# ----------------------------------------------------------------------------------------------
# typed field access
# ----------------------------------------------------------------------------------------------
def _require(d: dict, key: str, path: Path, prefix: str = "") -> Any:
    if key not in d:
        raise InputError("missing field", file=path, field=prefix + key)
    return d[key]


def _number(v: Any, path: Path, name: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise InputError(f"expected a number, found {v!r}", file=path, field=name)
    try:
        x = float(v)
    except (ValueError, OverflowError):
        raise InputError(f"expected a number, found {v!r}", file=path, field=name) from None
    if not np.isfinite(x):
        raise InputError(f"expected a finite number, found {v!r}", file=path, field=name)
    if positive and x <= 0:
        raise InputError(f"expected a positive number, found {v!r}", file=path, field=name)
    return x


def _numbers(v: Any, path: Path, name: str, n: int | None = None) -> NDArray[np.float64]:
    if isinstance(v, dict) and "data" in v:  # OpenCV matrix {rows, cols, data}
        v = v["data"]
    if not isinstance(v, (list, tuple)):
        raise InputError(f"expected a list of numbers, found {v!r}"[:200], file=path, field=name)
    flat: list[Any] = []
    for item in v:
        if isinstance(item, (list, tuple)):
            flat.extend(item)
        else:
            flat.append(item)
    out = np.array([_number(x, path, name) for x in flat], dtype=float)
    if n is not None and out.size != n:
        raise InputError(f"expected {n} numbers, found {out.size}", file=path, field=name)
    return out


def _transform(v: Any, path: Path, name: str) -> NDArray[np.float64]:
    T = _numbers(v, path, name, 16).reshape(4, 4)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"last row of a 4x4 transform must be [0, 0, 0, 1], found {T[3].tolist()}",
                         file=path, field=name)
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise InputError(f"rotation block is not a rotation (|RᵀR - I| = {err:.2e}, det = {np.linalg.det(R):.3f})",
                         file=path, field=name)
    return T


def _resolution(v: Any, path: Path, name: str = "resolution") -> tuple[int, int]:
    r = _numbers(v, path, name, 2)
    if np.any(r <= 0) or np.any(r != np.round(r)) or np.any(r > 100_000):
        raise InputError(f"expected [width, height] in whole pixels, found {r.tolist()}", file=path, field=name)
    return int(r[0]), int(r[1])


def _camera(model: Any, intrinsics: Any, resolution: Any, dist_model: Any, dist: Any, path: Path) -> CameraModel:
    if not isinstance(model, str):
        raise InputError(f"expected a camera model name, found {model!r}", file=path, field="camera_model")
    if not isinstance(dist_model, str):
        raise InputError(f"expected a distortion model name, found {dist_model!r}", file=path,
                         field="distortion_model")
    w, h = _resolution(resolution, path)
    intr = _numbers(intrinsics, path, "intrinsics")
    d = _numbers(dist, path, "distortion_coefficients") if dist is not None else np.zeros(0)
    cam = make_camera(model, intr, w, h, dist_model, d, source=str(path))
    if np.any(cam.intrinsics[:2] <= 0):
        raise InputError(f"focal lengths must be positive, found {cam.intrinsics[:2].tolist()}", file=path,
                         field="intrinsics")
    return cam


# ----------------------------------------------------------------------------------------------
# EuRoC / ASL sensor.yaml
# ----------------------------------------------------------------------------------------------
def read_euroc_camera(path: str | Path) -> tuple[CameraModel, NDArray[np.float64], float]:
    """``cam{k}/sensor.yaml`` -> (camera, T_BS (camera -> body), rate_hz)."""
    path = Path(path)
    d = load_yaml(path)
    st = d.get("sensor_type", "camera")
    if st != "camera":
        raise InputError(f"expected sensor_type 'camera', found {st!r}", file=path, field="sensor_type")
    cam = _camera(_require(d, "camera_model", path), _require(d, "intrinsics", path),
                  _require(d, "resolution", path), d.get("distortion_model", "none"),
                  d.get("distortion_coefficients"), path)
    T = _transform(_require(d, "T_BS", path), path, "T_BS")
    rate = _number(d.get("rate_hz", 20.0), path, "rate_hz", positive=True)
    return cam, T, rate


def read_euroc_imu(path: str | Path) -> tuple[ImuNoise, NDArray[np.float64]]:
    """``imu0/sensor.yaml`` -> (noise, T_BS (imu -> body))."""
    path = Path(path)
    d = load_yaml(path)
    st = d.get("sensor_type", "imu")
    if st != "imu":
        raise InputError(f"expected sensor_type 'imu', found {st!r}", file=path, field="sensor_type")
    noise = _imu_noise(d, path, rate_key="rate_hz")
    T = _transform(d["T_BS"], path, "T_BS") if "T_BS" in d else np.eye(4)
    return noise, T


def _imu_noise(d: dict, path: Path, rate_key: str, prefix: str = "") -> ImuNoise:
    def num(key: str) -> float:
        return _number(_require(d, key, path, prefix), path, prefix + key, positive=True)

    return ImuNoise(gyro_noise=num("gyroscope_noise_density"), gyro_walk=num("gyroscope_random_walk"),
                    accel_noise=num("accelerometer_noise_density"), accel_walk=num("accelerometer_random_walk"),
                    rate_hz=num(rate_key))


def read_euroc_calibration(mav0: str | Path, cam_ids: list[int] | None = None) -> Calibration:
    """Calibration of an ASL folder (``ROOT`` or ``ROOT/mav0``) from its ``sensor.yaml`` files.

    ``cam_ids`` None reads every ``cam*`` folder that has a ``sensor.yaml``.
    """
    mav0 = Path(mav0)
    if (mav0 / "mav0").is_dir():
        mav0 = mav0 / "mav0"
    if not mav0.is_dir():
        raise InputError("ASL folder not found (expected ROOT/mav0 with cam*/ and imu0/)", file=mav0)
    if cam_ids is None:
        cam_ids = sorted(int(p.parent.name[3:]) for p in mav0.glob("cam*/sensor.yaml") if p.parent.name[3:].isdigit())
        if not cam_ids:
            raise InputError("no camera calibration found (expected cam0/sensor.yaml)", file=mav0)
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    if imu_yaml.exists():
        noise, T_BI = read_euroc_imu(imu_yaml)
    else:
        log.warning("%s missing: using the default (EuRoC ADIS16448) IMU noise", imu_yaml)
        noise, T_BI = ImuNoise(), np.eye(4)
    from vio.geometry import transform_inverse

    T_IB = transform_inverse(T_BI)
    cams, T_IC = {}, {}
    rate = 20.0
    for k in cam_ids:
        cam, T_BC, rate_k = read_euroc_camera(mav0 / f"cam{k}" / "sensor.yaml")
        cams[k] = cam
        T_IC[k] = T_IB @ T_BC
        if k == cam_ids[0]:
            rate = rate_k
    return Calibration(cams, T_IC, noise, 0.0, rate)


# ----------------------------------------------------------------------------------------------
# Kalibr camchain.yaml + imu.yaml
# ----------------------------------------------------------------------------------------------
def read_kalibr_imu(path: str | Path) -> ImuNoise:
    """Kalibr ``imu.yaml`` (``imu0: {...}`` or the flat older form)."""
    path = Path(path)
    d = load_yaml(path)
    prefix = ""
    if "imu0" in d:
        if not isinstance(d["imu0"], dict):
            raise InputError("expected a mapping", file=path, field="imu0")
        d, prefix = d["imu0"], "imu0."
    rate_key = "update_rate" if "update_rate" in d else "rate_hz"
    return _imu_noise(d, path, rate_key, prefix)


def read_kalibr_camchain(path: str | Path, imu_yaml: str | Path | None = None,
                         cam_ids: list[int] | None = None) -> Calibration:
    """Kalibr ``camchain-imucam.yaml`` (+ optional ``imu.yaml``; default noise otherwise).

    A camera without ``T_cam_imu`` but with ``T_cn_cnm1`` is chained to the previous camera."""
    path = Path(path)
    d = load_yaml(path)
    keys = sorted((k for k in d if isinstance(k, str) and re.fullmatch(r"cam\d+", k)), key=lambda k: int(k[3:]))
    if not keys:
        raise InputError("no cameras (expected keys cam0, cam1, ...)", file=path)
    from vio.geometry import transform_inverse

    cams, T_IC = {}, {}
    chain: dict[int, NDArray[np.float64]] = {}  # T_IC of every camera read so far (also the unrequested)
    offset = 0.0
    for n, key in enumerate(keys):
        k = int(key[3:])
        c = d[key]
        if not isinstance(c, dict):
            raise InputError("expected a mapping of camera fields", file=path, field=key)
        prev_k = int(keys[n - 1][3:]) if n > 0 else None
        if "T_cam_imu" in c:
            T = transform_inverse(_transform(c["T_cam_imu"], path, f"{key}.T_cam_imu"))
        elif "T_cn_cnm1" in c and prev_k in chain:
            # camera n from camera n-1: T_I_Cn = T_I_Cn-1 · T_Cn_Cn-1^-1
            T = chain[prev_k] @ transform_inverse(_transform(c["T_cn_cnm1"], path, f"{key}.T_cn_cnm1"))
        else:
            raise InputError("missing field (camera-IMU extrinsics; run kalibr_calibrate_imu_camera)", file=path,
                             field=f"{key}.T_cam_imu")
        chain[k] = T
        if n == 0 and "timeshift_cam_imu" in c:
            offset = _number(c["timeshift_cam_imu"], path, f"{key}.timeshift_cam_imu")
        if cam_ids is not None and k not in cam_ids:
            continue
        cams[k] = _camera(_require(c, "camera_model", path, key + "."), _require(c, "intrinsics", path, key + "."),
                          _require(c, "resolution", path, key + "."), c.get("distortion_model", "none"),
                          c.get("distortion_coeffs"), path)
        T_IC[k] = T
    if cam_ids is not None:
        missing = sorted(set(cam_ids) - set(cams))
        if missing:
            raise InputError(f"camera(s) {missing} requested but not in the camchain (has {keys})", file=path)
    noise = read_kalibr_imu(imu_yaml) if imu_yaml is not None else ImuNoise()
    return Calibration(cams, T_IC, noise, offset, 20.0)


def topics_from_camchain(path: str | Path) -> dict[int, str]:
    """``{cam_id: rostopic}`` of a Kalibr camchain (used to pick bag topics)."""
    d = load_yaml(path)
    out = {}
    for key, c in d.items():
        if isinstance(key, str) and re.fullmatch(r"cam\d+", key) and isinstance(c, dict) \
                and isinstance(c.get("rostopic"), str):
            out[int(key[3:])] = c["rostopic"]
    return out


def read_calibration(path: str | Path, imu_yaml: str | Path | None = None,
                     cam_ids: list[int] | None = None) -> Calibration:
    """Any supported calibration: an ASL folder, a ``sensor.yaml`` folder, or a Kalibr camchain file.

    For a camchain, ``imu_yaml`` defaults to an ``*imu*.yaml`` beside it when there is exactly one.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("calibration not found (expected an ASL folder or a Kalibr camchain.yaml)", file=path)
    if path.is_dir():
        return read_euroc_calibration(path, cam_ids)
    d = load_yaml(path)
    if any(isinstance(k, str) and re.fullmatch(r"cam\d+", k) for k in d):
        if imu_yaml is None:
            cands = [p for p in path.parent.glob("*imu*.yaml") if p != path and "camchain" not in p.name]
            if len(cands) == 1:
                imu_yaml = cands[0]
        return read_kalibr_camchain(path, imu_yaml, cam_ids)
    if d.get("sensor_type") == "camera" or "camera_model" in d:
        cam, T_BC, rate = read_euroc_camera(path)
        return Calibration({0: cam}, {0: T_BC}, ImuNoise(), 0.0, rate)
    raise InputError("not a calibration file: expected Kalibr keys cam0, cam1, ... or EuRoC camera fields",
                     file=path)


def write_kalibr_camchain(path: str | Path, calib: Calibration, imu_path: str | Path | None = None, *,
                          comment: str = "", imu_comment: str = "", rostopics: bool = False) -> Path:
    """Write ``calib`` as a Kalibr ``camchain-imucam.yaml`` (``T_cam_imu`` = ``T_CI``, ``timeshift_cam_imu`` = the
    time offset ``t_imu = t_cam + shift``) and, with ``imu_path``, its IMU noise as a Kalibr ``imu.yaml``;
    :func:`read_kalibr_camchain` reads them back. ``comment``: a first line (``# ...``) of each file;
    ``rostopics``: add ``/cam{k}/image_raw`` and ``/imu0`` topics."""
    import yaml

    from vio.geometry import transform_inverse

    chain: dict[str, Any] = {}
    for k in calib.cam_ids:
        cam = calib.cameras[k]
        chain[f"cam{k}"] = {"camera_model": cam.model_name, "intrinsics": [float(v) for v in cam.intrinsics],
                            "distortion_model": cam.distortion_name,
                            "distortion_coeffs": [float(v) for v in cam.distortion],
                            "resolution": [int(cam.width), int(cam.height)],
                            "T_cam_imu": [[float(v) for v in row] for row in transform_inverse(calib.T_IC[k])],
                            "timeshift_cam_imu": float(calib.time_offset_s),
                            **({"rostopic": f"/cam{k}/image_raw"} if rostopics else {})}
    path = Path(path)
    path.write_text((f"# {comment}\n" if comment else "") + yaml.safe_dump(chain, sort_keys=False))
    if imu_path is not None:
        n = calib.imu
        imu = {"imu0": {"accelerometer_noise_density": n.accel_noise, "accelerometer_random_walk": n.accel_walk,
                        "gyroscope_noise_density": n.gyro_noise, "gyroscope_random_walk": n.gyro_walk,
                        "update_rate": n.rate_hz, **({"rostopic": "/imu0"} if rostopics else {})}}
        Path(imu_path).write_text((f"# {imu_comment}\n" if imu_comment else "")
                                  + yaml.safe_dump(imu, sort_keys=False))
    return path
