"""A simulated lossy, bandwidth-limited network driven by simulation time and a seeded Generator.

Each directed link (src -> dst) applies, in the order a real path would:
  1. admission to the sender's transmit queue (tail drop when ``queue_packets`` are waiting,
     or, optionally, when the packet would make the waiting bytes exceed ``queue_bytes``),
  2. serialisation at ``bandwidth_bps`` (the packet leaves when the previous one has),
  3. loss on the wire: i.i.d. ``loss`` and a Gilbert-Elliott two-state burst channel,
  4. propagation ``latency_s`` + uniform jitter, plus occasional extra ``reorder_delay_s``,
  5. bit-flip corruption and duplication (both still delivered).
Delivery is ordered by arrival time, so jitter and reordering really reorder packets.

Every packet consumes exactly 8 uniforms from the link's own Generator whatever happens to it,
so a run is a pure function of (seed, configs, send schedule): changing one link's config does
not change the random stream of any other link.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Hashable

import numpy as np

from cgsim.comms.channel import Clock, LinkStats
from cgsim.comms.codec import BROADCAST_ID
from cgsim.comms.errors import ConfigError


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """Behaviour of one directed simulated link. Probabilities are per packet."""

    loss: float = 0.0
    """Independent drop probability."""
    burst_p: float = 0.0
    """Gilbert-Elliott: probability of going good -> bad at each packet."""
    burst_r: float = 1.0
    """Gilbert-Elliott: probability of going bad -> good at each packet (mean burst = 1/r)."""
    burst_loss: float = 1.0
    """Drop probability while in the bad state."""
    latency_s: float = 0.0
    """One-way propagation delay, seconds."""
    jitter_s: float = 0.0
    """Extra delay drawn uniformly from [0, jitter_s], seconds; reorders close packets."""
    bandwidth_bps: float = math.inf
    """Serialisation rate, bits per second (inf: no cap, no queue)."""
    queue_packets: int = 1000
    """Packets that may wait for the transmitter; more are tail-dropped."""
    queue_bytes: int | None = None
    """Bytes that may wait for the transmitter (the packet being serialised included), as a real
    router's or radio's buffer; a packet that would exceed it is tail-dropped. None: only
    ``queue_packets`` limits the queue. Only meaningful with a finite ``bandwidth_bps``."""
    reorder: float = 0.0
    """Probability that a packet is held back an extra ``reorder_delay_s``."""
    reorder_delay_s: float = 0.02
    """Hold-back of a reordered packet, seconds."""
    duplicate: float = 0.0
    """Probability that a packet is delivered twice."""
    corrupt: float = 0.0
    """Probability that a packet has ``corrupt_bits`` random bits flipped."""
    corrupt_bits: int = 1
    """Bits flipped in a corrupted packet."""
    up: bool = True
    """False: the link drops everything (a disconnect)."""

    def __post_init__(self) -> None:
        for name in ("loss", "burst_p", "burst_r", "burst_loss", "reorder", "duplicate", "corrupt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ConfigError(f"expected a probability in [0, 1], got {v!r}", field=name)
        if self.burst_p > 0 and self.burst_r <= 0:
            raise ConfigError("must be > 0 when burst_p > 0 (the bad state would never end)", field="burst_r")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"expected a finite duration >= 0 s, got {v!r}", field=name)
        if not (isinstance(self.bandwidth_bps, (int, float)) and self.bandwidth_bps > 0):
            raise ConfigError(f"expected bits/s > 0 (inf for no cap), got {self.bandwidth_bps!r}",
                              field="bandwidth_bps")
        if not (isinstance(self.queue_packets, int) and self.queue_packets >= 1):
            raise ConfigError(f"expected an integer >= 1, got {self.queue_packets!r}", field="queue_packets")
        if self.queue_bytes is not None and not (isinstance(self.queue_bytes, int) and self.queue_bytes >= 1):
            raise ConfigError(f"expected an integer >= 1 (or None), got {self.queue_bytes!r}", field="queue_bytes")
        if not (isinstance(self.corrupt_bits, int) and self.corrupt_bits >= 1):
            raise ConfigError(f"expected an integer >= 1, got {self.corrupt_bits!r}", field="corrupt_bits")

    @classmethod
    def gilbert_elliott(cls, loss_rate: float, mean_burst: float, **kw) -> "LinkConfig":
        """Bursty loss with long-run ``loss_rate`` in bursts of ``mean_burst`` packets on average.

        With burst_loss = 1 the stationary bad-state probability is p / (p + r) and bursts
        last 1 / r packets, which gives r = 1 / mean_burst and p = r * rate / (1 - rate).
        """
        if not 0.0 <= loss_rate < 1.0:
            raise ConfigError(f"expected [0, 1), got {loss_rate!r}", field="loss_rate")
        if not mean_burst >= 1.0:
            raise ConfigError(f"expected >= 1 packet, got {mean_burst!r}", field="mean_burst")
        r = 1.0 / mean_burst
        return cls(burst_p=min(1.0, r * loss_rate / (1.0 - loss_rate)), burst_r=r, burst_loss=1.0, **kw)

    @property
    def expected_loss(self) -> float:
        """Long-run fraction of packets lost on the wire (excluding queue drops)."""
        pi_bad = self.burst_p / (self.burst_p + self.burst_r) if self.burst_p > 0 else 0.0
        return 1.0 - (1.0 - self.loss) * (1.0 - pi_bad * self.burst_loss)

    def replace(self, **changes) -> "LinkConfig":
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return LinkConfig(**values)


class SimulatedLink:
    """One directed link. ``transmit`` is called by the network; deliveries go to ``deliver``."""

    def __init__(self, config: LinkConfig, rng: np.random.Generator, deliver) -> None:
        self.config = config
        self.stats = LinkStats()
        self._rng = rng
        self._deliver = deliver  # callable(arrival_time, link, data)
        self._bad = False
        self._busy_until = -math.inf
        self._queue: deque[tuple[float, int]] = deque()  # (transmit-end time, bytes) of packets not yet sent
        self._queued_bytes = 0

    def queued(self, now: float) -> tuple[int, int]:
        """(packets, bytes) waiting for or in the transmitter at ``now``."""
        n = b = 0
        for end, size in self._queue:
            if end > now:
                n += 1
                b += size
        return n, b

    def transmit(self, data: bytes, now: float) -> None:
        c = self.config
        u = self._rng.random(8)  # fixed draw count per packet keeps streams aligned (module doc)
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(data)
        if not c.up:
            self.stats.dropped["link_down"] += 1
            return
        t = now
        if math.isfinite(c.bandwidth_bps):
            q = self._queue
            while q and q[0][0] <= now:
                self._queued_bytes -= q.popleft()[1]
            if len(q) >= c.queue_packets or (c.queue_bytes is not None
                                             and self._queued_bytes + len(data) > c.queue_bytes):
                self.stats.dropped["queue_full"] += 1
                return
            start = max(now, self._busy_until)
            self._busy_until = t = start + len(data) * 8.0 / c.bandwidth_bps
            q.append((t, len(data)))
            self._queued_bytes += len(data)
        # Gilbert-Elliott state moves once per packet, before this packet's fate is drawn.
        if c.burst_p > 0 or self._bad:
            self._bad = (u[0] >= c.burst_r) if self._bad else (u[0] < c.burst_p)
        if u[1] < c.loss:
            self.stats.dropped["loss"] += 1
            return
        if self._bad and u[2] < c.burst_loss:
            self.stats.dropped["burst_loss"] += 1
            return
        arrival = t + c.latency_s + u[3] * c.jitter_s
        if u[4] < c.reorder:
            arrival += c.reorder_delay_s
        if u[5] < c.corrupt and data:
            data = self._flip_bits(data, c.corrupt_bits)
            self.stats.packets_corrupted += 1
        self._deliver(arrival, self, data)
        if u[6] < c.duplicate:
            self.stats.packets_duplicated += 1
            self._deliver(arrival + u[7] * max(c.jitter_s, 1e-4), self, data)

    def _flip_bits(self, data: bytes, nbits: int) -> bytes:
        # Extra draws only on the (rare) corrupted packets; deterministic all the same.
        buf = bytearray(data)
        for pos in self._rng.integers(0, len(buf) * 8, size=nbits):
            buf[pos >> 3] ^= 1 << (pos & 7)
        return bytes(buf)


class SimEndpoint:
    """One node's view of a SimulatedNetwork; implements the Channel protocol."""

    def __init__(self, network: "SimulatedNetwork", node_id: int) -> None:
        self.network = network
        self.node_id = node_id
        self.stats = LinkStats()  # this node's totals; per-link counters live on the links
        self._inbox: list = []  # heap of (arrival, tiebreak, src, link, data)

    def send(self, datagram: bytes, dst: int) -> None:
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(datagram)
        self.network._send(self.node_id, dst, bytes(datagram))

    def poll(self, now: float) -> list[tuple[Hashable, bytes]]:
        out = []
        inbox = self._inbox
        while inbox and inbox[0][0] <= now:
            _, _, src, link, data = heapq.heappop(inbox)
            link.stats.packets_delivered += 1
            link.stats.bytes_delivered += len(data)
            self.stats.packets_delivered += 1
            self.stats.bytes_delivered += len(data)
            out.append((src, data))
        return out

    def register_peer(self, node_id: int, address: Hashable) -> None:
        """Nothing to learn: in simulation the address is the node id."""

    def next_arrival(self) -> float | None:
        """Arrival time of the earliest pending datagram (lets a simulation skip idle time)."""
        return self._inbox[0][0] if self._inbox else None


class SimulatedNetwork:
    """Nodes (a server and N agents) joined by per-direction SimulatedLinks.

    clock: the simulation clock stamped on every send. seed: root of every link's Generator;
    link (src, dst) draws from SeedSequence([seed, src, dst]), independent of creation order.
    default: the LinkConfig of any link not configured with :meth:`set_link`.
    """

    def __init__(self, clock: Clock, seed: int = 0, default: LinkConfig | None = None) -> None:
        self.clock = clock
        self.seed = int(seed)
        self.default = default or LinkConfig()
        self._configs: dict[tuple[int, int], LinkConfig] = {}
        self._links: dict[tuple[int, int], SimulatedLink] = {}
        self._endpoints: dict[int, SimEndpoint] = {}
        self._tiebreak = 0
        self.unrouted = LinkStats()

    def endpoint(self, node_id: int) -> SimEndpoint:
        """The Channel of ``node_id`` (created on first call)."""
        if not 0 <= node_id < BROADCAST_ID:
            raise ValueError(f"node_id: expected 0..{BROADCAST_ID - 1}, got {node_id}")
        if node_id not in self._endpoints:
            self._endpoints[node_id] = SimEndpoint(self, node_id)
        return self._endpoints[node_id]

    def set_link(self, src: int, dst: int, config: LinkConfig, *, both_ways: bool = False) -> None:
        """Configure src -> dst (and dst -> src); keeps the link's counters and random stream."""
        for a, b in ((src, dst), (dst, src)) if both_ways else ((src, dst),):
            self._configs[(a, b)] = config
            if (a, b) in self._links:
                self._links[(a, b)].config = config

    def set_up(self, a: int, b: int, up: bool) -> None:
        """Disconnect (up=False) or reconnect both directions between a and b."""
        for s, d in ((a, b), (b, a)):
            self.set_link(s, d, self.link_config(s, d).replace(up=up))

    def link_config(self, src: int, dst: int) -> LinkConfig:
        return self._configs.get((src, dst), self.default)

    def link(self, src: int, dst: int) -> SimulatedLink:
        """The directed link src -> dst (created on first use)."""
        key = (src, dst)
        if key not in self._links:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, src, dst]))
            self._links[key] = SimulatedLink(self.link_config(src, dst), rng,
                                             lambda t, link, data, d=dst, s=src: self._enqueue(d, s, link, t, data))
        return self._links[key]

    def links(self) -> dict[tuple[int, int], SimulatedLink]:
        return dict(self._links)

    def _enqueue(self, dst: int, src: int, link: SimulatedLink, arrival: float, data: bytes) -> None:
        self._tiebreak += 1
        heapq.heappush(self._endpoints[dst]._inbox, (arrival, self._tiebreak, src, link, data))

    def _send(self, src: int, dst: int, data: bytes) -> None:
        now = self.clock()
        if dst == BROADCAST_ID:
            for node in sorted(self._endpoints):
                if node != src:
                    self.link(src, node).transmit(data, now)
            return
        if dst not in self._endpoints:
            self.unrouted.packets_sent += 1
            self.unrouted.dropped["no_route"] += 1
            self._endpoints[src].stats.dropped["no_route"] += 1
            return
        self.link(src, dst).transmit(data, now)
