"""The tiny mission as processes over UDP on 127.0.0.1: server + 2 agents, bounded, cleaned up."""

from __future__ import annotations

import json
import math
import os

import pytest

from cgsim.mission import load_mission
from cgsim.mission.distributed import run_distributed

pytestmark = pytest.mark.slow


def _children_of(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parts = f.read().rsplit(")", 1)[1].split()
                if int(parts[1]) == pid and parts[0] != "Z":
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def test_tiny_mission_distributed(tmp_path):
    spec = load_mission("tiny")
    before = set(_children_of(os.getpid()))
    r = run_distributed(spec, tmp_path / "dist", progress=False, record=False, agent_timeout_s=240,
                        merge_timeout_s=120)
    assert set(_children_of(os.getpid())) <= before  # server and agents are gone
    d = r.run_dir
    m = json.loads((d / "metrics.json").read_text())
    assert m["mode"] == "distributed" and not m["interrupted"]
    assert set(m["agents"]) == {"agent_0", "agent_1"}
    for n, a in m["agents"].items():
        assert a["frames"] == 11 and a["uploaded"] is True, n
        assert math.isfinite(a["ate_rmse_m"]) and a["bytes_up"] > a["submap_bytes"] > 0, n
        assert (d / "agents" / n / "map.ply").is_file() and (d / "datasets" / n / "rgb.txt").is_file()
        assert a["imu_scale"]["windows"] == 2, n  # the agent process kept the IMU it read (imu0/data.csv)
    assert (d / "global_map.ply").is_file() and (d / "report.md").is_file()
    assert m["server"].get("submaps_received") == 2
    # after merging both (pycolmap loaded), the server still flushed and exited 0 on SIGTERM
    assert json.loads((d / "run.json").read_text())["server_exit_code"] == 0
    assert "loopback" in m["models"]["network"] and "impairments" in m["models"]["network"]
    assert m["models"]["align_overrides"].startswith("applied")  # tiny.yaml has an `align:` block
    assert json.loads((d / "align.json").read_text())["pose_iters"] == 30
    # the mission's links were applied on the UDP path: agent_1's uplink has 10 % loss
    facts = json.loads((d / "run.json").read_text())["agents"]
    imp = facts["agent_1"]["uplink_impairment"]
    assert imp["packets_sent"] > 0 and 0 < imp["dropped"].get("loss", 0) < 0.3 * imp["packets_sent"]
    assert facts["agent_0"]["uplink_impairment"]["dropped"].get("loss", 0) == 0
    for n in ("agent_0", "agent_1"):
        assert 0 < facts[n]["bytes_up_exploration"] < facts[n]["bytes_up"]


def test_tiny_mission_distributed_with_depth_on_the_server(tmp_path):
    """models.depth_on_server over real sockets: the server process runs the mission's depth
    model (its simulator hook: the exported datasets), the agent processes ask it at keyframes."""
    from cgsim.mission.spec import mission_to_dict

    d = mission_to_dict(load_mission("tiny"), resolved=False)
    d["models"]["depth_on_server"] = True
    r = run_distributed(load_mission(d), tmp_path / "dist", progress=False, record=False, agent_timeout_s=240,
                        merge_timeout_s=120)
    m = json.loads((r.run_dir / "metrics.json").read_text())
    assert m["models"]["depth_on_server"] is True and not m["interrupted"]
    for n, a in m["agents"].items():
        assert a["depth_on_server"] is True and a["depth_replies"] == a["depth_calls"] > 0, (n, a)
        assert a["depth_timeouts"] == 0 and math.isfinite(a["ate_rmse_m"]) and a["uploaded"] is True, n
    assert "--depth-model" not in (r.run_dir / "server.log").read_text()  # it started (no usage error)
