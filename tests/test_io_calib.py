"""Calibration readers: EuRoC sensor.yaml, Kalibr camchain.yaml + imu.yaml."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from vio.calib import EUROC_T_IC1
from vio.camera import PinholeEquidistant, PinholeRadtan
from vio.errors import InputError
from vio.geometry import transform_inverse
from vio.imu import ImuNoise
from vio.io.asl_writer import AslWriter
from vio.io.calib import (
    load_yaml,
    read_calibration,
    read_euroc_calibration,
    read_kalibr_camchain,
    read_kalibr_imu,
    topics_from_camchain,
)

# A Kalibr camchain in the TUM-VI layout (equidistant, 512x512); cam1's T_cam_imu is composed from
# T_cn_cnm1 so the file is self-consistent.
_T_C0_I = np.array([[-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
                    [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
                    [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297],
                    [0.0, 0.0, 0.0, 1.0]])
_T_C1_C0 = np.array([[0.9999994457734953, -0.0008233639921576076, -0.0006561436136444361, -0.10106110275180535],
                     [0.0008236177282222863, 0.9999993889926755, 0.0003866735263359204, -0.0019691780426885],
                     [0.0006558285463706207, -0.0003872136221830937, 0.9999997099631849, 0.0011611069047530889],
                     [0.0, 0.0, 0.0, 1.0]])


def _rows(T):
    return "\n".join(f"  - {[float(v) for v in row]}" for row in T)


TUMVI_CAMCHAIN = f"""\
cam0:
  T_cam_imu:
{_rows(_T_C0_I)}
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182]
  distortion_model: equidistant
  intrinsics: [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
  resolution: [512, 512]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.0001
cam1:
  T_cam_imu:
{_rows(_T_C1_C0 @ _T_C0_I)}
  T_cn_cnm1:
{_rows(_T_C1_C0)}
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [0.0034003170790442797, 0.001766278153469831, -0.00266312569781606, 0.0003299517423931039]
  distortion_model: equidistant
  intrinsics: [190.44236969414825, 190.4344384721956, 252.59949716835982, 254.91723064636983]
  resolution: [512, 512]
  rostopic: /cam1/image_raw
  timeshift_cam_imu: 0.0001
"""

KALIBR_IMU = """\
imu0:
  T_i_b:
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  accelerometer_noise_density: 0.0028
  accelerometer_random_walk: 0.00086
  gyroscope_noise_density: 0.00016
  gyroscope_random_walk: 2.2e-05
  model: calibrated
  rostopic: /imu0
  time_offset: 0.0
  update_rate: 200.0
"""


def test_euroc_sensor_yaml():
    c = read_euroc_calibration(shared_path("euroc", "V1_01_easy_micro"))
    assert c.cam_ids == [0, 1] and isinstance(c.cameras[1], PinholeRadtan)
    assert np.allclose(c.T_IC[1], EUROC_T_IC1) and c.camera_rate_hz == 20
    assert c.imu == ImuNoise(1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, 200.0)
    assert np.allclose(c.cameras[1].intrinsics, [457.587, 456.134, 379.999, 255.238])
    assert read_calibration(shared_path("euroc", "V1_01_easy_micro", "mav0")).cam_ids == [0, 1]


def test_kalibr_camchain_and_imu(tmp_path):
    (tmp_path / "camchain-imucam.yaml").write_text(TUMVI_CAMCHAIN)
    (tmp_path / "imu.yaml").write_text(KALIBR_IMU)
    c = read_calibration(tmp_path / "camchain-imucam.yaml")  # imu.yaml found beside it
    assert c.cam_ids == [0, 1] and isinstance(c.cameras[0], PinholeEquidistant)
    assert (c.cameras[0].width, c.cameras[0].height) == (512, 512)
    assert c.time_offset_s == pytest.approx(1e-4)
    T_cam_imu = np.array(load_yaml(tmp_path / "camchain-imucam.yaml")["cam0"]["T_cam_imu"])
    assert np.allclose(c.T_IC[0] @ T_cam_imu, np.eye(4), atol=1e-12)
    # consistency of the chain: T_c1_c0 = T_c1_imu T_imu_c0 (Kalibr's T_cn_cnm1)
    T_c1c0 = transform_inverse(c.T_IC[1]) @ c.T_IC[0]
    T_cn = np.array(load_yaml(tmp_path / "camchain-imucam.yaml")["cam1"]["T_cn_cnm1"])
    assert np.allclose(T_c1c0, T_cn, atol=1e-12)
    assert c.imu == ImuNoise(0.00016, 2.2e-05, 0.0028, 0.00086, 200.0)
    assert topics_from_camchain(tmp_path / "camchain-imucam.yaml") == {0: "/cam0/image_raw", 1: "/cam1/image_raw"}
    mono = read_kalibr_camchain(tmp_path / "camchain-imucam.yaml", cam_ids=[1])
    assert mono.cam_ids == [1]
    with pytest.raises(InputError, match=r"camera\(s\) \[2\] requested"):
        read_kalibr_camchain(tmp_path / "camchain-imucam.yaml", cam_ids=[2])


def test_kalibr_flat_imu_yaml(tmp_path):
    p = tmp_path / "imu.yaml"
    p.write_text("rostopic: /imu\nupdate_rate: 400\naccelerometer_noise_density: 0.01\n"
                 "accelerometer_random_walk: 0.0002\ngyroscope_noise_density: 0.005\ngyroscope_random_walk: 4e-6\n")
    n = read_kalibr_imu(p)
    assert n.rate_hz == 400 and n.gyro_noise == 0.005 and n.accel_walk == 0.0002
    p.write_text(p.read_text().replace("gyroscope_noise_density: 0.005", "gyroscope_noise_density: -1"))
    with pytest.raises(InputError, match=r"field 'gyroscope_noise_density': expected a positive number"):
        read_kalibr_imu(p)


@pytest.mark.parametrize("edit, pattern", [
    (("camera_model: pinhole", "camera_model: omni", 1), r"field 'camera_model': unknown camera model 'omni'"),
    (("distortion_model: equidistant", "distortion_model: fov", 1), r"field 'distortion_model': unknown distortion"),
    (("resolution: [512, 512]", "resolution: [512.5, 512]", 1), r"field 'resolution': expected \[width, height\]"),
    (("  T_cam_imu:\n", "  T_xx:\n", 1), r"field 'cam0.T_cam_imu': missing field"),
    (("intrinsics: [190.97847715128717,", "intrinsics: [", 1), r"field 'intrinsics': pinhole intrinsics need 4"),
])
def test_kalibr_bad_fields(tmp_path, edit, pattern):
    p = tmp_path / "camchain.yaml"
    p.write_text(TUMVI_CAMCHAIN.replace(*edit))
    with pytest.raises(InputError, match=pattern) as e:
        read_calibration(p)
    assert e.value.file == str(p)


def test_not_a_calibration(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("foo: 1\n")
    with pytest.raises(InputError, match="not a calibration file"):
        read_calibration(p)
    with pytest.raises(InputError, match="calibration not found"):
        read_calibration(tmp_path / "nope.yaml")


def test_safe_loader_only(tmp_path):
    p = tmp_path / "evil.yaml"
    p.write_text("a: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(InputError, match="malformed YAML"):
        load_yaml(p)


def test_writer_roundtrip_equidistant(tmp_path):
    cam = PinholeEquidistant(np.array([190.0, 191.0, 255.0, 256.0]), 512, 512, np.array([0.003, 7e-4, -2e-3, 2e-4]))
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    noise = ImuNoise(1e-4, 2e-5, 3e-3, 4e-4, 400.0)
    with AslWriter(tmp_path / "s") as w:
        w.write_camera_calibration(0, cam, T, 30.0)
        from vio.types import ImuData

        w.write_imu(ImuData(np.array([0, 1], dtype=np.int64), np.zeros((2, 3)), np.zeros((2, 3))), noise)
    c = read_euroc_calibration(tmp_path / "s")
    assert isinstance(c.cameras[0], PinholeEquidistant) and np.array_equal(c.cameras[0].distortion, cam.distortion)
    assert np.array_equal(c.T_IC[0], T) and c.imu == noise and c.camera_rate_hz == 30.0


def test_kalibr_double_sphere(tmp_path):
    from vio.camera import DoubleSphere

    p = tmp_path / "camchain.yaml"
    p.write_text("cam0:\n  camera_model: ds\n  intrinsics: [-0.17, 0.59, 158.3, 158.2, 255.0, 256.9]\n"
                 "  distortion_model: none\n  distortion_coeffs: []\n  resolution: [512, 512]\n"
                 "  T_cam_imu: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    c = read_calibration(p)
    assert isinstance(c.cameras[0], DoubleSphere) and np.allclose(c.cameras[0].distortion, [-0.17, 0.59])


def test_kalibr_chain_from_T_cn_cnm1(tmp_path):
    """cam1 given only by T_cn_cnm1 (relative to cam0): the same T_IC as from its T_cam_imu."""
    full = tmp_path / "full.yaml"
    full.write_text(TUMVI_CAMCHAIN)
    ref = read_kalibr_camchain(full)
    lines = TUMVI_CAMCHAIN.splitlines()
    i = lines.index("cam1:") + 1
    del lines[i:i + 5]  # cam1's T_cam_imu block
    p = tmp_path / "chain.yaml"
    p.write_text("\n".join(lines) + "\n")
    assert "T_cam_imu" not in load_yaml(p)["cam1"]
    c = read_kalibr_camchain(p)
    assert np.allclose(c.T_IC[1], ref.T_IC[1], atol=1e-12)
    assert np.allclose(read_kalibr_camchain(p, cam_ids=[1]).T_IC[1], ref.T_IC[1], atol=1e-12)
