"""ReliableEndpoint over SimulatedNetwork: lossy transfers, resume, forgery and replay."""

import numpy as np
import pytest

from cgsim.comms import (
    BROADCAST_ID,
    SERVER_ID,
    Bye,
    Heartbeat,
    Init,
    KeyframeEncoding,
    LinkConfig,
    ManualClock,
    PacketCodec,
    ReliableConfig,
    ReliableEndpoint,
    SimulatedNetwork,
    Submap,
)
from cgsim.types import CameraIntrinsics

KEY = b"mission-key-0123456789abcdef"
K = CameraIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)


class Recorder:
    """Wraps a Channel and records the header of every datagram it sends."""

    def __init__(self, inner):
        self.inner, self.sent = inner, []
        self.stats = inner.stats
        self._codec = PacketCodec(KEY)

    def send(self, datagram, dst):
        self.sent.append((self._codec.open(datagram).header, datagram))
        self.inner.send(datagram, dst)

    def poll(self, now):
        return self.inner.poll(now)

    def register_peer(self, node_id, address):
        self.inner.register_peer(node_id, address)

    def data_indices(self, msg_type=Submap.TYPE_ID):
        return [h.fragment_index for h, _ in self.sent if h.msg_type == msg_type]


def submap(nbytes, seed=0):
    blob = np.random.default_rng(seed).bytes(nbytes)
    return Submap(1, 3, blob, (b"\xff\xd8\xff" + bytes(3000),), np.eye(4, dtype=np.float32)[None],
                  np.array([1.5]), K, np.ones((1, 256), np.float16))


def setup(config, seed=0, rconfig=None):
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=seed, default=config)
    rec = Recorder(net.endpoint(1))
    agent = ReliableEndpoint(1, rec, KEY, clock, config=rconfig)
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), KEY, clock, config=rconfig)
    return clock, net, rec, agent, server


def run_until(clock, endpoints, done, max_time, dt=0.005):
    got = []
    while clock.now < max_time:
        clock.advance(dt)
        for ep in endpoints:
            got += [(ep.node_id, r) for r in ep.poll()]
        if done(got):
            break
    return got


def test_5mb_over_50_percent_bursty_link_is_byte_exact():
    cfg = LinkConfig.gilbert_elliott(0.5, mean_burst=4.0, latency_s=0.02, jitter_s=0.005,
                                     bandwidth_bps=100e6, duplicate=0.01, corrupt=0.01)
    clock, net, rec, agent, server = setup(cfg, seed=3)
    msg = submap(5_000_000)
    mid = agent.send(msg, SERVER_ID)
    got = run_until(clock, [agent, server], lambda g: agent.pending_transfers == 0, max_time=120.0)
    received = [r for node, r in got if node == SERVER_ID]
    assert len(received) == 1
    back = received[0].message
    assert back.gaussians == msg.gaussians and back.keyframe_images == msg.keyframe_images
    assert received[0].src == 1 and received[0].message_id == mid
    status = agent.transfer_status(mid, SERVER_ID)
    assert status.state == "done" and status.fragments_acked == status.fragment_count
    # The link really was that bad, in both directions.
    for link in (net.link(1, SERVER_ID), net.link(SERVER_ID, 1)):
        lost = link.stats.dropped["burst_loss"] / link.stats.packets_sent
        assert lost == pytest.approx(0.5, abs=0.06)
    assert server.stats.rejected_integrity > 0  # corrupted datagrams were caught, not delivered
    assert agent.stats.retransmissions > status.fragment_count * 0.5


def test_reliable_transfer_is_deterministic():
    def once():
        clock, net, rec, agent, server = setup(LinkConfig(loss=0.3, latency_s=0.01, jitter_s=0.01), seed=9)
        agent.send(submap(300_000), SERVER_ID)
        run_until(clock, [agent, server], lambda g: agent.pending_transfers == 0, max_time=60.0)
        return clock.now, rec.data_indices(), net.link(1, SERVER_ID).stats.as_dict()
    assert once() == once()


def test_resume_after_reconnect_skips_held_fragments():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.01, bandwidth_bps=20e6))
    msg = submap(1_500_000)
    mid = agent.send(msg, SERVER_ID)
    while server.reassembler.held_indices(1, mid).size < 500:
        clock.advance(0.005)
        agent.poll()
        assert not server.poll()
    net.set_up(SERVER_ID, 1, False)  # the radio drops out; the agent process restarts
    for _ in range(100):  # let what was already on the wire land (a 256-fragment window)
        clock.advance(0.005)
        server.poll()
    held = set(server.reassembler.held_indices(1, mid).tolist())
    count = agent.transfer_status(mid, SERVER_ID).fragment_count
    assert 500 <= len(held) < count
    net.set_up(SERVER_ID, 1, True)
    rec2 = type(rec)(net.endpoint(1))
    agent2 = ReliableEndpoint(1, rec2, KEY, clock, initial_sequence=agent.next_sequence, initial_message_id=mid + 1)
    agent2.send(msg, SERVER_ID, message_id=mid, resume=True)
    got = run_until(clock, [agent2, server], lambda g: agent2.pending_transfers == 0, max_time=60.0)
    assert [r.message.gaussians == msg.gaussians for n, r in got if n == SERVER_ID] == [True]
    resent = rec2.data_indices()
    assert not held & set(resent)  # nothing the server held was sent again
    assert sorted(resent) == sorted(set(range(count)) - held)  # and each missing one exactly once
    assert agent2.stats.queries_sent == 1


def test_transfer_survives_outage_without_resending_acked_fragments():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.01, bandwidth_bps=20e6))
    msg = submap(1_000_000)
    mid = agent.send(msg, SERVER_ID)
    while agent.transfer_status(mid, SERVER_ID).fragments_acked < 300:
        clock.advance(0.005)
        agent.poll(), server.poll()
    acked_before = set(agent.acked_fragments(mid, SERVER_ID).tolist())
    first_pass = len(rec.sent)
    net.set_up(SERVER_ID, 1, False)
    for _ in range(400):  # two seconds of outage: timeouts fire and back off
        clock.advance(0.005)
        agent.poll(), server.poll()
    net.set_up(SERVER_ID, 1, True)
    run_until(clock, [agent, server], lambda g: agent.pending_transfers == 0, max_time=120.0)
    assert agent.transfer_status(mid, SERVER_ID).state == "done"
    later = [h.fragment_index for h, _ in rec.sent[first_pass:] if h.msg_type == Submap.TYPE_ID]
    assert later and not acked_before & set(later)  # nothing acknowledged before the outage went again


def test_forged_and_replayed_datagrams_are_rejected_and_counted():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.001))
    stranger = ReliableEndpoint(2, net.endpoint(2), b"not-the-mission-key-at-all!!", clock)
    stranger.send(Init("evil", K, True, "1"), SERVER_ID)
    agent.send(Init("agent-1", K, True, "0.1"), SERVER_ID)
    got = run_until(clock, [agent, server, stranger], lambda g: False, max_time=0.2)
    delivered = [r.message.agent_name for n, r in got if n == SERVER_ID]
    assert delivered == ["agent-1"]
    assert server.stats.rejected_auth >= 1
    # Replay the agent's captured Init datagram: authentic bytes, old sequence number.
    header, datagram = next((h, d) for h, d in rec.sent if h.msg_type == Init.TYPE_ID)
    net.endpoint(1).send(datagram, SERVER_ID)
    got = run_until(clock, [server], lambda g: False, max_time=0.4)
    assert got == [] and server.stats.rejected_replay >= 1


def test_garbage_never_kills_the_server():
    clock, net, rec, agent, server = setup(LinkConfig())
    rng = np.random.default_rng(0)
    raw = net.endpoint(5)
    for _ in range(2000):
        raw.send(rng.bytes(int(rng.integers(0, 1300))), SERVER_ID)
    agent.send(Heartbeat(1.0), SERVER_ID)
    got = run_until(clock, [agent, server], lambda g: False, max_time=0.05)
    assert [type(r.message) for n, r in got] == [Heartbeat]
    assert server.stats.rejected == 2000


def test_unreliable_multifragment_and_broadcast():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.001))
    agent2 = ReliableEndpoint(2, net.endpoint(2), KEY, clock)
    enc = KeyframeEncoding(1, 5, 2.0, np.random.default_rng(0).normal(size=4096))  # 8 kB: 8 datagrams
    agent.send(enc, SERVER_ID, reliable=False)
    server.send(Bye("end"), BROADCAST_ID, reliable=False)
    with pytest.raises(ValueError, match="unicast"):
        server.send(Bye("end"), BROADCAST_ID, reliable=True)
    got = run_until(clock, [agent, agent2, server], lambda g: False, max_time=0.05)
    kinds = sorted((n, type(r.message).__name__, r.broadcast) for n, r in got)
    assert kinds == [(1, "Bye", True), (2, "Bye", True), (SERVER_ID, "KeyframeEncoding", False)]
    assert server.stats.acks_sent == 0


def test_reliable_config_validation_names_field():
    from cgsim.comms import ConfigError
    with pytest.raises(ConfigError, match="window"):
        ReliableConfig(window=0)
    with pytest.raises(ConfigError, match="min_rto_s"):
        ReliableConfig(min_rto_s=5.0, max_rto_s=1.0)


def test_receiver_dropping_acked_fragments_never_yields_a_false_done():
    """The 50 % loss bug's mechanism in isolation: the receiver evicts a half-received message
    whose fragments it has acked. The sender must take those acks back, resend, and report
    done only once the receiver says the message is complete."""
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.01, bandwidth_bps=20e6))
    msg = submap(200_000)  # 173 fragments
    mid = agent.send(msg, SERVER_ID)
    got = []
    while agent.transfer_status(mid, SERVER_ID).fragments_acked < 100:
        clock.advance(0.001)
        agent.poll()
        got += server.poll()
    assert got == []
    assert server.reassembler.discard(1, mid)  # what eviction under the per-sender limit does
    seen_done_before_delivery = False
    while agent.pending_transfers and clock.now < 30.0:
        clock.advance(0.001)
        agent.poll()
        got += server.poll()
        st = agent.transfer_status(mid, SERVER_ID)
        seen_done_before_delivery |= st.state == "done" and not got
    assert not seen_done_before_delivery
    assert agent.transfer_status(mid, SERVER_ID).state == "done"
    assert [r.message.gaussians == msg.gaussians for r in got] == [True]
    assert agent.stats.fragments_reneged >= 100


def test_a_sender_keeps_few_multifragment_transfers_on_the_wire_per_peer():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.05), rconfig=ReliableConfig(max_multifragment_per_peer=3))
    rng = np.random.default_rng(0)
    mids = [agent.send(KeyframeEncoding(1, i, 0.0, rng.normal(size=1024)), SERVER_ID) for i in range(10)]
    clock.advance(0.001)
    agent.poll()
    started = {h.message_id for h, _ in rec.sent if h.msg_type == KeyframeEncoding.TYPE_ID}
    assert len(started) == 3  # the rest wait without a datagram
    got = run_until(clock, [agent, server], lambda g: agent.pending_transfers == 0, max_time=10.0)
    assert sorted(r.message.keyframe_id for n, r in got if n == SERVER_ID) == list(range(10))
    assert all(agent.transfer_status(m, SERVER_ID).state == "done" for m in mids)
    assert server.reassembler.stats.messages_evicted == 0


def test_a_refused_message_is_never_reported_complete_not_even_to_a_query():
    """message_filter: the receiver drops a complete message; its sender must not take it for
    delivered (the server refusing a conflicting submap relies on this)."""
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.01))
    seen = []
    server.message_filter = lambda r, payload: seen.append((r.src, len(payload))) or False
    msg = submap(20_000)
    mid = agent.send(msg, SERVER_ID)
    got = run_until(clock, [agent, server], lambda g: False, max_time=3.0)
    assert seen == [(1, len(msg.encode()))] and not [r for n, r in got if n == SERVER_ID]
    assert server.stats.refused_messages == 1
    assert agent.transfer_status(mid, SERVER_ID).state != "done"
    agent.cancel(mid, SERVER_ID)
    mid2 = agent.send(msg, SERVER_ID, message_id=mid, resume=True)  # asks what the server holds
    run_until(clock, [agent, server], lambda g: False, max_time=6.0)
    assert agent.transfer_status(mid2, SERVER_ID).state != "done"
    # other messages pass
    server.message_filter = lambda r, payload: True
    ok = agent.send(Bye("x"), SERVER_ID)
    got = run_until(clock, [agent, server], lambda g: agent.transfer_status(ok, SERVER_ID).state == "done",
                    max_time=9.0)
    assert [r.message for n, r in got if n == SERVER_ID] == [Bye("x")]


def test_a_sender_filter_sees_replays_and_a_refused_datagram_moves_nothing():
    clock, net, rec, agent, server = setup(LinkConfig(latency_s=0.01))
    calls = []
    verdict = {"ok": False}
    server.sender_filter = lambda s, addr, now, fresh: calls.append((s, addr, fresh)) or verdict["ok"]
    agent.send(Heartbeat(1.0), SERVER_ID)
    run_until(clock, [agent, server], lambda g: False, max_time=0.1)
    assert calls == [(1, 1, True)] and server.stats.rejected_sender == 1
    assert 1 not in server.last_heard  # refused before anything was learnt from it
    verdict["ok"] = True
    h, datagram = rec.sent[-1]
    net.endpoint(1).send(datagram, SERVER_ID)  # the same datagram again: the window never moved
    got = run_until(clock, [agent, server], lambda g: g, max_time=0.2)
    assert [r.message for n, r in got] == [Heartbeat(1.0)] and calls[-1][2] is True
    net.endpoint(1).send(datagram, SERVER_ID)  # now it is a replay, and the filter is told so
    run_until(clock, [agent, server], lambda g: False, max_time=0.3)
    assert calls[-1][2] is False and server.stats.rejected_replay == 1
