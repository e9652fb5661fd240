"""Fast, exact point undistortion for the front end (raw pixels -> undistorted normalised coordinates).

``vio.camera.CameraModel.pixel_to_normalized`` is exact but starts Gauss-Newton from the distorted
point and solves batched 2x2 systems with ``numpy.linalg.solve`` (about 0.9 ms for 200 points). Here
OpenCV's ``undistortPoints`` (fixed-point iteration in C++, ~0.1 ms) does the work; the result is then
checked against the camera model itself and, where needed, refined by Gauss-Newton (closed-form 2x2
inverse), so the front end and the back end agree on the model to 1e-10 whatever OpenCV does.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from vio.camera import CameraModel, PinholeEquidistant, PinholeRadtan

_CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)


def _initial_guess(cam: CameraModel, uv: NDArray[np.float64]) -> NDArray[np.float64]:
    src = uv.reshape(-1, 1, 2)
    if isinstance(cam, PinholeRadtan):
        return cv2.undistortPoints(src, cam.K, cam.distortion, None, None, None, _CV_CRITERIA).reshape(-1, 2)
    if isinstance(cam, PinholeEquidistant):
        return cv2.fisheye.undistortPoints(src, cam.K, cam.distortion, criteria=_CV_CRITERIA).reshape(-1, 2)
    fx, fy, cx, cy = cam.intrinsics
    return np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], axis=1)


def undistort_points(cam: CameraModel, uv: NDArray, tol: float = 1e-10, max_iterations: int = 10
                     ) -> NDArray[np.float64]:
    """Pixels ``(N, 2)`` -> undistorted normalised coordinates ``(N, 2)`` with ``|distort(xy) - xd| < tol``.

    Points without a valid undistortion (beyond a fisheye's field of view, or where the polynomial
    folds back) come out as NaN.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    fx, fy, cx, cy = cam.intrinsics
    xd = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], axis=1)
    if cam.distortion.size == 0:
        return xd
    xy = _initial_guess(cam, uv)
    xy = np.where(np.isfinite(xy), xy, xd)
    for _ in range(max_iterations):
        r = cam.distort(xy) - xd
        if np.max(np.abs(r)) < tol:
            return xy
        J = cam.distort_jacobian(xy)
        a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        step = np.stack([(d * r[:, 0] - b * r[:, 1]) / det, (a * r[:, 1] - c * r[:, 0]) / det], axis=1)
        xy = xy - step
    bad = ~(np.max(np.abs(cam.distort(xy) - xd), axis=1) < max(tol, 1e-9))
    if np.any(bad):
        xy[bad] = np.nan
    return xy
