"""Double sphere camera model; point and image undistortion checks for all models (against OpenCV)."""

from __future__ import annotations

import numpy as np
import pytest

from vio.camera import DoubleSphere, PinholeEquidistant, euroc_camera, make_camera
from vio.errors import InputError
from vio.geometry import numerical_jacobian

# Basalt's calibration of the TUM-VI 512x512 cam0 (double sphere)
DS = DoubleSphere(np.array([158.28600034966977, 158.2743455478755, 254.96116578191653, 256.8894394501779]),
                  512, 512, np.array([-0.17213086034353243, 0.5931177593944744]))


def test_ds_roundtrip_including_wide_angles(rng):
    # directions up to 100° off the optical axis (Z < 0 for the widest)
    th = rng.uniform(0, np.radians(100), 200)
    ph = rng.uniform(-np.pi, np.pi, 200)
    b = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    assert (b[:, 2] < 0).any() and DS.valid(b).all()
    P = b * rng.uniform(0.5, 10, (200, 1))
    uv = DS.project(P)
    assert np.allclose(DS.unproject(uv), b, atol=1e-9)


def test_ds_jacobians_numerically(rng):
    for _ in range(20):
        P = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.3, 3)])
        assert np.allclose(DS.project_jacobian(P), numerical_jacobian(DS.project, P), rtol=1e-5, atol=1e-5)
        if P[2] > 0.2:
            xy = P[:2] / P[2]
            assert np.allclose(DS.distort_jacobian(xy), numerical_jacobian(DS.distort, xy), atol=1e-7)


def test_ds_front_hemisphere_consistent_with_base(rng):
    """Through xy = X/Z the base-class path (distort, Gauss-Newton undistort) agrees with the 3D one."""
    P = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 3, 50)])
    xy = P[:, :2] / P[:, 2:]
    uv = DS.project(P)
    assert np.allclose(DS.normalized_to_pixel(xy), uv, atol=1e-9)
    assert np.allclose(DS.pixel_to_normalized(uv), xy, atol=1e-9)
    xd = DS.distort(xy)
    from vio.camera import CameraModel

    assert np.allclose(CameraModel.undistort(DS, xd), DS.undistort(xd), atol=1e-9)


def test_ds_make_camera_and_bad_params():
    k = make_camera("ds", [-0.17, 0.59, 158.3, 158.2, 255.0, 256.9], 512, 512)  # Kalibr order
    assert isinstance(k, DoubleSphere) and np.allclose(k.distortion, [-0.17, 0.59])
    assert np.allclose(k.intrinsics, [158.3, 158.2, 255.0, 256.9])
    w = make_camera("ds", [158.3, 158.2, 255.0, 256.9], 512, 512, "double-sphere", [-0.17, 0.59])
    assert np.allclose(w.distortion, k.distortion)
    with pytest.raises(InputError, match="alpha must be in"):
        make_camera("ds", [-0.17, 1.5, 158.3, 158.2, 255.0, 256.9], 512, 512)
    with pytest.raises(InputError, match="double sphere intrinsics need"):
        make_camera("ds", [1, 2, 3], 512, 512)


def test_ds_through_asl_writer_and_reader(tmp_path):
    from vio.io.asl_writer import AslWriter
    from vio.io.calib import read_euroc_camera

    with AslWriter(tmp_path / "s") as w:
        w.write_camera_calibration(0, DS, np.eye(4), 20.0)
    cam, T, rate = read_euroc_camera(tmp_path / "s" / "mav0" / "cam0" / "sensor.yaml")
    assert isinstance(cam, DoubleSphere) and np.array_equal(cam.distortion, DS.distortion)
    assert np.array_equal(cam.intrinsics, DS.intrinsics)


def test_equidistant_undistort_beyond_90_degrees_is_nan():
    fe = PinholeEquidistant(np.array([190.98, 190.97, 254.93, 256.89]), 512, 512,
                            np.array([0.0034, 0.00077, -0.0027, 0.00058]))
    xy = fe.pixel_to_normalized(np.array([[0.0, 0.0], [254.93, 256.89], [400.0, 300.0]]))
    assert np.isnan(xy[0]).all() and np.allclose(xy[1], 0) and np.isfinite(xy[2]).all()
    assert np.allclose(fe.normalized_to_pixel(xy[2]), [400.0, 300.0], atol=1e-9)


def test_undistort_points_match_opencv(rng):
    import cv2

    cam = euroc_camera(0)
    uv = np.column_stack([rng.uniform(0, 751, 100), rng.uniform(0, 479, 100)])
    cv = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.distortion,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)).reshape(-1, 2)
    assert np.allclose(cam.pixel_to_normalized(uv), cv, atol=1e-6)
    fe = PinholeEquidistant(np.array([190.98, 190.97, 254.93, 256.89]), 512, 512,
                            np.array([0.0034, 0.00077, -0.0027, 0.00058]))
    r = rng.uniform(0, 240, 100)  # within the image circle (< 80° off axis)
    a = rng.uniform(-np.pi, np.pi, 100)
    uv = np.column_stack([254.93 + r * np.cos(a), 256.89 + r * np.sin(a)])
    cv = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), fe.K, fe.distortion,
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    assert np.allclose(fe.pixel_to_normalized(uv), cv.reshape(-1, 2), atol=1e-6)


def _checkerboard(h: int, w: int, sq: int = 16) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return (((u // sq) + (v // sq)) % 2 * 200 + 30).astype(np.uint8)


@pytest.mark.parametrize("cam", [euroc_camera(0), DS,
                                 PinholeEquidistant(np.array([190.98, 190.97, 254.93, 256.89]), 512, 512,
                                                    np.array([0.0034, 0.00077, -0.0027, 0.00058]))],
                         ids=["radtan", "ds", "equidistant"])
def test_undistort_image_recovers_pinhole_image(cam):
    """Render a distorted image of a pinhole checkerboard, undistort it, compare with the checkerboard."""
    import cv2

    K = cam.K if not isinstance(cam, DoubleSphere) else np.array([[120.0, 0, 255.5], [0, 120.0, 255.5], [0, 0, 1]])
    ideal = cv2.GaussianBlur(_checkerboard(cam.height, cam.width), (5, 5), 1.5)
    # distorted image: each raw pixel looks up the ideal pinhole image at K · undistort(pixel)
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    xy = cam.pixel_to_normalized(np.stack([u, v], axis=-1))  # NaN beyond 90° for the fisheye: remap -> black
    mx = np.nan_to_num(K[0, 0] * xy[..., 0] + K[0, 2], nan=-1e4).astype(np.float32)
    my = np.nan_to_num(K[1, 1] * xy[..., 1] + K[1, 2], nan=-1e4).astype(np.float32)
    raw = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR)
    back = cam.undistort_image(raw, K)
    h, w = cam.height, cam.width
    c = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    err = np.abs(back[c].astype(float) - ideal[c].astype(float))
    assert err.mean() < 3.0, err.mean()
    # and the distortion is real: the raw image differs from the ideal one
    assert np.abs(raw[c].astype(float) - ideal[c].astype(float)).mean() > 10
