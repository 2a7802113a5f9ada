"""UdpEndpoint on 127.0.0.1: a few messages and a ~2 MB reliable transfer, bounded in time."""

import time

import numpy as np
import pytest

from cgsim.comms import SERVER_ID, Heartbeat, Init, PacketCodec, PoseUpdate, ReliableEndpoint, Submap, UdpEndpoint
from cgsim.types import CameraIntrinsics

KEY = b"udp-test-mission-key-0123456789"
K = CameraIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)


@pytest.fixture
def pair():
    server_sock = UdpEndpoint()
    agent_sock = UdpEndpoint(peers={SERVER_ID: server_sock.address})  # the server learns the agent
    server = ReliableEndpoint(SERVER_ID, server_sock, KEY, time.monotonic)
    agent = ReliableEndpoint(1, agent_sock, KEY, time.monotonic)
    yield agent, server, agent_sock, server_sock
    server_sock.close()
    agent_sock.close()


def pump(endpoints, done, timeout_s):
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for ep in endpoints:
            got += [(ep.node_id, r) for r in ep.poll()]
        if done(got):
            break
        time.sleep(0.0005)
    return got


def test_loopback_round_trip(pair):
    agent, server, agent_sock, server_sock = pair
    assert server_sock.address[0] == "127.0.0.1"
    agent.send(Init("udp-agent", K, True, "0.1"), SERVER_ID)
    agent.send(PoseUpdate(0, 1, 0.5, (1, 2, 3, 1, 0, 0, 0)), SERVER_ID)
    got = pump([agent, server], lambda g: len(g) >= 2, timeout_s=5.0)
    assert sorted(type(r.message).__name__ for _, r in got) == ["Init", "PoseUpdate"]
    # The server learned the agent's address from its authenticated packet and can reply.
    assert server_sock.peers()[1] == agent_sock.address
    server.send(Heartbeat(42.0), 1)
    got = pump([agent, server], lambda g: len(g) >= 1, timeout_s=5.0)
    assert [(n, r.message) for n, r in got] == [(1, Heartbeat(42.0))]


def test_loopback_2mb_reliable_transfer(pair):
    agent, server, _, _ = pair
    blob = np.random.default_rng(0).bytes(2_000_000)
    msg = Submap(1, 0, blob, (), np.zeros((0, 4, 4), np.float32), np.zeros(0), K, np.zeros((0, 0), np.float16))
    mid = agent.send(msg, SERVER_ID)
    got = pump([agent, server], lambda g: agent.pending_transfers == 0, timeout_s=30.0)
    assert agent.transfer_status(mid, SERVER_ID).state == "done"
    assert [r.message.gaussians == blob for n, r in got if n == SERVER_ID] == [True]


def test_send_to_address_reaches_a_socket_the_node_is_not_registered_at(pair):
    agent, server, agent_sock, server_sock = pair
    with UdpEndpoint() as other:
        assert server.send_to_address(Heartbeat(7.0), 1, other.address)
        deadline = time.monotonic() + 5.0
        data = []
        while not data and time.monotonic() < deadline:
            data = other.poll(0.0)
            time.sleep(0.001)
    assert len(data) == 1 and data[0][0] == server_sock.address
    h = PacketCodec(KEY).open(data[0][1]).header
    assert (h.sender, h.dst, h.msg_type) == (SERVER_ID, 1, Heartbeat.TYPE_ID)
