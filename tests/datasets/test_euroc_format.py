"""EuRoC CSV: imu0/data.csv round trip and errors, ground-truth state reading."""

from __future__ import annotations

import numpy as np
import pytest

from cgsim.datasets import (EUROC_IMU_HEADER, DatasetFormatError, read_euroc_groundtruth, read_euroc_imu,
                            write_euroc_imu)
from cgsim.geometry import quat_to_rotmat
from cgsim.types import ImuSamples

# Header and one sample line in EuRoC's own formatting (MH_01_easy-like values: 19-digit
# ns timestamps, 17 significant digits).
REAL_IMU = (EUROC_IMU_HEADER + "\n"
            "1403636579758555392,-0.099134701513277898,0.14032447186034408,0.02722713633111154,"
            "8.1476917083333333,-0.37592158333333331,-2.4026292499999999\n")


def test_header_is_exactly_euroc():
    assert EUROC_IMU_HEADER == ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                                "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")


def test_read_real_euroc_line(tmp_path):
    p = tmp_path / "data.csv"
    p.write_text(REAL_IMU)
    s = read_euroc_imu(p)
    assert s.t[0] == pytest.approx(1403636579.758555392)
    np.testing.assert_array_equal(s.gyro[0], [-0.099134701513277898, 0.14032447186034408, 0.02722713633111154])
    np.testing.assert_array_equal(s.accel[0], [8.1476917083333333, -0.37592158333333331, -2.4026292499999999])


def test_imu_round_trip_exact(tmp_path):
    rng = np.random.default_rng(3)
    t = 1403636579.758555392 + np.arange(500) * 0.005
    s = ImuSamples(t, rng.normal(size=(500, 3)) * 9.81, rng.normal(size=(500, 3)))
    p = tmp_path / "imu0" / "data.csv"
    write_euroc_imu(p, s)
    r = read_euroc_imu(p)
    np.testing.assert_array_equal(r.accel, s.accel)
    np.testing.assert_array_equal(r.gyro, s.gyro)
    np.testing.assert_allclose(r.t, t, atol=1e-6)   # epoch float64 itself only resolves ~0.2 us
    assert p.read_text().splitlines()[0] == EUROC_IMU_HEADER


def test_write_needs_gyro(tmp_path):
    with pytest.raises(ValueError, match="gyro"):
        write_euroc_imu(tmp_path / "d.csv", ImuSamples(np.zeros(1), np.zeros((1, 3)), None))


@pytest.mark.parametrize("line, message", [
    ("2,0,0,0,0,0", "expected 7"),
    ("2,0,0,0,zero,0,0", "not a number"),
    ("2.5,0,0,0,0,0,0", "not an integer number of nanoseconds"),
    ("1,0,0,0,0,0,0", "duplicate timestamp"),
    ("0,0,0,0,0,0,0", "decreasing timestamp"),
    ("99999999999999999999999,0,0,0,0,0,0", "does not fit in int64"),
    ("2,0,0,0,1e308,0,0", "acceleration 1e\\+308 m/s\\^2"),
    ("2,0,5000,0,0,0,9.8", "angular rate 5000 rad/s"),
])
def test_imu_errors_name_file_and_line(tmp_path, line, message):
    p = tmp_path / "data.csv"
    p.write_text(f"{EUROC_IMU_HEADER}\n1,0,0,0,0,0,9.81\n{line}\n")
    with pytest.raises(DatasetFormatError, match=message) as e:
        read_euroc_imu(p)
    assert e.value.file == str(p) and e.value.line == 3


def test_groundtruth_state_csv(tmp_path):
    header = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [],"
              " v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1],"
              " b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2],"
              " b_a_RS_S_z [m s^-2]")
    # An EuRoC-formatted row (MH_01_easy-like values), plus a 90-degree yaw (w = cos 45,
    # z = sin 45) that pins the scalar-first quaternion order.
    row1 = ("1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,"
            "-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593")
    c = np.sqrt(0.5)
    row2 = f"1403636580843555328,1,2,3,{c},0,0,{c},0,0,0,0,0,0,0,0,0"
    p = tmp_path / "data.csv"
    p.write_text(f"{header}\n{row1}\n{row2}\n")
    gt = read_euroc_groundtruth(p)
    assert gt.t.shape == (2,) and gt.T_ref_imu.shape == (2, 4, 4)
    np.testing.assert_allclose(gt.T_ref_imu[0, :3, 3], [4.688319, -1.786938, 0.783338])
    q = np.array([0.534108, -0.153029, -0.827383, -0.082152])
    np.testing.assert_allclose(gt.T_ref_imu[0, :3, :3], quat_to_rotmat(q / np.linalg.norm(q)), atol=1e-12)
    np.testing.assert_allclose(gt.T_ref_imu[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(gt.velocity[0], [-0.027876, 0.033207, 0.800006])
    np.testing.assert_allclose(gt.gyro_bias[0], [-0.003172, 0.021267, 0.078502])
    np.testing.assert_allclose(gt.accel_bias[0], [-0.025266, 0.136696, 0.075593])

    p.write_text(f"{header}\n{row1}\n1403636580843555328,1,2,3,2,0,0,0,0,0,0,0,0,0,0,0,0\n")
    with pytest.raises(DatasetFormatError, match="norm") as e:
        read_euroc_groundtruth(p)
    assert e.value.line == 3
