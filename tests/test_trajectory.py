from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, shared_path

from vio.errors import InputError, OutOfRangeError
from vio.geometry import quat_to_rot, so3_exp
from vio.motion.interpolation import interpolate_linear
from vio.trajectory import (
    Trajectory,
    format_ns_as_seconds,
    parse_time_seconds_to_ns,
    read_asl_groundtruth,
    read_kitti,
    read_trajectory,
    read_tum,
    write_asl_groundtruth,
    write_kitti,
    write_tum,
)


def _all(folder: str, pattern: str):
    base = SHARED_DATA / folder
    return sorted(base.glob(pattern)) if base.exists() else []


def test_time_exact():
    assert parse_time_seconds_to_ns("1403715273.262142976") == 1403715273262142976
    assert parse_time_seconds_to_ns("1.403715529112143517e+09") == 1403715529112143517
    assert format_ns_as_seconds(1403715273262142976) == "1403715273.262142976"
    assert format_ns_as_seconds(5) == "0.000000005"


def _euroc_txt() -> list[Path]:
    """The 11 EuRoC ground-truth files in TUM format (without the original V1_01 export)."""
    return [p for p in _all("groundtruth/euroc_mav", "*.txt") if p.name != "V1_01_easy_original.txt"]


@pytest.mark.parametrize("path", _all("groundtruth", "**/*.txt"), ids=lambda p: p.name)
def test_groundtruth_tum_roundtrip(path: Path, tmp_path):
    """Read and written back: the same stamps (to the ns), positions and quaternions; the EuRoC files
    (``_euroc_txt``) also give the same numbers as the originals, as text parsed by numpy."""
    traj = read_tum(path)
    assert len(traj) > 100
    out = tmp_path / "t.txt"
    write_tum(traj, out)
    back = read_tum(out)
    assert np.array_equal(back.t_ns, traj.t_ns)
    assert np.array_equal(back.positions_xyz, traj.positions_xyz)
    assert np.allclose(back.quat_xyzw, traj.quat_xyzw, rtol=0, atol=1e-15)
    if path in _euroc_txt():
        assert np.array_equal(np.loadtxt(path), np.loadtxt(out))


def test_euroc_txt_numbers_identical():
    """The 11 EuRoC ground-truth files are all there, so the round trip above compares each one's numbers."""
    files = _euroc_txt()
    if not files:
        pytest.skip("shared data not available")
    assert len(files) == 11


@pytest.mark.parametrize("path", _all("groundtruth/euroc_mav", "*.csv") + _all("eval/evo", "*.csv"),
                         ids=lambda p: p.name)
def test_asl_roundtrip(path: Path, tmp_path):
    traj = read_asl_groundtruth(path)
    assert traj.velocities is not None and traj.biases is not None
    out = tmp_path / "data.csv"
    write_asl_groundtruth(traj, out)
    back = read_asl_groundtruth(out)
    assert np.array_equal(back.t_ns, traj.t_ns)
    assert np.array_equal(back.positions_xyz, traj.positions_xyz)
    assert np.array_equal(back.velocities, traj.velocities)
    assert np.allclose(back.quat_xyzw, traj.quat_xyzw, atol=1e-15)


@pytest.mark.parametrize("path", [p for p in _all("eval/evo", "*.txt") if "KITTI" not in p.name],
                         ids=lambda p: p.name)
def test_evo_tum_files(path: Path):
    traj = read_trajectory(path, duplicates="drop")
    assert len(traj) > 10


def test_duplicates_policy(tmp_path):
    f = tmp_path / "d.txt"
    f.write_text("1.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="duplicate"):
        read_tum(f)
    t = read_tum(f, duplicates="drop")
    assert len(t) == 2 and t.positions_xyz[1, 0] == 2


@pytest.mark.parametrize("path", _all("eval/evo", "KITTI*.txt"), ids=lambda p: p.name)
def test_kitti_roundtrip(path: Path, tmp_path):
    traj = read_trajectory(path)
    assert len(traj) == 4541
    write_kitti(traj, tmp_path / "k.txt")
    back = read_kitti(tmp_path / "k.txt")
    assert np.allclose(back.positions_xyz, traj.positions_xyz)
    assert np.allclose(np.abs(np.sum(back.quat_xyzw * traj.quat_xyzw, axis=1)), 1.0)


def test_euroc_txt_matches_csv():
    txt = read_tum(shared_path("groundtruth", "euroc_mav", "V1_01_easy.txt"))
    csv = read_asl_groundtruth(shared_path("groundtruth", "euroc_mav", "V1_01_easy.csv"))
    assert len(txt) == len(csv)
    assert np.all(np.abs(txt.t_ns - csv.t_ns) < 10_000)  # the txt rounds time to 10 µs
    assert np.allclose(txt.positions_xyz, csv.positions_xyz, atol=1e-5)
    R1, R2 = txt.rotations, csv.rotations
    assert np.allclose(R1, R2, atol=1e-4)  # quaternion order converted correctly


@pytest.mark.parametrize(
    "content, match, line",
    [
        ("", "no poses", None),
        ("# only a comment\n", "no poses", None),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", "expected 8 columns", 2),
        ("1.0 0 0 x 0 0 0 1\n", "expected a number, found 'x'", 1),
        ("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", "non-monotonic", 2),
        ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "duplicate", 2),
        ("1.0 0 0 0 0 0 0 1.5\n", "quaternion norm", 1),
        ("1.0 0 0 nan 0 0 0 1\n", "finite", 1),
        ("abc 0 0 0 0 0 0 1\n", "not a number", 1),
    ],
)
def test_tum_errors(tmp_path, content, match, line):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(InputError, match=match) as e:
        read_tum(f)
    assert str(f) in str(e.value)
    if line is not None:
        assert e.value.line == line and f"line {line}" in str(e.value)


def test_asl_errors(tmp_path):
    f = tmp_path / "data.csv"
    f.write_text("#h\n1,0,0,0,1,0,0,0\n2,0,0,0,1,0,0\n")
    with pytest.raises(InputError, match="expected 8 columns") as e:
        read_asl_groundtruth(f)
    assert e.value.line == 3
    f.write_text("#h\n1.5,0,0,0,1,0,0,0\n")
    with pytest.raises(InputError, match="integer timestamp"):
        read_asl_groundtruth(f)
    with pytest.raises(InputError, match="file not found"):
        read_tum(tmp_path / "missing.txt")


def test_kitti_errors(tmp_path):
    f = tmp_path / "k.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(InputError, match="12 columns"):
        read_kitti(f)
    f.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="orthonormal"):
        read_kitti(f)


def _circle(n=50):
    t = np.arange(n, dtype=np.int64) * 50_000_000
    ang = np.linspace(0, 2, n)
    pos = np.column_stack([np.cos(ang), np.sin(ang), 0.1 * ang])
    from vio.geometry import rot_to_quat

    q = rot_to_quat(so3_exp(np.column_stack([0 * ang, 0 * ang, ang])))
    return Trajectory(t, pos, q)


def test_linear_interpolation_exact_on_line_and_at_knots():
    traj = _circle()
    mid = interpolate_linear(traj, traj.t_ns)
    assert np.allclose(mid.positions_xyz, traj.positions_xyz)
    t = np.array([0, 100_000_000, 200_000_000], dtype=np.int64)
    line = Trajectory(t, np.array([[0, 0, 0], [1, 2, 3], [2, 4, 6]], float), np.tile([0, 0, 0, 1.0], (3, 1)))
    out = interpolate_linear(line, [50_000_000, 150_000_000])
    assert np.allclose(out.positions_xyz, [[0.5, 1, 1.5], [1.5, 3, 4.5]])
    with pytest.raises(OutOfRangeError):
        interpolate_linear(line, [-1])
    ex = interpolate_linear(line, [300_000_000], extrapolate=True)
    assert np.allclose(ex.positions_xyz, [[3, 6, 9]])
    # yaw about z at constant rate: slerp gives the mid angle
    q = interpolate_linear(traj, [25_000_000]).quat_xyzw[0]
    yaw = np.arctan2(quat_to_rot(q)[1, 0], quat_to_rot(q)[0, 0])
    assert np.isclose(yaw, 1 / 49, atol=1e-9)


def test_transformed_and_select():
    traj = _circle()
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.1, 0.2, 0.3])
    T[:3, 3] = [1, 2, 3]
    moved = traj.transformed(T, scale=2.0)
    assert np.allclose(moved.positions_xyz, 2 * traj.positions_xyz @ T[:3, :3].T + T[:3, 3])
    assert len(traj.select(slice(0, 10))) == 10
    assert len(traj.time_slice(0, 100_000_000)) == 3
