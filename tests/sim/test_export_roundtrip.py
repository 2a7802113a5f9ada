"""Dataset export then read back equals the simulated stream; the CLI rejects bad input clearly."""

import numpy as np
import pytest

from cgsim.cli.main import main as cli
from cgsim.datasets import load_sequence
from cgsim.sim.export import export_dataset
from cgsim.sim.world import AgentSpec, World, WorldConfig
from cgsim.types import ImuNoise

CFG = WorldConfig(scene="office", agents=(AgentSpec("agent_0", "desk-sweep"), AgentSpec("agent_1", "slow-straight")),
                  duration_s=0.5, width=32, height=24, fps=10.0, seed=5, imu_noise=ImuNoise())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    summary = export_dataset(CFG, out, progress=False)
    return out, summary


def test_export_reads_back_as_the_same_stream(exported):
    out, summary = exported
    assert summary["frames"] == 6 and summary["agents"] == 2
    with World(CFG) as world:
        for i, name in enumerate(world.agent_names):
            seq = load_sequence(out / name)
            assert len(seq) == world.n_frames
            np.testing.assert_allclose(seq.intrinsics.K, world.intrinsics.K)
            np.testing.assert_allclose(seq.T_cam_imu, world.T_cam_imu, atol=1e-12)
            for k, frame in enumerate(seq.frames()):
                sim_frame, gt = world.frame(i, k)
                assert frame.t == pytest.approx(sim_frame.t, abs=1e-6)
                np.testing.assert_array_equal(frame.rgb, sim_frame.rgb)  # lossless PNG
                np.testing.assert_allclose(frame.imu.t, sim_frame.imu.t, atol=1e-9)
                np.testing.assert_allclose(frame.imu.gyro, sim_frame.imu.gyro, rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(frame.imu.accel, sim_frame.imu.accel, rtol=1e-9, atol=1e-12)
                seq_gt = seq.ground_truth(k)
                np.testing.assert_allclose(seq_gt.T_world_cam, gt.T_world_cam, atol=1e-6)
                valid = (gt.depth > 0) & (gt.depth < 13.0)
                np.testing.assert_allclose(seq_gt.depth[valid], gt.depth[valid], atol=2e-4 + 1e-7)


def test_same_seed_gives_bit_identical_export(exported, tmp_path):
    out, _ = exported
    export_dataset(CFG, tmp_path, progress=False)
    for name in ("agent_0", "agent_1"):
        for f in ("groundtruth.txt", "imu0/data.csv", "accelerometer.txt", "rgb.txt"):
            assert (out / name / f).read_bytes() == (tmp_path / name / f).read_bytes(), f
        a, b = sorted((out / name / "rgb").iterdir()), sorted((tmp_path / name / "rgb").iterdir())
        assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]


@pytest.mark.parametrize("argv, message", [
    (["--profile", "sqare"], "unknown profile 'sqare'"),
    (["--agents", "2", "--profile", "square,square,square"], "3 profiles for 2 agents"),
    (["--trajectory", "agent_5=x.txt"], "only 1 agents"),
    (["--trajectory", "/no/such/file.txt"], "file not found"),
    (["--scene", "atlantis"], "atlantis"),
    (["--width", "2"], "width"),
    (["--preset", "mars"], "mars"),
])
def test_dataset_cli_rejects_bad_input_naming_it(argv, message, tmp_path, capsys):
    rc = cli(["dataset", "--out", str(tmp_path / "o"), "--seconds", "0.2", "--quiet", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_dataset_cli_replays_a_real_tum_trajectory(tmp_path, capsys):
    from pathlib import Path

    tum = Path(__file__).resolve().parents[2] / "data" / "trajectories" / "freiburg1_xyz-groundtruth.txt"
    rc = cli(["dataset", "--scene", "apartment", "--out", str(tmp_path), "--seconds", "1", "--width", "32",
              "--height", "24", "--trajectory", str(tum), "--no-noise", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    seq = load_sequence(tmp_path / "agent_0")
    assert len(seq) == 11
    # The replayed motion is the file's motion relative to its first pose.
    from cgsim.datasets.tum import read_tum_trajectory
    from cgsim.geometry import se3_inverse, interpolate_poses

    t, T = read_tum_trajectory(tum)
    ref = interpolate_poses(t - t[0], se3_inverse(T[0]) @ T, seq.timestamps)
    est = se3_inverse(seq.gt_poses[0]) @ seq.gt_poses
    err = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    assert err.max() < 0.005  # the spline fit smooths the real handheld motion by a few mm at most


def test_world_imu_cache_equals_per_window_synthesis():
    with World(CFG) as world:
        for i in range(2):
            tr, imu = world.trajectories[i], world.imus[i]
            for k in range(1, world.n_frames):
                t0, t1 = world.frame_times[k - 1], world.frame_times[k]
                cached = world.imu_between(i, t0, t1)
                direct = imu.synthesize(tr, tr.t_start + t0, tr.t_start + t1)
                np.testing.assert_array_equal(cached.t, direct.t - tr.t_start)
                np.testing.assert_array_equal(cached.gyro, direct.gyro)
                np.testing.assert_array_equal(cached.accel, direct.accel)


def test_a_second_export_into_a_recording_is_refused_unless_overwrite(exported, tmp_path, capsys):
    out, _ = exported
    before = (out / "agent_0" / "rgb.txt").read_bytes()
    with pytest.raises(FileExistsError, match="already holds a recording"):
        export_dataset(CFG, out, progress=False)
    rc = cli(["dataset", "--scene", "office", "--profile", "desk-sweep", "--out", str(out), "--seconds", "0.2",
              "--width", "32", "--height", "24", "--quiet"])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "agent_0" / "rgb.txt").read_bytes() == before  # nothing was touched
    export_dataset(CFG, tmp_path, progress=False)
    stale = tmp_path / "agent_0" / "rgb" / "99.000000.png"  # as a longer earlier recording would leave
    stale.write_bytes(b"old")
    summary = export_dataset(CFG, tmp_path, progress=False, overwrite=True)
    assert summary["frames_written"] == [6, 6]
    assert (tmp_path / "agent_0" / "rgb.txt").read_bytes() == before
    assert not stale.exists() and len(list((tmp_path / "agent_0" / "rgb").iterdir())) == 6


def test_text_files_have_tums_three_header_lines(exported):
    out, _ = exported
    for f in ("rgb.txt", "depth.txt", "groundtruth.txt", "accelerometer.txt"):
        lines = (out / "agent_0" / f).read_text().splitlines()
        assert [ln.startswith("#") for ln in lines[:4]] == [True, True, True, False], f


def test_the_euroc_view_matches_the_tum_files(exported):
    """mav0/ as EuRoC readers expect it: the same images (linked) under ns names, the IMU CSV,
    sensor.yaml with T_BS = T_imu_cam, and the IMU body's ground-truth pose."""
    import yaml

    from cgsim.datasets import read_euroc_groundtruth, read_euroc_imu
    from cgsim.geometry import se3_inverse

    out, _ = exported
    root = out / "agent_0"
    seq = load_sequence(root)
    mav0 = root / "mav0"
    rows = [ln.split(",") for ln in (mav0 / "cam0" / "data.csv").read_text().splitlines()]
    assert rows[0] == ["#timestamp [ns]", "filename"] and len(rows) - 1 == len(seq)
    for (ns, name), t in zip(rows[1:], seq.timestamps):
        assert int(ns) == round(t * 1e9) and name == f"{ns}.png"
        img = mav0 / "cam0" / "data" / name
        tum = root / f"rgb/{t:.6f}.png"
        assert img.read_bytes() == tum.read_bytes() and img.stat().st_ino == tum.stat().st_ino  # a link
    cam = yaml.safe_load((mav0 / "cam0" / "sensor.yaml").read_text())
    assert cam["sensor_type"] == "camera" and cam["resolution"] == [seq.intrinsics.width, seq.intrinsics.height]
    K = seq.intrinsics.K
    assert cam["intrinsics"] == [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] and cam["rate_hz"] == 10.0
    T_BS = np.array(cam["T_BS"]["data"]).reshape(4, 4)
    np.testing.assert_allclose(T_BS, se3_inverse(seq.T_cam_imu), atol=1e-12)
    imu = yaml.safe_load((mav0 / "imu0" / "sensor.yaml").read_text())
    assert imu["rate_hz"] == 200.0 and imu["gyroscope_noise_density"] == ImuNoise().gyro_noise_density
    a, b = read_euroc_imu(mav0 / "imu0" / "data.csv"), read_euroc_imu(root / "imu0" / "data.csv")
    np.testing.assert_array_equal(a.accel, b.accel)
    gt = read_euroc_groundtruth(mav0 / "state_groundtruth_estimate0" / "data.csv")
    np.testing.assert_allclose(gt.t, seq.timestamps, atol=1e-9)
    np.testing.assert_allclose(gt.T_ref_imu @ se3_inverse(seq.T_cam_imu), seq.gt_poses, atol=1e-6)
    chain = yaml.safe_load((mav0 / "camchain-imucam.yaml").read_text())["cam0"]   # Kalibr's format
    np.testing.assert_allclose(np.array(chain["T_cam_imu"]), seq.T_cam_imu, atol=1e-12)
    assert chain["intrinsics"] == cam["intrinsics"] and chain["timeshift_cam_imu"] == 0.0
    kimu = yaml.safe_load((mav0 / "imu.yaml").read_text())
    assert kimu["update_rate"] == 200.0 and kimu["accelerometer_random_walk"] == ImuNoise().accel_random_walk


def test_kalibr_timeshift_combines_the_world_offset_and_the_realism_clock():
    """t_imu = t_cam + shift: a realism camera clock stamps t + offset on a true-time IMU, so its
    offset enters with a minus sign; the clean world's time_offset_s enters as it is."""
    from cgsim.datasets.calib import Calibration
    from cgsim.datasets.euroc_view import timeshift_cam_imu
    from cgsim.types import CameraIntrinsics

    K = CameraIntrinsics.from_fov(32, 24, 60.0)
    extra = {"time_offset_s": 0.004, "realism": {"camera": {"time_sync": {"offset_s": 0.03, "drift_ppm": 100.0}}}}
    assert timeshift_cam_imu(Calibration(K, np.eye(4), ImuNoise(), extra)) == (pytest.approx(-0.026, abs=1e-5), 100.0)
    assert timeshift_cam_imu(Calibration(K, np.eye(4), ImuNoise(), {})) == (0.0, 0.0)


def _imu_csv(path):
    a = np.loadtxt(path, delimiter=",", comments="#")
    return a[:, 0].astype(np.int64), a[:, 1:4]


def test_a_positive_time_offset_starts_the_imu_late_with_the_shifted_motion(tmp_path):
    """Kalibr's t_imu = t_cam + offset with offset > 0: the sample stamped t measures the motion
    at t - offset, so the stream starts at the offset (it used to fail asking for motion before
    the trajectory), and its samples are the zero-offset ones shifted by it."""
    base = ["dataset", "--scene", "office", "--profile", "desk-sweep", "--seconds", "0.5", "--width", "32",
            "--height", "24", "--no-noise", "--quiet"]
    assert cli(base + ["--out", str(tmp_path / "zero")]) == 0
    assert cli(base + ["--out", str(tmp_path / "late"), "--time-offset", "0.05"]) == 0
    t0, g0 = _imu_csv(tmp_path / "zero" / "agent_0" / "imu0" / "data.csv")
    t1, g1 = _imu_csv(tmp_path / "late" / "agent_0" / "imu0" / "data.csv")
    assert t1[0] == 50_000_000                        # the first sample whose motion exists
    shift = 10                                         # 0.05 s at 200 Hz
    n = len(t1)
    np.testing.assert_array_equal(t1, t0[shift:shift + n])
    np.testing.assert_allclose(g1, g0[:n], atol=1e-12)  # stamp t <-> the zero-offset stamp t - 0.05
    assert len(load_sequence(tmp_path / "late" / "agent_0")) == 6
    # and the Kalibr file says the same: t_imu = t_cam + 0.05
    import yaml

    chain = yaml.safe_load((tmp_path / "late" / "agent_0" / "mav0" / "camchain-imucam.yaml").read_text())
    assert chain["cam0"]["timeshift_cam_imu"] == pytest.approx(0.05, abs=1e-12)


def test_an_export_that_fails_before_its_first_frame_leaves_no_recording(tmp_path, monkeypatch):
    """Otherwise the header-only rgb.txt marks the folder as recorded and the retry is refused."""
    def boom(self, agent, k):
        raise RuntimeError("renderer died")

    monkeypatch.setattr(World, "frame", boom)
    with pytest.raises(RuntimeError, match="renderer died"):
        export_dataset(CFG, tmp_path, progress=False)
    assert not (tmp_path / "agent_0" / "rgb.txt").exists() and not (tmp_path / "agent_0").exists()
    monkeypatch.undo()
    assert export_dataset(CFG, tmp_path, progress=False)["frames_written"] == [6, 6]


def test_dataset_cli_names_an_empty_trajectory_and_the_default_profile(tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("# only a comment\n")
    rc = cli(["dataset", "--scene", "office", "--seconds", "0.2", "--trajectory", str(empty), "--out",
              str(tmp_path / "a"), "--quiet"])
    assert rc == 2 and f"{empty}: no poses" in capsys.readouterr().err
    rc = cli(["dataset", "--scene", "office", "--seconds", "0.2", "--out", str(tmp_path / "b"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "room-tour is --profile's default" in err and "--profile square" in err


def test_an_rgb_only_export_has_no_depth_files(tmp_path):
    export_dataset(CFG, tmp_path, write_depth=False, progress=False)
    root = tmp_path / "agent_0"
    assert not (root / "depth").exists() and not (root / "depth.txt").exists()
    seq = load_sequence(root)
    assert len(seq) == 6 and seq.ground_truth(0).depth is None
