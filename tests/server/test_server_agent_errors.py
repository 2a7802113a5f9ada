"""`cgsim agent` when it cannot work: nobody answers at --connect, or its --agent-id is taken.

CollabClient's no-reply notice on its own, then the command in-process (cgsim.cli.main.main)
on a three-frame dataset written here, so each run takes seconds: what is asserted is the one
line the user gets and the exit status.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest

from agents.collab_client import CollabClient, make_agent_endpoint
from cgsim.cli.main import main as cli
from cgsim.comms import SERVER_ID, ReliableEndpoint, UdpEndpoint
from server.runtime import CollabServer, make_endpoint
from test_server_fixtures import FAST, KEY, K_SMALL


def test_no_reply_is_reported_once_for_a_wrong_key_and_for_no_server():
    udp = UdpEndpoint()
    srv = CollabServer(FAST, make_endpoint(udp, KEY, time.monotonic))
    silent = UdpEndpoint()  # bound, never read: nobody answers there
    socks, clients = [udp, silent], []
    told = {"wrong key": [], "no server": []}
    try:
        for what, addr, key in (("wrong key", udp.address, b"another-mission-key-0123456789"),
                                ("no server", silent.address, KEY)):
            sock = UdpEndpoint(peers={SERVER_ID: addr})
            socks.append(sock)
            c = CollabClient(1, ReliableEndpoint(1, sock, key, time.monotonic), connect_timeout_s=0.3,
                             on_no_reply=told[what].append)
            c.start("agent_1", K_SMALL)
            clients.append(c)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            srv.step()
            for c in clients:
                c.step()
            time.sleep(0.002)
        assert [len(v) for v in told.values()] == [1, 1]  # once each, not once per step
        assert all(v[0] >= 0.3 for v in told.values())
        assert not any(c.server_heard or c.registered for c in clients)
        assert srv.counters()["guard"]["rejected_auth"] > 0  # what the wrong key looks like there
        assert len(srv.registry) == 0
    finally:
        srv.close()
        for sock in socks:
            sock.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A dataset of three identical frames (a textured plane 2 m away) and the mission key file."""
    from cgsim.datasets import DatasetWriter
    from cgsim.types import CameraIntrinsics, ImuNoise, ImuSamples

    root = tmp_path_factory.mktemp("agent_errors")
    intr = CameraIntrinsics.from_fov(64, 48, 60.0)
    tex = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    with DatasetWriter(root / "agent_0", intr, np.eye(4), ImuNoise.zero(), extra_calib={"fps": 10.0}) as w:
        ts = np.arange(-0.5, 0.3, 0.005)
        w.add_imu(ImuSamples(ts, np.tile([0.0, -9.81, 0.0], (len(ts), 1)), np.zeros((len(ts), 3))))
        for i in range(3):
            w.add_frame(0.1 * i, tex, np.full((48, 64), 2.0, np.float32), np.eye(4))
    key = root / "mission.key"
    key.write_text(KEY.hex() + "\n")
    return root / "agent_0", key


def _agent(ds, key, addr, out, *extra):
    return ["agent", "--connect", addr, "--key-file", str(key), "--dataset", str(ds), "--out", str(out),
            "--depth-model", "oracle", "--max-frames", "3", *extra]


@pytest.mark.slow
def test_an_agent_with_no_server_says_so_and_exits_1(tiny, tmp_path, capsys):
    ds, key = tiny
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    rc = cli(_agent(ds, key, f"127.0.0.1:{port}", tmp_path / "a", "--connect-timeout", "0.5", "--upload-timeout", "1",
                    "--quiet"))
    cap = capsys.readouterr()
    assert rc == 1
    lines = cap.err.strip().splitlines()
    warn = [ln for ln in lines if ln.startswith("cgsim agent: warning:")]
    assert len(warn) == 1 and f"127.0.0.1:{port}" in warn[0] and "rejected_auth" in warn[0] \
        and "--key-file" in warn[0], cap.err
    assert lines[-1].startswith(f"cgsim agent: error: the server at 127.0.0.1:{port} never answered"), cap.err
    assert "frame " not in cap.out  # --quiet: no progress line; the summary is still printed
    assert '"uploaded": false' in cap.out


@pytest.mark.slow
def test_an_agent_whose_id_is_taken_by_a_live_agent_exits_1_naming_it(tiny, tmp_path, capsys):
    ds, key = tiny
    udp = UdpEndpoint()
    srv = CollabServer(FAST, make_endpoint(udp, KEY, time.monotonic))
    mine = UdpEndpoint(peers={SERVER_ID: udp.address})
    incumbent = CollabClient(1, make_agent_endpoint(1, mine, KEY, time.monotonic), heartbeat_interval_s=0.2)
    incumbent.start("agent_1", K_SMALL)
    ihost, iport = mine.address
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            srv.step()
            incumbent.step()
            time.sleep(0.002)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 10
        while not incumbent.registered and time.monotonic() < deadline:
            time.sleep(0.01)
        assert incumbent.registered
        host, port = udp.address
        rc = cli(_agent(ds, key, f"{host}:{port}", tmp_path / "b", "--agent-id", "1", "--quiet"))
    finally:
        stop.set()
        t.join(10)
        srv.close()
        udp.close()
        mine.close()
    cap = capsys.readouterr()
    assert rc == 1
    errors = [ln for ln in cap.err.splitlines() if "error" in ln]
    assert errors == [f"cgsim agent: error: agent id 1 is already in use by another live agent at {ihost}:{iport}; "
                      "pass --agent-id N, an id no other agent of the mission uses (0..31)"], cap.err
    assert srv.counters()["guard"]["agent_id_clash"] == 1
    # the run's own results are kept, and say the upload was refused, not done
    collab = json.loads((tmp_path / "b" / "collab.json").read_text())
    assert collab["uploaded"] is False and collab["refused"].startswith("id-in-use")
    assert (tmp_path / "b" / "trajectory.txt").is_file()
