"""Scoring trajectory files against a dataset's ground truth (cgsim.eval.score, cgsim eval --trajectory):
known perturbations with known answers, the ground-truth frames (TUM camera, EuRoC IMU body), evo
reading the same files, and one-line errors."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from cgsim.cli.main import main
from cgsim.datasets import DatasetWriter, load_groundtruth, write_tum_trajectory
from cgsim.eval.score import score_trajectory, score_trajectory_file
from cgsim.geometry import se3_exp, se3_from_rt, so3_exp
from cgsim.types import CameraIntrinsics, ImuNoise

from test_eval_trajectory import DATA, _transform, needs_data, smooth_trajectory

T_CAM_IMU = se3_from_rt(so3_exp(np.array([0.3, -0.2, 1.4])), np.array([0.03, 0.045, -0.005]))


@pytest.fixture(scope="module")
def agent_dir(tmp_path_factory):
    """A cgsim agent folder (groundtruth.txt, calib.yaml, mav0/) of 120 frames at 30 Hz, blank images."""
    t, T = smooth_trajectory(120, seed=4)
    root = tmp_path_factory.mktemp("ds") / "agent_0"
    blank = np.zeros((12, 16, 3), np.uint8)
    with DatasetWriter(root, CameraIntrinsics.from_fov(16, 12, 60.0), T_CAM_IMU, ImuNoise.zero()) as w:
        for ti, Ti in zip(t, T):
            w.add_frame(float(ti), blank, None, Ti)
    return root


def gt_of(agent_dir):
    g = load_groundtruth(agent_dir)
    return g.t, g.T


def scores(est_file, agent_dir, *extra, capsys):
    """`cgsim eval --trajectory est_file --dataset agent_dir --json`: exit status, the parsed JSON
    (None on an error) and what went to stderr."""
    rc = main(["eval", "--trajectory", str(est_file), "--dataset", str(agent_dir), "--json", *extra])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc == 0 else None), cap.err


def write(path, t, T):
    write_tum_trajectory(path, t, T)
    return path


# --------------------------------------------------------------------------- known answers


def test_ground_truth_scores_zero(agent_dir, tmp_path, capsys):
    rc, m, _ = scores(agent_dir / "groundtruth.txt", agent_dir, capsys=capsys)
    assert rc == 0
    assert m["association"]["pairs"] == 120 and m["association"]["max_abs_dt_s"] == 0.0
    for mode in ("se3", "sim3", "origin"):
        assert m["ate"][mode]["rmse_m"] < 1e-8, mode
    assert m["sim3_scale"] == pytest.approx(1.0, abs=1e-8)
    assert m["rpe"]["trans_rmse_m"] < 1e-8 and m["rpe"]["pairs"] == 119
    assert m["groundtruth_frame"] == "camera" and m["groundtruth_converted"] is None


def test_a_rigid_world_change_scores_zero_but_a_turned_first_pose_shows_in_origin_only(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    G = se3_exp(np.array([1.0, -2.0, 0.5, 0.2, -0.4, 1.1]))
    rc, m, _ = scores(write(tmp_path / "world.txt", t, G @ T), agent_dir, capsys=capsys)
    assert rc == 0
    for mode in ("se3", "sim3", "origin"):  # a world change is what every alignment removes
        assert m["ate"][mode]["rmse_m"] < 1e-7, mode
    # the first camera turned 2 degrees about its own centre: positions (all SE(3) / Sim(3) see) are
    # unchanged, but "origin" pins the first pose and so turns the whole path about it
    E = T.copy()
    R = so3_exp(np.array([0.0, np.deg2rad(2.0), 0.0]))
    E[0, :3, :3] = T[0, :3, :3] @ R
    rc, m, _ = scores(write(tmp_path / "turned.txt", t, G @ E), agent_dir, capsys=capsys)
    assert m["ate"]["se3"]["rmse_m"] < 1e-7 and m["ate"]["sim3"]["rmse_m"] < 1e-7
    # expected: p_i - c0 rotated by R0 R^-1 R0^T; the error is 2 sin(1 deg) x the distance from the axis
    axis = T[0, :3, :3] @ np.array([0.0, 1.0, 0.0])
    d = T[:, :3, 3] - T[0, :3, 3]
    r_perp = np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)
    expected = 2 * np.sin(np.deg2rad(1.0)) * r_perp
    assert m["ate"]["origin"]["rmse_m"] == pytest.approx(np.sqrt(np.mean(expected ** 2)), rel=1e-5)
    assert m["ate"]["origin"]["max_m"] == pytest.approx(expected.max(), rel=1e-5)
    assert m["ate"]["origin"]["rmse_m"] > 0.05


def test_a_scaled_copy_needs_scale_one_over_the_factor(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    S = (1.1, so3_exp(np.array([0.1, 0.2, -0.3])), np.array([0.5, 0.0, -1.0]))
    rc, m, _ = scores(write(tmp_path / "scaled.txt", t, _transform(S, T)), agent_dir, capsys=capsys)
    assert rc == 0
    assert m["sim3_scale"] == pytest.approx(1 / 1.1, rel=1e-7)
    assert m["ate"]["sim3"]["rmse_m"] < 1e-7
    assert m["ate"]["se3"]["rmse_m"] > 0.05  # a rigid fit cannot undo 10 %


def test_a_one_cm_step_on_a_subset_gives_its_rms_and_one_rpe_pair(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    E = T.copy()
    E[80:, :3, 3] += 0.01  # 1 cm on each axis from frame 80 on: sqrt(3) cm on 40 of 120 poses
    rc, m, _ = scores(write(tmp_path / "step.txt", t, E), agent_dir, "--align", "origin,none", capsys=capsys)
    assert rc == 0 and set(m["ate"]) == {"origin", "none"} and "ate_rmse_m" not in m
    step = np.sqrt(3) * 0.01
    for mode in ("origin", "none"):  # the first pose is exact: origin alignment is the identity
        assert m["ate"][mode]["rmse_m"] == pytest.approx(step * np.sqrt(40 / 120), rel=1e-6)
        assert m["ate"][mode]["max_m"] == pytest.approx(step, rel=1e-6)
        assert m["ate"][mode]["median_m"] < 1e-8
    # RPE over 1 frame: only the pair (79, 80) sees the step, whole
    assert m["rpe"]["trans_max_m"] == pytest.approx(step, rel=1e-6)
    assert m["rpe"]["trans_rmse_m"] == pytest.approx(step / np.sqrt(119), rel=1e-6)


def test_association_takes_the_nearest_stamp_within_max_dt(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    late = write(tmp_path / "late.txt", t + 0.005, T)  # a 5 ms clock offset
    rc, m, _ = scores(late, agent_dir, capsys=capsys)
    assert m["association"]["pairs"] == 120 and m["association"]["max_abs_dt_s"] == pytest.approx(0.005, abs=1e-9)
    assert m["ate"]["se3"]["rmse_m"] < 1e-8
    rc, m, _ = scores(late, agent_dir, "--offset", "-0.005", capsys=capsys)
    assert m["association"]["max_abs_dt_s"] < 1e-9 and m["association"]["offset_s"] == -0.005
    rc, _, err = scores(late, agent_dir, "--max-dt", "0.004", capsys=capsys)
    assert rc == 2
    assert "late.txt: no overlap with the ground truth" in err and "max_dt=0.004" in err, err
    # every other frame at 15 Hz against 30 Hz ground truth: each estimate stamp finds its frame
    rc, m, _ = scores(write(tmp_path / "half.txt", t[::2], T[::2]), agent_dir, capsys=capsys)
    assert m["association"]["pairs"] == 60 and m["ate"]["sim3"]["rmse_m"] < 1e-8


def test_rpe_in_seconds_and_a_delta_longer_than_the_run(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    E = T.copy()
    E[80:, :3, 3] += 0.01
    est = write(tmp_path / "step.txt", t, E)
    rc, m, _ = scores(est, agent_dir, "--rpe-delta", "1", "--rpe-unit", "s", capsys=capsys)
    assert m["rpe"]["pairs"] == 3 and m["rpe"]["delta_unit"] == "s"  # 3.97 s of 30 Hz frames
    rc, m, _ = scores(est, agent_dir, "--rpe-delta", "10", "--rpe-unit", "s", capsys=capsys)
    assert rc == 0 and "no pose pairs" in m["rpe"]["error"] and m["ate"]["se3"]["rmse_m"] > 0


# ------------------------------------------------------------------------ ground-truth frames


def test_euroc_ground_truth_is_converted_to_camera_poses(agent_dir, tmp_path, capsys):
    tum = load_groundtruth(agent_dir)
    for where in (agent_dir / "mav0", tmp_path / "mav0"):  # with calib.yaml above it, and alone
        if where.parent == tmp_path:
            import shutil

            shutil.copytree(agent_dir / "mav0", where)
        eu = load_groundtruth(where)
        assert eu.file.name == "data.csv" and eu.frame == "camera" and "T_cam_imu from" in eu.converted
        assert ("calib.yaml" in eu.converted) == (where.parent == agent_dir)
        np.testing.assert_allclose(eu.t, tum.t, atol=1e-9)
        np.testing.assert_allclose(eu.T, tum.T, atol=1e-7)  # 9 printed decimals
    # the same folder through the CLI: ground truth scored against the EuRoC view of itself
    rc = main(["eval", "--trajectory", str(agent_dir / "groundtruth.txt"), "--dataset", str(agent_dir / "mav0"),
               "--json"])
    m = json.loads(capsys.readouterr().out)
    assert rc == 0 and m["ate"]["se3"]["rmse_m"] < 1e-7 and m["groundtruth"].endswith("data.csv")
    # an IMU-body estimate: scored against the EuRoC file as it is, or the converted TUM one
    t, T = tum.t, tum.T
    imu = write(tmp_path / "imu.txt", t, T @ T_CAM_IMU)
    for gt in (agent_dir / "mav0", agent_dir):
        rc, m, _ = scores(imu, gt, "--frame", "imu", capsys=capsys)
        assert rc == 0 and m["groundtruth_frame"] == "imu" and m["ate"]["origin"]["rmse_m"] < 1e-7, gt
    # the same poses taken for camera poses are off by the lever arm: what --frame is for
    rc, m, _ = scores(imu, agent_dir, capsys=capsys)
    assert m["ate"]["origin"]["rmse_m"] > 0.01


def test_a_frame_conversion_without_T_cam_imu_is_refused(agent_dir, tmp_path, capsys):
    import shutil

    shutil.copytree(agent_dir / "mav0", tmp_path / "mav0")
    (tmp_path / "mav0" / "cam0" / "sensor.yaml").unlink()
    rc = main(["eval", "--trajectory", str(agent_dir / "groundtruth.txt"), "--dataset", str(tmp_path / "mav0")])
    err = capsys.readouterr().err
    assert rc == 2 and "IMU body's pose" in err and "--calib" in err and err.count("\n") == 1, err
    rc = main(["eval", "--trajectory", str(agent_dir / "groundtruth.txt"), "--dataset", str(tmp_path / "mav0"),
               "--calib", str(agent_dir / "calib.yaml"), "--json"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["ate"]["se3"]["rmse_m"] < 1e-7
    # a TUM folder with no calib.yaml (a real TUM sequence) cannot give IMU poses
    shutil.copy(agent_dir / "groundtruth.txt", tmp_path / "groundtruth.txt")
    rc = main(["eval", "--trajectory", str(agent_dir / "groundtruth.txt"), "--groundtruth",
               str(tmp_path / "groundtruth.txt"), "--frame", "imu"])
    assert rc == 2 and "camera poses" in capsys.readouterr().err


# ------------------------------------------------------------------------ against evo / NOTES.md


@needs_data
def test_fr1_xyz_files_give_the_known_answers(capsys):
    rc = main(["eval", "--trajectory", str(DATA / "freiburg1_xyz-rgbdslam.txt"), "--groundtruth",
               str(DATA / "freiburg1_xyz-groundtruth.txt")])
    out = capsys.readouterr().out
    assert rc == 0 and "786 pairs" in out, out
    m = score_trajectory_file(DATA / "freiburg1_xyz-rgbdslam.txt", groundtruth=DATA / "freiburg1_xyz-groundtruth.txt")
    # shared/NOTES.md (evo 1.38.1): 1.347 / 1.339 / 1.937 cm
    for mode, cm in (("se3", 1.347), ("sim3", 1.339), ("origin", 1.937)):
        assert abs(100 * m["ate"][mode]["rmse_m"] - cm) < 0.001, mode
    assert f"| SE(3) | {100 * m['ate_rmse_m']:.3g} |" in out


@needs_data
def test_evo_reading_the_same_files_agrees():
    pytest.importorskip("evo")
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync
    from evo.core.units import Unit
    from evo.tools import file_interface

    est, gt = DATA / "freiburg1_xyz-rgbdslam.txt", DATA / "freiburg1_xyz-groundtruth.txt"
    ref_s, est_s = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt)),
                                               file_interface.read_tum_trajectory_file(str(est)), max_diff=0.02)
    m = score_trajectory_file(est, groundtruth=gt)
    assert m["association"]["pairs"] == est_s.num_poses
    for mode, kw in (("se3", dict(align=True)), ("sim3", dict(align=True, correct_scale=True)),
                     ("origin", dict(align_origin=True))):
        r = main_ape.ape(copy.deepcopy(ref_s), copy.deepcopy(est_s), metrics.PoseRelation.translation_part, **kw)
        for k in ("rmse", "mean", "median", "max"):
            assert m["ate"][mode][f"{k}_m"] == pytest.approx(r.stats[k], rel=1e-9), (mode, k)
    r = main_rpe.rpe(copy.deepcopy(ref_s), copy.deepcopy(est_s), metrics.PoseRelation.translation_part, delta=1,
                     delta_unit=Unit.frames)
    assert m["rpe"]["trans_rmse_m"] == pytest.approx(r.stats["rmse"], rel=1e-7)


def test_score_trajectory_matches_the_library_calls():
    """The wrapper adds association and bookkeeping only (cgsim.eval.trajectory does the maths)."""
    from cgsim.eval import associate, ate

    t_ref, T_ref = smooth_trajectory(200, seed=5)
    rng = np.random.default_rng(1)
    T_est = _transform((0.8, so3_exp(np.array([0.0, 0.1, 0.4])), np.ones(3)), T_ref)
    T_est[:, :3, 3] += 0.01 * rng.standard_normal((200, 3))
    t_est = t_ref + rng.uniform(-0.01, 0.01, 200)
    m = score_trajectory(t_est, T_est, t_ref, T_ref, max_dt=0.02)
    ie, ir = associate(t_est, t_ref, max_dt=0.02)
    for mode in ("se3", "sim3", "origin"):
        assert m["ate"][mode]["rmse_m"] == ate(T_est[ie], T_ref[ir], align=mode).rmse


# ------------------------------------------------------------------------------------ errors


@pytest.mark.parametrize("content, message", [
    (None, "does not exist"),
    ("", "no poses (the file is empty or only comments)"),
    ("# only a comment\n", "no poses"),
    ("0.0 1 2 3\n", ":1: expected 8 columns"),
    ("0,1,2,3,0,0,0,1\n", ":1: comma-separated"),
    ("0.0 1 2 3 0 0 0 1\n0.0 1 2 3 0 0 0 1\n", ":2: duplicate timestamp"),
])
def test_bad_estimate_files_are_one_line_errors_naming_the_file(agent_dir, tmp_path, capsys, content, message):
    est = tmp_path / "est.txt"
    if content is not None:
        est.write_text(content)
    rc = main(["eval", "--trajectory", str(est), "--dataset", str(agent_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{est}" in err and message in err and err.count("\n") == 1, err


def test_nanosecond_stamps_get_a_hint(agent_dir, tmp_path, capsys):
    t, T = gt_of(agent_dir)
    est = write(tmp_path / "ns.txt", 1.4e18 + t * 1e9, T)
    rc = main(["eval", "--trajectory", str(est), "--dataset", str(agent_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and "no overlap" in err and "look like nanoseconds" in err, err


def test_bad_ground_truth_and_arguments_are_one_line_errors(agent_dir, tmp_path, capsys):
    est = str(agent_dir / "groundtruth.txt")
    (tmp_path / "empty").mkdir()
    (tmp_path / "gt.txt").write_text("# nothing\n")
    cases = [
        (["--trajectory", est, "--dataset", str(tmp_path / "nope")], "nope: does not exist"),
        (["--trajectory", est, "--dataset", str(tmp_path / "empty")], "no ground truth here"),
        (["--trajectory", est, "--dataset", str(agent_dir.parent)], "give one of them (agent_0)"),
        (["--trajectory", est, "--groundtruth", str(tmp_path / "gt.txt")], "gt.txt: no poses"),
        (["--trajectory", est], "needs the ground truth"),
        (["--trajectory", est, "--dataset", str(agent_dir), "--align", "se3,bogus"], "--align"),
        (["--trajectory", est, "--dataset", str(agent_dir), "--max-dt", "-1"], "--max-dt"),
        ([str(agent_dir), "--trajectory", est], "not both"),
        ([str(agent_dir)], "is a dataset folder"),
        ([str(agent_dir.parent)], "is a dataset (one folder per agent)"),
        ([str(tmp_path / "nope")], "nope does not exist"),
        ([est], "is not a folder"),
        ([], "give a run folder"),
    ]
    for argv, message in cases:
        rc = main(["eval", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and err.count("\n") == 1, (argv, err)


def test_json_file_holds_the_printed_numbers(agent_dir, tmp_path, capsys):
    out = tmp_path / "scores.json"
    rc = main(["eval", "--trajectory", str(agent_dir / "groundtruth.txt"), "--dataset", str(agent_dir),
               "--json", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "| SE(3) |" in printed and f"wrote {out}" in printed
    m = json.loads(out.read_text())
    assert m["estimate_poses"] == 120 and m["association"]["method"].startswith("nearest stamp")
    assert "NaN" not in out.read_text()


def test_python_api_arguments_checked_up_front():
    """align="sim3" is one mode (it was iterated letter by letter: "got s, i, m, 3"); a bad RPE unit
    or step is an error (it was swallowed into rpe["error"] with the ATE returned as if all went well)."""
    t, T = smooth_trajectory(30, seed=1)
    T2 = T.copy()
    T2[:, :3, 3] *= 2.0  # a pure scale error: Sim(3) aligns it exactly, with scale 1/2
    out = score_trajectory(t, T2, t, T, align="sim3")
    assert out["ate_rmse_sim3_m"] < 1e-9 and abs(out["sim3_scale"] - 0.5) < 1e-9
    assert "ate_rmse_m" not in out
    with pytest.raises(ValueError, match="rpe_unit: expected 'frames', 'm' or 's', got 'sec'"):
        score_trajectory(t, T, t, T, rpe_unit="sec")
    with pytest.raises(ValueError, match="rpe_delta: expected a positive whole number of frames, got 1.5"):
        score_trajectory(t, T, t, T, rpe_delta=1.5)
    with pytest.raises(ValueError, match="rpe_delta"):
        score_trajectory(t, T, t, T, rpe_delta=0.0, rpe_unit="m")
    assert score_trajectory(t, T, t, T, rpe_delta=0.5, rpe_unit="s")["rpe"]["trans_rmse_m"] < 1e-12
