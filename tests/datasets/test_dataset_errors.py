"""Malformed folders raise DatasetFormatError naming the file (and line)."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import yaml

from cgsim.datasets import DatasetFormatError, DatasetWriter, load_sequence
from cgsim.types import CameraIntrinsics, ImuNoise, ImuSamples

W, H = 32, 24


@pytest.fixture()
def folder(tmp_path):
    root = tmp_path / "agent_0"
    K = CameraIntrinsics.from_fov(W, H, 60.0)
    with DatasetWriter(root, K, np.eye(4), ImuNoise()) as w:
        t = np.arange(1, 21) * 0.005
        w.add_imu(ImuSamples(t, np.zeros((20, 3)), np.zeros((20, 3))))
        for i in range(3):
            w.add_frame(0.03 * (i + 1), np.full((H, W, 3), i, np.uint8), np.ones((H, W), np.float32), np.eye(4))
    return root


def _err(root, **kw) -> DatasetFormatError:
    with pytest.raises(DatasetFormatError) as e:
        load_sequence(root, **kw)
    return e.value


def test_valid_fixture_loads(folder):
    assert len(load_sequence(folder)) == 3


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    e = _err(tmp_path / "empty")
    assert e.file == str(tmp_path / "empty" / "rgb.txt") and "empty" in e.message


def test_not_a_folder(tmp_path):
    e = _err(tmp_path / "missing")
    assert e.file == str(tmp_path / "missing") and "not a folder" in e.message


def test_missing_rgb_txt(folder):
    (folder / "rgb.txt").unlink()
    e = _err(folder)
    assert e.file == str(folder / "rgb.txt") and "not found" in e.message


def test_a_dataset_parent_folder_points_at_its_agent_folders(folder):
    """`cgsim dataset --out D` writes D/agent_<i>/: passing D names the folder to pass instead."""
    e = _err(folder.parent)
    assert "not found" in e.message and str(folder) in e.message


def test_rgb_txt_lists_missing_file(folder):
    (folder / "rgb" / "0.060000.png").unlink()
    e = _err(folder)
    assert e.file == str(folder / "rgb.txt") and e.line == 5       # 3 comment lines, then frames
    assert "rgb/0.060000.png" in e.message and "does not exist" in e.message


def test_depth_txt_lists_missing_file(folder):
    (folder / "depth" / "0.090000.png").unlink()
    e = _err(folder)
    assert e.file == str(folder / "depth.txt") and e.line == 6     # 3 comment lines, third frame


def test_unreadable_png(folder):
    (folder / "rgb" / "0.030000.png").write_bytes(b"not a png at all")
    seq = load_sequence(folder)                                   # lazy: opening is fine
    with pytest.raises(DatasetFormatError) as e:
        next(seq.frames())
    assert e.value.file == str(folder / "rgb" / "0.030000.png")
    assert "rgb.txt line 4" in e.value.message


def test_rgb_of_wrong_size(folder):
    cv2.imwrite(str(folder / "rgb" / "0.030000.png"), np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(DatasetFormatError, match="calibration says 32x24") as e:
        load_sequence(folder).rgb(0)
    assert e.value.file.endswith("0.030000.png")


def test_depth_png_wrong_dtype(folder):
    path = folder / "depth" / "0.060000.png"
    cv2.imwrite(str(path), np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetFormatError, match="uint16") as e:
        load_sequence(folder).ground_truth(1)
    assert e.value.file == str(path) and "depth.txt line 5" in e.value.message


def test_depth_png_wrong_size(folder):
    path = folder / "depth" / "0.060000.png"
    cv2.imwrite(str(path), np.zeros((H, W + 2), np.uint16))
    with pytest.raises(DatasetFormatError, match="34x24") as e:
        load_sequence(folder).ground_truth(1)
    assert e.value.file == str(path)


def test_calib_missing_K(folder):
    d = yaml.safe_load((folder / "calib.yaml").read_text())
    del d["K"]
    (folder / "calib.yaml").write_text(yaml.safe_dump(d))
    e = _err(folder)
    assert e.file == str(folder / "calib.yaml") and "'K'" in e.message


def test_calib_K_not_3x3(folder):
    d = yaml.safe_load((folder / "calib.yaml").read_text())
    d["K"] = [[1.0, 0.0], [0.0, 1.0]]
    text = yaml.safe_dump(d, sort_keys=False)
    (folder / "calib.yaml").write_text(text)
    e = _err(folder)
    assert e.file == str(folder / "calib.yaml") and "3x3" in e.message
    assert e.line == 1 + text.splitlines().index("K:")


def test_no_calib_and_no_tum_name(folder):
    (folder / "calib.yaml").unlink()
    e = _err(folder)
    assert e.file == str(folder / "calib.yaml") and "intrinsics=" in e.message
    assert "write a calib.yaml with K, width, height" in e.message  # what a CLI user can do
    seq = load_sequence(folder, intrinsics=CameraIntrinsics.from_fov(W, H, 60.0))
    assert not seq.T_cam_imu_known


def test_garbage_in_imu_csv(folder):
    path = folder / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    lines[3] = "150000000,0.0,0.0,garbage,0.0,0.0,9.81"
    path.write_text("\n".join(lines) + "\n")
    e = _err(folder)
    assert e.file == str(path) and e.line == 4 and "'garbage'" in e.message


def test_garbage_in_rgb_txt(folder):
    path = folder / "rgb.txt"
    path.write_text(path.read_text() + "oops\n")
    e = _err(folder)
    assert e.file == str(path) and e.line == 7


def test_groundtruth_bad_line(folder):
    path = folder / "groundtruth.txt"
    path.write_text(path.read_text() + "0.2 1 2 3\n")
    e = _err(folder)
    assert e.file == str(path) and "8 columns" in e.message


def test_error_pickles(folder):
    import pickle
    e = DatasetFormatError(folder / "x.txt", 3, "bad")
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.file, e2.line, e2.message, str(e2)) == (e.file, 3, "bad", str(e))
    assert isinstance(e2, ValueError)


def test_rgb_only_folder_copy_has_no_depth(folder, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(folder, dst)
    (dst / "depth.txt").unlink()
    seq = load_sequence(dst)
    assert seq.ground_truth(0).depth is None
