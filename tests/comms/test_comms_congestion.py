"""Congestion control of the reliable transport (cgsim.comms.congestion, ReliableConfig.congestion_control).

Everything runs on simulation time over a SimulatedNetwork with a finite drop-tail queue, so the
numbers are known answers, not wall-clock timings: a 50 KB/s link (400 kbit/s) with 20 ms one way
and 5 ms jitter serialises one full datagram (1200 B) in 24 ms; its round trip without a queue is
about 2 x 20 ms + 24 ms + the ack's 1-2 ms + poll steps, ~66 ms.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from cgsim.comms import (
    SERVER_ID,
    ConfigError,
    KeyframeEncoding,
    LinkConfig,
    ManualClock,
    PacketCodec,
    ReliableConfig,
    ReliableEndpoint,
    SimulatedNetwork,
    Submap,
)
from cgsim.comms import scenario
from cgsim.comms.congestion import PROBE_BW, BbrLite
from cgsim.types import CameraIntrinsics

KEY = b"congestion-test-key-0123456789ab"
K = CameraIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
RATE = 50e3  # bytes/s of the bottleneck
SER = 1200 / RATE  # serialisation of one full datagram, s


def link(loss=0.0, **kw):
    return LinkConfig(loss=loss, latency_s=0.02, jitter_s=0.005, bandwidth_bps=8 * RATE, queue_bytes=128_000, **kw)


def blob_submap(size, seed):
    return scenario.blob_submap(size, seed, K)


def upload(cfg: LinkConfig, cc: str, size: int = 1_000_000, seed: int = 0, enc_every: float = 0.25, max_s=600.0):
    """A submap upload with a one-datagram encoding (int8 976-d, as agents send) every
    ``enc_every`` s while it lasts (cgsim.comms.scenario). Returns the numbers, the agent and the network."""
    run = scenario.upload_with_encodings(cfg, cc, KEY, K, size, seed, seed + 1, enc_every, 0.002, max_s)
    st, latency, sent_at = run.status, run.latency, run.sent_at
    assert st.state == "done" and run.ok and len(latency) == run.encodings > 0
    lat = np.array(sorted(latency.values()))
    return {"upload_s": st.finished - st.started, "goodput": size / (st.finished - st.started),
            "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)), "max": float(lat.max()),
            "retx_bytes": run.agent.stats.bytes_retransmitted, "end": run.clock.now,
            "latency_by_send_time": {sent_at[i]: latency[i] for i in latency},
            "queue_drops": run.net.link(1, SERVER_ID).stats.dropped.get("queue_full", 0)}, run.agent, run.net


@pytest.fixture(scope="module")
def lossless():
    return upload(link(), "bbr"), upload(link(), "off")


def test_lossless_upload_finds_the_bottleneck_and_keeps_encodings_out_of_the_queue(lossless):
    (on, agent, net), (off, _, _) = lossless
    ctl = agent.congestion(SERVER_ID)
    assert ctl.state == PROBE_BW
    assert ctl.btl_bw == pytest.approx(RATE, rel=0.2)  # the bottleneck rate, within 20 %
    assert 0.060 <= ctl.min_rtt <= 0.080  # 2 x 20 ms + one serialisation + ack and poll steps
    # The link is kept busy: 1 MB of payload in 1.04 MB of datagrams, plus the encodings' 4 kB/s.
    assert on["goodput"] > 0.8 * RATE * 1158 / 1200
    # An encoding sent mid-upload waits behind at most a small standing queue (the delay guard
    # keeps it near min RTT / 2): below the bound of 2 x min RTT + one serialisation, every one
    # once STARTUP (which overshoots to fill the pipe, ~3 s here) is over.
    bound = 2 * ctl.min_rtt + SER
    assert on["p95"] < bound, (on["p95"], bound)
    assert max(v for t, v in on["latency_by_send_time"].items() if t > 3.0) < bound
    assert on["queue_drops"] == 0 and on["retx_bytes"] < 20_000  # a few spurious encoding timeouts at most
    # Without congestion control the window (256 datagrams = 6 s of this link) fills the 128 kB
    # queue: encodings wait seconds, the tail drops cost a full second copy of the upload.
    assert off["p50"] > 10 * on["p50"] and off["p50"] > 1.5
    assert off["queue_drops"] > 500 and off["retx_bytes"] > 1_000_000


def test_random_loss_is_not_read_as_congestion():
    # 30 % i.i.d. loss each way: a loss-based controller would halve its window every few
    # datagrams. The rate estimate must stay at the bottleneck and the link stay busy.
    on, agent, net = upload(link(0.3), "bbr")
    ctl = agent.congestion(SERVER_ID)
    assert ctl.btl_bw == pytest.approx(RATE, rel=0.2)
    assert 0.2 <= ctl.loss_rate <= 0.4  # RACK's verdicts: what the link lost, not congestion
    # what the link can carry: its rate x (1 - loss) x payload share; the encodings take ~10 %
    assert on["goodput"] > 0.6 * RATE * 0.7 * 1158 / 1200, on
    assert on["queue_drops"] == 0
    assert on["p50"] < 3 * ctl.min_rtt + SER  # half the encodings need no retransmission at all
    off, _, _ = upload(link(0.3), "off")
    assert off["p50"] > 5 * on["p50"] and off["goodput"] < on["goodput"]


def test_half_the_datagrams_lost_each_way_still_completes_byte_exact():
    on, agent, net = upload(link(0.5), "bbr", size=300_000, seed=2)  # upload() checks the bytes
    ctl = agent.congestion(SERVER_ID)
    assert ctl.btl_bw == pytest.approx(RATE, rel=0.35)
    assert ctl.ack_clock_fragments >= 8  # acks of most fragments are lost: a window that allows for it
    assert on["goodput"] > 0.3 * RATE * 0.5


def test_same_seed_same_run():
    def once():
        r, agent, net = upload(link(0.3), "bbr", size=200_000, seed=4)
        snap = agent.congestion(SERVER_ID).snapshot()
        return r, snap, agent.stats.datagrams_sent, net.link(1, SERVER_ID).stats.as_dict()
    assert once() == once()


def _golden_run(rcfg, **link_kw):
    """The scenario whose results were recorded with the transport *before* congestion control."""
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=4, default=LinkConfig(latency_s=0.02, jitter_s=0.004, bandwidth_bps=400e3,
                                                             **link_kw))
    a = ReliableEndpoint(1, net.endpoint(1), KEY, clock, config=rcfg)
    s = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), KEY, clock, config=rcfg)
    _, m = blob_submap(300_000, 1)
    a.send(m, SERVER_ID)
    rng = np.random.default_rng(2)
    h = hashlib.sha256()
    got, i = [], 0
    while (a.pending_transfers or i < 10) and clock.now < 120:
        if i < 10 and clock.now >= 0.5 * i:
            a.send(KeyframeEncoding(1, i, clock.now, rng.normal(size=976), "int8"), SERVER_ID)
            i += 1
        clock.advance(0.005)
        a.poll()
        got += s.poll()
        h.update(repr((round(clock.now, 6), a.stats.datagrams_sent, s.stats.datagrams_sent)).encode())
    return (round(clock.now, 6), a.stats.datagrams_sent, a.stats.retransmissions, len(got),
            dict(net.link(1, SERVER_ID).stats.dropped), h.hexdigest()[:16])


def test_off_switch_restores_the_behaviour_before_congestion_control():
    off = ReliableConfig(congestion_control="off")
    # Recorded with the code before congestion control (same seeds): every datagram at the same time.
    assert _golden_run(off, loss=0.3) == (20.58, 399, 129, 11, {"loss": 121}, "158fb3e586f24855")
    assert _golden_run(off, queue_packets=50) == (13.52, 795, 525, 11, {"queue_full": 525}, "14d78b7e7025c6e4")
    # and with it on, the tail-drop case no longer drops (and finishes sooner)
    on = _golden_run(ReliableConfig(), queue_packets=50)
    assert on[4] == {} and on[0] < 13.52 and on[2] < 20


class _Recorder:
    def __init__(self, inner, clock):
        self.inner, self.clock, self.sent = inner, clock, []
        self.stats = inner.stats
        self._codec = PacketCodec(KEY)

    def send(self, datagram, dst):
        self.sent.append((self.clock(), self._codec.open(datagram).header))
        self.inner.send(datagram, dst)

    def __getattr__(self, name):
        return getattr(self.__dict__["inner"], name)


def test_small_messages_take_the_priority_lane():
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=0, default=link())
    rec = _Recorder(net.endpoint(1), clock)
    agent = ReliableEndpoint(1, rec, KEY, clock)
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), KEY, clock)
    _, msg = blob_submap(500_000, 0)
    agent.send(msg, SERVER_ID)
    for _ in range(1500):  # 3 s: past STARTUP, the bulk lane is paced and window-limited
        clock.advance(0.002)
        agent.poll()
        server.poll()
    ctl = agent.congestion(SERVER_ID)
    while ctl.can_send(clock.now, 1200):  # a moment when the bulk lane must wait (pacing or window)
        clock.advance(0.002)
        agent.poll()
        server.poll()
    n = len(rec.sent)
    for i in range(3):  # 1 and 2 datagrams (int8 and float16 encodings): sent at once, not queued
        agent.send(KeyframeEncoding(1, i, 0.0, np.ones(976 if i < 2 else 1024), "int8" if i < 2 else "float16"),
                   SERVER_ID)
    new = [h for _, h in rec.sent[n:]]
    assert [h.msg_type for h in new] == [KeyframeEncoding.TYPE_ID] * 4  # in the send() calls themselves
    assert not ctl.can_send(clock.now, 1200)  # and the bulk lane still waits
    bulk = [t for t, h in rec.sent if h.msg_type == Submap.TYPE_ID]
    gaps = np.diff(bulk[-20:])
    assert gaps.min() >= 0.01  # the bulk lane, meanwhile, is paced (one datagram per ~24 ms)


def test_drop_tail_queue_in_bytes():
    clock = ManualClock()
    cfg = LinkConfig(bandwidth_bps=8e3 * 100, queue_bytes=5_000)  # 100 kB/s, 5 kB buffer
    net = SimulatedNetwork(clock, seed=0, default=cfg)
    a, b = net.endpoint(1), net.endpoint(0)
    for _ in range(10):
        a.send(bytes(1000), 0)  # a burst of 10 kB into 5 kB of buffer
    lk = net.link(1, 0)
    assert lk.stats.dropped["queue_full"] == 5 and lk.queued(clock.now) == (5, 5000)
    clock.advance(0.0105)  # one 1000-B packet per 10 ms has left
    assert lk.queued(clock.now) == (4, 4000)
    a.send(bytes(1000), 0)
    assert lk.stats.dropped["queue_full"] == 5
    assert LinkConfig().queue_bytes is None  # default: only queue_packets, as before
    with pytest.raises(ConfigError, match="queue_bytes"):
        LinkConfig(queue_bytes=0)


def test_congestion_config_validation():
    with pytest.raises(ConfigError, match="congestion_control"):
        ReliableConfig(congestion_control="reno")
    with pytest.raises(ConfigError, match="cc_min_cwnd_fragments"):
        ReliableConfig(cc_min_cwnd_fragments=20)
    with pytest.raises(ConfigError, match="cc_probe_gain"):
        ReliableConfig(cc_probe_gain=0.9)
    e = ReliableEndpoint(1, SimulatedNetwork(ManualClock()).endpoint(1), KEY, ManualClock(),
                         config=ReliableConfig(congestion_control="off"))
    assert e.congestion(SERVER_ID) is None


def test_controller_arithmetic():
    c = BbrLite(1200)
    assert c.cwnd == 10 * 1200 and math.isinf(c.pacing_rate)  # before any sample: IW10, unpaced
    c.ack_gap = 4.0  # one useful ack per 4 fragments (50 % loss each way)
    assert c.ack_clock_fragments == 17  # (3/4)^17 < 1 % < (3/4)^16
    c.ack_gap = 1.0
    assert c.ack_clock_fragments == 1
    c.max_delivery_rate, c.min_rtt, c.state = 50e3, 0.066, PROBE_BW
    assert c.bdp == pytest.approx(3300)
    assert c.cwnd == pytest.approx(max(4 * 1200, 2 * 3300, 3300 + 1200))
    # the priority lane's debt on the pacer is capped at the slack (never starves bulk for long)
    for _ in range(50):
        c.charge(10.0, 1038)
    assert c.next_send_time <= 10.0 + max(c.pacing_slack_s, 2 * 1200 / c.pacing_rate) + 1e-9
