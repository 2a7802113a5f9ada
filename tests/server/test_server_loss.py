"""Regression: nothing is lost, and nothing is acked that the server did not store, at 50 % loss.

The failure this guards against (issue #5/#7, `cgsim ablate apartment-two-agents --what
packet-loss`): at 50 % loss an agent's Init ack came back late, so its queued encodings (two
datagrams each) were all sent at once *after* its submap upload had started. The server's
Reassembler keeps 16 partial messages per sender and evicted the least recently updated one,
the half-received submap. The sender had already seen those fragments acked and never sent
them again; it counted every fragment acked once and called the upload done, while the
server held a partial that could never complete. Now a transfer is done only when the
receiver reports it *complete*, acks it later takes back are re-sent, and a sender keeps at
most ReliableConfig.max_multifragment_per_peer multi-fragment transfers on the wire per peer.
"""

from __future__ import annotations

import numpy as np
import pytest

from cgsim.comms import SERVER_ID, LinkConfig, ReliableConfig
from test_server_fixtures import FAST, Mission, tiny_submap, unit

from cgsim.types import CameraIntrinsics

K_MID = CameraIntrinsics(96, 72, 90.0, 90.0, 47.5, 35.5)


def _stored(srv, aid, sid):
    return srv.store.get(aid, sid) if srv.store.has(aid, sid) else None


def _mission_like_run(link: LinkConfig, seed: int, state_dir, reliable: ReliableConfig | None = None):
    """Two agents as in a mission: Init, keyframe encodings and poses queued while the Init is
    still unacknowledged, the submap upload started at once, then everything is stepped."""
    rng = np.random.default_rng(seed)
    w = Mission(link, seed=seed, config=FAST, state_dir=state_dir)
    maps, poses_sent = {}, {}
    for aid in (1, 2):
        c = w.add_agent(aid, K_MID, reliable=reliable)
        for j in range(30):  # 1024-d float16: two datagrams per encoding
            c.send_encoding(1000 * aid + j, 0.1 * j, unit(rng, 1024), quantization="float16")
            T = np.eye(4)
            T[0, 3] = 0.01 * j
            c.send_pose(0, 1000 * aid + j, 0.1 * j, T)
        poses_sent[aid] = 30
        maps[aid] = tiny_submap(aid, 0, k=6, seed=aid, intr=K_MID, image_noise=True)
        c.upload_submap(maps[aid])
    violations = []

    def check() -> bool:
        for aid, c in w.clients.items():
            # the contract: an upload the client believes done is stored on the server
            if c.upload_done(0) and _stored(w.server, aid, 0) != maps[aid].encode():
                violations.append((aid, w.clock.now))
        return all(c.upload_done(0) for c in w.clients.values()) and len(w.server.cache) == 60
    w.run(300.0, dt=0.005, until=check)
    return w, maps, poses_sent, violations


@pytest.mark.parametrize("link", [
    LinkConfig(loss=0.5, latency_s=0.02, jitter_s=0.005, bandwidth_bps=10e6),
    LinkConfig.gilbert_elliott(0.5, mean_burst=4.0, latency_s=0.02, jitter_s=0.005, bandwidth_bps=10e6),
], ids=["iid50", "gilbert_elliott50"])
def test_every_submap_arrives_complete_and_nothing_is_acked_unstored(link, tmp_path):
    w, maps, poses_sent, violations = _mission_like_run(link, seed=5, state_dir=tmp_path)
    srv = w.server
    assert violations == []
    assert sorted(srv.submaps) == [(1, 0), (2, 0)]
    for aid, m in maps.items():
        assert _stored(srv, aid, 0) == m.encode()
        assert w.clients[aid].upload_done(0)
    assert len(srv.cache) == 60  # every encoding arrived (reliable)
    # Pose updates are unreliable by design (docs/protocol.md): what arrived is every one the
    # server's endpoint delivered (none dropped by the server, not even before Init), and the
    # rest is what the link lost; the submap carries every keyframe's final pose anyway.
    got = srv.stats.messages["PoseUpdate"]
    assert srv.stats.pose_updates == got == sum(srv.pose_updates_by_agent.values())
    for aid in (1, 2):
        assert w.clients[aid].poses_sent == poses_sent[aid]
        assert 0 < srv.pose_updates_by_agent[aid] <= poses_sent[aid]
    assert srv.guard.counters.get("unregistered_dropped", 0) == 0
    # The link really lost about half of everything, both ways.
    for a, b in ((1, SERVER_ID), (SERVER_ID, 1)):
        st = w.net.link(a, b).stats
        lost = sum(st.dropped.values()) / st.packets_sent
        assert lost == pytest.approx(0.5, abs=0.08)


def test_receiver_that_drops_acked_fragments_is_caught_by_the_sender(tmp_path):
    """With the per-peer cap lifted, the server does evict the half-received submap; the
    sender must notice (newest Ack lacks fragments it reported) and send them again."""
    link = LinkConfig(loss=0.5, latency_s=0.02, jitter_s=0.005, bandwidth_bps=10e6)
    w, maps, _, violations = _mission_like_run(link, seed=5, state_dir=tmp_path, reliable=ReliableConfig(max_multifragment_per_peer=4096))
    assert w.server.endpoint.reassembler.stats.messages_evicted > 0  # the old failure did happen
    assert violations == []
    for aid, m in maps.items():
        assert _stored(w.server, aid, 0) == m.encode()
    assert sum(c.endpoint.stats.fragments_reneged for c in w.clients.values()) > 0


def test_pose_updates_all_arrive_without_loss():
    w = Mission(LinkConfig(latency_s=0.01), seed=0)
    c = w.add_agent(1)
    for j in range(10):
        c.send_pose(0, j, 0.1 * j, np.eye(4))
    w.run(2.0)
    assert c.poses_sent == 10 and w.server.pose_updates_by_agent[1] == 10


def test_upload_behind_a_bandwidth_cap_does_not_collapse_into_retransmissions(tmp_path):
    """Found with the fix above: after the exploration phase the agent's RTO was tuned to small
    encodings (~60 ms); its submap's first window (256 datagrams) then waited ~250 ms in the
    10 Mbit/s link's queue, every fragment timed out, the whole window was resent, Karn's rule
    gave no samples, and `apartment-two-agents` at 30 % loss offered 9.6 MB for a 1.15 MB
    submap (3226 tail drops). Now a timeout resends at most 32, acks of spurious
    retransmissions give samples, and the RTO backoff is kept until a valid sample."""
    link = LinkConfig(loss=0.3, latency_s=0.02, jitter_s=0.005, bandwidth_bps=10e6)
    rng = np.random.default_rng(0)
    w = Mission(link, seed=0, config=FAST, state_dir=tmp_path)
    for aid in (0, 1):
        c = w.add_agent(aid, K_MID)
        for j in range(37):
            c.send_encoding(1000 * aid + j, 0.1 * j, unit(rng, 1024), quantization="float16")
    w.run(30.0, until=lambda: all(c.idle for c in w.clients.values()))
    maps = {aid: tiny_submap(aid, 0, k=24, seed=aid, intr=K_MID, image_noise=True) for aid in (0, 1)}
    for aid, c in w.clients.items():
        c.upload_submap(maps[aid])
    w.run(60.0, until=lambda: all(c.upload_done(0) for c in w.clients.values()))
    for aid, c in w.clients.items():
        assert c.upload_done(0) and _stored(w.server, aid, 0) == maps[aid].encode()
        n = c.upload_status(0).fragment_count
        assert n > 400
        # about 1 / (1 - 0.3) sends per fragment; the collapse sent 7-8
        assert c.endpoint.stats.fragments_sent < 1.9 * n, (c.endpoint.stats.fragments_sent, n)
        assert w.net.link(aid, SERVER_ID).stats.dropped.get("queue_full", 0) == 0
