"""Camera models: projection, unprojection, their Jacobians, undistortion.

A model maps a point ``P_C = [X, Y, Z]`` in the camera frame (z forward, x right, y down) to a pixel
``uv``. Every model goes through undistorted normalised coordinates ``xy = [X/Z, Y/Z]``:
``uv = K(distort(xy))``. Models:

* :class:`PinholeRadtan` — pinhole with radial-tangential distortion ``[k1, k2, p1, p2]``
  (EuRoC ``radial-tangential``, Kalibr ``radtan``, OpenCV's model with k3 = 0);
* :class:`PinholeEquidistant` — pinhole with Kannala-Brandt equidistant distortion ``[k1..k4]``
  (Kalibr ``equidistant``, TUM-VI, OpenCV fisheye);
* :class:`Pinhole` — no distortion;
* :class:`DoubleSphere` — the double sphere model (Usenko et al. 2018) ``[ξ, α]`` for wide-angle and fisheye
  lenses (Kalibr / Basalt ``ds``); it projects points with ``Z <= 0`` too, within its valid region.

Jacobians are analytic and tested against numerical ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vio.errors import InputError

Array = NDArray[np.float64]


@dataclass
class CameraModel:
    """Base: intrinsics ``[fx, fy, cx, cy]``, image ``width x height``, distortion coefficients."""

    intrinsics: Array
    width: int
    height: int
    distortion: Array = field(default_factory=lambda: np.zeros(0))
    model_name: str = "pinhole"
    distortion_name: str = "none"
    #: The distortion coefficients a model needs, by name, and what the message calls them (empty: any).
    COEFFICIENTS: ClassVar[tuple[str, ...]] = ()
    DISTORTION: ClassVar[str] = "distortion"

    def __post_init__(self) -> None:
        self.intrinsics = np.asarray(self.intrinsics, dtype=float).reshape(4)
        self.distortion = np.asarray(self.distortion, dtype=float).reshape(-1)
        n = len(self.COEFFICIENTS)
        if n and self.distortion.size != n:
            raise InputError(f"{self.DISTORTION} needs {n} coefficients [{', '.join(self.COEFFICIENTS)}], "
                             f"got {self.distortion.size}", field="distortion_coefficients")

    @property
    def K(self) -> Array:
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    # distortion in normalised coordinates; overridden by subclasses -----------------------------
    def distort(self, xy: ArrayLike) -> Array:
        return np.asarray(xy, dtype=float)

    def distort_jacobian(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        return np.broadcast_to(np.eye(2), xy.shape[:-1] + (2, 2)).copy()

    def undistort(self, xy_d: ArrayLike, iterations: int = 20) -> Array:
        """Invert :meth:`distort` by Gauss-Newton (a few iterations converge for real lenses)."""
        xy_d = np.asarray(xy_d, dtype=float)
        xy = xy_d.copy()
        for _ in range(iterations):
            r = self.distort(xy) - xy_d
            J = self.distort_jacobian(xy)
            step = np.linalg.solve(J, r[..., None])[..., 0]
            xy = xy - step
            if np.max(np.abs(step), initial=0.0) < 1e-12:
                break
        return xy

    # pixels <-> normalised ---------------------------------------------------------------------
    def normalized_to_pixel(self, xy: ArrayLike) -> Array:
        """Undistorted normalised coordinates -> raw pixels."""
        fx, fy, cx, cy = self.intrinsics
        d = self.distort(xy)
        return np.stack([fx * d[..., 0] + cx, fy * d[..., 1] + cy], axis=-1)

    def pixel_to_normalized(self, uv: ArrayLike) -> Array:
        """Raw pixels -> undistorted normalised coordinates (``undistortPoints``)."""
        uv = np.asarray(uv, dtype=float)
        fx, fy, cx, cy = self.intrinsics
        xd = np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], axis=-1)
        return self.undistort(xd)

    def normalized_to_pixel_jacobian(self, xy: ArrayLike) -> Array:
        """``∂uv/∂xy`` (..., 2, 2)."""
        fx, fy = self.intrinsics[:2]
        return np.array([[fx, 0.0], [0.0, fy]]) @ self.distort_jacobian(xy)

    # 3D ----------------------------------------------------------------------------------------
    def project(self, P_C: ArrayLike) -> Array:
        """Camera-frame points (..., 3) -> pixels (..., 2). Points must have ``Z > 0``."""
        P = np.asarray(P_C, dtype=float)
        return self.normalized_to_pixel(P[..., :2] / P[..., 2:3])

    def project_jacobian(self, P_C: ArrayLike) -> Array:
        """``∂uv/∂P_C`` (..., 2, 3)."""
        P = np.asarray(P_C, dtype=float)
        X, Y, Z = P[..., 0], P[..., 1], P[..., 2]
        zi = 1.0 / Z
        Jn = np.zeros(P.shape[:-1] + (2, 3))
        Jn[..., 0, 0] = zi
        Jn[..., 1, 1] = zi
        Jn[..., 0, 2] = -X * zi * zi
        Jn[..., 1, 2] = -Y * zi * zi
        return self.normalized_to_pixel_jacobian(P[..., :2] * zi[..., None]) @ Jn

    def unproject(self, uv: ArrayLike) -> Array:
        """Pixels -> unit bearing vectors in the camera frame (..., 3)."""
        xy = self.pixel_to_normalized(uv)
        b = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return b / np.linalg.norm(b, axis=-1, keepdims=True)

    def in_image(self, uv: ArrayLike, border: float = 0.0) -> NDArray[np.bool_]:
        uv = np.asarray(uv, dtype=float)
        return ((uv[..., 0] >= border) & (uv[..., 0] <= self.width - 1 - border)
                & (uv[..., 1] >= border) & (uv[..., 1] <= self.height - 1 - border))

    # images ------------------------------------------------------------------------------------
    def undistort_maps(self, K_new: ArrayLike | None = None) -> tuple[Array, Array]:
        """Maps for ``cv2.remap`` producing an undistorted pinhole image with ``K_new`` (default K)."""
        K_new = self.K if K_new is None else np.asarray(K_new, dtype=float)
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        xy = np.stack([(u - K_new[0, 2]) / K_new[0, 0], (v - K_new[1, 2]) / K_new[1, 1]], axis=-1)
        uv = self.normalized_to_pixel(xy)
        return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)

    def undistort_image(self, image: NDArray, K_new: ArrayLike | None = None) -> NDArray:
        import cv2

        mx, my = self.undistort_maps(K_new)
        return cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR)

    def check_image_size(self, image: NDArray, source: str = "image") -> None:
        h, w = image.shape[:2]
        if (w, h) != (self.width, self.height):
            raise InputError(f"image is {w}x{h}, the calibration says {self.width}x{self.height}", file=source)

    def summary(self) -> str:
        fx, fy, cx, cy = self.intrinsics
        d = ", ".join(f"{v:.6g}" for v in self.distortion)
        return (f"{self.model_name}/{self.distortion_name} {self.width}x{self.height} "
                f"fx={fx:.3f} fy={fy:.3f} cx={cx:.3f} cy={cy:.3f} dist=[{d}]")


class Pinhole(CameraModel):
    """Pinhole camera without distortion."""


@dataclass
class PinholeRadtan(CameraModel):
    """Pinhole + radial-tangential ``[k1, k2, p1, p2]``:
    ``x_d = x (1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2x²)``,
    ``y_d = y (1 + k1 r² + k2 r⁴) + p1 (r² + 2y²) + 2 p2 x y``."""

    distortion_name: str = "radtan"
    COEFFICIENTS = ("k1", "k2", "p1", "p2")
    DISTORTION = "radial-tangential distortion"

    def distort(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        k1, k2, p1, p2 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        rad = 1.0 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def distort_jacobian(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        k1, k2, p1, p2 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        rad = 1.0 + k1 * r2 + k2 * r2 * r2
        drad = 2.0 * k1 + 4.0 * k2 * r2  # d(rad)/d(r2) * 2
        J = np.empty(xy.shape[:-1] + (2, 2))
        J[..., 0, 0] = rad + x * drad * x + 2.0 * p1 * y + 6.0 * p2 * x
        J[..., 0, 1] = x * drad * y + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 0] = y * drad * x + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 1] = rad + y * drad * y + 6.0 * p1 * y + 2.0 * p2 * x
        return J


@dataclass
class PinholeEquidistant(CameraModel):
    """Pinhole + Kannala-Brandt equidistant ``[k1, k2, k3, k4]``:
    ``θ = atan(r)``, ``θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)``, ``xy_d = θ_d / r · xy``."""

    distortion_name: str = "equidistant"
    COEFFICIENTS = ("k1", "k2", "k3", "k4")
    DISTORTION = "equidistant distortion"

    def distort(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        k1, k2, k3, k4 = self.distortion
        r = np.linalg.norm(xy, axis=-1)
        th = np.arctan(r)
        t2 = th * th
        thd = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        small = r < 1e-9
        scale = np.where(small, 1.0, thd / np.where(small, 1.0, r))
        return xy * scale[..., None]

    def distort_jacobian(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        k1, k2, k3, k4 = self.distortion
        r = np.linalg.norm(xy, axis=-1)
        small = r < 1e-9
        rs = np.where(small, 1.0, r)
        th = np.arctan(rs)
        t2 = th * th
        poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        thd = th * poly
        dthd_dth = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        dth_dr = 1.0 / (1.0 + rs * rs)
        s = thd / rs
        ds_dr = (dthd_dth * dth_dr * rs - thd) / (rs * rs)
        # d(xy * s(r))/dxy = s I + xy (ds/dr) (xy/r)ᵀ
        outer = xy[..., :, None] * xy[..., None, :] / rs[..., None, None]
        J = s[..., None, None] * np.eye(2) + ds_dr[..., None, None] * outer
        return np.where(small[..., None, None], np.eye(2), J)

    def undistort(self, xy_d: ArrayLike, iterations: int = 20) -> Array:
        """Closed-form direction + scalar Newton on ``θ`` (robust for wide angles); NaN beyond 90°."""
        xy_d = np.asarray(xy_d, dtype=float)
        k1, k2, k3, k4 = self.distortion
        thd = np.linalg.norm(xy_d, axis=-1)
        th = np.minimum(thd, 1.5)
        for _ in range(iterations):
            t2 = th * th
            f = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - thd
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = f / df
            th = th - step
            if np.max(np.abs(step), initial=0.0) < 1e-14:
                break
        small = thd < 1e-12
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(small, 1.0, np.tan(th) / np.where(small, 1.0, thd))
        scale = np.where((th >= 0) & (th < np.pi / 2), scale, np.nan)
        return xy_d * scale[..., None]


@dataclass
class DoubleSphere(CameraModel):
    """Double sphere model, ``distortion = [ξ, α]``: with ``d1 = |P|``, ``d2 = |(X, Y, ξ d1 + Z)|``,
    ``uv = K [X, Y] / (α d2 + (1 - α)(ξ d1 + Z))``. Valid for ``Z > -w2 d1`` (see :meth:`valid`).

    ``distort`` / ``undistort`` act on ``xy = X/Z`` (front hemisphere); :meth:`project`,
    :meth:`project_jacobian` and :meth:`unproject` work on 3D points and bearings directly (closed form)."""

    model_name: str = "ds"
    distortion_name: str = "double-sphere"
    COEFFICIENTS = ("xi", "alpha")
    DISTORTION = "double sphere"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.distortion[1] <= 1.0:
            raise InputError(f"double sphere alpha must be in [0, 1], got {self.distortion[1]}",
                             field="distortion_coefficients")

    def _denominator(self, P: Array) -> tuple[Array, Array, Array, Array]:
        xi, a = self.distortion
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        d1 = np.sqrt(x * x + y * y + z * z)
        e = xi * d1 + z
        d2 = np.sqrt(x * x + y * y + e * e)
        return a * d2 + (1.0 - a) * e, d1, d2, e

    def _jac3(self, P: Array) -> Array:
        """``∂(P_xy / D)/∂P`` (..., 2, 3)."""
        xi, a = self.distortion
        D, d1, d2, e = self._denominator(P)
        dd1 = P / d1[..., None]
        de = xi * dd1
        de[..., 2] += 1.0
        xy0 = P.copy()
        xy0[..., 2] = 0.0
        dd2 = (xy0 + e[..., None] * de) / d2[..., None]
        dD = a * dd2 + (1.0 - a) * de
        J = np.zeros(P.shape[:-1] + (2, 3))
        J[..., 0, 0] = 1.0 / D
        J[..., 1, 1] = 1.0 / D
        return J - (P[..., :2] / (D * D)[..., None])[..., :, None] * dD[..., None, :]

    def distort(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        P = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return xy / self._denominator(P)[0][..., None]

    def distort_jacobian(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        P = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return self._jac3(P)[..., :2]

    def undistort(self, xy_d: ArrayLike, iterations: int = 20) -> Array:
        b = self._unproject_m(np.asarray(xy_d, dtype=float))
        return b[..., :2] / b[..., 2:3]

    def valid(self, P_C: ArrayLike) -> NDArray[np.bool_]:
        """Points inside the model's valid projection region."""
        P = np.asarray(P_C, dtype=float)
        xi, a = self.distortion
        w1 = a / (1.0 - a) if a <= 0.5 else (1.0 - a) / a
        w2 = (w1 + xi) / np.sqrt(2.0 * w1 * xi + xi * xi + 1.0)
        return P[..., 2] > -w2 * np.linalg.norm(P, axis=-1)

    def project(self, P_C: ArrayLike) -> Array:
        P = np.asarray(P_C, dtype=float)
        fx, fy, cx, cy = self.intrinsics
        m = P[..., :2] / self._denominator(P)[0][..., None]
        return np.stack([fx * m[..., 0] + cx, fy * m[..., 1] + cy], axis=-1)

    def project_jacobian(self, P_C: ArrayLike) -> Array:
        P = np.asarray(P_C, dtype=float)
        fx, fy = self.intrinsics[:2]
        return np.array([[fx, 0.0], [0.0, fy]]) @ self._jac3(P)

    def _unproject_m(self, m: Array) -> Array:
        xi, a = self.distortion
        mx, my = m[..., 0], m[..., 1]
        r2 = mx * mx + my * my
        with np.errstate(invalid="ignore"):
            mz = (1.0 - a * a * r2) / (a * np.sqrt(1.0 - (2.0 * a - 1.0) * r2) + 1.0 - a)
            k = (mz * xi + np.sqrt(mz * mz + (1.0 - xi * xi) * r2)) / (mz * mz + r2)
        b = np.stack([k * mx, k * my, k * mz - xi], axis=-1)
        return b / np.linalg.norm(b, axis=-1, keepdims=True)

    def unproject(self, uv: ArrayLike) -> Array:
        """Pixels -> unit bearings (NaN outside the valid image region when ``α > 0.5``)."""
        uv = np.asarray(uv, dtype=float)
        fx, fy, cx, cy = self.intrinsics
        m = np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], axis=-1)
        return self._unproject_m(m)


_DISTORTIONS = {
    "radial-tangential": PinholeRadtan,
    "radtan": PinholeRadtan,
    "plumb_bob": PinholeRadtan,
    "equidistant": PinholeEquidistant,
    "fisheye": PinholeEquidistant,
    "kannala-brandt": PinholeEquidistant,
    "none": Pinhole,
}


def make_camera(camera_model: str, intrinsics: ArrayLike, width: int, height: int,
                distortion_model: str = "none", distortion: ArrayLike = (), source: str | None = None
                ) -> CameraModel:
    """Build a camera from calibration-file names (EuRoC ``sensor.yaml``, Kalibr ``camchain.yaml``).

    Double sphere (``ds``): Kalibr's 6 intrinsics ``[ξ, α, fu, fv, cu, cv]``, or 4 intrinsics with
    ``distortion = [ξ, α]`` (what :mod:`vio.io.asl_writer` writes)."""
    if str(camera_model).lower() in ("ds", "double-sphere", "double_sphere"):
        intr = np.asarray(intrinsics, dtype=float).reshape(-1)
        dist = np.asarray(distortion, dtype=float).reshape(-1)
        kalibr = intr.size == 6
        if kalibr:
            intr, dist = intr[2:], intr[:2]
        elif intr.size != 4:
            raise InputError(f"double sphere intrinsics need [xi, alpha, fu, fv, cu, cv] (6) or [fu, fv, cu, cv] "
                             f"(4) with distortion [xi, alpha], got {intr.size}", file=source, field="intrinsics")
        try:
            return DoubleSphere(intr, int(width), int(height), dist)
        except InputError as e:
            raise InputError(e.reason, file=source, field="intrinsics" if kalibr
                             else "distortion_coefficients") from None
    if str(camera_model).lower() != "pinhole":
        raise InputError(f"unknown camera model '{camera_model}' (supported: pinhole, ds)", file=source,
                         field="camera_model")
    key = str(distortion_model).lower()
    if key not in _DISTORTIONS:
        raise InputError(f"unknown distortion model '{distortion_model}' "
                         f"(supported: {', '.join(sorted(_DISTORTIONS))})", file=source, field="distortion_model")
    cls = _DISTORTIONS[key]
    intr = np.asarray(intrinsics, dtype=float).reshape(-1)
    if intr.size != 4:
        raise InputError(f"pinhole intrinsics need 4 values [fu, fv, cu, cv], got {intr.size}", file=source,
                         field="intrinsics")
    if cls is Pinhole:
        return Pinhole(intr, int(width), int(height))
    try:
        return cls(intr, int(width), int(height), np.asarray(distortion, dtype=float))
    except InputError as e:
        raise InputError(e.reason, file=source, field="distortion_coefficients") from None


#: EuRoC MAV cam0 / cam1 (the default calibration of the simulator).
EUROC_CAM0 = dict(intrinsics=[458.654, 457.296, 367.215, 248.375],
                  distortion=[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
EUROC_CAM1 = dict(intrinsics=[457.587, 456.134, 379.999, 255.238],
                  distortion=[-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05])


def euroc_camera(cam_id: int = 0) -> PinholeRadtan:
    c = EUROC_CAM0 if cam_id == 0 else EUROC_CAM1
    return PinholeRadtan(np.array(c["intrinsics"]), 752, 480, np.array(c["distortion"]))
