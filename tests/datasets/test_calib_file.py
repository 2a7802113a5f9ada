"""calib.yaml: round trip, kept extra keys, and errors naming the key and line."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from cgsim.datasets import Calibration, DatasetFormatError, read_calib, write_calib
from cgsim.geometry import se3_exp
from cgsim.types import CameraIntrinsics, ImuNoise


def _calib() -> Calibration:
    return Calibration(CameraIntrinsics(640, 480, 517.3, 516.5, 318.6, 255.3),
                       se3_exp(np.array([0.1, 0.2, 0.3, 0.3, -0.1, 0.2])), ImuNoise(),
                       {"imu_rate_hz": 200.0, "fps": 30, "time_offset_s": -0.003, "scene": "room", "seed": 3,
                        "ground_truth_biases": {"gyro": [0.001, 0.0, -0.002]}, "future_key": "kept"})


def test_round_trip_exact(tmp_path):
    c = _calib()
    p = tmp_path / "calib.yaml"
    write_calib(p, c)
    r = read_calib(p)
    assert r.intrinsics == c.intrinsics and r.imu_noise == c.imu_noise
    np.testing.assert_array_equal(r.T_cam_imu, c.T_cam_imu)   # yaml floats use repr
    assert r.extra == c.extra
    raw = yaml.safe_load(p.read_text())
    assert raw["K"] == [[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]]
    assert r.depth_scale == 5000.0


def _write(tmp_path, d) -> str:
    p = tmp_path / "calib.yaml"
    p.write_text(yaml.safe_dump(d, sort_keys=False, default_flow_style=None))
    return p


@pytest.mark.parametrize("mutate, key, message", [
    (lambda d: d.pop("K"), None, "missing required key 'K'"),
    (lambda d: d.update(K=[[1, 0, 0], [0, 1, 0]]), "K", "3x3"),
    (lambda d: d.update(K=[[-5, 0, 1], [0, 5, 1], [0, 0, 1]]), "K", "positive"),
    (lambda d: d.update(K=[[5, 1, 1], [0, 5, 1], [0, 0, 1]]), "K", "no skew"),
    (lambda d: d.update(K=[[5, 0, "a"], [0, 5, 1], [0, 0, 1]]), "K", "numbers"),
    (lambda d: d.update(T_cam_imu=np.diag([2.0, 1, 1, 1]).tolist()), "T_cam_imu", "rotation"),
    (lambda d: d.update(T_cam_imu=np.eye(3).tolist()), "T_cam_imu", "4x4"),
    (lambda d: d.update(T_cam_imu=np.diag([-1.0, 1, 1, 1]).tolist()), "T_cam_imu", "det"),
    (lambda d: d.update(width=640.5), "width", "integer"),
    (lambda d: d.update(height=0), "height", "positive"),
    (lambda d: d.update(width=100000000), "width", "more than any camera"),
    (lambda d: d["K"][0].__setitem__(0, 1e300), "K", "not a focal length"),
    (lambda d: d["K"][0].__setitem__(2, -5000.0), "K", "principal point"),
    (lambda d: d["imu_noise"].pop("gyro_random_walk"), "imu_noise", "missing"),
    (lambda d: d["imu_noise"].update(accel_random_walk=-1.0), "imu_noise", "non-negative"),
    (lambda d: d.update(fps="thirty"), "fps", "number"),
    (lambda d: d.update(seed=1.5), "seed", "integer"),
])
def test_errors_name_key_and_line(tmp_path, mutate, key, message):
    d = _calib().to_dict()
    mutate(d)
    p = _write(tmp_path, d)
    with pytest.raises(DatasetFormatError, match=message) as e:
        read_calib(p)
    assert e.value.file == str(p)
    if key is not None:
        assert f"key {key!r}" in str(e.value)
        expected_line = 1 + next(i for i, l in enumerate(p.read_text().splitlines()) if l.startswith(f"{key}:"))
        assert e.value.line == expected_line


def test_yaml_syntax_error_and_non_mapping(tmp_path):
    p = tmp_path / "calib.yaml"
    p.write_text("K: [[1, 0, 0]\nwidth: 3\n")
    with pytest.raises(DatasetFormatError, match="invalid YAML") as e:
        read_calib(p)
    assert e.value.line is not None
    p.write_text("- 1\n- 2\n")
    with pytest.raises(DatasetFormatError, match="mapping"):
        read_calib(p)
    p.write_text("")
    with pytest.raises(DatasetFormatError, match="empty"):
        read_calib(p)
