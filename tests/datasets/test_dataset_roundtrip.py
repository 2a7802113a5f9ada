"""Write a synthetic agent folder with DatasetWriter and read it back with load_sequence."""

from __future__ import annotations

import numpy as np
import pytest

from cgsim.datasets import DatasetWriter, load_sequence, read_calib, read_euroc_imu, EUROC_IMU_HEADER
from cgsim.datasets.writer import encode_depth
from cgsim.geometry import se3_exp
from cgsim.types import CameraIntrinsics, ImuNoise, ImuSamples

W, H = 64, 48
FPS = 10.0
IMU_HZ = 200.0
N_FRAMES = 5


def _synthetic(rng: np.random.Generator):
    K = CameraIntrinsics.from_fov(W, H, 60.0)
    T_cam_imu = se3_exp(np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.05]))
    noise = ImuNoise(1e-3, 2e-5, 2e-3, 3e-4)
    t_frames = 1.0 + np.arange(N_FRAMES) / FPS
    # Textured images: random noise over a gradient, so every pixel value matters.
    rgbs = [np.clip(rng.integers(0, 256, (H, W, 3)) // 2 + np.arange(W)[None, :, None] * 2, 0, 255).astype(np.uint8)
            for _ in range(N_FRAMES)]
    depths = [rng.uniform(0.1, 10.0, (H, W)).astype(np.float32) for _ in range(N_FRAMES)]
    for d in depths:
        d[0, :5] = 0.0   # unknown stays unknown
    poses = se3_exp(rng.normal(scale=[0.5, 0.5, 0.5, 1.0, 1.0, 1.0], size=(N_FRAMES, 6)))
    # IMU from before the first frame to exactly the last frame time (200 Hz grid).
    t_imu = 0.9 + np.arange(int(round((t_frames[-1] - 0.9) * IMU_HZ)) + 1) / IMU_HZ
    imu = ImuSamples(t_imu, rng.normal(size=(len(t_imu), 3)) + [0, 0, 9.81], rng.normal(size=(len(t_imu), 3)))
    return K, T_cam_imu, noise, t_frames, rgbs, depths, poses, imu


@pytest.fixture()
def written(tmp_path):
    rng = np.random.default_rng(0)
    data = _synthetic(rng)
    K, T_cam_imu, noise, t_frames, rgbs, depths, poses, imu = data
    root = tmp_path / "agent_0"
    extra = {"fps": FPS, "imu_rate_hz": IMU_HZ, "scene": "room", "seed": 7, "my_custom_key": {"a": [1, 2]}}
    with DatasetWriter(root, K, T_cam_imu, noise, extra) as w:
        # IMU in two batches, frames interleaved, as a simulator would produce them.
        half = len(imu) // 2
        w.add_imu(ImuSamples(imu.t[:half], imu.accel[:half], imu.gyro[:half]))
        for i in range(N_FRAMES):
            w.add_frame(t_frames[i], rgbs[i], depths[i], poses[i])
        w.add_imu(ImuSamples(imu.t[half:], imu.accel[half:], imu.gyro[half:]))
    return root, data


def test_round_trip_images_depth_poses_imu(written):
    root, (K, T_cam_imu, noise, t_frames, rgbs, depths, poses, imu) = written
    seq = load_sequence(root)
    assert len(seq) == N_FRAMES
    assert seq.intrinsics == K
    np.testing.assert_array_equal(seq.T_cam_imu, T_cam_imu)
    assert seq.T_cam_imu_known and seq.imu_noise_known
    assert seq.imu_noise == noise
    np.testing.assert_allclose(seq.timestamps, t_frames, atol=1e-9)
    assert seq.gt_valid.all()
    np.testing.assert_allclose(seq.gt_poses, poses, atol=1e-6)
    assert not np.isnan(seq.gt_poses).any()

    for i, frame in enumerate(seq.frames()):
        assert frame.index == i
        np.testing.assert_array_equal(frame.rgb, rgbs[i])          # bit-identical, RGB order
        gt = seq.ground_truth(i)
        assert gt.depth.dtype == np.float32 and gt.depth.shape == (H, W)
        np.testing.assert_allclose(gt.depth, depths[i], atol=2e-4)  # 0.2 mm
        assert (gt.depth[0, :5] == 0).all()
        np.testing.assert_allclose(gt.T_world_cam, poses[i], atol=1e-6)
        np.testing.assert_array_equal(gt.K, K.K)
        assert gt.extra["pose_valid"]


def test_imu_round_trip_and_partition(written):
    root, (*_, t_frames, _r, _d, _p, imu) = written
    seq = load_sequence(root)
    assert seq.imu.gyro is not None
    np.testing.assert_array_equal(seq.imu.accel, imu.accel)       # repr precision: exact
    np.testing.assert_array_equal(seq.imu.gyro, imu.gyro)
    np.testing.assert_allclose(seq.imu.t, imu.t, atol=1e-9)       # stored as integer ns

    parts = [f.imu for f in seq.frames()]
    t_all = np.concatenate([p.t for p in parts])
    np.testing.assert_array_equal(t_all, seq.imu.t)               # every sample once, in order
    np.testing.assert_array_equal(np.concatenate([p.gyro for p in parts]), imu.gyro)
    prev = -np.inf
    for p, tf in zip(parts, seq.timestamps):
        assert np.all(p.t > prev) and np.all(p.t <= tf)
        prev = tf
    # A sample stamped exactly at a frame time belongs to that frame (t_prev < t <= t_frame).
    assert parts[1].t[-1] == pytest.approx(t_frames[1], abs=1e-12)
    assert len(parts[0]) == int(round((t_frames[0] - 0.9) * IMU_HZ)) + 1
    assert all(len(p) == int(IMU_HZ / FPS) for p in parts[1:])


def test_written_files_follow_the_formats(written):
    root, _ = written
    lines = (root / "imu0" / "data.csv").read_text().splitlines()
    assert lines[0] == EUROC_IMU_HEADER
    assert lines[1].split(",")[0].isdigit()                       # integer nanoseconds
    rgb_lines = [l for l in (root / "rgb.txt").read_text().splitlines() if not l.startswith("#")]
    assert rgb_lines[0] == "1.000000 rgb/1.000000.png"
    assert (root / "rgb" / "1.000000.png").is_file() and (root / "depth" / "1.400000.png").is_file()
    gt0 = [l for l in (root / "groundtruth.txt").read_text().splitlines() if not l.startswith("#")][0].split()
    assert len(gt0) == 8
    acc = [l for l in (root / "accelerometer.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(acc[0].split()) == 4
    cal = read_calib(root / "calib.yaml")
    assert cal.extra["scene"] == "room" and cal.extra["seed"] == 7
    assert cal.extra["my_custom_key"] == {"a": [1, 2]}            # unknown keys survive
    assert cal.depth_scale == 5000.0
    assert not list(root.rglob("*.tmp"))
    assert len(read_euroc_imu(root / "imu0" / "data.csv")) > 0


def test_frames_without_pose_or_depth(tmp_path):
    K = CameraIntrinsics.from_fov(W, H, 60.0)
    img = np.zeros((H, W, 3), np.uint8)
    with DatasetWriter(tmp_path / "a", K, np.eye(4), ImuNoise()) as w:
        w.add_frame(0.0, img, np.ones((H, W), np.float32), np.eye(4))
        w.add_frame(0.1, img, None, None)                          # no depth, no pose
        T = np.eye(4)
        T[:3, 3] = [1, 2, 3]
        w.add_frame(0.2, img, np.ones((H, W), np.float32), T)
    seq = load_sequence(tmp_path / "a")
    assert seq.gt_valid.tolist() == [True, False, True]
    np.testing.assert_array_equal(seq.gt_poses[1], np.eye(4))     # documented placeholder
    gt1 = seq.ground_truth(1)
    assert gt1.depth is None and not gt1.extra["pose_valid"]
    np.testing.assert_allclose(seq.ground_truth(2).T_world_cam, T, atol=1e-9)
    assert len(seq.imu) == 0 and all(len(f.imu) == 0 for f in seq.frames())


def test_depth_saturates_to_zero():
    d = np.array([[0.0, -1.0, np.nan, np.inf], [1.0, 13.1, 13.2, 100.0]], np.float32)
    q = encode_depth(d)
    assert q.dtype == np.uint16
    assert q.tolist() == [[0, 0, 0, 0], [5000, 65500, 0, 0]]
    assert encode_depth(np.array([65535 / 5000.0]))[0] == 65535   # the last representable depth


def test_depth_scale_follows_the_scene_range(tmp_path):
    from cgsim.datasets.writer import depth_scale_for_range

    assert depth_scale_for_range(7.5) == 5000.0            # fits TUM's 13.107 m
    assert depth_scale_for_range(43.2) == 1000.0           # the hall: millimetres, up to 65.5 m
    s = depth_scale_for_range(200.0)
    assert s < 1000.0 and 65535 / s >= 200.0
    with pytest.raises(ValueError, match="max_depth_m"):
        depth_scale_for_range(float("nan"))
    # a far wall at 30 m survives a round trip at the recorded scale (it became 0 at 5000)
    K = CameraIntrinsics.from_fov(W, H, 60.0)
    d = np.full((H, W), 30.0, np.float32)
    with DatasetWriter(tmp_path / "far", K, np.eye(4), ImuNoise(), extra_calib={"depth_scale": 1000.0}) as w:
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), d, np.eye(4))
    seq = load_sequence(tmp_path / "far")
    assert read_calib(tmp_path / "far" / "calib.yaml").depth_scale == 1000.0
    np.testing.assert_allclose(seq.ground_truth(0).depth, d, atol=5e-4)
    assert encode_depth(d)[0, 0] == 0


def test_writer_rejects_bad_input(tmp_path):
    K = CameraIntrinsics.from_fov(W, H, 60.0)
    with DatasetWriter(tmp_path / "a", K, np.eye(4), ImuNoise()) as w:
        with pytest.raises(ValueError, match="rgb must be uint8"):
            w.add_frame(0.0, np.zeros((H, W, 3), np.float32))
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8))
        with pytest.raises(ValueError, match="1 us after"):
            w.add_frame(0.0000001, np.zeros((H, W, 3), np.uint8))
        with pytest.raises(ValueError, match="strictly increase"):
            w.add_imu(ImuSamples(np.array([0.2, 0.1]), np.zeros((2, 3)), np.zeros((2, 3))))
    with pytest.raises(FileExistsError):
        DatasetWriter(tmp_path / "a", K, np.eye(4), ImuNoise())
    bad_T = np.eye(4)
    bad_T[0, 0] = 2.0
    from cgsim.datasets import DatasetFormatError
    with pytest.raises(DatasetFormatError, match="T_cam_imu"):
        DatasetWriter(tmp_path / "b", K, bad_T, ImuNoise())
    with pytest.raises(ValueError, match="extra_calib"):
        DatasetWriter(tmp_path / "c", K, np.eye(4), ImuNoise(), {"K": [[1]]})
