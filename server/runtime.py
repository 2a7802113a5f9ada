"""The collaboration server's core loop: registry, encoding broadcast, submap collection.

Transport-agnostic and clock-driven: :class:`CollabServer` owns no socket and no thread of
its own (except an optional merge worker). The caller builds a ReliableEndpoint over any
Channel (SimulatedNetwork in tests and benchmarks, UDP in ``server.service``) and calls
:meth:`CollabServer.step` as often as it likes; every time-dependent decision reads the
endpoint's injected clock, so a mission over a SimulatedNetwork is deterministic.

    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=0, default=LinkConfig(loss=0.5))
    ep = make_endpoint(net.endpoint(SERVER_ID), key, clock, state_dir="state")
    srv = CollabServer(ServerConfig(), ep, merge_stage=GlobalMapStage("out"), state_dir="state")
    while ...: clock.advance(0.005); srv.step()
    srv.close()

What a step does (paper, supplementary "Message passing"): deliver arrivals (Init registers an
agent with its own intrinsics; KeyframeEncoding is cached and queued for every *other*
registered agent; Submap is persisted, decoded and handed to the merge stage), then fan out
queued encodings as reliable unicasts, track their acks, update liveness, and periodically
flush state to ``state_dir`` (server.store). Every handler runs under a try/except that
counts the failure (server.guard): one bad message never stops the server.
"""

from __future__ import annotations

import dataclasses

import logging
import queue
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cgsim.comms import (
    AlignmentTrigger,
    Bye,
    DepthReply,
    DepthRequest,
    Heartbeat,
    Init,
    KeyframeEncoding,
    PoseUpdate,
    REFUSAL_ID_IN_USE,
    REFUSAL_ID_STALE,
    REFUSAL_SUBMAP_CONFLICT,
    SERVER_ID,
    QueueFullError,
    Received,
    ReliableConfig,
    ReliableEndpoint,
    Submap,
)
from cgsim.comms.codec import OVERHEAD, MAX_PAYLOAD

from .encoding_cache import EncodingCache
from .guard import Guard, GuardConfig, GuardedChannel
from .registry import LEFT, AddressBinding, AgentRegistry, IdClash
from .store import (
    CounterReservation,
    EncodingLog,
    SpoolingReassembler,
    StoreError,
    SubmapStore,
    endpoint_counters,
    make_spooling_reassembler,
    read_json,
    write_json,
)

log = logging.getLogger(__name__)

__all__ = ["ServerConfig", "CollabServer", "SubmapDecodeError", "make_endpoint", "to_server_submap",
           "GlobalMapStage", "ServerStats"]


@dataclass(frozen=True, slots=True)
class ServerConfig:
    """Tuning of the collaboration server. Durations in seconds of the injected clock."""

    liveness_timeout_s: float = 10.0
    """An agent not heard (any authenticated datagram) for this long gets no broadcasts until it is."""
    max_inflight_per_agent: int = 64
    """Encoding transfers in flight towards one agent (a late joiner's backlog is paced by this)."""
    transfer_headroom: int = 64
    """Endpoint transfer slots kept free for non-broadcast traffic (acks need none; Byes do)."""
    status_interval_s: float = 0.02
    """How often the acks of in-flight encodings are collected."""
    flush_interval_s: float = 1.0
    """How often registry, delivery state and the encoding log are written to ``state_dir``."""
    partial_timeout_s: float = 600.0
    """How long a partial upload is kept for its sender to resume it (also across restarts)."""
    pre_init_buffer: int = 32
    """Messages kept from an agent whose Init has not arrived yet (reordering under loss)."""
    id_handover_s: float = 2.0
    """A live agent's id heard from a new address is held this long: if the old address speaks
    meanwhile, two processes share the id (a clash; the newcomer is refused), else the agent
    moved (a restart, a new port) and the new address takes over (server.registry.AddressBinding)."""
    merge_in_background: bool = True
    """Run the merge stage in a worker thread (alignment takes seconds; the network must not wait)."""
    remerge_on_restart: bool = True
    """A restarted server hands the stored submaps to its (fresh) merge stage again."""
    reliable: ReliableConfig = ReliableConfig(max_transfers=4096)
    """ARQ settings of the server endpoint built by :func:`make_endpoint`."""
    guard: GuardConfig = GuardConfig()
    """Flood protection (server.guard)."""

    def __post_init__(self) -> None:
        for name in ("liveness_timeout_s", "status_interval_s", "flush_interval_s", "partial_timeout_s",
                     "id_handover_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ServerConfig.{name}: expected > 0, got {getattr(self, name)!r}")
        if self.max_inflight_per_agent < 1 or self.pre_init_buffer < 0 or self.transfer_headroom < 0:
            raise ValueError("ServerConfig.max_inflight_per_agent >= 1, pre_init_buffer/transfer_headroom >= 0")


class SubmapDecodeError(ValueError):
    """A Submap message that passed the codec but whose contents do not decode (names the field)."""


@dataclass(slots=True)
class ServerStats:
    """Counters of one server run (runtime state)."""

    steps: int = 0
    messages: Counter = field(default_factory=Counter)
    encodings_cached: int = 0
    encodings_duplicate: int = 0
    encodings_sent: int = 0
    encodings_delivered: int = 0
    fanout_bytes: int = 0
    submaps_received: int = 0
    submaps_duplicate: int = 0
    submaps_rejected: int = 0
    submaps_merged: int = 0
    merge_errors: int = 0
    pose_updates: int = 0
    alignment_triggers: int = 0
    depth_requests: int = 0
    depth_replies: int = 0
    flushes: int = 0
    handle_seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"steps": self.steps, "messages": dict(self.messages), "encodings_cached": self.encodings_cached,
                "encodings_duplicate": self.encodings_duplicate, "encodings_sent": self.encodings_sent,
                "encodings_delivered": self.encodings_delivered, "fanout_bytes": self.fanout_bytes,
                "submaps_received": self.submaps_received, "submaps_duplicate": self.submaps_duplicate,
                "submaps_rejected": self.submaps_rejected, "submaps_merged": self.submaps_merged,
                "merge_errors": self.merge_errors, "pose_updates": self.pose_updates,
                "alignment_triggers": self.alignment_triggers, "depth_requests": self.depth_requests,
                "depth_replies": self.depth_replies, "flushes": self.flushes}


def make_endpoint(channel, key: bytes, clock, *, state_dir: str | Path | None = None,
                  config: ServerConfig | None = None) -> ReliableEndpoint:
    """The server's ReliableEndpoint (node SERVER_ID = 32) over ``channel``.

    With ``state_dir``: Submap uploads in progress are spooled to ``state_dir/partials`` and
    restored (so a restarted server resumes them), and the sequence / message-id counters
    start above the ceiling reserved by the previous run (server.store.CounterReservation),
    so agents do not reject the restarted server as a replayer.
    """
    cfg = config or ServerConfig()
    init_seq = init_mid = 0
    reassembler = None
    if state_dir is not None:
        root = Path(state_dir)
        root.mkdir(parents=True, exist_ok=True)
        init_seq, init_mid = CounterReservation(root / "endpoint.json").initial()
        reassembler = make_spooling_reassembler(root / "partials", timeout_s=cfg.partial_timeout_s)
        n = reassembler.restore(clock())
        if n:
            log.info("restored %d spooled fragments of partial uploads", n)
    else:
        from cgsim.comms import Reassembler
        from cgsim.comms.messages import max_message_size

        reassembler = Reassembler(type_limit=max_message_size, max_fragment_payload=MAX_PAYLOAD,
                                  timeout_s=cfg.partial_timeout_s)
    return ReliableEndpoint(SERVER_ID, channel, key, clock, config=cfg.reliable, reassembler=reassembler,
                            initial_sequence=init_seq, initial_message_id=init_mid)


# --------------------------------------------------------------------------------------------
def _decode_image(data: bytes, i: int):
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise SubmapDecodeError(f"Submap.keyframe_images[{i}]: not a decodable JPEG/PNG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def to_server_submap(msg: Submap, agent_name: str,
                     keyframes: dict[float, tuple[int, np.ndarray]] | None = None):
    """comms Submap -> server.submap.Submap (the merge stage's input).

    Gaussians via cgsim.splat.compact.decode_compact, images via OpenCV (RGB uint8 [K, H, W, 3],
    which must match the intrinsics), poses [K, 4, 4] float64, encodings [K, D] renormalised.
    ``keyframes`` (timestamp -> (keyframe id, descriptor), from the encoding cache) supplies the
    keyframe ids, which the wire format does not carry, and the encodings when D = 0.
    Raises SubmapDecodeError naming what is wrong.
    """
    from cgsim.splat.compact import CompactFormatError, decode_compact

    from .submap import Submap as ServerSubmap, SubmapError

    k = len(msg.keyframe_images)
    if k == 0:
        raise SubmapDecodeError("Submap.keyframe_images: no keyframes (the merge stage needs at least one)")
    try:
        gaussians = decode_compact(msg.gaussians)
    except CompactFormatError as exc:
        raise SubmapDecodeError(f"Submap.gaussians: {exc}") from exc
    images = [_decode_image(b, i) for i, b in enumerate(msg.keyframe_images)]
    K = msg.intrinsics
    for i, img in enumerate(images):
        if img.shape[:2] != (K.height, K.width):
            raise SubmapDecodeError(f"Submap.keyframe_images[{i}]: {img.shape[1]}x{img.shape[0]} does not match "
                                    f"the intrinsics {K.width}x{K.height}")
    keyframes = keyframes or {}
    ts = np.asarray(msg.keyframe_timestamps, dtype=np.float64)
    ids = np.array([keyframes.get(float(t), (i, None))[0] for i, t in enumerate(ts)], dtype=np.int64)
    enc = np.asarray(msg.keyframe_encodings, dtype=np.float32)
    if enc.shape[1] == 0:
        rows = [keyframes.get(float(t), (0, None))[1] for t in ts]
        if any(r is None for r in rows) or len({r.shape for r in rows}) != 1:
            raise SubmapDecodeError("Submap.keyframe_encodings: D = 0 and the cache lacks encodings for "
                                    "some keyframes")
        enc = np.stack(rows).astype(np.float32)
    norms = np.linalg.norm(enc, axis=1, keepdims=True)
    if np.any(norms == 0):
        raise SubmapDecodeError("Submap.keyframe_encodings: a zero row cannot be L2-normalised")
    enc = enc / norms
    try:
        return ServerSubmap(agent=agent_name, gaussians=gaussians, keyframe_ids=ids, timestamps=ts,
                            T_submap_cam=np.asarray(msg.keyframe_poses, dtype=np.float64),
                            images=np.stack(images), intrinsics=K, encodings=enc)
    except SubmapError as exc:
        raise SubmapDecodeError(str(exc)) from exc


class GlobalMapStage:
    """Adapter: the merge stage as a callable over server.merge.GlobalMap.

    Each submap is added (aligned and merged incrementally) and the global map is saved to
    ``out_dir`` (global_map.ply, global/agent_<i>.txt, pairs.json, summary.json).
    """

    def __init__(self, out_dir: str | Path | None, global_map=None) -> None:
        self.out_dir = None if out_dir is None else Path(out_dir)
        self._gm = global_map

    @property
    def global_map(self):
        if self._gm is None:
            from .merge import GlobalMap

            self._gm = GlobalMap()
        return self._gm

    def __call__(self, submap) -> None:
        self.global_map.add(submap)
        if self.out_dir is not None:
            self.global_map.save(self.out_dir)


class _MergeRunner:
    """Runs the merge stage inline or on one worker thread, counting outcomes."""

    def __init__(self, stage: Callable | None, background: bool, stats: ServerStats) -> None:
        self.stage, self.stats = stage, stats
        self._q: queue.Queue | None = None
        self._t: threading.Thread | None = None
        if stage is not None and background:
            self._q = queue.Queue()
            self._t = threading.Thread(target=self._loop, name="cgsim-merge", daemon=True)
            self._t.start()

    def submit(self, submap) -> None:
        if self.stage is None:
            return
        if self._q is None:
            self._run(submap)
        else:
            self._q.put(submap)

    def _run(self, submap) -> None:
        try:
            self.stage(submap)
            self.stats.submaps_merged += 1
        except Exception as exc:  # the merge stage is someone else's code: never fatal here
            self.stats.merge_errors += 1
            log.exception("merge stage failed on submap %s: %s", getattr(submap, "agent", "?"), exc)

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            self._run(item)

    def pending(self) -> int:
        return 0 if self._q is None else self._q.qsize()

    def close(self, timeout: float | None = 30.0) -> None:
        if self._t is not None:
            self._q.put(None)
            self._t.join(timeout)
            self._t = None


def _bye(reason: str) -> Bye:
    """A Bye whose reason fits its str8 (255 bytes; a long host name must not make it fail)."""
    return Bye(reason.encode()[:255].decode(errors="ignore"))


def _address_text(addr) -> str:
    """(host, port) as host:port; anything else (a simulated node id) as it prints."""
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def _encoding_wire_bytes(msg: KeyframeEncoding) -> int:
    d = int(msg.descriptor.shape[0])
    n = 16 + (2 * d if msg.quantization == "float16" else d + 4)
    frags = max(1, -(-n // MAX_PAYLOAD))
    return n + frags * OVERHEAD


# --------------------------------------------------------------------------------------------
class CollabServer:
    """The server core (module docstring).

    config: ServerConfig. endpoint: a ReliableEndpoint with node id SERVER_ID (see :func:`make_endpoint`);
    its channel is wrapped in a GuardedChannel. merge_stage: a callable taking a
    server.submap.Submap (e.g. :class:`GlobalMapStage`), or None to only collect.
    state_dir: where state is persisted and, if present, restored from (server.store).
    """

    def __init__(self, config: ServerConfig, endpoint: ReliableEndpoint, merge_stage: Callable | None = None,
                 state_dir: str | Path | None = None, depth_service=None) -> None:
        if endpoint.node_id != SERVER_ID:
            raise ValueError(f"endpoint: the server must be node {SERVER_ID}, got {endpoint.node_id}")
        self.config = config
        self.endpoint = endpoint
        self.clock = endpoint.clock
        self.guard = Guard(config.guard)
        if not isinstance(endpoint.channel, GuardedChannel):
            endpoint.channel = GuardedChannel(endpoint.channel, self.guard)
        else:
            endpoint.channel.guard = self.guard
        self.registry = AgentRegistry(config.liveness_timeout_s)
        self.depth_service = depth_service
        """server.depth_service.DepthService answering DepthRequests, or None (they are counted)."""
        self.cache = EncodingCache()
        self.stats = ServerStats()
        self.poses: dict[tuple[int, int], tuple[int, float, tuple]] = {}
        self.pose_updates_by_agent: Counter = Counter()  # PoseUpdates handled, per agent id
        self.triggers: list[AlignmentTrigger] = []
        self._pre_init: dict[int, list[Received]] = {}
        self._merge = _MergeRunner(merge_stage, config.merge_in_background, self.stats)
        self.state_dir = None if state_dir is None else Path(state_dir)
        self.store: SubmapStore | None = None
        self._enc_log: EncodingLog | None = None
        self._reservation: CounterReservation | None = None
        self.submaps: dict[tuple[int, int], int] = {}  # (agent, submap id) -> payload bytes
        self._submap_crc: dict[tuple[int, int], int] = {}  # ... -> CRC-32 of the payload
        self._conflicts: set[tuple[int, int, int]] = set()  # (agent, submap id, CRC) refused (one per distinct upload)
        self.addresses = AddressBinding(config.id_handover_s, forget_s=config.liveness_timeout_s)
        self.id_clashes: list[IdClash] = []  # every clash noticed, oldest first (at most 1000)
        self._refusals: list[tuple[int, str]] = []  # (agent, Bye reason) to send after this poll
        endpoint.sender_filter = self._check_sender
        endpoint.message_filter = self._accept_message
        now = self.clock()
        self._next_flush = now + config.flush_interval_s
        self._next_status = now
        self._next_liveness = now
        self._dirty = False
        self._closed = False
        if self.state_dir is not None:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            self.store = SubmapStore(self.state_dir)
            self._enc_log = EncodingLog(self.state_dir / "encodings.log")
            self._reservation = CounterReservation(self.state_dir / "endpoint.json")
            self._restore(now)
            self._reservation.check(*endpoint_counters(endpoint))

    # -- persistence ---------------------------------------------------------------------------
    def _restore(self, now: float) -> None:
        d = read_json(self.state_dir / "registry.json", None)
        if d is not None:
            self.registry = AgentRegistry.from_dict(d.get("registry", {}), self.config.liveness_timeout_s)
            for rec in self.registry.agents.values():
                # Clock values of the previous process mean nothing now: a fresh liveness window.
                rec.last_heard = now
                if rec.state != LEFT:
                    rec.state = "active"
        for t, msg in self._enc_log.read():
            if self.cache.add(int(msg.agent_id), msg, t) is not None:
                self.stats.encodings_cached += 1
        if d is not None:
            self.cache.delivery_from_dict(d.get("delivery", {}))
        for agent, sid in self.store.keys():
            try:
                msg = self.store.load(agent, sid)
            except StoreError as exc:
                log.error("%s", exc)
                self.guard.count("store_unreadable")
                continue
            payload = msg.encode()
            self.submaps[(agent, sid)] = len(payload)
            self._submap_crc[(agent, sid)] = zlib.crc32(payload)
            rec = self.registry.get(agent)
            if rec is not None and sid not in rec.submaps:
                rec.submaps.append(sid)
            if self.config.remerge_on_restart:
                self._decode_and_merge(agent, msg)
        if d is not None or self.cache.entries or self.submaps:
            log.info("restored %d agents, %d encodings, %d submaps from %s", len(self.registry),
                     len(self.cache), len(self.submaps), self.state_dir)

    def flush(self, fsync: bool = False) -> None:
        """Write registry, delivery state and counters; push the encoding log to the OS."""
        if self.state_dir is None:
            return
        self._enc_log.flush(fsync=fsync)
        reasm = self.endpoint.reassembler
        if isinstance(reasm, SpoolingReassembler):
            reasm.flush()
        write_json(self.state_dir / "registry.json",
                   {"registry": self.registry.to_dict(), "delivery": self.cache.delivery_to_dict(),
                    "stats": self.stats.to_dict(), "guard": self.guard.snapshot(self.endpoint.stats),
                    "submaps": sorted([list(k) for k in self.submaps])}, fsync=fsync)
        self.stats.flushes += 1
        self._dirty = False

    def close(self) -> None:
        """Final flush (fsynced), stop the merge worker, close files. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._reservation is not None:
            self._reservation.check(*endpoint_counters(self.endpoint))
        self.flush(fsync=True)
        self._merge.close()
        if self._enc_log is not None:
            self._enc_log.close()
        reasm = self.endpoint.reassembler
        if isinstance(reasm, SpoolingReassembler):
            reasm.close()

    # -- the loop ------------------------------------------------------------------------------
    def step(self) -> int:
        """One pass: receive and handle, fan out, track acks, liveness, periodic flush.

        Returns the number of messages delivered by the endpoint in this step.
        """
        now = self.clock()
        self.stats.steps += 1
        try:
            received = self.endpoint.poll()
        except Exception as exc:  # a transport error (e.g. a socket error) is counted, not fatal
            self.guard.handler_failed("poll", exc)
            received = []
        t0 = time.perf_counter()
        for r in received:
            self._dispatch(r, now)
        self.stats.handle_seconds += time.perf_counter() - t0
        try:
            self._send_refusals()
        except Exception as exc:
            self.guard.handler_failed("refusal", exc)
        try:
            if now >= self._next_liveness:
                self._liveness(now)
                self._next_liveness = now + min(0.5, self.config.liveness_timeout_s / 4)
            if now >= self._next_status:
                self._collect_acks()
                self._next_status = now + self.config.status_interval_s
            self._fan_out()
            if self._reservation is not None:
                self._reservation.check(*endpoint_counters(self.endpoint))
            if now >= self._next_flush:
                self.flush()
                self._next_flush = now + self.config.flush_interval_s
        except Exception as exc:  # a bug in our own housekeeping must not end the mission either
            self.guard.handler_failed("housekeeping", exc)
        return len(received)

    def run_forever(self, should_stop: Callable[[], bool], wait: Callable[[float], None] = time.sleep,
                    idle_s: float = 0.005) -> None:
        """Step until ``should_stop()``; ``wait(idle_s)`` between steps (e.g. a select on the socket)."""
        while not should_stop():
            n = self.step()
            if n == 0:
                wait(idle_s)

    # -- who may speak for an id ---------------------------------------------------------------
    def _check_sender(self, sender: int, addr, now: float, fresh: bool) -> bool:
        """The endpoint's sender filter: every authentic datagram, before the replay window.
        It runs inside the endpoint's poll, where an exception would drop the whole batch of
        completed messages (their senders already told "done"): a failure here accepts the
        datagram, as before this check existed, and is counted."""
        try:
            return self._check_sender_unguarded(sender, addr, now, fresh)
        except Exception as exc:  # noqa: BLE001 - nothing may escape into the endpoint's poll
            self.guard.handler_failed("sender_filter", exc)
            return True

    def _check_sender_unguarded(self, sender: int, addr, now: float, fresh: bool) -> bool:
        rec = self.registry.get(sender)
        verdict = self.addresses.check(sender, addr, now, fresh, None if rec is None else rec.state)
        if verdict == "ok":
            return True
        # counted here, not through guard.count: that logs each kind's first drop, and a clash
        # is logged once, with both addresses, in _send_refusals
        self.guard.counters["dropped_id_clash" if verdict == "refused" else "held_id_handover"] += 1
        return False

    def _send_refusals(self) -> None:
        """Tell refused newcomers (at their own address) and agents whose submap was refused."""
        for clash, new in self.addresses.take_refusals():
            n, who = clash.node_id, _address_text(clash.incumbent)
            if clash.live:
                reason = f"{REFUSAL_ID_IN_USE}: agent id {n} is already in use by another live agent at {who}"
            else:
                reason = (f"{REFUSAL_ID_STALE}: agent id {n} was used earlier in this mission (last from {who}) and "
                          f"this agent's sequence numbers are behind that one's: the server takes every packet "
                          f"for a replay")
            if new:
                self.guard.counters["agent_id_clash" if clash.live else "agent_id_stale"] += 1
                self.id_clashes = self.id_clashes[-999:] + [clash]
                log.warning("agent id %d from %s refused: %s", n, _address_text(clash.newcomer),
                            reason.split(": ", 1)[1])
            # Unreliable, to the newcomer's address (the id's replies go to the incumbent); lost
            # ones are repeated while the newcomer keeps sending (AddressBinding.retell_s).
            self.endpoint.send_to_address(_bye(reason), clash.node_id, clash.newcomer)
        refusals, self._refusals = self._refusals, []
        for agent, reason in refusals:
            try:
                self.endpoint.send(_bye(reason), agent)
            except QueueFullError:
                self.guard.count("refusal_not_sent", detail=f"agent {agent}: {reason}")

    def _accept_message(self, r: Received, payload: bytes) -> bool:
        """The endpoint's message filter: a Submap whose (agent, submap id) is already stored with
        other bytes is refused, so its sender never sees it complete (it would think it uploaded).
        Guarded as ``_check_sender`` is: a failure accepts the message and is counted."""
        try:
            return self._accept_message_unguarded(r, payload)
        except Exception as exc:  # noqa: BLE001 - nothing may escape into the endpoint's poll
            self.guard.handler_failed("message_filter", exc)
            return True

    def _accept_message_unguarded(self, r: Received, payload: bytes) -> bool:
        m = r.message
        if not isinstance(m, Submap):
            return True
        key = (r.src, int(m.submap_id))
        if key not in self.submaps or self._same_submap(key, payload):
            return True
        self._submap_conflict(r.src, m, payload)
        return False

    def _same_submap(self, key: tuple[int, int], payload: bytes) -> bool:
        return self.submaps.get(key) == len(payload) and self._submap_crc.get(key) == zlib.crc32(payload)

    def _submap_conflict(self, src: int, m: Submap, payload: bytes) -> None:
        sid = int(m.submap_id)
        reason = (f"{REFUSAL_SUBMAP_CONFLICT}: submap {sid} of agent {src} differs from the one this server "
                  f"already stored ({self.submaps[(src, sid)]} B, this one {len(payload)} B); not stored")
        self._refusals.append((src, reason))
        seen = (src, sid, zlib.crc32(payload))
        if seen in self._conflicts:
            return  # a retransmission of a refused upload: told again, counted and kept once
        self._conflicts.add(seen)
        self.guard.counters["submap_conflict"] += 1
        log.warning("%s", reason.split(": ", 1)[1])
        if self.store is not None:
            try:
                self.store.put_rejected(src, sid, payload, reason)
            except OSError as exc:  # disk full: the refusal stands, only the evidence copy is lost
                self.guard.handler_failed("put_rejected", exc)

    # -- handlers ------------------------------------------------------------------------------
    def _dispatch(self, r: Received, now: float) -> None:
        name = type(r.message).__name__
        self.stats.messages[name] += 1
        if not self.guard.allow_message(r.src, now):
            return
        try:
            if isinstance(r.message, Init):
                self._on_init(r, now)
                return
            if r.src not in self.registry:
                self._buffer_pre_init(r)
                return
            self._handle(r, now)
        except Exception as exc:
            self.guard.handler_failed(name, exc)

    def _buffer_pre_init(self, r: Received) -> None:
        if isinstance(r.message, (Heartbeat, Bye)):
            return
        buf = self._pre_init.setdefault(r.src, [])
        if len(buf) >= self.config.pre_init_buffer:
            self.guard.count("unregistered_dropped", detail=f"node {r.src} sent {type(r.message).__name__} before Init")
            return
        buf.append(r)

    def _on_init(self, r: Received, now: float) -> None:
        rec, new = self.registry.register(r.src, r.message, now)
        self._dirty = True
        st = self.cache.state(r.src)
        if not new:
            # A second Init means the agent restarted and lost what it had received:
            # replay the whole backlog to it (it drops duplicates by (agent, keyframe id)).
            for mid in list(st.inflight):
                self.endpoint.cancel(mid, r.src)
            st.inflight.clear()
            st.retry.clear()
            st.cursor = 0
        for pending in self._pre_init.pop(r.src, []):
            try:
                self._handle(pending, now)
            except Exception as exc:
                self.guard.handler_failed(type(pending.message).__name__, exc)

    def _handle(self, r: Received, now: float) -> None:
        m = r.message
        rec = self.registry.get(r.src)
        if isinstance(m, KeyframeEncoding):
            e = self.cache.add(r.src, m, now)
            if e is None:
                self.stats.encodings_duplicate += 1
                return
            rec.encodings += 1
            self.stats.encodings_cached += 1
            if self._enc_log is not None:
                self._enc_log.append(now, e.message)
        elif isinstance(m, PoseUpdate):
            self.stats.pose_updates += 1
            self.pose_updates_by_agent[r.src] += 1
            if len(self.poses) < 1_000_000 or (r.src, m.keyframe_id) in self.poses:
                self.poses[(r.src, m.keyframe_id)] = (m.submap_id, m.timestamp, m.T_submap_cam)
        elif isinstance(m, Submap):
            self._on_submap(r.src, m)
        elif isinstance(m, AlignmentTrigger):
            self.stats.alignment_triggers += 1
            if len(self.triggers) < 100_000:
                self.triggers.append(m)
        elif isinstance(m, Bye):
            self.registry.leave(r.src, m.reason, now)
            self._drop_inflight(r.src)
            self._dirty = True
        elif isinstance(m, Heartbeat):
            pass  # liveness comes from the endpoint's last_heard
        elif isinstance(m, DepthRequest) and self.depth_service is not None:
            self._on_depth_request(r.src, m, rec)
        elif isinstance(m, (DepthRequest, DepthReply)):
            self.guard.count("unsupported_message", detail=f"{type(m).__name__} from node {r.src}")
        else:
            self.guard.count("unexpected_message", detail=f"{type(m).__name__} from node {r.src}")

    def _on_depth_request(self, src: int, m: DepthRequest, rec) -> None:
        """Depth on the server: the agent's image through the server's model, the depth back."""
        self.stats.depth_requests += 1
        try:
            reply = self.depth_service.reply(src, rec.intrinsics, m)
        except Exception as exc:  # noqa: BLE001 - a bad image or a failing model must not stop the server
            self.guard.count("depth_request_failed", detail=f"node {src}: {type(exc).__name__}: {exc}")
            return
        self.endpoint.send(reply, src)
        self.stats.depth_replies += 1

    def _on_submap(self, src: int, m: Submap) -> None:
        sid = int(m.submap_id)
        if m.agent_id != src:
            self.guard.count("submap_agent_mismatch", detail=f"node {src} sent a submap labelled agent {m.agent_id}")
        key = (src, sid)
        payload = m.encode()
        if key in self.submaps:
            # The same bytes again (a resumed upload the server had finished): nothing to do.
            # Other bytes got past the message filter in the same poll as the first: refused now.
            if self._same_submap(key, payload):
                self.stats.submaps_duplicate += 1
            else:
                self._submap_conflict(src, m, payload)
            return
        if self.store is not None:
            self.store.put(src, sid, payload)
        self.submaps[key] = len(payload)
        self._submap_crc[key] = zlib.crc32(payload)
        self.stats.submaps_received += 1
        if not self._decode_and_merge(src, m, payload):
            self.submaps.pop(key, None)
            self._submap_crc.pop(key, None)
            if self.store is not None:
                self.store.path(src, sid).unlink(missing_ok=True)
            return
        rec = self.registry.get(src)
        if rec is not None and sid not in rec.submaps:
            rec.submaps.append(sid)
        self._dirty = True
        log.info("submap %d of agent %d (%s): %d keyframes, %d bytes", sid, src, self.registry.name(src),
                 len(m.keyframe_images), len(payload))

    def _decode_and_merge(self, src: int, m: Submap, payload: bytes | None = None) -> bool:
        name = self.registry.name(src)
        rec = self.registry.get(src)
        if rec is not None and rec.submaps and int(m.submap_id) not in rec.submaps[:1]:
            name = f"{name}_submap{int(m.submap_id)}"
        try:
            sub = to_server_submap(m, name, self.cache.keyframe_lookup(src))
            if self.depth_service is not None:  # depth on the server: the keyframes' own depth, for the overlaps
                est = self.depth_service.depths_for(src, sub.keyframe_ids)
                if est:
                    sub = dataclasses.replace(sub, estimated_depths=est)
        except (SubmapDecodeError, ValueError) as exc:
            self.stats.submaps_rejected += 1
            self.guard.count("submap_decode_error", detail=f"agent {src} submap {m.submap_id}: {exc}")
            if self.store is not None:
                self.store.put_rejected(src, int(m.submap_id), payload if payload is not None else m.encode(),
                                        str(exc))
            return False
        self._merge.submit(sub)
        return True

    # -- broadcast -----------------------------------------------------------------------------
    def _fan_out(self) -> None:
        cfg = self.config
        room_total = cfg.reliable.max_transfers - cfg.transfer_headroom - self.endpoint.pending_transfers
        for dst in self.registry.active_ids():
            if room_total <= 0:
                return
            st = self.cache.state(dst)
            room = min(cfg.max_inflight_per_agent - len(st.inflight), room_total)
            if room <= 0:
                continue
            for e in self.cache.next_for(dst, room):
                try:
                    mid = self.endpoint.send(e.message, dst)
                except QueueFullError:
                    self.cache.unsent(dst, e.seq)
                    return
                self.cache.sent(dst, mid, e.seq)
                self.stats.encodings_sent += 1
                self.stats.fanout_bytes += _encoding_wire_bytes(e.message)
                room_total -= 1

    def _collect_acks(self) -> None:
        ep = self.endpoint
        for dst, st in self.cache.delivery.items():
            for mid in list(st.inflight):
                ts = ep.transfer_status(mid, dst)
                if ts is None or ts.state == "failed":
                    self.cache.failed(dst, mid)
                elif ts.state == "done":
                    self.cache.done(dst, mid)
                    self.stats.encodings_delivered += 1

    def _drop_inflight(self, dst: int) -> None:
        st = self.cache.state(dst)
        for mid in list(st.inflight):
            self.endpoint.cancel(mid, dst)
            self.cache.failed(dst, mid)

    def _liveness(self, now: float) -> None:
        self.addresses.expire(now)
        silent, back = self.registry.update_liveness(self.endpoint.last_heard, now)
        for nid in silent:
            self._drop_inflight(nid)  # stop probing a dead path; everything is retried on return
        if silent or back:
            self._dirty = True

    # -- introspection -------------------------------------------------------------------------
    def counters(self) -> dict:
        """Server, guard and endpoint counters in one flat dict."""
        out = self.stats.to_dict()
        out["guard"] = self.guard.snapshot(self.endpoint.stats)
        out["agents"] = {n: r.state for n, r in self.registry.agents.items()}
        out["merge_pending"] = self._merge.pending()
        return out

