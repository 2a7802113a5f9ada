"""TUM text formats: trajectories (real TUM files included), lists, association."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cgsim.datasets import (DatasetFormatError, associate, read_tum_accelerometer, read_tum_list,
                            read_tum_trajectory, tum_camera_for, write_tum_accelerometer, write_tum_trajectory)
from cgsim.geometry import quat_xyzw_to_wxyz, rotmat_to_quat, se3_exp
from cgsim.types import ImuSamples

TRAJ = Path(__file__).resolve().parents[2] / "data" / "trajectories"  # real TUM files shipped in the repo
needs_data = pytest.mark.skipif(not TRAJ.is_dir(), reason="shared TUM trajectories not present")


def test_trajectory_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    t = 1305031102.175304 + np.cumsum(rng.uniform(0.01, 0.05, 50))
    t = np.round(t, 6)
    T = se3_exp(rng.normal(size=(50, 6)) * [2, 2, 2, 1, 1, 1])
    p = tmp_path / "traj.txt"
    write_tum_trajectory(p, t, T, header="test\nsecond line")
    t2, T2 = read_tum_trajectory(p)
    np.testing.assert_array_equal(t2, t)      # 6 decimals are exact for these times
    np.testing.assert_allclose(T2, T, atol=1e-8)
    assert p.read_text().startswith("# test\n# second line\n")


@needs_data
def test_real_fr1_xyz_groundtruth():
    t, T = read_tum_trajectory(TRAJ / "freiburg1_xyz-groundtruth.txt")
    assert t.shape == (3000,) and T.shape == (3000, 4, 4)
    # First data line: 1305031098.6659 1.3563 0.6305 1.6380 0.6132 0.5962 -0.3311 -0.3986
    assert t[0] == pytest.approx(1305031098.6659)
    np.testing.assert_allclose(T[0, :3, 3], [1.3563, 0.6305, 1.6380])
    q = np.array([0.6132, 0.5962, -0.3311, -0.3986])
    q_wxyz = quat_xyzw_to_wxyz(q / np.linalg.norm(q))
    q_back = rotmat_to_quat(T[0, :3, :3])                      # w >= 0, so compare up to sign
    np.testing.assert_allclose(np.abs(q_back @ q_wxyz), 1.0, atol=1e-12)
    np.testing.assert_allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (3000, 3, 3)),
                               atol=1e-12)
    assert np.all(np.diff(t) > 0)


@needs_data
def test_real_rgbdslam_estimate():
    t, T = read_tum_trajectory(TRAJ / "freiburg1_xyz-rgbdslam.txt")
    assert len(t) == 788
    assert t[0] == pytest.approx(1305031102.160407)
    np.testing.assert_allclose(T[0, :3, 3], [1.344379, 0.627206, 1.661754])


@needs_data
def test_real_fr2_desk_duplicate_timestamp():
    # TUM's fr2/desk ground truth repeats 1311868229.5760 on lines 10862 and 10863.
    path = TRAJ / "fr2_desk_groundtruth.txt"
    with pytest.raises(DatasetFormatError) as e:
        read_tum_trajectory(path)
    assert e.value.line == 10863 and "duplicate" in str(e.value) and str(path) in str(e.value)
    t, T = read_tum_trajectory(path, duplicates="first")
    assert len(t) == 20956
    k = int(np.searchsorted(t, 1311868229.5760 - 1e-6))
    np.testing.assert_allclose(T[k, :3, 3], [1.4054, 0.9615, 1.3677])   # the first of the pair


@pytest.mark.parametrize("line, message", [
    ("1.0 0 0 0 0 0 0", "expected 8 columns"),
    ("1.0 0 0 x 0 0 0 1", "'x' is not a number"),
    ("1.0 0 0 0 0 0 0 2", "norm 2"),
    ("1.0 0 0 nan 0 0 0 1", "not finite"),
    ("0.5 0 0 0 0 0 0 1", "decreasing timestamp"),
    ("0.9 0 0 0 0 0 0 1", "duplicate timestamp"),
])
def test_trajectory_errors_name_file_and_line(tmp_path, line, message):
    p = tmp_path / "bad.txt"
    p.write_text(f"# header\n\n0.9 0 0 0 0 0 0 1\n{line}\n")
    with pytest.raises(DatasetFormatError, match=message) as e:
        read_tum_trajectory(p)
    assert e.value.file == str(p) and e.value.line == 4
    assert str(e.value).startswith(f"{p}:4: ")


def test_quaternion_close_to_unit_is_normalised(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("0 0 0 0 0 0 0 1.004\n1 0 0 0 0.7072 0 0 0.7072\n")
    _, T = read_tum_trajectory(p)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_missing_trajectory_file(tmp_path):
    with pytest.raises(DatasetFormatError, match="file not found") as e:
        read_tum_trajectory(tmp_path / "nope.txt")
    assert "nope.txt" in str(e.value)


def test_list_errors(tmp_path):
    p = tmp_path / "rgb.txt"
    p.write_text("# c\n1.0 rgb/1.png\n2.0\n")
    with pytest.raises(DatasetFormatError, match="expected 2 columns") as e:
        read_tum_list(p)
    assert e.value.line == 3
    p.write_text("1.0 rgb/1.png\nabc rgb/2.png\n")
    with pytest.raises(DatasetFormatError, match="not a number") as e:
        read_tum_list(p)
    assert e.value.line == 2
    # a list written in nanoseconds instead of seconds (an easy mistake) is named, not an overflow
    p.write_text("1.0 rgb/1.png\n1305031102175304000 rgb/2.png\n")
    with pytest.raises(DatasetFormatError, match="is it in nanoseconds") as e:
        read_tum_list(p)
    assert e.value.line == 2


def test_list_exact_nanoseconds(tmp_path):
    p = tmp_path / "rgb.txt"
    p.write_text("1305031102.175304 rgb/a.png\n1305031102.211214 rgb/b.png\n")
    lst = read_tum_list(p)
    assert lst.t_ns.tolist() == [1305031102175304000, 1305031102211214000]
    assert lst.files == ["rgb/a.png", "rgb/b.png"] and lst.lines == [1, 2]


def test_accelerometer_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    s = ImuSamples(np.arange(10) * 0.01 + 5.0, rng.normal(size=(10, 3)), None)
    p = tmp_path / "accelerometer.txt"
    write_tum_accelerometer(p, s)
    r = read_tum_accelerometer(p)
    assert r.gyro is None
    np.testing.assert_array_equal(r.accel, s.accel)
    np.testing.assert_allclose(r.t, s.t, atol=1e-9)


def test_associate_matches_tum_associate_py():
    a = np.array([0.00, 0.033, 0.066, 0.100])
    b = np.array([0.005, 0.030, 0.031, 0.150])
    # 0.033<->0.031 (2 ms) and 0.033<->0.030 (3 ms) compete: the closer wins, one-to-one;
    # 0.000<->0.005; 0.066 has nothing within 20 ms left; 0.100 too far from 0.150.
    assert associate(a, b, 0.02) == [(0, 0), (1, 2)]
    assert associate(a, a, 0.02) == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert associate(a, b - 0.05, 0.02, offset=0.05) == [(0, 0), (1, 2)]


def test_tum_camera_table():
    key, K, dist = tum_camera_for("rgbd_dataset_freiburg1_desk")
    assert key == "fr1" and (K.fx, K.fy, K.cx, K.cy) == (517.3, 516.5, 318.6, 255.3)
    assert (K.width, K.height) == (640, 480) and len(dist) == 5
    assert tum_camera_for("rgbd_dataset_freiburg3_long_office_household")[0] == "fr3"
    assert tum_camera_for("fr2_desk")[0] == "fr2"
    assert tum_camera_for("agent_0") is None
