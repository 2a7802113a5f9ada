"""What `cgsim slam --out` and `cgsim agent --out` leave behind can be scored again: `cgsim eval OUT`
reproduces the run's own metrics.json from trajectory.txt and the dataset's ground truth, and
`cgsim compare` puts two such folders side by side (or says clearly why it cannot)."""

from __future__ import annotations

import json
import shutil
import threading
import time

import numpy as np
import pytest
import torch

from agents.config import SlamConfig
from cgsim.cli.main import main
from cgsim.datasets import read_tum_list, read_tum_trajectory
from cgsim.eval.score import STORED_KEYS

from test_end_to_end import write_dataset  # noqa: E402  (8 rendered frames of a synthetic room, 64x48)

CFG = SlamConfig().replace(mapping={"iterations_per_keyframe": 4})
KEY = b"test-mission-key-0123456789"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    torch.set_flush_denormal(True)
    return write_dataset(tmp_path_factory.mktemp("synthetic") / "agent_0", 8)


@pytest.fixture(scope="module")
def slam_out(dataset, tmp_path_factory):
    from agents.runner import run_slam

    out = tmp_path_factory.mktemp("slam") / "out"
    run_slam(dataset, out, CFG, depth_model="simulated", progress=False, record=False)
    return out


def _eval_json(folder, capsys, *extra):
    rc = main(["eval", str(folder), "--json", *extra])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out)


def _same_scores(rescored: dict, stored: dict):
    # trajectory.txt has 9 decimals (1 nm): the rescore agrees far below a micrometre
    for k in STORED_KEYS:
        assert rescored[k] == pytest.approx(stored[k], rel=1e-6, abs=1e-8), k


def test_eval_rescores_a_slam_folder_to_its_metrics(slam_out, capsys):
    stored = json.loads((slam_out / "metrics.json").read_text())
    m = _eval_json(slam_out, capsys)
    _same_scores(m, stored)
    assert m["association"]["pairs"] == stored["frames"] == 8 and m["association"]["max_abs_dt_s"] == 0.0
    assert m["stored"]["ate_rmse_m"] == stored["ate_rmse_m"]
    # the scale bound carries over; its distance from the run follows the Sim(3) scale scored now
    sb, sb0 = m["scale_bound"], stored["scale_bound"]
    assert sb["bound"] == sb0["bound"] > 0 and sb["bound_applies"] == sb0["bound_applies"]
    assert sb["sigmas"] == pytest.approx(abs(np.log(m["sim3_scale"])) / sb["bound"], rel=1e-9)
    assert sb["sigmas"] == pytest.approx(sb0["sigmas"], rel=1e-5)
    assert main(["eval", str(slam_out)]) == 0
    out = capsys.readouterr().out
    assert "metrics.json ATE [cm]" in out and f"| SE(3) | {100 * m['ate_rmse_m']:.2f} |" in out, out


def test_eval_of_a_slam_folder_whose_dataset_moved(slam_out, dataset, tmp_path, capsys):
    d = tmp_path / "out"
    shutil.copytree(slam_out, d)
    m = json.loads((d / "metrics.json").read_text())
    m["dataset"] = str(tmp_path / "moved")
    m["dataset_relative"] = "../moved"  # gone from both places
    (d / "metrics.json").write_text(json.dumps(m))
    assert main(["eval", str(d)]) == 2
    err = capsys.readouterr().err
    assert "moved, which is not a folder here: give it with --dataset DIR" in err and err.count("\n") == 1, err
    _same_scores(_eval_json(d, capsys, "--dataset", str(dataset)), json.loads((slam_out / "metrics.json").read_text()))
    # mission-only and file-only options are refused with a reason
    assert main(["eval", str(d), "--groundtruth", str(dataset / "groundtruth.txt")]) == 2
    assert "--groundtruth goes with --trajectory" in capsys.readouterr().err


def test_compare_puts_slam_folders_side_by_side_and_refuses_what_it_cannot_read(slam_out, tmp_path, capsys):
    b = tmp_path / "b"
    shutil.copytree(slam_out, b)
    assert main(["compare", str(slam_out), str(b)]) == 0
    out = capsys.readouterr().out
    row = next(ln for ln in out.splitlines() if ln.startswith("| ATE [cm] |"))
    stored = json.loads((slam_out / "metrics.json").read_text())
    assert f"{100 * stored['ate_rmse_m']:.3g}" in row and row.rstrip(" |").endswith("+0"), row
    mission = tmp_path / "mission"
    mission.mkdir()
    (mission / "metrics.json").write_text(json.dumps({"agents": {"agent_0": {"ate_rmse_m": 0.01}}}))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.json").write_text("{}")
    for argv, message in (([slam_out, tmp_path / "nope"], "nope does not exist"),
                          ([slam_out, slam_out / "trajectory.txt"], "is not a folder"),
                          ([slam_out, bad], "not a cgsim metrics.json"),
                          ([slam_out, mission], "cannot put a mission run folder")):
        assert main(["compare", *map(str, argv)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)


def test_cgsim_agent_writes_the_trajectory_and_metrics_of_cgsim_slam(dataset, tmp_path, capsys):
    """run_collab_agent (what `cgsim agent` runs) against a server on 127.0.0.1 in a thread."""
    from agents.collab_client import CollabClient, make_agent_endpoint, run_collab_agent
    from cgsim.comms import SERVER_ID, UdpEndpoint
    from server.runtime import CollabServer, ServerConfig, make_endpoint

    config = ServerConfig(merge_in_background=False)
    s_udp = UdpEndpoint()
    srv = CollabServer(config, make_endpoint(s_udp, KEY, time.monotonic, state_dir=tmp_path / "state", config=config),
                       state_dir=tmp_path / "state")
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            if srv.step() == 0:
                time.sleep(0.002)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    a_udp = UdpEndpoint(peers={SERVER_ID: s_udp.address})
    out = tmp_path / "agent"
    try:
        client = CollabClient(1, make_agent_endpoint(1, a_udp, KEY, time.monotonic))
        summary = run_collab_agent(dataset, client, out, config=CFG, depth_model="simulated", upload_timeout_s=30.0)
    finally:
        stop.set()
        th.join(10)
        srv.close()
        a_udp.close()
        s_udp.close()
    assert summary["uploaded"] is True
    t, T = read_tum_trajectory(out / "trajectory.txt")
    np.testing.assert_array_equal(t, read_tum_list(dataset / "rgb.txt").t)  # every frame, the dataset's stamps
    tk, _ = read_tum_trajectory(out / "keyframes.txt")
    assert len(tk) == summary["keyframes"] >= 1 and set(tk) <= set(t)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)  # world = the first camera, as cgsim slam
    for name in ("map.ply", "collab.json"):
        assert (out / name).is_file(), name
    stored = json.loads((out / "metrics.json").read_text())
    assert stored["frames"] == 8 and stored["keyframes"] == summary["keyframes"]
    assert np.isfinite(stored["ate_rmse_m"]) and stored["ate_rmse_m"] < 0.05 and stored["dataset"] == str(dataset)
    assert stored["depth_model"] == "simulated" and "imu_scale" in stored and np.isfinite(stored["psnr_db"])
    _same_scores(_eval_json(out, capsys), stored)
    # and as an external trajectory: the documented alternative gives the same numbers
    rc = main(["eval", "--trajectory", str(out / "trajectory.txt"), "--dataset", str(dataset), "--json"])
    _same_scores(json.loads(capsys.readouterr().out), stored)
    assert rc == 0
