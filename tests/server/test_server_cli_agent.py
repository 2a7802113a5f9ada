"""End to end through the CLI: `cgsim dataset` -> `cgsim server` process -> `cgsim agent` process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def _cgsim(*args):
    return [sys.executable, "-m", "cgsim.cli.main", *args]



def _readline(proc, timeout_s: float) -> str:
    """The process's first stdout line, or a clear failure (not a hang) if it stalls."""
    import threading

    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    if not box:
        proc.kill()
        raise AssertionError(f"no line from the server within {timeout_s} s")
    return box[0]

def test_cgsim_agent_uploads_its_submap_to_a_cgsim_server(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    env.setdefault("MUJOCO_GL", "egl")
    ds = tmp_path / "ds"
    r = subprocess.run(_cgsim("dataset", "--scene", "apartment", "--agents", "1", "--profile", "square",
                              "--seconds", "1.2", "--width", "64", "--height", "48", "--fps", "5",
                              "--out", str(ds)), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (ds / "agent_0" / "rgb.txt").is_file()
    key = tmp_path / "mission.key"
    key.write_text("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n")
    cfg = tmp_path / "slam.yaml"
    cfg.write_text("mapping: {iterations_per_keyframe: 4}\ntracking: {gn_iterations: 4}\n")
    state = tmp_path / "state"
    truth = tmp_path / "truth"  # the depth service's simulator hook: ROOT/<agent name>/ is its dataset
    truth.mkdir()
    (truth / "agent_1").symlink_to(ds / "agent_0")
    srv = subprocess.Popen(_cgsim("server", "--port", "0", "--key-file", str(key), "--state-dir", str(state),
                                  "--merge", "globalmap", "--log-level", "WARNING",
                                  "--depth-model", "oracle", "--depth-ground-truth", str(truth)),
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = _readline(srv, timeout_s=120)
        assert "listening on" in line, (line, srv.stderr.read() if srv.poll() is not None else "")
        addr = line.strip().rsplit(" ", 1)[-1]
        out = tmp_path / "agent"
        a = subprocess.run(_cgsim("agent", "--connect", addr, "--key-file", str(key), "--dataset", str(ds / "agent_0"),
                                  "--agent-id", "0", "--out", str(out), "--config", str(cfg), "--upload-timeout", "60"),
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert a.returncode == 0, (a.stdout[-2000:], a.stderr[-2000:])
        summary = json.loads((out / "collab.json").read_text())
        assert summary["uploaded"] is True and summary["frames"] == 7 and summary["keyframes"] >= 1  # 1.2 s at 5 fps
        assert (out / "map.ply").is_file()
        assert "depth_replies" not in summary  # its own depth model
        # a second agent asks the server for its keyframe depth (the paper's arrangement)
        out1 = tmp_path / "agent1"
        a = subprocess.run(_cgsim("agent", "--connect", addr, "--key-file", str(key), "--dataset", str(ds / "agent_0"),
                                  "--agent-id", "1", "--out", str(out1), "--config", str(cfg), "--upload-timeout", "60",
                                  "--depth-on-server", "--depth-timeout", "20"),
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert a.returncode == 0, (a.stdout[-2000:], a.stderr[-2000:])
        s1 = json.loads((out1 / "collab.json").read_text())
        assert s1["uploaded"] is True and s1["depth_replies"] == s1["keyframes"] >= 1 and s1["depth_timeouts"] == 0
        assert srv.poll() is None  # the server kept running
    finally:
        srv.send_signal(signal.SIGTERM)
        try:
            rc = srv.wait(timeout=60)
        except subprocess.TimeoutExpired:  # never leave a server behind
            srv.kill()
            srv.wait()
            raise
    assert rc == 0, srv.stderr.read()[-3000:]
    stored = state / "submaps" / "agent00_submap000000.cgsm"
    assert stored.is_file() and stored.stat().st_size == summary["submap_bytes"]
    reg = json.loads((state / "registry.json").read_text())
    assert reg["registry"]["agents"]["0"]["name"] == "agent_0"
    # the global map stage writes a mission run folder's layout to STATE_DIR/merged (not global/global/)
    merged = json.loads((state / "merged" / "summary.json").read_text())
    assert merged["merged"][0] == "agent_0" and (state / "merged" / "global_map.ply").is_file()
    assert (state / "merged" / merged["agent_files"]["agent_0"]).is_file()
