import numpy as np
import pytest

from vio.camera import PinholeEquidistant, euroc_camera, make_camera
from vio.errors import InputError
from vio.geometry import numerical_jacobian


def cameras():
    return [
        euroc_camera(0),
        PinholeEquidistant(np.array([190.98, 190.97, 254.93, 256.89]), 512, 512,
                           np.array([0.0034, 0.00077, -0.0027, 0.00058])),
        make_camera("pinhole", [400, 410, 320, 240], 640, 480),
    ]


@pytest.mark.parametrize("cam", cameras(), ids=lambda c: c.distortion_name)
def test_project_unproject_roundtrip(cam, rng):
    P = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.7, 0.7, 50), rng.uniform(1.5, 5, 50)])
    uv = cam.project(P)
    b = cam.unproject(uv)
    assert np.allclose(b, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-9)
    assert np.allclose(cam.normalized_to_pixel(cam.pixel_to_normalized(uv)), uv, atol=1e-7)


@pytest.mark.parametrize("cam", cameras(), ids=lambda c: c.distortion_name)
def test_jacobians_numerically(cam, rng):
    for _ in range(10):
        P = np.array([rng.uniform(-1, 1), rng.uniform(-0.7, 0.7), rng.uniform(1.5, 5)])
        assert np.allclose(cam.project_jacobian(P), numerical_jacobian(cam.project, P), rtol=1e-5, atol=1e-4)
        xy = P[:2] / P[2]
        assert np.allclose(cam.distort_jacobian(xy), numerical_jacobian(cam.distort, xy), atol=1e-7)


def test_matches_opencv(rng):
    import cv2

    cam = euroc_camera(0)
    P = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-0.7, 0.7, 20), rng.uniform(1.5, 5, 20)])
    uv_cv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.distortion)
    assert np.allclose(cam.project(P), uv_cv.reshape(-1, 2), atol=1e-8)


def test_unknown_models():
    with pytest.raises(InputError, match="unknown camera model 'omni'"):
        make_camera("omni", [1, 1, 1, 1], 10, 10)
    with pytest.raises(InputError, match="unknown distortion model"):
        make_camera("pinhole", [1, 1, 1, 1], 10, 10, "weird", [0, 0, 0, 0])
    with pytest.raises(InputError, match="4 coefficients"):
        make_camera("pinhole", [1, 1, 1, 1], 10, 10, "radial-tangential", [0, 0])


def test_undistort_image_shape():
    cam = euroc_camera(0)
    img = np.zeros((480, 752), np.uint8)
    assert cam.undistort_image(img).shape == img.shape
