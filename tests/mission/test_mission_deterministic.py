"""The tiny mission end to end in deterministic mode: outputs, report, recording, eval/compare,
and bit-for-bit reproducibility (two runs, same seed)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cgsim.mission import load_mission
from cgsim.mission.deterministic import run_mission
from cgsim.mission.report import FIGURES, parse_report_numbers
from cgsim.mission.rescore import strip_wall_clock

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    spec = load_mission("tiny")
    a = run_mission(spec, root / "a", progress=False)
    b = run_mission(spec, root / "b", progress=False, report=False, record=False)
    return a, b


def test_run_folder_has_everything(tiny_runs):
    r, _ = tiny_runs
    d = r.run_dir
    for name in ("mission.yaml", "metrics.json", "run.json", "report.md", "recording.rrd", "bandwidth.csv",
                 "agents/agent_0/trajectory.txt", "agents/agent_0/keyframes.txt", "agents/agent_0/map.ply",
                 "agents/agent_1/map.ply", "gt/agent_0.txt", "gt/agent_1.txt", "gt/agent_0_keyframes.npz",
                 "global_map.ply", "global/agent_0.txt", "summary.json", "pairs.json", "overlaps.csv",
                 "agents/agent_0/imu0/data.csv"):
        assert (d / name).is_file(), name
    # the IMU each agent received (EuRoC), over the whole trajectory, for the scale check
    from cgsim.datasets import read_euroc_imu, read_tum_trajectory
    for n in ("agent_0", "agent_1"):
        imu = read_euroc_imu(d / "agents" / n / "imu0" / "data.csv")
        t, _ = read_tum_trajectory(d / "agents" / n / "trajectory.txt")
        # every 200 Hz sample from 0 to 2 s once: none lost or repeated at the frame boundaries
        assert len(imu) == 401, (n, len(imu))
        np.testing.assert_allclose(imu.t, 5e-3 * np.arange(401), atol=1e-9, err_msg=n)
        # and it is this agent's IMU, in the trajectory's clock, with the right extrinsic: the
        # check on the ground-truth poses gives the true scale (agent_1's IMU is noise-free)
        from cgsim.eval import imu_scale_check
        tg, Tg = read_tum_trajectory(d / "gt" / f"{n}.txt")
        cam = json.loads((d / "run.json").read_text())["agents"][n]["camera"]
        s = imu_scale_check(tg, Tg, imu, np.asarray(cam["T_cam_imu"]))
        assert abs(s.scale - 1.0) < 0.01, (n, s)
    assert load_mission(d / "mission.yaml").slam_config() == load_mission("tiny").slam_config()


def test_metrics_schema(tiny_runs):
    m = json.loads((tiny_runs[0].run_dir / "metrics.json").read_text())
    assert set(m["agents"]) == {"agent_0", "agent_1"}
    for name, a in m["agents"].items():
        for k in ("ate_rmse_m", "ate_rmse_sim3_m", "psnr_db", "ssim", "depth_l1", "fps"):
            assert isinstance(a[k], float) and math.isfinite(a[k]), (name, k)
        assert a["frames"] == 11 and a["keyframes"] >= 2
        assert set(a["rpe"]) >= {"trans_rmse_m", "rot_rmse_deg"}
        assert math.isfinite(a["rotation_breakdown_origin"]["tilt_rmse_deg"]), name
        assert a["ate_breakdown_sim3"]["align"] == "sim3", name
        assert a["bytes_up"] > a["submap_bytes"] > 0 and a["bytes_down"] > 0 and a["bytes_up_per_s"] > 0
        assert a["uploaded"] is True and a["encodings_sent"] == a["keyframes"]
        assert a["remote_encodings"] >= 1  # the other agent's keyframes, relayed by the server
        s = a["imu_scale"]  # from agents/<name>/imu0: 11 frames at 5 fps make two 1 s windows
        assert s["windows"] == 2 and s["frames"] == 10 and s["std"] > 0 and s["lam"] > 0, (name, s)
    assert isinstance(m["pairs"], list) and m["pairs"]
    for p in m["pairs"]:
        assert {"a", "b", "trans_err_m", "rot_err_deg", "seconds", "merged"} <= set(p)
    assert math.isfinite(m["global_ate_rmse_m"]) and m["reference"] == "agent_0"
    assert m["wall_seconds"] > 0 and m["peak_rss_mib"] > 0
    assert {"render", "slam", "network"} <= set(m["timing"]["frames_per_s"])
    models = m["models"]
    assert models["depth"] == "simulated" and models["depth_uses_ground_truth"] is True
    assert models["view_alignment"] == "geometric" and models["encoder"] in ("vlad", "tiny-image")
    assert m["server"]["submaps_received"] == 2
    # the server's overlap graph, scored against the true covisibility of every cross-agent pair
    o = m["overlaps"]
    assert "error" not in o and "note" not in o, o
    n0, n1 = (m["agents"][n]["keyframes"] for n in ("agent_0", "agent_1"))
    assert o["pairs"] == n0 * n1 and o["covisible"] > 0
    # at 64x48 agent_1 stays unmerged: the graph is empty and its covisible pairs are misses
    assert m["merged"] == ["agent_0"] and o["predicted_pairs"] == 0 and o["at_threshold"]["recall"] == 0.0
    assert o["precision_at_recall_0.6"] == pytest.approx(o["covisible"] / o["pairs"])  # all tied at 0
    assert set(o["cosine"]) == {"precision_at_recall_0.6", "threshold_at_recall_0.6", "recall_at_precision_0.95",
                                "average_precision"}


def test_overlap_scoring_of_a_truthful_overlaps_file(tiny_runs, tmp_path):
    # a copy whose overlaps.csv says the truth: every covisible pair, and nothing else, is found
    from cgsim.mission.overlap_score import _agent_keyframes, score_overlaps
    from cgsim.mission.rescore import _gt_at
    from cgsim.models.covisibility import symmetric_covisibility_matrix
    from server.overlap import OverlapGraph, write_overlaps

    d = tmp_path / "run"
    shutil.copytree(tiny_runs[0].run_dir, d)
    cams = {n: a["camera"] for n, a in json.loads((d / "run.json").read_text())["agents"].items()}
    A, B = (_agent_keyframes(d, n, _gt_at) for n in ("agent_0", "agent_1"))
    G = symmetric_covisibility_matrix(A["T"], A["depth"], np.asarray(cams["agent_0"]["K"]), B["T"], B["depth"],
                                      np.asarray(cams["agent_1"]["K"]), stride=4)
    ii, jj = np.nonzero(G >= 0.3)
    assert len(ii) > 0
    write_overlaps(d / "overlaps.csv", OverlapGraph(("agent_1",) * len(ii), B["t"][jj], ("agent_0",) * len(ii),
                                                    A["t"][ii], np.round(G[ii, jj], 4)))  # agents swapped: either order
    o = score_overlaps(d, ["agent_0", "agent_1"], cams)
    assert o["covisible"] == len(ii) == o["at_threshold"]["true_positives"]
    assert o["at_threshold"]["false_positives"] == 0 and o["precision_at_recall_0.6"] == 1.0
    # true depth for only some of agent_1's keyframes: those are scored, the rest named
    gt_npz = d / "gt" / "agent_1_keyframes.npz"
    with np.load(gt_npz) as z:
        idx, dep = z["index"], z["depth"]
    np.savez(gt_npz, index=idx[1:], depth=dep[1:])
    o2 = score_overlaps(d, ["agent_0", "agent_1"], cams)
    assert o2["pairs"] == len(A["t"]) * (len(B["t"]) - 1) and "agent_1: 1 keyframes without true depth" in o2["note"]
    # an overlaps.csv the summary does not vouch for (a stale one) is not scored
    summary = json.loads((d / "summary.json").read_text())
    del summary["overlaps"]
    (d / "summary.json").write_text(json.dumps(summary))
    assert "no overlaps.csv from this merge" in score_overlaps(d, ["agent_0", "agent_1"], cams)["note"]
    summary["overlaps"] = {"error": "MemoryError: "}
    (d / "summary.json").write_text(json.dumps(summary))
    assert "could not compute" in score_overlaps(d, ["agent_0", "agent_1"], cams)["error"]
    summary["overlaps"] = {"file": "overlaps.csv"}
    (d / "summary.json").write_text(json.dumps(summary))
    (d / "overlaps.csv").write_text("not,an,overlaps,file\n")
    from cgsim.mission.rescore import score_run
    assert "expected the header" in score_run(d)["overlaps"]["error"]


def test_report_and_figures_parse_back(tiny_runs):
    d = tiny_runs[0].run_dir
    m = json.loads((d / "metrics.json").read_text())
    nums = parse_report_numbers(d / "report.md")
    assert float(nums["global ATE [cm]"]) == pytest.approx(100 * m["global_ate_rmse_m"], rel=1e-2)
    assert int(nums["keyframes (all agents)"]) == sum(a["keyframes"] for a in m["agents"].values())
    import matplotlib.image as mpimg

    text = (d / "report.md").read_text()
    for f in FIGURES[:1] + FIGURES[2:]:  # "after" needs a merged pair or the reference alone: both fine
        assert (d / f).is_file() and f in text, f
        img = mpimg.imread(d / f)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_recording_verifies(tiny_runs):
    rrd = tiny_runs[0].run_dir / "recording.rrd"
    exe = Path(sys.executable).with_name("rerun")
    if not exe.is_file():
        exe = shutil.which("rerun")
        if exe is None:
            pytest.skip("rerun CLI not found")
    r = subprocess.run([str(exe), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert rrd.stat().st_size > 10_000


def test_two_runs_are_identical(tiny_runs):
    a, b = tiny_runs
    ma = json.loads((a.run_dir / "metrics.json").read_text())
    mb = json.loads((b.run_dir / "metrics.json").read_text())
    # json text, so NaN == NaN; wall-clock fields (fps, seconds, memory) left out
    assert json.dumps(strip_wall_clock(ma), sort_keys=True) == json.dumps(strip_wall_clock(mb), sort_keys=True)
    for f in ("agents/agent_0/trajectory.txt", "agents/agent_1/trajectory.txt", "agents/agent_1/keyframes.txt",
              "global/agent_0.txt", "bandwidth.csv"):
        assert (a.run_dir / f).read_bytes() == (b.run_dir / f).read_bytes(), f
    assert (a.run_dir / "global_map.ply").read_bytes() == (b.run_dir / "global_map.ply").read_bytes()


def test_eval_rescores_to_the_same_numbers(tiny_runs, tmp_path, capsys):
    from cgsim.cli.main import main

    src = tiny_runs[1].run_dir
    d = tmp_path / "copy"
    shutil.copytree(src, d, ignore=shutil.ignore_patterns("server_state"))
    before = json.loads((d / "metrics.json").read_text())
    assert main(["eval", str(d), "--no-report"]) == 0
    out = capsys.readouterr().out
    assert "agent_0" in out and "ATE" in out
    after = json.loads((d / "metrics.json").read_text())
    for n in before["agents"]:
        for k in ("ate_rmse_m", "psnr_db", "depth_l1", "keyframes", "bytes_up"):
            assert after["agents"][n][k] == before["agents"][n][k] or (
                isinstance(before["agents"][n][k], float) and math.isnan(before["agents"][n][k])), (n, k)
        assert after["agents"][n]["imu_scale"]["scale"] == before["agents"][n]["imu_scale"]["scale"], n
    assert after["global_ate_rmse_m"] == before["global_ate_rmse_m"] and after["rescored"] is True


def test_eval_never_replaces_good_scores_with_missing_ones(tiny_runs, tmp_path, capsys):
    """A run folder that lost a file keeps its metrics.json (the error names the file; --force
    writes the incomplete scores); damaged or foreign files are one-line errors, not tracebacks."""
    from cgsim.cli.main import main

    src = tiny_runs[1].run_dir
    d = tmp_path / "copy"
    shutil.copytree(src, d, ignore=shutil.ignore_patterns("server_state"))
    before = (d / "metrics.json").read_bytes()
    (d / "gt" / "agent_0.txt").unlink()
    assert main(["eval", str(d), "--no-report"]) == 2
    err = capsys.readouterr().err
    assert "gt/agent_0.txt is missing" in err and "left unchanged" in err, err
    assert (d / "metrics.json").read_bytes() == before
    assert main(["eval", str(d), "--no-report", "--force"]) == 0
    m = json.loads((d / "metrics.json").read_text())
    assert m["agents"]["agent_0"]["not_scored"] == ["gt/agent_0.txt is missing: no ATE / RPE"]
    assert "not_scored" not in m["agents"]["agent_1"]
    capsys.readouterr()
    # a truncated keyframes.npz is named; a foreign run.json / metrics.json is refused
    npz = d / "agents" / "agent_1" / "keyframes.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    assert main(["eval", str(d), "--no-write", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert "keyframes.npz: unreadable" in printed["agents"]["agent_1"]["error"], printed["agents"]["agent_1"]
    for bad in ("[1, 2]", "{}", "{\"agents\": {\"a\": 3}}", "{trunc"):
        (d / "run.json").write_text(bad)
        assert main(["eval", str(d), "--no-write"]) == 2
        assert "run.json" in capsys.readouterr().err, bad
    (d / "metrics.json").write_text("[1]")
    assert main(["compare", str(d), str(src)]) == 2
    assert "not a cgsim metrics.json" in capsys.readouterr().err


def test_compare_prints_side_by_side_with_deltas(tiny_runs, capsys):
    from cgsim.cli.main import main

    a, b = tiny_runs
    assert main(["compare", str(a.run_dir), str(b.run_dir)]) == 0
    out = capsys.readouterr().out
    assert "global ATE [cm]" in out and "delta" in out and "agent_1 ATE [cm]" in out
    row = next(ln for ln in out.splitlines() if ln.startswith("| global ATE [cm]"))
    assert row.rstrip(" |").endswith("0")  # identical runs: zero delta


def test_ctrl_c_stops_cleanly_and_keeps_partial_results(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "int"
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    root = Path(__file__).resolve().parents[2]
    # 10 s: long enough that the interrupt lands mid-run however fast the machine.
    p = subprocess.Popen([sys.executable, "-m", "cgsim.cli.main", "run", "tiny", "--out", str(out), "--no-record",
                          "--duration", "10"],
                         cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    import re

    def progressed(b: bytes) -> bool:  # tqdm bars on stderr: some agent at frame k, 3 <= k < total - 2
        return any(3 <= int(k) < int(n) - 2 for k, n in re.findall(rb"\| *(\d+)/(\d+) ", b))

    def total_frames(b: bytes) -> int:
        return max(int(n) for _, n in re.findall(rb"\| *(\d+)/(\d+) ", b))

    try:
        buf = b""
        t_end = time.monotonic() + 240
        while not progressed(buf) and time.monotonic() < t_end and p.poll() is None:
            buf += os.read(p.stderr.fileno(), 4096)
        assert progressed(buf), buf[-2000:]
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True
    assert 3 <= m["agents"]["agent_0"]["frames"] < total_frames(buf)
    assert (out / "agents" / "agent_0" / "trajectory.txt").is_file() and (out / "report.md").is_file()
    assert "Interrupted" in (out / "report.md").read_text()


def test_run_folder_keeps_live_encodings_for_remerge(tiny_runs, monkeypatch):
    """keyframes.npz stores the encodings the agent sent; the offline re-merge loads those, not
    a recomputation with the encoder as it is now (which would differ after a codebook change)."""
    import cgsim.eval.remerge as remerge

    d = tiny_runs[1].run_dir
    kz = np.load(d / "agents" / "agent_0" / "keyframes.npz")
    assert "encodings" in kz.files and kz["encodings"].shape[0] == kz["rgb"].shape[0]
    np.testing.assert_allclose(np.linalg.norm(kz["encodings"], axis=1), 1.0, atol=1e-4)

    class _Broken:
        def encode(self, rgb):
            raise AssertionError("remerge recomputed an encoding the run folder stores")

    monkeypatch.setattr(remerge, "_encoder", lambda facts: _Broken())
    subs = {s.agent: s for s in remerge.load_run_submaps(d, with_gt=False)}
    np.testing.assert_allclose(subs["agent_0"].encodings, kz["encodings"], atol=1e-6)


def test_depth_on_the_server_through_the_mission_links(tiny_runs, tmp_path):
    """models.depth_on_server: every keyframe's depth comes from the server over the agent's
    simulated link (image up, depth down); the SLAM still tracks."""
    from cgsim.mission.spec import mission_to_dict

    d = mission_to_dict(load_mission("tiny"), resolved=False)
    d["models"]["depth_on_server"] = True
    r = run_mission(load_mission(d), tmp_path / "dos", progress=False, report=False, record=False)
    r2 = run_mission(load_mission(d), tmp_path / "dos2", progress=False, report=False, record=False)
    for n in ("agent_0", "agent_1"):  # still bit-reproducible
        for f in ("trajectory.txt", "keyframes.txt", "map.ply"):
            assert (r.run_dir / "agents" / n / f).read_bytes() == (r2.run_dir / "agents" / n / f).read_bytes(), (n, f)
    m = r.metrics
    assert m["models"]["depth_on_server"] is True
    facts = json.loads((r.run_dir / "run.json").read_text())
    assert facts["server"]["depth_requests"] == facts["server"]["depth_replies"] > 0
    # the waits ran the clock ahead of the frames; rates are over the frames' time
    frames_time = facts["frames_per_agent"] / 5.0
    assert facts["clock_lag_s"] == pytest.approx(facts["sim_duration_s"] - frames_time) and facts["clock_lag_s"] > 0
    a0 = facts["agents"]["agent_0"]
    assert a0["bytes_up_exploration_per_s"] == pytest.approx(a0["bytes_up_exploration"] / frames_time)
    for n, a in m["agents"].items():
        assert a["depth_on_server"] is True and a["depth_replies"] == a["depth_calls"] > 0, (n, a)
        assert a["depth_timeouts"] == 0 and a["depth_wait_median_s"] >= 0.02  # a round trip of 10 ms links
        # the SLAM is as good as with depth on the agent (tiny: 3-7 cm; the frames' timing differs)
        assert a["ate_rmse_m"] < 2.5 * tiny_runs[0].metrics["agents"][n]["ate_rmse_m"] + 0.02, (n, a["ate_rmse_m"])
        # the images went up: more uplink than the local-depth run
        assert a["bytes_up_exploration"] > tiny_runs[0].metrics["agents"][n]["bytes_up_exploration"]
