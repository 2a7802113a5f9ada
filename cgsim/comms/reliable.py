"""Message endpoint: framing, authentication, replay protection, and selective-repeat ARQ.

:class:`ReliableEndpoint` turns messages into authenticated datagrams over any Channel and
back. Messages whose class says ``RELIABLE`` (or ``send(..., reliable=True)``) become
*transfers*: the receiver acks them with fragment bitmaps, the sender retransmits what is
missing (RACK, and a retransmission timeout per peer: RFC 6298 estimator, Karn's rule, backoff
kept until a valid sample), and keeps at most ``window`` fragments in flight per transfer and
``max_multifragment_per_peer`` multi-fragment transfers per peer; per-peer congestion control
(``congestion_control``, cgsim.comms.congestion) paces bulk transfers at the estimated bottleneck
rate with about 2 x BDP in flight, while small messages take a priority lane that is never held
(docs/protocol.md, "Congestion control"). Lost acks cost nothing extra
because every ack carries the whole picture (cumulative index + bitmap). A transfer is done
only when the receiver reports the message *complete*; fragments a newer ack no longer shows
(the receiver dropped them) are sent again (docs/protocol.md, "When a transfer is done").

Resumption: a sender that lost its state (reconnect, restart) sends the same message under the
same message id with ``resume=True``; it first asks the receiver (TransferQuery) which fragments
it holds and only sends the rest. The receiver keeps partial messages until its Reassembler's
timeout, so a reconnect within that time loses nothing.

Everything is driven by ``poll()``, which reads the injected clock: simulation time over a
SimulatedNetwork (deterministic), ``time.monotonic`` over UDP. Nothing blocks or sleeps.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable

import numpy as np

from cgsim.comms.channel import Channel, Clock
from cgsim.comms.codec import (
    BROADCAST_ID,
    FLAG_RELIABLE,
    MAX_AGENT_ID,
    MAX_PAYLOAD,
    OVERHEAD,
    SERVER_ID,
    Packet,
    PacketCodec,
    PacketHeader,
    ReplayWindow,
)
from cgsim.comms.congestion import BbrLite
from cgsim.comms.errors import (
    AuthenticationError,
    ConfigError,
    FragmentError,
    IntegrityError,
    ProtocolError,
    QueueFullError,
    ReplayError,
)
from cgsim.comms.fragment import Reassembler, split_payload
from cgsim.comms.messages import (
    MAX_ACK_BITMAP_BYTES,
    Ack,
    TransferQuery,
    decode_message,
    encode_message,
    max_message_size,
    registered_types,
)

_TYPE_NAMES = {tid: cls.__name__ for tid, cls in registered_types().items()}

# Fragments beyond the acked prefix a sender may run ahead: what one Ack bitmap can describe
# (its base is rounded down to a multiple of 8, hence the 8 spare bits).
ACK_SPAN = 8 * MAX_ACK_BITMAP_BYTES - 8


@dataclass(frozen=True, slots=True)
class ReliableConfig:
    """Tuning of the ARQ. Durations in seconds of the injected clock."""

    window: int = 256
    """Unacknowledged fragments in flight per transfer (256 x 1158 B = 296 kB: fills 50 Mbit/s
    at a 45 ms round trip)."""
    initial_rto_s: float = 0.3
    """Retransmission timeout before any round trip was measured."""
    min_rto_s: float = 0.02
    """Floor of the adaptive timeout (RFC 6298 says 1 s; simulated links are faster)."""
    max_rto_s: float = 4.0
    """Ceiling of the timeout, after backoff."""
    backoff: float = 2.0
    """Timeout multiplier per retransmission of the same fragment."""
    max_backoff_steps: int = 2
    """Backoff stops growing after this many timeouts in a row (4 x the timeout). Random loss is
    not an outage: at 50 % loss each way a probe and its ack both survive only 1 time in 4, so
    four failed probes in a row are common (32 %), and a 16x cap then left a finished upload
    waiting up to 4 s per probe. After the first timeout only two fragments are probed, so a
    dead peer still costs at most two datagrams per 4 x RTO (and fails after stall_timeout_s)."""
    stall_timeout_s: float = 120.0
    """A transfer with no newly acknowledged fragment for this long fails (a lost peer)."""
    transfer_timeout_s: float = 3600.0
    """A transfer not finished after this long fails."""
    rate_limit_bps: float = math.inf
    """Pacing of data fragments (token bucket), bits/s; inf sends as fast as the window allows."""
    max_fragment_payload: int = MAX_PAYLOAD
    """Bytes of message per datagram."""
    query_retries: int = 4
    """TransferQuery attempts of a resumed transfer before sending everything."""
    replay_window: int = 1024
    """Width of the per-sender anti-replay window, datagrams."""
    max_transfers: int = 256
    """Reliable transfers in progress per endpoint; more raise QueueFullError."""
    max_multifragment_per_peer: int = 8
    """Multi-fragment transfers a peer is sent at once; later ones wait (state stays "sending",
    nothing on the wire). Each costs the receiver a partial-message slot, and a Reassembler
    keeps 16 per sender (more evict the least recently updated): staying below that means an
    honest sender never makes the receiver drop fragments it has already acked."""
    congestion_control: str = "bbr"
    """Per-peer congestion control of bulk transfers: "bbr" (cgsim.comms.congestion.BbrLite: the
    bulk lane is paced at the estimated bottleneck rate with about 2 x BDP in flight; random
    loss is not read as congestion) or "off" (the window alone: the behaviour before congestion
    control, for ablation)."""
    cc_priority_max_fragments: int = 2
    """Reliable transfers of at most this many fragments (keyframe encodings, Init, triggers)
    take the priority lane: never paced, never held by the congestion window (but counted in
    it, so bulk yields). Unreliable messages, acks and queries always do."""
    cc_initial_cwnd_fragments: int = 10
    """Bulk fragments in flight before the first rate sample (RFC 6928's IW10)."""
    cc_min_cwnd_fragments: int = 4
    """Floor of the congestion window, fragments (so loss recovery has acks to work with)."""
    cc_cwnd_gain: float = 2.0
    """Congestion window in PROBE_BW, multiple of the estimated BDP."""
    cc_probe_gain: float = 1.25
    """Pacing gain of the probe-up phase (the drain phase uses 2 - this)."""
    cc_bw_window_rounds: int = 10
    """Round trips the bottleneck-rate max filter remembers."""
    cc_min_rtt_window_s: float = 10.0
    """Seconds the min-RTT filter keeps a minimum before accepting a larger sample."""
    cc_max_probes: int = 3
    """A bulk transfer whose window is full and that heard no new ack for max(2 x SRTT, min_rto_s)
    sends its next fragment anyway (a tail-loss probe, RFC 8985 section 7 / RFC 9002's PTO), at
    most this many times in a row. On a lossy link the acks of a whole small window are lost
    now and then (at 30 % loss each way, 5 fragments all unacked: 3 %); without a probe the
    sender would wait for the RTO, and the inflated RTT sample would slow the next wait."""
    cc_queue_target_s: float = 0.01
    """Delay guard: a standing queue above max(this, min RTT / 2) is drained (pacing at the
    drain gain) before the bulk lane probes for more, seconds."""
    cc_pacing_slack_s: float = 0.02
    """Pacing credit kept across a coarse poll step or idle time, seconds (at least two full
    datagrams' worth). An endpoint polled less often than this will not reach the rate."""

    def __post_init__(self) -> None:
        positive = {"window": self.window, "initial_rto_s": self.initial_rto_s, "min_rto_s": self.min_rto_s,
                    "max_rto_s": self.max_rto_s, "stall_timeout_s": self.stall_timeout_s,
                    "transfer_timeout_s": self.transfer_timeout_s, "rate_limit_bps": self.rate_limit_bps,
                    "replay_window": self.replay_window, "max_transfers": self.max_transfers,
                    "max_multifragment_per_peer": self.max_multifragment_per_peer}
        for name, v in positive.items():
            if not v > 0:
                raise ConfigError(f"expected > 0, got {v!r}", field=name)
        if self.window > ACK_SPAN:
            raise ConfigError(f"expected <= {ACK_SPAN} (what one Ack can describe)", field="window")
        if self.min_rto_s > self.max_rto_s:
            raise ConfigError("must not exceed max_rto_s", field="min_rto_s")
        if self.backoff < 1.0:
            raise ConfigError(f"expected >= 1, got {self.backoff}", field="backoff")
        if self.max_backoff_steps < 0 or self.query_retries < 0:
            raise ConfigError("expected >= 0", field="max_backoff_steps/query_retries")
        if not 1 <= self.max_fragment_payload <= MAX_PAYLOAD:
            raise ConfigError(f"expected 1..{MAX_PAYLOAD}", field="max_fragment_payload")
        if self.congestion_control not in ("bbr", "off"):
            raise ConfigError(f"expected 'bbr' or 'off', got {self.congestion_control!r}", field="congestion_control")
        if not (isinstance(self.cc_max_probes, int) and self.cc_max_probes >= 0):
            raise ConfigError("expected an integer >= 0", field="cc_max_probes")
        for name in ("cc_priority_max_fragments", "cc_bw_window_rounds"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ConfigError("expected an integer >= 1", field=name)
        if not (isinstance(self.cc_min_cwnd_fragments, int)
                and 1 <= self.cc_min_cwnd_fragments <= self.cc_initial_cwnd_fragments):
            raise ConfigError("expected an integer in 1..cc_initial_cwnd_fragments", field="cc_min_cwnd_fragments")
        if not self.cc_cwnd_gain >= 1.0:
            raise ConfigError(f"expected >= 1, got {self.cc_cwnd_gain!r}", field="cc_cwnd_gain")
        if not 1.0 <= self.cc_probe_gain < 2.0:
            raise ConfigError(f"expected [1, 2), got {self.cc_probe_gain!r}", field="cc_probe_gain")
        for name in ("cc_min_rtt_window_s", "cc_pacing_slack_s", "cc_queue_target_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError("expected a finite duration > 0 s", field=name)


@dataclass(frozen=True, slots=True)
class Received:
    """A message delivered by poll(): authenticated sender id, the message, its id."""

    src: int
    message: Any
    message_id: int
    broadcast: bool = False


@dataclass(frozen=True, slots=True)
class TransferStatus:
    """Progress of one outgoing reliable transfer. state: querying | sending | done | failed."""

    message_id: int
    dst: int
    msg_type: int
    fragment_count: int
    fragments_acked: int
    fragments_sent: int
    state: str
    started: float
    finished: float | None
    reason: str = ""


@dataclass(slots=True)
class EndpointStats:
    """Counters of one endpoint (runtime state)."""

    datagrams_sent: int = 0
    datagrams_received: int = 0
    rejected_integrity: int = 0
    rejected_auth: int = 0
    rejected_replay: int = 0
    rejected_malformed: int = 0
    rejected_fragment: int = 0
    misdirected: int = 0
    rejected_sender: int = 0
    """Authentic datagrams the receiver's ``sender_filter`` refused (the server: an agent id clash)."""
    refused_messages: int = 0
    """Complete messages the receiver's ``message_filter`` refused: never delivered, never acked complete."""
    messages_sent: int = 0
    messages_delivered: int = 0
    fragments_sent: int = 0
    retransmissions: int = 0
    bytes_retransmitted: int = 0
    """Datagram bytes of retransmitted fragments (headers included)."""
    acks_sent: int = 0
    acks_received: int = 0
    queries_sent: int = 0
    transfers_completed: int = 0
    transfers_failed: int = 0
    fragments_reneged: int = 0
    """Fragments acked by a receiver and later reported missing (then sent again)."""
    completion_probes: int = 0
    """TransferQuery probes of a transfer whose fragments are all acked but not its completion."""
    bytes_sent_by_type: dict = field(default_factory=dict)
    """Datagram bytes sent (headers included, retransmissions included) per message type name."""

    @property
    def rejected(self) -> int:
        return (self.rejected_integrity + self.rejected_auth + self.rejected_replay + self.rejected_malformed
                + self.rejected_fragment + self.misdirected + self.rejected_sender)


class RttEstimator:
    """RFC 6298 round-trip estimator of the path to one peer (mutable runtime state).

    Samples come only from fragments sent once (Karn's rule, applied by the caller). The
    first sample r sets SRTT = r, RTTVAR = r / 2; later ones RTTVAR = 3/4 RTTVAR + 1/4 |SRTT - r|,
    SRTT = 7/8 SRTT + 1/8 r; RTO = SRTT + 4 RTTVAR clamped to [min_rto, max_rto] (the clock
    granularity term G is folded into the floor). Seconds.
    """

    __slots__ = ("srtt", "rttvar", "rto", "min_rtt", "samples", "min_rto", "max_rto", "backoff", "max_backoff",
                 "factor", "_next_backoff")

    def __init__(self, initial_rto: float, min_rto: float, max_rto: float, max_backoff: float = 4.0,
                 factor: float = 2.0) -> None:
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.rto = min(max(float(initial_rto), float(min_rto)), float(max_rto))  # clamped from the start
        self.min_rtt = math.inf
        self.samples = 0
        self.min_rto, self.max_rto = float(min_rto), float(max_rto)
        self.backoff = 1.0  # RFC 6298 (5.5): doubled per timeout, kept until a valid sample (5.7)
        self.max_backoff = float(max_backoff)
        self.factor = float(factor)  # ReliableConfig.backoff
        self._next_backoff = -math.inf

    @property
    def effective_rto(self) -> float:
        """The timeout in force: RTO times the backoff, clamped to max_rto. Seconds."""
        return min(self.max_rto, self.rto * self.backoff)

    def timed_out(self, now: float) -> None:
        """A retransmission timeout fired on this path: double the backoff (at most once per
        effective RTO, however many transfers share the path), up to ``max_backoff``."""
        if now >= self._next_backoff:
            self.backoff = min(self.max_backoff, self.factor * self.backoff)
            self._next_backoff = now + self.effective_rto

    def sample(self, r: float) -> None:
        self.backoff = 1.0
        self._next_backoff = -math.inf
        self.samples += 1
        self.min_rtt = min(self.min_rtt, r)
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2.0
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r
        self.rto = min(self.max_rto, max(self.min_rto, self.srtt + 4.0 * self.rttvar))


class _Transfer:
    """Sender-side state of one reliable message (mutable runtime state)."""

    __slots__ = ("message_id", "dst", "msg_type", "frags", "count", "acked", "n_acked", "cum_acked",
                 "next_new", "inflight", "state", "started", "finished", "sent", "query_tries",
                 "query_due", "reason", "rack_time", "backoff_level", "probe_after", "last_progress", "last_ack_seq",
                 "reneged", "probes", "last_probe")

    def __init__(self, message_id: int, dst: int, msg_type: int, frags: list[bytes], now: float, resume: bool):
        self.message_id, self.dst, self.msg_type = message_id, dst, msg_type
        self.frags = frags
        self.count = len(frags)
        self.acked = np.zeros(self.count, dtype=bool)
        self.n_acked = 0
        self.cum_acked = 0
        self.next_new = 0
        # index -> [last_sent_time, transmissions, first_sent_time, datagram bytes, congestion snapshot
        #           (None without congestion control), lost kind (0 in flight, 1 RACK loss, 2 timed out)]
        self.inflight: dict[int, list] = {}
        self.state = "querying" if resume else "sending"
        self.started = now
        self.finished: float | None = None
        self.sent = 0
        self.query_tries = 0
        self.query_due = now
        self.reason = ""
        self.rack_time = -math.inf  # latest send time of a fragment known delivered (RACK)
        self.backoff_level = 0  # timeouts in a row without any progress
        self.probe_after = -math.inf  # no timeout retransmission before this time
        self.last_progress = now
        self.last_ack_seq = -1  # header sequence of the newest Ack applied (the receiver's latest state)
        self.reneged = 0  # fragments the receiver acked and later dropped (evicted, expired, restarted)
        self.probes = 0  # congestion-window probes sent since the last newly acked fragment
        self.last_probe = -math.inf

    def status(self) -> TransferStatus:
        return TransferStatus(self.message_id, self.dst, self.msg_type, self.count, self.n_acked, self.sent,
                              self.state, self.started, self.finished, self.reason)


class ReliableEndpoint:
    """One node's message endpoint over a Channel.

    node_id: this node (SERVER_ID = 32, or an agent id 0..31). key: the mission key.
    clock: seconds; read once per poll() and send(). reassembler: receive-side limits
    (default: per-type size limits from the message registry).
    initial_sequence / initial_message_id: where this node's counters start. A node that
    restarts during a mission must start above the values it used before (persist them, or
    derive them from a clock), or its peers' replay windows reject it as a replayer.

    Two optional receive-side policies (attributes, None by default; the server sets them):
    ``sender_filter(sender, address, now, fresh) -> bool`` is asked about every authentic
    datagram addressed to this node, before the replay window moves and before ``address`` is
    registered for ``sender`` (``fresh``: the window would accept it); False drops it
    (``rejected_sender``). ``message_filter(received, payload) -> bool`` is asked about every
    complete message before it is delivered; False drops it and this endpoint never reports
    it complete (no completing Ack, also not to a later query or retransmission), so the
    sender cannot mistake it for delivered (``refused_messages``).
    """

    def __init__(self, node_id: int, channel: Channel, key: bytes, clock: Clock, *,
                 config: ReliableConfig | None = None, reassembler: Reassembler | None = None,
                 initial_sequence: int = 0, initial_message_id: int = 0) -> None:
        if not (0 <= node_id <= MAX_AGENT_ID or node_id == SERVER_ID):
            raise ValueError(f"node_id: expected {SERVER_ID} (server) or an agent 0..{MAX_AGENT_ID}, got {node_id}")
        self.node_id = node_id
        self.channel = channel
        self.clock = clock
        self.config = config or ReliableConfig()
        self.codec = PacketCodec(key)
        self.reassembler = reassembler or Reassembler(type_limit=max_message_size,
                                                      max_fragment_payload=MAX_PAYLOAD)
        self.stats = EndpointStats()
        self._seq = initial_sequence
        self._next_message_id = initial_message_id
        self._windows: dict[int, ReplayWindow] = {}
        self._transfers: OrderedDict[tuple[int, int], _Transfer] = OrderedDict()
        self._finished: OrderedDict[tuple[int, int], TransferStatus] = OrderedDict()
        self._rtt: dict[int, RttEstimator] = {}  # per peer: paths to different agents differ
        self._cc: dict[int, BbrLite] = {}  # per peer congestion state (ReliableConfig.congestion_control)
        self._cc_on = self.config.congestion_control != "off"
        self._last_poll: float | None = None
        self._poll_gap = 0.0  # seconds between polls: jumps up at once, decays slowly (pacing credit)
        self._tokens = 0.0
        self._tokens_at: float | None = None
        self._next_expire = -math.inf
        self.last_heard: dict[int, float] = {}
        self.sender_filter: Callable[[int, Hashable, float, bool], bool] | None = None
        self.message_filter: Callable[[Received, bytes], bool] | None = None
        self._refused: OrderedDict[tuple[int, int], None] = OrderedDict()  # (sender, message id), newest last

    # -- sending ------------------------------------------------------------------------------
    @property
    def next_sequence(self) -> int:
        return self._seq

    @property
    def rto(self) -> float:
        """Largest current base retransmission timeout over the peers, seconds (initial_rto_s if none)."""
        return max((e.rto for e in self._rtt.values()), default=self.config.initial_rto_s)

    def rtt_estimate(self, peer: int) -> RttEstimator:
        """The RFC 6298 estimator of the path to ``peer`` (created with initial_rto_s if new)."""
        return self._peer(peer)

    def congestion(self, peer: int) -> BbrLite | None:
        """The congestion controller of the path to ``peer`` (None with congestion_control="off")."""
        return self._cc_for(peer) if self._cc_on else None

    def _cc_for(self, peer: int) -> BbrLite:
        c = self._cc.get(peer)
        if c is None:
            cfg = self.config
            c = self._cc[peer] = BbrLite(cfg.max_fragment_payload + OVERHEAD,
                                         initial_cwnd_fragments=cfg.cc_initial_cwnd_fragments,
                                         min_cwnd_fragments=cfg.cc_min_cwnd_fragments, cwnd_gain=cfg.cc_cwnd_gain,
                                         probe_gain=cfg.cc_probe_gain, bw_window_rounds=cfg.cc_bw_window_rounds,
                                         min_rtt_window_s=cfg.cc_min_rtt_window_s,
                                         pacing_slack_s=cfg.cc_pacing_slack_s,
                                         queue_target_s=cfg.cc_queue_target_s)
        return c

    def _peer(self, peer: int) -> RttEstimator:
        e = self._rtt.get(peer)
        if e is None:
            e = self._rtt[peer] = RttEstimator(self.config.initial_rto_s, self.config.min_rto_s, self.config.max_rto_s,
                                               self.config.backoff ** self.config.max_backoff_steps,
                                               factor=self.config.backoff)
        return e

    def send(self, message, dst: int, *, reliable: bool | None = None, message_id: int | None = None,
             resume: bool = False) -> int:
        """Queue ``message`` for ``dst`` (node id or BROADCAST_ID); returns its message id.

        reliable: None uses the message class's default. Unreliable messages go out at once;
        reliable ones are sent by poll() as the window allows. Broadcast is never reliable
        (the sender does not know who should ack): unicast to each peer instead.
        message_id + resume=True: continue an earlier transfer of the *same* message to the
        same node, skipping the fragments it already holds.
        """
        msg_type, payload = encode_message(message)
        if reliable is None:
            reliable = type(message).RELIABLE
        if self.node_id == SERVER_ID:
            if not (0 <= dst <= MAX_AGENT_ID or dst == BROADCAST_ID):
                raise ValueError(f"dst: the server sends to agents 0..{MAX_AGENT_ID} or {BROADCAST_ID}, got {dst}")
        elif dst != SERVER_ID:
            raise ValueError(f"dst: an agent sends only to the server ({SERVER_ID}), got {dst}")
        if reliable and dst == BROADCAST_ID:
            raise ValueError("dst: reliable delivery needs a unicast destination")
        if resume and (message_id is None or not reliable):
            raise ValueError("resume: needs an explicit message_id and reliable=True")
        now = self.clock()
        mid = self._allocate_message_id() if message_id is None else int(message_id)
        frags = split_payload(payload, self.config.max_fragment_payload)
        self.stats.messages_sent += 1
        if not reliable:
            for i, frag in enumerate(frags):
                self._emit(dst, msg_type, 0, mid, i, len(frags), frag)
            return mid
        key = (dst, mid)
        if key in self._transfers:
            raise ValueError(f"message_id: {mid} to node {dst} is already in progress")
        if len(self._transfers) >= self.config.max_transfers:
            raise QueueFullError(f"{len(self._transfers)} reliable transfers in progress (max_transfers)")
        self._transfers[key] = _Transfer(mid, dst, msg_type, frags, now, resume)
        self._finished.pop(key, None)
        self._pump(now)
        return mid

    def transfer_status(self, message_id: int, dst: int) -> TransferStatus | None:
        """Progress of a reliable transfer (kept for the last 4096 finished ones)."""
        t = self._transfers.get((dst, message_id))
        return t.status() if t is not None else self._finished.get((dst, message_id))

    def acked_fragments(self, message_id: int, dst: int) -> np.ndarray:
        """Indices of a transfer in progress that the receiver has acknowledged (empty if none)."""
        t = self._transfers.get((dst, message_id))
        return np.flatnonzero(t.acked) if t is not None else np.zeros(0, dtype=np.int64)

    @property
    def pending_transfers(self) -> int:
        return len(self._transfers)

    def cancel(self, message_id: int, dst: int) -> bool:
        """Abandon an outgoing transfer (e.g. the peer said Bye). True if one was in progress."""
        t = self._transfers.get((dst, message_id))
        if t is None:
            return False
        self._finish(t, "failed", self.clock(), "cancelled")
        return True

    def _allocate_message_id(self) -> int:
        mid = self._next_message_id
        self._next_message_id = (mid + 1) & 0xFFFFFFFF
        return mid

    def _emit(self, dst: int, msg_type: int, flags: int, mid: int, idx: int, count: int, payload: bytes, *,
              address: Hashable | None = None) -> None:
        if self._seq > 0xFFFFFFFF:
            # A wrapped sequence would look like a replay to every peer: rekey the mission first.
            raise RuntimeError("sequence numbers exhausted; start a new mission key")
        header = PacketHeader(self.node_id, dst, msg_type, flags, self._seq, mid, idx, count)
        self._seq += 1
        datagram = self.codec.seal(header, payload)
        if address is None:
            self.channel.send(datagram, dst)
        else:
            self.channel.send_to(datagram, address)
        self.stats.datagrams_sent += 1
        if self._cc_on and dst != BROADCAST_ID and address is None:
            # everything to the peer uses its path
            self._cc_for(dst).charge(self.clock(), len(datagram), self._poll_gap)
        by_type = self.stats.bytes_sent_by_type
        name = _TYPE_NAMES.get(msg_type, str(msg_type))
        by_type[name] = by_type.get(name, 0) + len(datagram)

    def send_to_address(self, message, dst: int, address: Hashable) -> bool:
        """Send an unreliable ``message`` for node ``dst`` to ``address``, not to the address
        registered for ``dst``: how the server answers a second process that claims a live
        agent's id (the registered address is the other one's). Needs a channel with
        ``send_to(datagram, address)`` (UdpEndpoint); returns False, sending nothing, without one."""
        if getattr(self.channel, "send_to", None) is None:
            return False
        msg_type, payload = encode_message(message)
        if len(payload) > self.config.max_fragment_payload:
            raise ValueError(f"message: {len(payload)} bytes do not fit one datagram")
        self.stats.messages_sent += 1
        self._emit(dst, msg_type, 0, self._allocate_message_id(), 0, 1, payload, address=address)
        return True

    def _send_control(self, message, dst: int) -> None:
        msg_type, payload = encode_message(message)
        self._emit(dst, msg_type, 0, self._allocate_message_id(), 0, 1, payload)

    # -- receiving ----------------------------------------------------------------------------
    def poll(self) -> list[Received]:
        """Process arrivals, send acks and (re)transmissions; return delivered messages."""
        now = self.clock()
        if self._last_poll is not None and now > self._last_poll:
            gap = now - self._last_poll
            self._poll_gap = max(gap, 0.875 * self._poll_gap + 0.125 * gap)
        self._last_poll = now
        out: list[Received] = []
        acks_due: dict[tuple[int, int], None] = {}
        for addr, data in self.channel.poll(now):
            self._handle(addr, data, now, out, acks_due)
        for sender, mid in acks_due:
            self._send_acks(sender, mid, full=False)
        self._pump(now)
        if now >= self._next_expire:
            self.reassembler.expire(now)
            self._next_expire = now + 1.0
        return out

    def _open(self, data: bytes) -> Packet | None:
        try:
            return self.codec.open(data)
        except IntegrityError:
            self.stats.rejected_integrity += 1
        except AuthenticationError:
            self.stats.rejected_auth += 1
        except ProtocolError:
            self.stats.rejected_malformed += 1
        return None

    def _handle(self, addr, data: bytes, now: float, out: list, acks_due: dict) -> None:
        self.stats.datagrams_received += 1
        pkt = self._open(data)
        if pkt is None:
            return
        h = pkt.header
        if h.sender == self.node_id or h.dst not in (self.node_id, BROADCAST_ID):
            self.stats.misdirected += 1
            return
        window = self._windows.get(h.sender)
        if window is None:
            window = self._windows[h.sender] = ReplayWindow(self.config.replay_window)
        try:
            window.check(h.sequence)
            fresh = True
        except ReplayError:
            fresh = False
        # The sender filter sees replays too: a second process with the same id starts behind
        # the first one's sequence numbers, and that is what it is there to notice.
        if self.sender_filter is not None and not self.sender_filter(h.sender, addr, now, fresh):
            self.stats.rejected_sender += 1
            return
        if not fresh:
            self.stats.rejected_replay += 1
            return
        window.accept(h.sequence)
        self.channel.register_peer(h.sender, addr)
        self.last_heard[h.sender] = now
        if h.msg_type in (Ack.TYPE_ID, TransferQuery.TYPE_ID):
            self._handle_control(h, pkt.payload, now)
            return
        try:
            payload = self.reassembler.add(h, pkt.payload, now)
        except FragmentError:
            self.stats.rejected_fragment += 1
            return
        if h.reliable:
            acks_due[(h.sender, h.message_id)] = None
        if payload is None:
            return
        try:
            msg = decode_message(h.msg_type, payload)
        except ProtocolError:
            self.stats.rejected_malformed += 1
            return
        rec = Received(h.sender, msg, h.message_id, h.dst == BROADCAST_ID)
        if self.message_filter is not None and not self.message_filter(rec, payload):
            key = (h.sender, h.message_id)
            self._refused[key] = None
            self._refused.move_to_end(key)
            while len(self._refused) > 4096:
                self._refused.popitem(last=False)
            acks_due.pop(key, None)
            self.stats.refused_messages += 1
            return
        self.stats.messages_delivered += 1
        out.append(rec)

    def _handle_control(self, h: PacketHeader, payload: bytes, now: float) -> None:
        if h.fragment_count != 1:
            self.stats.rejected_malformed += 1
            return
        try:
            msg = decode_message(h.msg_type, payload)
        except ProtocolError:
            self.stats.rejected_malformed += 1
            return
        if isinstance(msg, Ack):
            self.stats.acks_received += 1
            self._apply_ack(h.sender, msg, now, h.sequence)
            return
        # TransferQuery: a sender resumes; answer with everything we hold.
        st = self.reassembler.status(h.sender, msg.message_id)
        if st is not None and (st.fragment_count, st.msg_type) != (msg.fragment_count, msg.msg_type):
            self.reassembler.discard(h.sender, msg.message_id)  # an old message under a reused id
        self._send_acks(h.sender, msg.message_id, full=True, count=msg.fragment_count)

    def _send_acks(self, sender: int, mid: int, *, full: bool, count: int | None = None) -> None:
        if (sender, mid) in self._refused:
            return  # the application refused it: never say "complete", nor anything that leads there
        st = self.reassembler.status(sender, mid)
        if st is None:
            if count is None:
                return  # e.g. the partial was evicted; the sender's next fragment re-creates it
            acks = [(count, 0, 0, b"")]
        elif st.complete:
            acks = [(st.fragment_count, st.fragment_count, st.fragment_count, b"")]
        else:
            chunks = [st.held_bitmap[i:i + MAX_ACK_BITMAP_BYTES]
                      for i in range(0, len(st.held_bitmap), MAX_ACK_BITMAP_BYTES)] if full else \
                     [st.held_bitmap[:MAX_ACK_BITMAP_BYTES]]
            acks = [(st.fragment_count, st.cumulative, st.bitmap_base + 8 * MAX_ACK_BITMAP_BYTES * j, c)
                    for j, c in enumerate(chunks or [b""])]
        for j, (n, cum, base, bitmap) in enumerate(acks):
            # In a query reply the *last* Ack carries the flag: the sender waits for it.
            self._send_control(Ack(mid, n, cum, base, bitmap, query_reply=full and j == len(acks) - 1), sender)
            self.stats.acks_sent += 1

    def _apply_ack(self, sender: int, ack: Ack, now: float, seq: int = -1) -> None:
        """Apply one Ack to the transfer it names.

        The bitmap is a *selective* ack (as TCP SACK, RFC 2018 section 8): the receiver may
        still drop fragments it reported (a partial evicted under its per-sender limits,
        expired, or lost in a restart). So a transfer is done only when an Ack says the
        message is *complete* (``cumulative == fragment_count``: the receiver reassembled and
        delivered it), never because every fragment was once reported held. And the newest Ack
        (highest header sequence: the receiver's latest state) takes back what it no longer
        shows, so those fragments are sent again.
        """
        t = self._transfers.get((sender, ack.message_id))
        if t is None or ack.fragment_count != t.count:
            return  # late ack of a finished transfer, or not ours
        fresh = seq > t.last_ack_seq
        if fresh:
            t.last_ack_seq = seq
        complete = ack.cumulative >= t.count
        newly = []
        if ack.cumulative > t.cum_acked:
            span = np.arange(t.cum_acked, ack.cumulative)
            newly.append(span[~t.acked[span]])
        held = ack.held_indices()
        if held.size:
            newly.append(held[~t.acked[held]])
        if newly:
            new = np.unique(np.concatenate(newly))
            est = self._peer(sender)
            if new.size:
                t.backoff_level = 0  # the peer is alive and receiving: no reason to back off
                t.probes = 0
                t.last_progress = now
                t.acked[new] = True
                t.n_acked += int(new.size)
                sample = None
                cc_acked = [] if self._cc_on else None
                for i in new.tolist():
                    entry = t.inflight.pop(i, None)
                    if entry is None:
                        continue
                    if cc_acked is not None:
                        cc_acked.append((entry[3], entry[0], entry[4], entry[1], entry[5]))
                    r = None
                    if entry[1] == 1:  # Karn: only unambiguous samples
                        r = now - entry[0]
                    elif entry[1] == 2 and math.isfinite(est.min_rtt) and now - entry[0] < 0.8 * est.min_rtt:
                        # Acked sooner after the retransmission than any round trip ever took:
                        # the ack is the first copy's, so the timeout was spurious (the fragment
                        # sat in a queue) and now - first send is an unambiguous sample (as
                        # Eifel, RFC 3522). Without it a queue longer than the RTO left every
                        # fragment retransmitted, Karn's rule starved the estimator of samples
                        # and a 10 Mbit/s upload sent 8x its size.
                        r = now - entry[2]
                    if r is not None and (sample is None or entry[0] > sample[0]):
                        # One sample per Ack, from the latest-sent fragment it newly covers (as a
                        # TCP ack echoes its newest segment): behind a bandwidth cap the fragments
                        # of one window wait in a queue, and the earliest ones' short round trips
                        # would hide the queue from the RTO.
                        sample = (entry[0], r)
                    # RACK (RFC 8985): a retransmission acked sooner than any round trip seen
                    # can only be the ack of an earlier copy, so it says nothing about time.
                    if entry[1] == 1 or now - entry[0] >= 0.8 * est.min_rtt:
                        t.rack_time = max(t.rack_time, entry[0])
                if sample is not None:
                    est.sample(sample[1])
                if cc_acked:
                    self._cc_for(sender).on_ack(now, cc_acked)
        if fresh and not complete:
            self._take_back(t, ack, held)
        while t.cum_acked < t.count and t.acked[t.cum_acked]:
            t.cum_acked += 1
        if t.state == "querying" and ack.query_reply:
            t.state = "sending"  # earlier acks may be stale ones from before the reconnect
        if complete:
            self._finish(t, "done", now)
        elif t.n_acked == t.count:
            # All held but not reported complete: give the completing Ack one RTO to arrive.
            t.probe_after = max(t.probe_after, now + self._peer(t.dst).effective_rto)

    def _take_back(self, t: _Transfer, ack: Ack, held: np.ndarray) -> None:
        """Un-ack fragments the receiver's newest Ack no longer shows (reneging)."""
        lo = ack.base
        # A bitmap of the maximum length may have been cut short: beyond it nothing is known.
        hi = ack.base + 8 * len(ack.bitmap) if len(ack.bitmap) >= MAX_ACK_BITMAP_BYTES else t.count
        lo, hi = max(lo, ack.cumulative), min(hi, t.count)
        if hi <= lo:
            return
        region = t.acked[lo:hi].copy()
        if not region.any():
            return
        rx = np.zeros(hi - lo, dtype=bool)
        inside = held[(held >= lo) & (held < hi)]
        rx[inside - lo] = True
        lost = np.flatnonzero(region & ~rx) + lo
        if lost.size == 0:
            return
        t.acked[lost] = False
        t.n_acked -= int(lost.size)
        t.reneged += int(lost.size)
        self.stats.fragments_reneged += int(lost.size)
        first = int(lost[0])
        t.cum_acked = min(t.cum_acked, first)
        t.next_new = min(t.next_new, first)

    # -- the sender pump ----------------------------------------------------------------------
    def _finish(self, t: _Transfer, state: str, now: float, reason: str = "") -> None:
        t.state, t.finished, t.reason = state, now, reason
        if self._cc_on and t.inflight:
            cc = self._cc_for(t.dst)
            for entry in t.inflight.values():
                if entry[5] == 0:
                    cc.on_give_up(entry[3])  # no longer in flight as far as the window goes
            t.inflight.clear()
        key = (t.dst, t.message_id)
        self._transfers.pop(key, None)
        self._finished[key] = t.status()
        while len(self._finished) > 4096:
            self._finished.popitem(last=False)
        if state == "done":
            self.stats.transfers_completed += 1
        else:
            self.stats.transfers_failed += 1

    def _take_tokens(self, now: float, nbytes: int) -> bool:
        rate = self.config.rate_limit_bps
        if math.isinf(rate):
            return True
        burst = 16.0 * 8 * (self.config.max_fragment_payload + 64)  # bits
        if self._tokens_at is None:
            self._tokens_at, self._tokens = now, burst
        self._tokens = min(burst, self._tokens + (now - self._tokens_at) * rate)
        self._tokens_at = now
        if self._tokens < nbytes * 8:
            return False
        self._tokens -= nbytes * 8
        return True

    def _send_fragment(self, t: _Transfer, idx: int, now: float) -> None:
        nbytes = len(t.frags[idx]) + OVERHEAD
        kind, snap = 0, None
        if self._cc_on:
            in_window = t.count > self.config.cc_priority_max_fragments
            kind = 0 if in_window else 3
            snap = self._cc_for(t.dst).on_send(now, nbytes, in_window)
        self._emit(t.dst, t.msg_type, FLAG_RELIABLE, t.message_id, idx, t.count, t.frags[idx])
        entry = t.inflight.get(idx)
        if entry is None:
            t.inflight[idx] = [now, 1, now, nbytes, snap, kind]
        else:
            entry[0] = now
            entry[1] += 1
            entry[4] = snap
            entry[5] = kind
            self.stats.retransmissions += 1
            self.stats.bytes_retransmitted += nbytes
        t.sent += 1
        self.stats.fragments_sent += 1

    def _pump(self, now: float) -> None:
        cfg = self.config
        active: dict[int, int] = {}  # peer -> multi-fragment transfers already on the wire
        for t in self._transfers.values():
            if t.count > 1 and (t.sent > 0 or t.state == "querying"):
                active[t.dst] = active.get(t.dst, 0) + 1
        blocked: set[int] = set()  # peers whose bulk lane ran into the congestion window or pacing
        # Smallest transfers first: a pose or encoding must not queue behind a 30 MB submap.
        for t in sorted(self._transfers.values(), key=lambda t: t.count - t.n_acked):
            if now - t.started > cfg.transfer_timeout_s:
                self._finish(t, "failed", now, "transfer_timeout_s exceeded")
                continue
            if t.count > 1 and t.sent == 0 and t.state == "sending":
                if active.get(t.dst, 0) >= cfg.max_multifragment_per_peer:
                    t.last_progress = now  # waiting is not stalling
                    continue
                active[t.dst] = active.get(t.dst, 0) + 1
            if t.state == "querying":
                if now >= t.query_due:
                    if t.query_tries >= cfg.query_retries:
                        t.state = "sending"  # the receiver is silent: send everything
                    else:
                        self._send_control(TransferQuery(t.message_id, t.count, t.msg_type), t.dst)
                        self.stats.queries_sent += 1
                        t.query_tries += 1
                        t.query_due = now + min(cfg.max_rto_s,
                                                self._peer(t.dst).effective_rto * cfg.backoff ** (t.query_tries - 1))
                if t.state == "querying":
                    continue
            r = self._pump_transfer(t, now)
            if r is False:
                return  # out of pacing tokens: nothing else may send either
            if r is _BLOCKED:
                blocked.add(t.dst)
        if self._cc_on:
            # A peer whose bulk lane was not held back had nothing more to send: its rate samples
            # until that data is acked say how fast the sender was, not the path (BBR's app-limited).
            for peer, cc in self._cc.items():
                if peer not in blocked and cc.inflight < cc.cwnd:
                    cc.mark_app_limited()

    def _pump_transfer(self, t: _Transfer, now: float):
        """Send what ``t`` may send now. Returns True, False (out of the endpoint's rate-limit
        tokens: stop everything) or _BLOCKED (the peer's congestion window or pacing holds its
        bulk lane; other peers and the priority lane go on)."""
        cfg = self.config
        if now - t.last_progress > cfg.stall_timeout_s:
            self._finish(t, "failed", now, f"no fragment acknowledged for {cfg.stall_timeout_s} s")
            return True
        # Retransmissions first: the oldest holes are what hold the window back.
        # RACK (RFC 8985): a fragment is lost once one sent more than a reordering window after
        # it has been acked. That needs acks, i.e. a live path, so it is never throttled by the
        # timeout logic: on a lossy but live link every loss is repaired about one round trip later.
        # Timeouts catch the rest (an outage, the tail of a transfer): each resends the oldest
        # timed-out fragments (32, then 2) and doubles the path's RTO (RttEstimator.timed_out, kept
        # until a valid sample), so a dead path costs two datagrams per backoff period. After
        # two timeouts in a row without progress no new data goes out until a probe is
        # answered. Any newly acked fragment resets the transfer's level (in _apply_ack).
        # With congestion control, fragments found lost are marked (and leave the window) at
        # once; retransmissions and new data of a bulk transfer then wait for the window and
        # the pacer, those of a small transfer (the priority lane) do not.
        est = self._peer(t.dst)
        rto = est.effective_rto
        reo_wnd = est.min_rtt / 4.0 if math.isfinite(est.min_rtt) else 0.0
        lost_before = t.rack_time - reo_wnd
        cc = self._cc_for(t.dst) if self._cc_on else None
        priority = cc is None or t.count <= cfg.cc_priority_max_fragments
        resend, timed = [], []
        on_wire = 0  # fragments of t in flight and not found lost
        if priority:  # no congestion control, or the priority lane (not in the window): as before
            for idx, entry in t.inflight.items():
                sent_at = entry[0]
                if sent_at < lost_before:
                    resend.append((sent_at, idx))
                elif now - sent_at >= rto:
                    timed.append((sent_at, idx))
        else:
            for idx, entry in t.inflight.items():
                sent_at = entry[0]
                if entry[5]:
                    resend.append((sent_at, idx))
                elif sent_at < lost_before:
                    entry[5] = 1
                    cc.on_lost(entry[3])
                    resend.append((sent_at, idx))
                else:
                    on_wire += 1
                    if now - sent_at >= rto:
                        timed.append((sent_at, idx))
        if timed and now >= t.probe_after:
            timed.sort()
            # At most 32 of the oldest (2 once the path looks dead): a timeout is as often a
            # queue longer than the RTO as a loss, and resending a whole timed-out window
            # (256) into a bandwidth-capped queue doubled the queue and the upload's bytes.
            # The tail of a transfer (few in flight) is still resent at once; once acks of
            # the resent ones come back, RACK finds the rest.
            chosen = timed[:32] if t.backoff_level == 0 else timed[:2]
            if not priority:
                for _, idx in chosen:
                    entry = t.inflight[idx]
                    entry[5] = 2
                    cc.on_give_up(entry[3])
                    on_wire -= 1
            resend += chosen
            t.backoff_level = min(t.backoff_level + 1, cfg.max_backoff_steps)
            est.timed_out(now)
            t.probe_after = now + est.effective_rto
        resend.sort()
        for _, idx in resend:
            if not priority and not cc.can_send(now, len(t.frags[idx]) + OVERHEAD):
                if self._may_probe(t, now, on_wire, est):
                    # A probe: new data if there is any (its ack gives an RTT sample), else this.
                    new = self._next_new_index(t)
                    if not self._take_tokens(now, len(t.frags[idx if new is None else new])):
                        return False
                    self._send_fragment(t, idx if new is None else new, now)
                    if new is not None:
                        t.next_new = new + 1
                return self._held_back(t, now, on_wire)
            if not self._take_tokens(now, len(t.frags[idx])):
                return False
            self._send_fragment(t, idx, now)
            on_wire += 1
        if t.n_acked == t.count and not t.inflight:
            # Every fragment was reported held, but no Ack said "complete" (lost, or the
            # receiver dropped fragments since): ask for its current state, with backoff.
            if now >= t.probe_after:
                self._send_control(TransferQuery(t.message_id, t.count, t.msg_type), t.dst)
                self.stats.completion_probes += 1
                t.backoff_level = min(t.backoff_level + 1, cfg.max_backoff_steps)
                t.probe_after = now + min(cfg.max_rto_s, rto * cfg.backoff ** t.backoff_level)
            return True
        if t.backoff_level > 1:
            return True  # the path looks dead: no new data until a probe is answered
        limit = min(t.count, t.cum_acked + ACK_SPAN)
        while len(t.inflight) < cfg.window and t.next_new < limit:
            idx = t.next_new
            if t.acked[idx]:
                t.next_new += 1
                continue
            if not priority and not cc.can_send(now, len(t.frags[idx]) + OVERHEAD):
                if self._may_probe(t, now, on_wire, est):
                    if not self._take_tokens(now, len(t.frags[idx])):
                        return False
                    self._send_fragment(t, idx, now)
                    t.next_new += 1
                return self._held_back(t, now, on_wire)
            if not self._take_tokens(now, len(t.frags[idx])):
                return False
            self._send_fragment(t, idx, now)
            on_wire += 1
            t.next_new += 1
        return True

    def _next_new_index(self, t: _Transfer) -> int | None:
        """The next never-acked fragment new data would send, if the window allows one."""
        if t.backoff_level > 1 or len(t.inflight) >= self.config.window:
            return None
        limit = min(t.count, t.cum_acked + ACK_SPAN)
        while t.next_new < limit and t.acked[t.next_new]:
            t.next_new += 1
        return t.next_new if t.next_new < limit else None

    def _may_probe(self, t: _Transfer, now: float, on_wire: int, est: RttEstimator) -> bool:
        """The window is full: may ``t`` send one fragment anyway, as a probe (cc_max_probes)?"""
        if on_wire <= 0 or t.probes >= self.config.cc_max_probes or est.srtt is None:
            return False
        if now - max(t.last_progress, t.last_probe) < max(2.0 * est.srtt, self.config.min_rto_s):
            return False
        t.probes += 1
        t.last_probe = now
        return True

    @staticmethod
    def _held_back(t: _Transfer, now: float, on_wire: int):
        if on_wire <= 0:
            t.last_progress = now  # waiting for the window (another transfer has it) is not stalling
        return _BLOCKED


_BLOCKED = object()
"""_pump_transfer's answer when congestion control holds a bulk transfer back."""
