"""Splitting encoded messages into datagram-sized fragments and putting them back together.

The :class:`Reassembler` is the receiver's only per-sender memory of partial messages, so it
is where a hostile or buggy peer could exhaust memory. Everything is bounded: fragment counts
against the message type's size limit, bytes per sender, bytes in total, partial messages per
sender, and an (injected-clock) timeout for partial messages nobody finishes. Partial state
outlives a disconnect until that timeout, which is what makes uploads resumable: the receiver
can report which fragments it holds (:meth:`Reassembler.status`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cgsim.comms.codec import MAX_PAYLOAD, PacketHeader
from cgsim.comms.errors import FragmentError, OversizedError

MiB = 1 << 20


def fragment_count(nbytes: int, max_fragment_payload: int = MAX_PAYLOAD) -> int:
    """Fragments needed for ``nbytes`` of payload (an empty payload still takes one)."""
    return max(1, -(-nbytes // max_fragment_payload))


def split_payload(payload: bytes, max_fragment_payload: int = MAX_PAYLOAD) -> list[bytes]:
    """Cut an encoded message into chunks of at most ``max_fragment_payload`` bytes.

    Deterministic in (payload, max_fragment_payload): a resumed upload regenerates the same
    fragment indices, so the receiver's partial state stays valid.
    """
    if not 1 <= max_fragment_payload <= MAX_PAYLOAD:
        raise ValueError(f"max_fragment_payload: expected 1..{MAX_PAYLOAD}, got {max_fragment_payload}")
    n = fragment_count(len(payload), max_fragment_payload)
    if n > 0xFFFFFFFF:
        raise OversizedError("payload: needs more than 2^32 fragments", field="payload")
    view = memoryview(payload)
    return [bytes(view[i * max_fragment_payload:(i + 1) * max_fragment_payload]) for i in range(n)]


@dataclass(frozen=True, slots=True)
class FragmentStatus:
    """What the receiver holds of one message.

    cumulative: every index below it is held. held_bitmap: bit i (LSB first) <=> fragment
    ``bitmap_base + i`` held, covering up to the highest index received (bitmap_base is a
    multiple of 8 at or below cumulative).
    """

    message_id: int
    msg_type: int
    fragment_count: int
    cumulative: int
    bitmap_base: int
    held_bitmap: bytes
    complete: bool

    def bitmap_window(self, base: int, max_bytes: int) -> bytes:
        """The held bits from ``base`` (a multiple of 8, >= bitmap_base), at most ``max_bytes``."""
        start = (base - self.bitmap_base) // 8
        return self.held_bitmap[start:start + max_bytes]


class _Partial:
    """Runtime state of one message being reassembled (mutable; not a message)."""

    __slots__ = ("msg_type", "count", "frags", "bits", "nbytes", "cumulative", "highest", "last_seen")

    def __init__(self, msg_type: int, count: int, now: float) -> None:
        self.msg_type = msg_type
        self.count = count
        self.frags: dict[int, bytes] = {}
        self.bits = bytearray((count + 7) // 8)
        self.nbytes = 0
        self.cumulative = 0
        self.highest = -1
        self.last_seen = now


@dataclass(slots=True)
class ReassemblyStats:
    """Counters (runtime state)."""

    fragments_accepted: int = 0
    fragments_duplicate: int = 0
    fragments_rejected: int = 0
    messages_completed: int = 0
    messages_expired: int = 0
    messages_evicted: int = 0


class Reassembler:
    """Collects fragments per (sender, message id) and returns whole payloads.

    max_message_bytes: cap on any message (256 MiB default), further capped per type by
    ``type_limit(msg_type)`` when given. max_inflight_per_sender: partial messages per sender;
    a new one evicts the least recently updated. max_bytes_per_sender / max_total_bytes: payload
    bytes buffered; exceeding them evicts least recently updated partials (never the one being
    added to). timeout_s: a partial untouched this long is dropped by :meth:`expire` (seconds
    of whatever clock the caller passes as ``now``). done_history: completed (sender, id) pairs
    remembered so a retransmitted fragment of a finished message is recognised, not redelivered.
    """

    def __init__(self, *, max_message_bytes: int = 256 * MiB, max_inflight_per_sender: int = 16,
                 max_bytes_per_sender: int | None = None, max_total_bytes: int = 1024 * MiB,
                 timeout_s: float = 120.0, max_fragment_payload: int = MAX_PAYLOAD,
                 type_limit: Callable[[int], int] | None = None, done_history: int = 4096) -> None:
        if max_message_bytes < 1 or max_inflight_per_sender < 1 or timeout_s <= 0:
            raise ValueError("max_message_bytes, max_inflight_per_sender and timeout_s must be positive")
        self.max_message_bytes = max_message_bytes
        self.max_inflight_per_sender = max_inflight_per_sender
        self.max_bytes_per_sender = max_bytes_per_sender or max_message_bytes
        self.max_total_bytes = max(max_total_bytes, max_message_bytes)
        self.timeout_s = timeout_s
        self.max_fragment_payload = max_fragment_payload
        self.type_limit = type_limit
        self.done_history = done_history
        self.stats = ReassemblyStats()
        # OrderedDict as an LRU: the first entry is the least recently updated partial.
        self._partials: OrderedDict[tuple[int, int], _Partial] = OrderedDict()
        self._sender_bytes: dict[int, int] = {}
        self._sender_count: dict[int, int] = {}
        self._total_bytes = 0
        self._done: OrderedDict[tuple[int, int], tuple[int, int, float]] = OrderedDict()

    # -- receiving ----------------------------------------------------------------------------
    def add(self, header: PacketHeader, payload: bytes, now: float) -> bytes | None:
        """Store one fragment; return the whole message payload when it completes, else None.

        Duplicates (also of an already completed message) return None. Raises FragmentError if
        the fragment contradicts earlier ones (count, type) or breaks a limit.
        """
        key = (header.sender, header.message_id)
        count, idx = header.fragment_count, header.fragment_index
        if key in self._done:
            done_type, done_count, _ = self._done[key]
            if (done_type, done_count) != (header.msg_type, count):
                self.stats.fragments_rejected += 1
                raise FragmentError(f"message_id {header.message_id}: completed earlier with a different "
                                    f"type/count", field="message_id")
            self.stats.fragments_duplicate += 1
            return None
        if len(payload) > self.max_fragment_payload or (idx < count - 1 and not payload):
            self.stats.fragments_rejected += 1
            raise FragmentError(f"fragment {idx}/{count}: payload of {len(payload)} bytes is not a valid fragment",
                                field="size")
        part = self._partials.get(key)
        if part is None:
            limit = self.max_message_bytes
            if self.type_limit is not None:
                limit = min(limit, self.type_limit(header.msg_type))
            if count > -(-limit // self.max_fragment_payload):
                self.stats.fragments_rejected += 1
                raise FragmentError(f"fragment_count: {count} fragments exceed the {limit}-byte limit for "
                                    f"type {header.msg_type}", field="fragment_count")
            if count == 1:  # fast path: single-datagram messages need no state
                if header.reliable:
                    # Only a reliable message is ever retransmitted (and so could be redelivered);
                    # pose updates and heartbeats would just flush the bounded record.
                    self._remember_done(key, header.msg_type, 1, now)
                self.stats.fragments_accepted += 1
                self.stats.messages_completed += 1
                return payload
            self._make_room_for_new(header.sender)
            part = _Partial(header.msg_type, count, now)
            self._partials[key] = part
            self._sender_count[header.sender] = self._sender_count.get(header.sender, 0) + 1
        elif part.count != count or part.msg_type != header.msg_type:
            self.stats.fragments_rejected += 1
            raise FragmentError(f"message_id {header.message_id}: fragment says count={count} type="
                                f"{header.msg_type}, earlier fragments said count={part.count} type={part.msg_type}",
                                field="fragment_count")
        self._partials.move_to_end(key)
        part.last_seen = now
        if part.bits[idx >> 3] & (1 << (idx & 7)):
            self.stats.fragments_duplicate += 1
            return None
        part.bits[idx >> 3] |= 1 << (idx & 7)
        part.frags[idx] = payload
        part.nbytes += len(payload)
        part.highest = max(part.highest, idx)
        self._sender_bytes[header.sender] = self._sender_bytes.get(header.sender, 0) + len(payload)
        self._total_bytes += len(payload)
        self.stats.fragments_accepted += 1
        while part.cumulative < count and part.cumulative in part.frags:
            part.cumulative += 1
        if part.cumulative == count:
            self._drop(key)
            self._remember_done(key, part.msg_type, count, now)
            self.stats.messages_completed += 1
            return b"".join(part.frags[i] for i in range(count))
        self._enforce_byte_limits(header.sender, keep=key)
        return None

    # -- querying -----------------------------------------------------------------------------
    def status(self, sender: int, message_id: int) -> FragmentStatus | None:
        """Fragments held of (sender, message_id): partial, complete (recent), or None if unknown."""
        key = (sender, message_id)
        if key in self._done:
            t, c, _ = self._done[key]
            return FragmentStatus(message_id, t, c, c, c - c % 8, b"", True)
        part = self._partials.get(key)
        if part is None:
            return None
        base = part.cumulative - part.cumulative % 8
        end = (part.highest + 1 + 7) // 8 if part.highest >= base else base // 8
        return FragmentStatus(message_id, part.msg_type, part.count, part.cumulative, base,
                              bytes(part.bits[base // 8:end]), False)

    def held_indices(self, sender: int, message_id: int) -> np.ndarray:
        """All fragment indices held of a partial message (empty if unknown)."""
        part = self._partials.get((sender, message_id))
        if part is None:
            return np.zeros(0, dtype=np.int64)
        return np.fromiter(sorted(part.frags), dtype=np.int64, count=len(part.frags))

    @property
    def buffered_bytes(self) -> int:
        return self._total_bytes

    def partial_count(self, sender: int | None = None) -> int:
        return len(self._partials) if sender is None else self._sender_count.get(sender, 0)

    # -- housekeeping -------------------------------------------------------------------------
    def expire(self, now: float) -> int:
        """Drop partials untouched for ``timeout_s`` and old done records; returns partials dropped."""
        stale = [k for k, p in self._partials.items() if now - p.last_seen > self.timeout_s]
        for k in stale:
            self._drop(k)
        self.stats.messages_expired += len(stale)
        while self._done:
            k, (_, _, t) = next(iter(self._done.items()))
            if now - t <= self.timeout_s:
                break
            self._done.popitem(last=False)
        return len(stale)

    def discard(self, sender: int, message_id: int) -> bool:
        """Forget a partial or completed (sender, message_id); True if there was one.

        Used when a sender announces (TransferQuery) a different message under an id the
        receiver still remembers, e.g. after the sender restarted its id counter.
        """
        key = (sender, message_id)
        found = False
        if key in self._partials:
            self._drop(key)
            found = True
        if self._done.pop(key, None) is not None:
            found = True
        return found

    def forget_sender(self, sender: int) -> None:
        """Drop all partial state of a sender (e.g. after Bye)."""
        for k in [k for k in self._partials if k[0] == sender]:
            self._drop(k)

    def _remember_done(self, key, msg_type: int, count: int, now: float) -> None:
        self._done[key] = (msg_type, count, now)
        self._done.move_to_end(key)
        while len(self._done) > self.done_history:
            self._done.popitem(last=False)

    def _drop(self, key) -> None:
        part = self._partials.pop(key)
        sender = key[0]
        self._sender_bytes[sender] -= part.nbytes
        self._sender_count[sender] -= 1
        self._total_bytes -= part.nbytes

    def _make_room_for_new(self, sender: int) -> None:
        while self._sender_count.get(sender, 0) >= self.max_inflight_per_sender:
            victim = next(k for k in self._partials if k[0] == sender)
            self._drop(victim)
            self.stats.messages_evicted += 1

    def _enforce_byte_limits(self, sender: int, keep) -> None:
        while self._sender_bytes.get(sender, 0) > self.max_bytes_per_sender:
            victim = next((k for k in self._partials if k[0] == sender and k != keep), None)
            if victim is None:
                break
            self._drop(victim)
            self.stats.messages_evicted += 1
        while self._total_bytes > self.max_total_bytes:
            victim = next((k for k in self._partials if k != keep), None)
            if victim is None:
                break
            self._drop(victim)
            self.stats.messages_evicted += 1
