"""The server as a process on real UDP sockets (127.0.0.1): two agents, a submap, SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cgsim.comms import SERVER_ID, UdpEndpoint

from agents.collab_client import CollabClient, make_agent_endpoint
from cgsim.cli.server_cmd import KeyFileError, load_key_file
from test_server_fixtures import K_OTHER, K_SMALL, KEY, tiny_submap, unit

ROOT = Path(__file__).resolve().parents[2]


def _start_server(tmp_path: Path):
    key_file = tmp_path / "mission.key"
    key_file.write_text(KEY.hex() + "\n")
    state = tmp_path / "state"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "server.service", "--port", "0", "--key-file", str(key_file),
                             "--state-dir", str(state), "--merge", "none", "--log-level", "INFO"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # blocks until the server is up (or has died)
    if "listening on" not in line:
        proc.kill()
        raise AssertionError(f"server did not start: {line!r} {proc.stderr.read()}")
    host, port = line.strip().rsplit(" ", 1)[1].rsplit(":", 1)
    return proc, (host, int(port)), state


def test_server_process_over_udp_exchanges_encodings_collects_a_submap_and_exits_0_on_sigterm(tmp_path):
    proc, addr, state = _start_server(tmp_path)
    socks = []
    try:
        rng = np.random.default_rng(0)
        clients = {}
        for aid, K in ((1, K_SMALL), (2, K_OTHER)):
            udp = UdpEndpoint(peers={SERVER_ID: addr})
            socks.append(udp)
            ep = make_agent_endpoint(aid, udp, KEY, time.monotonic)
            clients[aid] = CollabClient(aid, ep, heartbeat_interval_s=0.2)
            clients[aid].start(f"agent_{aid}", K)
        for aid, c in clients.items():
            for j in range(2):
                c.send_encoding(10 * aid + j, float(j), unit(rng))
        got = {1: set(), 2: set()}
        m = tiny_submap(1, 0, seed=3, image_noise=True)
        uploaded = False
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            for aid, c in clients.items():
                got[aid] |= {(e.agent_id, e.keyframe_id) for e in c.step()}
            if not uploaded and clients[1].registered:
                clients[1].upload_submap(m)
                uploaded = True
            if got[1] == {(2, 20), (2, 21)} and got[2] == {(1, 10), (1, 11)} and uploaded \
                    and clients[1].upload_done(0):
                break
            time.sleep(0.002)
        assert got[1] == {(2, 20), (2, 21)} and got[2] == {(1, 10), (1, 11)}
        assert clients[1].upload_done(0)
        assert proc.poll() is None  # still running
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        err = proc.stderr.read()
        for s in socks:
            s.close()
    assert rc == 0, err
    assert (state / "submaps" / "agent01_submap000000.cgsm").read_bytes() == m.encode()
    reg = json.loads((state / "registry.json").read_text())
    assert set(reg["registry"]["agents"]) == {"1", "2"}
    assert reg["registry"]["agents"]["2"]["intrinsics"][:2] == [K_OTHER.width, K_OTHER.height]
    # all 4 encodings persisted: each holds at least its 128 int8 values and their f32 scale
    assert (state / "encodings.log").stat().st_size > 4 * (128 + 4)
    assert json.loads((state / "endpoint.json").read_text())["sequence_ceiling"] > 0


def test_key_file_formats_and_errors(tmp_path):
    hexf = tmp_path / "k.hex"
    hexf.write_text("00112233445566778899aabbccddeeff\n")
    assert load_key_file(hexf) == bytes.fromhex("00112233445566778899aabbccddeeff")
    raw = tmp_path / "k.bin"
    raw.write_bytes(bytes(range(200, 232)))
    assert load_key_file(raw) == bytes(range(200, 232))
    short = tmp_path / "short"
    short.write_text("abcd")
    with pytest.raises(KeyFileError, match="2 hex-encoded bytes; the mission key needs at least 16"):
        load_key_file(short)
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key_file(tmp_path / "missing")
    odd = tmp_path / "odd"
    odd.write_text("0" * 33)
    with pytest.raises(KeyFileError, match="even number"):
        load_key_file(odd)
    # hex with one typo would be a 65-byte raw key no peer shares: named instead
    typo = tmp_path / "typo"
    typo.write_text("0123456789abcdef" * 4 + "g\n")
    with pytest.raises(KeyFileError, match="character 65 is 'g'"):
        load_key_file(typo)
    phrase = tmp_path / "phrase"  # a printable raw key that does not look like hex stays a raw key
    phrase.write_text("correct horse battery staple, twice over")
    assert load_key_file(phrase) == phrase.read_bytes()


def test_service_main_reports_a_bad_key_file(tmp_path):
    bad = tmp_path / "bad.key"
    bad.write_bytes(b"short")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "server.service", "--port", "0", "--key-file", str(bad),
                        "--state-dir", str(tmp_path / "s")], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "key file" in r.stderr


def test_align_config_file_overrides_nested_fields_and_names_bad_ones(tmp_path):
    from server.service import load_align_config

    p = tmp_path / "align.json"
    p.write_text(json.dumps({"pose_iters": 30, "view_aligner": "geometric", "candidates": {"top_k": 7}}))
    cfg = load_align_config(p)
    assert cfg.pose_iters == 30 and cfg.candidates.top_k == 7 and cfg.candidates.max_verified == 12
    y = tmp_path / "align.yaml"
    y.write_text("render_iters: 2\ncandidates:\n  feature: orb\n")
    assert load_align_config(y).candidates.feature == "orb"
    p.write_text(json.dumps({"candidates": {"top_kk": 7}}))
    with pytest.raises(ValueError, match="unknown config field candidates.top_kk"):
        load_align_config(p)
