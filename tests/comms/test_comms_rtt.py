"""Per-peer RFC 6298 round-trip estimation in the ARQ (Karn's rule, clamped RTO)."""

import numpy as np
import pytest

from cgsim.comms import SERVER_ID, KeyframeEncoding, LinkConfig, ManualClock, ReliableConfig, ReliableEndpoint, \
    SimulatedNetwork
from cgsim.comms.reliable import RttEstimator

KEY = b"rtt-test-key-0123456789abcdef"


def _server_sends_to_two_agents(loss: float, n_messages: int = 60, config: ReliableConfig | None = None):
    """Agent 1 is 10 ms away (each way), agent 2 is 100 ms away; the server sends both reliable
    multi-fragment encodings and we read its per-peer estimates."""
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=1)
    for aid, lat in ((1, 0.010), (2, 0.100)):
        net.set_link(SERVER_ID, aid, LinkConfig(latency_s=lat, loss=loss))
        net.set_link(aid, SERVER_ID, LinkConfig(latency_s=lat, loss=loss))
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), KEY, clock, config=config)
    agents = [ReliableEndpoint(aid, net.endpoint(aid), KEY, clock) for aid in (1, 2)]
    rng = np.random.default_rng(0)
    for i in range(n_messages):
        for aid in (1, 2):
            server.send(KeyframeEncoding(0, i, 0.0, rng.normal(size=1024)), aid)  # 2 datagrams each
        for _ in range(20):  # 20 ms between messages
            clock.advance(0.001)
            for ep in (server, *agents):
                ep.poll()
    while server.pending_transfers and clock.now < 60.0:
        clock.advance(0.001)
        for ep in (server, *agents):
            ep.poll()
    assert server.pending_transfers == 0
    return server


def test_estimates_converge_per_peer_on_links_of_known_latency():
    server = _server_sends_to_two_agents(loss=0.0)
    near, far = server.rtt_estimate(1), server.rtt_estimate(2)
    # RTT = 2 x one-way latency, plus up to one 1 ms poll step at each end
    assert near.srtt == pytest.approx(0.021, abs=0.0011) and near.min_rtt >= 0.020 - 1e-9
    assert far.srtt == pytest.approx(0.201, abs=0.0011) and far.min_rtt >= 0.200 - 1e-9
    assert near.samples > 30 and far.samples > 30
    # a steady path: RTTVAR decays, RTO approaches SRTT (well below the other peer's)
    assert near.rto < 0.03 and 0.2 <= far.rto < 0.21
    assert server.rto == far.rto


def test_karn_rule_keeps_the_estimate_right_under_loss():
    server = _server_sends_to_two_agents(loss=0.2, n_messages=40)
    assert server.stats.retransmissions > 0
    near, far = server.rtt_estimate(1), server.rtt_estimate(2)
    # Retransmitted fragments give no samples: an ack of the first copy would otherwise read
    # as a tiny RTT, an ack of the second as a huge one.
    assert near.min_rtt >= 0.020 - 1e-9 and far.min_rtt >= 0.200 - 1e-9
    assert near.srtt == pytest.approx(0.020, abs=0.003)
    assert far.srtt == pytest.approx(0.200, abs=0.003)


def test_rto_is_clamped():
    cfg = ReliableConfig(min_rto_s=0.05, max_rto_s=0.15)
    server = _server_sends_to_two_agents(loss=0.0, n_messages=20, config=cfg)
    assert server.rtt_estimate(1).rto == pytest.approx(0.05)
    assert server.rtt_estimate(2).rto == pytest.approx(0.15)
    e = RttEstimator(0.3, 0.02, 4.0)
    assert e.rto == 0.3 and e.srtt is None  # before any sample: the initial RTO
    e.sample(0.1)
    assert (e.srtt, e.rttvar, e.rto) == pytest.approx((0.1, 0.05, 0.3))  # RFC 6298 (2.2)
    e.sample(0.2)
    assert (e.srtt, e.rttvar) == pytest.approx((0.1125, 0.0625))  # (2.3): RTTVAR first, then SRTT
    assert e.rto == pytest.approx(0.1125 + 4 * 0.0625)


class _DropFirst:
    """A channel that loses the first ``n`` datagrams it is asked to send."""

    def __init__(self, inner, n: int):
        self.inner, self.left = inner, n

    def send(self, data, dst):
        if self.left > 0:
            self.left -= 1
            return
        self.inner.send(data, dst)

    def __getattr__(self, name):
        return getattr(self.__dict__["inner"], name)


def test_a_lost_first_window_gives_no_sample_from_the_retransmission():
    # Before any valid sample min_rtt is infinite; the retransmitted fragments' acks must not be
    # read as a (timeout-inflated) round trip just because they came "sooner than min_rtt".
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=1)
    net.set_link(SERVER_ID, 1, LinkConfig(latency_s=0.010))
    net.set_link(1, SERVER_ID, LinkConfig(latency_s=0.010))
    srv = ReliableEndpoint(SERVER_ID, _DropFirst(net.endpoint(SERVER_ID), 2), KEY, clock)
    ag = ReliableEndpoint(1, net.endpoint(1), KEY, clock)
    srv.send(KeyframeEncoding(0, 0, 0.0, np.ones(1024)), 1)  # both of its 2 datagrams are lost
    while srv.pending_transfers and clock.now < 5.0:
        clock.advance(0.001)
        srv.poll()
        ag.poll()
    assert srv.pending_transfers == 0  # delivered by retransmission
    e = srv.rtt_estimate(1)
    assert e.samples == 0 or e.srtt < 0.05, (e.samples, e.srtt)  # no 0.3 s "sample" from the timeout
