"""CollabServer over SimulatedNetwork: registry, broadcast, lossy submap collection, resume, restart."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cgsim.comms import SERVER_ID, LinkConfig, ReliableConfig, Submap

from agents.collab_client import CollabClient, make_agent_endpoint
from server.runtime import CollabServer, ServerConfig, make_endpoint, to_server_submap
from test_server_fixtures import FAST, K_OTHER, K_SMALL, KEY, Mission, tiny_submap, unit

from cgsim.types import CameraIntrinsics

K_BIG = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)


class FakeMerge:
    def __init__(self):
        self.submaps = []

    def __call__(self, s):
        self.submaps.append(s)


def _send_encodings(w: Mission, rng, per_agent=2, d=128):
    sent = {}
    for aid, c in w.clients.items():
        for j in range(per_agent):
            v = unit(rng, d)
            c.send_encoding(100 * aid + j, 0.1 * j, v)
            sent[(aid, 100 * aid + j)] = v
    return sent


def test_encodings_are_cached_and_broadcast_to_all_other_agents_and_late_joiners():
    rng = np.random.default_rng(0)
    w = Mission()
    for aid in (1, 2, 3):
        w.add_agent(aid)
    w.run(0.5)
    sent = _send_encodings(w, rng)
    w.run(2.0)
    assert len(w.server.cache) == 6
    for aid in (1, 2, 3):
        got = {(int(e.agent_id), int(e.keyframe_id)) for e in w.received[aid]}
        assert got == {k for k in sent if k[0] != aid}, aid
        for e in w.received[aid]:  # float16 on the wire: direction kept to ~1e-3
            assert float(e.descriptor @ sent[(e.agent_id, e.keyframe_id)]) > 0.999
    late = w.add_agent(7, K_OTHER)
    w.run(2.0)
    assert {(e.agent_id, e.keyframe_id) for e in w.received[7]} == set(sent)
    assert late.registered and w.server.registry.get(7).intrinsics == K_OTHER
    # every delivery acked, none pending
    assert all(not st.inflight and not st.retry for st in w.server.cache.delivery.values())


def test_duplicate_encodings_are_not_rebroadcast():
    rng = np.random.default_rng(1)
    w = Mission()
    a, b = w.add_agent(1), w.add_agent(2)
    w.run(0.5)
    v = unit(rng)
    a.send_encoding(5, 1.0, v)
    a.send_encoding(5, 1.0, v)
    w.run(1.0)
    assert len(w.server.cache) == 1 and w.server.stats.encodings_duplicate == 1
    assert len(w.received[2]) == 1


def test_submaps_arrive_byte_exact_at_50_percent_loss(tmp_path):
    merge = FakeMerge()
    w = Mission(LinkConfig(loss=0.5, latency_s=0.01, jitter_s=0.005), seed=3, state_dir=tmp_path,
                merge_stage=merge)
    maps = {}
    for aid in (1, 2, 3):
        c = w.add_agent(aid, K_SMALL)
        maps[aid] = tiny_submap(aid, 0, k=3, seed=aid, image_noise=True)  # ~25 fragments each
    w.run(1.0)
    for aid, c in w.clients.items():
        c.upload_submap(maps[aid])
    w.run(60.0, until=lambda: len(w.server.submaps) == 3)
    assert sorted(w.server.submaps) == [(1, 0), (2, 0), (3, 0)]
    for aid, m in maps.items():
        assert w.server.store.get(aid, 0) == m.encode()
    assert sorted(s.agent for s in merge.submaps) == ["agent_1", "agent_2", "agent_3"]
    s = merge.submaps[0]
    assert s.images.shape == (3, 48, 64, 3) and s.T_submap_cam.shape == (3, 4, 4)
    assert np.allclose(np.linalg.norm(s.encodings, axis=1), 1.0, atol=1e-3)
    # loss drops packets but forges nothing: no datagram fails authentication
    assert w.server.endpoint.stats.rejected_auth == 0
    # the completing Ack can need several probes at 50 % loss each way (each gets through 3 in 8)
    w.run(20.0, until=lambda: all(c.upload_done(0) for c in w.clients.values()))
    assert all(c.upload_done(0) for c in w.clients.values())


def test_conversion_uses_cached_keyframe_ids():
    w = Mission()
    a = w.add_agent(1)
    w.run(0.5)
    m = tiny_submap(1, 0, k=3, seed=5)
    for i, t in enumerate(m.keyframe_timestamps):
        a.send_encoding(40 + i, float(t), m.keyframe_encodings[i].astype(np.float32))
    w.run(1.0)
    s = to_server_submap(m, "agent_1", w.server.cache.keyframe_lookup(1))
    assert list(s.keyframe_ids) == [40, 41, 42]
    assert s.gaussians is not None and len(s.gaussians) == 100


def _held(server, sender, mid):
    st = server.endpoint.reassembler.status(sender, mid)
    return 0 if st is None else (st.fragment_count if st.complete else
                                 int(np.unpackbits(np.frombuffer(st.held_bitmap, np.uint8), bitorder="little").sum())
                                 + st.bitmap_base)


def test_resumed_upload_after_agent_restart_does_not_start_from_zero(tmp_path):
    link = LinkConfig(latency_s=0.01, bandwidth_bps=2e6)  # ~5 ms per datagram: the upload takes time
    w = Mission(link, seed=1)
    state = tmp_path / "agent1.json"
    small_window = ReliableConfig(window=16)  # so that little is in flight when the agent dies
    c = w.add_agent(1, K_BIG, state_path=state, reliable=small_window)
    w.run(0.3)
    m = tiny_submap(1, 4, k=2, seed=9, intr=K_BIG, image_noise=True)
    mid = c.upload_submap(m)
    n_frags = c.upload_status(4).fragment_count
    assert n_frags > 80
    w.run(0.25)
    # the agent process dies: a new endpoint and client from the same state file
    del w.clients[1]
    w.run(0.5)  # in-flight packets drain; the server keeps the partial upload
    held = _held(w.server, 1, mid)
    assert 0.2 * n_frags < held < 0.8 * n_frags
    c2 = w.add_agent(1, K_BIG, state_path=state, reliable=small_window)
    assert c2.endpoint.next_sequence > c.endpoint.next_sequence  # counters start above the old run
    mid2 = c2.upload_submap(m)
    assert mid2 == mid
    w.run(30.0, until=lambda: (1, 4) in w.server.submaps)
    assert w.server.store is None and w.server.submaps[(1, 4)] == len(m.encode())
    sent_after = c2.endpoint.stats.fragments_sent
    assert sent_after <= n_frags - held + 16, (sent_after, n_frags, held)
    assert w.server.registry.get(1).inits == 2


def test_restarted_server_loses_nothing(tmp_path):
    rng = np.random.default_rng(2)
    merge = FakeMerge()
    link = LinkConfig(latency_s=0.01, bandwidth_bps=4e6)
    w = Mission(link, seed=2, state_dir=tmp_path, merge_stage=merge)
    a = w.add_agent(1, K_SMALL)
    b = w.add_agent(2, K_OTHER, reliable=ReliableConfig(window=16))
    w.run(0.5)
    sent = _send_encodings(w, rng, per_agent=3)
    w.run(1.0)
    small = tiny_submap(1, 0, k=2, seed=1)
    a.upload_submap(small)
    w.run(2.0, until=lambda: (1, 0) in w.server.submaps)
    big = tiny_submap(2, 0, k=2, seed=2, intr=K_BIG, image_noise=True)
    mid = b.upload_submap(big)
    n_frags = b.upload_status(0).fragment_count
    w.run(0.12)
    held = _held(w.server, 2, mid)
    assert 0 < held < n_frags
    old_seq = w.server.endpoint.next_sequence
    w.server.close()  # what SIGTERM does: flush everything
    w.run(1.0, server=False)  # the server is down for a while; agents keep retrying

    w.merge_stage = merge2 = FakeMerge()
    srv = w.start_server()
    assert srv.endpoint.next_sequence > old_seq
    reg = srv.registry
    assert sorted(reg.agents) == [1, 2] and reg.get(2).intrinsics == K_OTHER and reg.get(1).name == "agent_1"
    assert len(srv.cache) == 6
    assert {(e.origin, e.message.keyframe_id) for e in srv.cache.entries} == set(sent)
    assert sorted(srv.submaps) == [(1, 0)] and [s.agent for s in merge2.submaps] == ["agent_1"]
    assert _held(srv, 2, mid) == held  # the partial upload was spooled and restored
    w.run(30.0, until=lambda: (2, 0) in srv.submaps)
    # The agent never resends what the old server acked, so completing at all needs the restored
    # fragments; and it sent each fragment about once.
    assert srv.store.get(2, 0) == big.encode()
    assert b.endpoint.stats.fragments_sent < n_frags + 48
    assert not list((tmp_path / "partials").iterdir())  # spool cleaned up on completion
    # agents accept the restarted server (no replay rejections), and a late joiner gets the backlog
    c3 = w.add_agent(3)
    w.run(3.0)
    assert {(e.agent_id, e.keyframe_id) for e in w.received[3]} == set(sent)
    assert a.endpoint.stats.rejected_replay == 0 and b.endpoint.stats.rejected_replay == 0
    srv.close()
    d = json.loads((tmp_path / "registry.json").read_text())
    assert set(d["registry"]["agents"]) == {"1", "2", "3"}


def test_vanished_agent_is_marked_silent_and_catches_up_when_back():
    rng = np.random.default_rng(4)
    cfg = ServerConfig(merge_in_background=False, liveness_timeout_s=2.0)
    w = Mission(config=cfg)
    a, b = w.add_agent(1), w.add_agent(2)
    w.run(0.5)
    w.net.set_up(SERVER_ID, 2, False)
    w.run(3.0)
    assert w.server.registry.get(2).state == "silent"
    for j in range(4):
        a.send_encoding(j, float(j), unit(rng))
    w.run(2.0)
    assert w.received[2] == [] and not w.server.cache.state(2).inflight
    w.net.set_up(SERVER_ID, 2, True)
    w.run(5.0)
    assert w.server.registry.get(2).state == "active" and w.server.registry.get(2).reconnects >= 1
    assert {e.keyframe_id for e in w.received[2]} == {0, 1, 2, 3}


def test_pose_updates_and_bye_are_recorded():
    w = Mission()
    a = w.add_agent(1)
    w.run(0.5)
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    a.send_pose(0, 7, 1.5, T)
    a.bye("done")
    w.run(1.0)
    assert w.server.poses[(1, 7)][2][:3] == pytest.approx((1, 2, 3))
    assert w.server.registry.get(1).state == "left"


def test_32_agents_node_ids_0_to_31_register_and_get_every_other_encoding():
    rng = np.random.default_rng(32)
    w = Mission(LinkConfig(latency_s=0.01, loss=0.02), seed=32)
    for aid in range(32):
        w.add_agent(aid, K_SMALL if aid % 2 else K_OTHER)
    w.run(1.0)
    assert sorted(w.server.registry.agents) == list(range(32))
    assert w.server.registry.get(0).name == "agent_0" and w.server.registry.get(31).intrinsics == K_SMALL
    for aid, c in w.clients.items():
        c.send_encoding(aid, 0.0, unit(rng, 64))
    w.run(6.0, until=lambda: all(len(w.received[a]) == 31 for a in range(32)))
    for aid in range(32):
        assert sorted(e.agent_id for e in w.received[aid]) == [a for a in range(32) if a != aid]
    assert w.server.endpoint.stats.rejected_malformed == 0
