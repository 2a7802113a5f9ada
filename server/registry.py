"""The agents the server knows: who sent an Init, with which camera, and whether they are alive.

Agents are keyed by their node id (0..31, the header's authenticated sender). Each agent may
have its own camera (heterogeneous intrinsics, the paper's reason for the Init message).
Liveness comes from the endpoint's ``last_heard`` (any authenticated datagram counts, acks and
heartbeats included): an agent silent for ``liveness_timeout_s`` is ``silent`` and receives no
broadcasts until it is heard again; ``Bye`` makes it ``left`` until its next Init.
A second Init from a known id is a reconnect (a restarted agent): counted, intrinsics updated.

:class:`AddressBinding` decides which source address speaks for an id, and notices two live
processes that claim the same one (an id clash, e.g. two ``cgsim agent`` left on the default
``--agent-id``) without mistaking a restart or a reconnect from a new port for one.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Hashable

from cgsim.comms import Init
from cgsim.types import CameraIntrinsics

log = logging.getLogger(__name__)

__all__ = ["AgentRecord", "AgentRegistry", "ACTIVE", "SILENT", "LEFT", "AddressBinding", "IdClash"]

ACTIVE, SILENT, LEFT = "active", "silent", "left"


@dataclass(slots=True)
class AgentRecord:
    """Runtime state of one registered agent (mutable; persisted as JSON by the server)."""

    node_id: int
    name: str
    intrinsics: CameraIntrinsics
    has_imu: bool
    software_version: str
    registered_at: float
    last_heard: float
    state: str = ACTIVE
    inits: int = 1
    """Init messages received: > 1 means the agent reconnected or restarted."""
    reconnects: int = 0
    """Times it came back from ``silent`` or ``left``."""
    submaps: list[int] = field(default_factory=list)
    encodings: int = 0
    bye_reason: str = ""

    def to_dict(self) -> dict:
        K = self.intrinsics
        return {"node_id": self.node_id, "name": self.name,
                "intrinsics": [K.width, K.height, K.fx, K.fy, K.cx, K.cy], "has_imu": self.has_imu,
                "software_version": self.software_version, "registered_at": self.registered_at,
                "last_heard": self.last_heard, "state": self.state, "inits": self.inits,
                "reconnects": self.reconnects, "submaps": list(self.submaps), "encodings": self.encodings,
                "bye_reason": self.bye_reason}

    @classmethod
    def from_dict(cls, d: dict) -> "AgentRecord":
        w, h, fx, fy, cx, cy = d["intrinsics"]
        return cls(int(d["node_id"]), str(d["name"]), CameraIntrinsics(int(w), int(h), fx, fy, cx, cy),
                   bool(d["has_imu"]), str(d["software_version"]), float(d["registered_at"]),
                   float(d["last_heard"]), str(d.get("state", ACTIVE)), int(d.get("inits", 1)),
                   int(d.get("reconnects", 0)), [int(s) for s in d.get("submaps", [])],
                   int(d.get("encodings", 0)), str(d.get("bye_reason", "")))


class AgentRegistry:
    """Registered agents by node id (module docstring)."""

    def __init__(self, liveness_timeout_s: float = 10.0) -> None:
        self.liveness_timeout_s = float(liveness_timeout_s)
        self.agents: dict[int, AgentRecord] = {}

    def __contains__(self, node_id: int) -> bool:
        return node_id in self.agents

    def __len__(self) -> int:
        return len(self.agents)

    def get(self, node_id: int) -> AgentRecord | None:
        return self.agents.get(node_id)

    def name(self, node_id: int) -> str:
        rec = self.agents.get(node_id)
        return rec.name if rec is not None else f"agent_{node_id}"

    def register(self, node_id: int, init: Init, now: float) -> tuple[AgentRecord, bool]:
        """Record an Init. Returns (record, is_new). A known id re-registering is a reconnect."""
        rec = self.agents.get(node_id)
        if rec is None:
            rec = AgentRecord(node_id, init.agent_name, init.intrinsics, bool(init.has_imu),
                              init.software_version, now, now)
            self.agents[node_id] = rec
            log.info("agent %d (%s) registered: %dx%d fx=%.1f", node_id, init.agent_name,
                     init.intrinsics.width, init.intrinsics.height, init.intrinsics.fx)
            return rec, True
        if rec.name != init.agent_name:
            log.warning("agent %d re-registered under a new name %r (was %r)", node_id, init.agent_name, rec.name)
        rec.inits += 1
        if rec.state != ACTIVE:
            rec.reconnects += 1
        rec.name, rec.intrinsics = init.agent_name, init.intrinsics
        rec.has_imu, rec.software_version = bool(init.has_imu), init.software_version
        rec.state, rec.last_heard, rec.bye_reason = ACTIVE, now, ""
        return rec, False

    def leave(self, node_id: int, reason: str, now: float) -> None:
        rec = self.agents.get(node_id)
        if rec is not None:
            rec.state, rec.bye_reason, rec.last_heard = LEFT, reason, now

    def update_liveness(self, last_heard: dict[int, float], now: float) -> tuple[list[int], list[int]]:
        """Apply the endpoint's last-heard times. Returns (went_silent, came_back) node ids."""
        silent, back = [], []
        for nid, rec in self.agents.items():
            t = last_heard.get(nid)
            if t is not None and t > rec.last_heard:
                rec.last_heard = t
            if rec.state == ACTIVE and now - rec.last_heard > self.liveness_timeout_s:
                rec.state = SILENT
                silent.append(nid)
                log.info("agent %d (%s) silent for %.1f s", nid, rec.name, now - rec.last_heard)
            elif rec.state == SILENT and now - rec.last_heard <= self.liveness_timeout_s:
                rec.state = ACTIVE
                rec.reconnects += 1
                back.append(nid)
                log.info("agent %d (%s) is back", nid, rec.name)
        return silent, back

    def active_ids(self) -> list[int]:
        return [n for n, r in self.agents.items() if r.state == ACTIVE]

    def to_dict(self) -> dict:
        return {"liveness_timeout_s": self.liveness_timeout_s,
                "agents": {str(n): r.to_dict() for n, r in sorted(self.agents.items())}}

    @classmethod
    def from_dict(cls, d: dict, liveness_timeout_s: float | None = None) -> "AgentRegistry":
        reg = cls(liveness_timeout_s if liveness_timeout_s is not None else d.get("liveness_timeout_s", 10.0))
        for v in d.get("agents", {}).values():
            rec = AgentRecord.from_dict(v)
            reg.agents[rec.node_id] = rec
        return reg


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class IdClash:
    """A second process claims agent id ``node_id``: ``incumbent`` keeps it, ``newcomer`` is
    refused. live: the incumbent is alive (two agents at once); False: it is gone, but the
    newcomer's sequence numbers are behind those the id already used, so every datagram it
    sends is a replay (it started afresh on an id used earlier in the mission). ``at``:
    seconds of the server's clock when it was noticed."""

    node_id: int
    incumbent: Hashable
    newcomer: Hashable
    at: float
    live: bool = True


class _Bound:
    __slots__ = ("addr", "heard", "since", "prev", "prev_left", "pending")

    def __init__(self, addr: Hashable, now: float) -> None:
        self.addr, self.heard, self.since = addr, now, now
        self.prev: Hashable | None = None  # the address that held the id before the last takeover
        self.prev_left = False  # ... and had said Bye: its last datagrams are no sign of a clash
        self.pending: dict[Hashable, float] = {}  # new address -> first datagram, while held


class AddressBinding:
    """Which source address speaks for each agent id, and who else claims it.

    The mission key proves that a datagram comes from *a* key holder; the header's sender id
    is whatever that process was told to use, and nothing on the wire names the process. Two
    processes with one id look like one agent whose address flips back and forth. What tells
    them apart from a restart or a reconnect from a new port is that both keep talking: a
    process that moved never sends from its old address again. Per agent id, for each
    authentic datagram (:meth:`check`):

    - the first address heard is bound to the id, and the bound address is always accepted;
    - a new address while the id is live (its agent registered and active, or the bound
      address heard within ``handover_s``) is held: its datagrams are dropped for up to
      ``handover_s``. If the bound address sends a fresh datagram (not a replay) more than
      ``grace_s`` after the newcomer's first one, both are alive: a clash, the newcomer is
      refused. Otherwise the agent has moved and the new address takes the id over (a
      restart costs ``handover_s``). ``grace_s`` covers datagrams a dying process sent just
      before it stopped that arrive late;
    - a new address while the id is not live (Bye, silent, never registered) takes it at once;
    - a new address about to take the id over whose datagram is a replay is refused instead
      (``IdClash.live`` False): it is behind the sequence numbers the id already used, so the
      replay window would drop everything it sends (a restart without its state file, or a
      second agent on an id that another one used and left);
    - a fresh datagram from the address that held the id before a takeover, more than
      ``grace_s`` later, is a clash too (the old holder's link was only lossy for a while): it
      gets the id back and the one that took over is refused. If it can only replay (the one
      that took over ran the sequence numbers ahead), it could never be heard again: it is
      refused instead (``IdClash.live`` False). Not if the old holder had said Bye: its last
      datagrams (acks, heartbeats) are dropped;
    - a refused address is dropped until it has been quiet for ``forget_s``.

    What a newcomer that took over the id sent before the old holder spoke again (its Init,
    encodings) is kept: that takes a holder silent for ``handover_s`` while it is alive.
    Clashes to tell the newcomer about (new ones, and a repeat at most every ``retell_s`` while
    it keeps sending) are collected for :meth:`take_refusals`.
    """

    def __init__(self, handover_s: float = 2.0, *, grace_s: float | None = None, forget_s: float = 10.0,
                 retell_s: float = 1.0, max_refused: int = 1024) -> None:
        if not handover_s > 0 or not forget_s > 0:
            raise ValueError(f"handover_s, forget_s: expected > 0, got {handover_s}, {forget_s}")
        self.handover_s = float(handover_s)
        self.grace_s = min(0.5, handover_s / 4) if grace_s is None else float(grace_s)
        self.forget_s, self.retell_s, self.max_refused = float(forget_s), float(retell_s), int(max_refused)
        self._bound: dict[int, _Bound] = {}
        # (id, refused address) -> [clash, last heard, last told], least recently heard first
        self._refused: OrderedDict[tuple[int, Hashable], list] = OrderedDict()
        self._tell: list[tuple[IdClash, bool]] = []

    def address(self, node_id: int) -> Hashable | None:
        """The address bound to ``node_id`` (None before its first datagram)."""
        b = self._bound.get(node_id)
        return None if b is None else b.addr

    def check(self, node_id: int, addr: Hashable, now: float, fresh: bool, state: str | None) -> str:
        """One authentic datagram from ``addr`` claiming ``node_id``; ``fresh``: not a replay;
        ``state``: the id's registry state (None: not registered). Returns "ok" (accept),
        "held" (a new address on probation, or a stray of an old holder) or "refused"."""
        r = self._refused.get((node_id, addr))
        if r is not None:
            r[1] = now
            self._refused.move_to_end((node_id, addr))
            if now - r[2] >= self.retell_s:
                r[2] = now
                self._tell.append((r[0], False))
            return "refused"
        b = self._bound.get(node_id)
        if b is None:
            self._bound[node_id] = _Bound(addr, now)
            return "ok"
        if addr == b.addr:
            if fresh:
                b.heard = now
                for new, t0 in list(b.pending.items()):
                    if now - t0 > self.grace_s:  # the holder is alive while a newcomer waits
                        del b.pending[new]
                        self._clash(node_id, addr, new, now)
            return "ok"
        if addr == b.prev:
            # Replays are a sign of life too: the one that took over may have run the sequence numbers ahead.
            if not b.prev_left and now - b.since > self.grace_s:
                if not fresh:
                    # alive, but behind the sequence numbers the new holder used: the replay window
                    # would drop all it sends, so the new holder keeps the id and the old one is told
                    self._clash(node_id, b.addr, addr, now, live=False)
                    b.prev = None
                    return "refused"
                newcomer = b.addr  # the old holder is alive: it keeps the id
                b.addr, b.heard, b.since, b.prev, b.pending = addr, now, now, None, {}
                self._clash(node_id, addr, newcomer, now)
                return "ok"
            return "held"
        live = state != LEFT and (state == ACTIVE or now - b.heard < self.handover_s)
        if live:
            t0 = b.pending.setdefault(addr, now)
            if now - t0 < self.handover_s:
                return "held"
            del b.pending[addr]
        if not fresh:  # it could take the id over, but the replay window would drop all it sends
            self._clash(node_id, b.addr, addr, now, live=False)
            return "refused"
        log.info("agent %d moved from %s to %s", node_id, b.addr, addr)
        b.prev, b.prev_left = b.addr, state == LEFT
        b.addr, b.heard, b.since, b.pending = addr, now, now, {}
        return "ok"

    def _clash(self, node_id: int, incumbent: Hashable, newcomer: Hashable, now: float, live: bool = True) -> None:
        c = IdClash(node_id, incumbent, newcomer, now, live)
        self._refused[(node_id, newcomer)] = [c, now, now]
        while len(self._refused) > self.max_refused:
            self._refused.popitem(last=False)
        self._tell.append((c, True))

    def take_refusals(self) -> list[tuple[IdClash, bool]]:
        """Refusals to send since the last call: (clash, whether it is new)."""
        out, self._tell = self._tell, []
        return out

    def expire(self, now: float) -> None:
        """Forget refused addresses quiet for ``forget_s`` (their process gave up)."""
        while self._refused:
            key, r = next(iter(self._refused.items()))
            if now - r[1] < self.forget_s:
                break
            del self._refused[key]

    @property
    def refused(self) -> list[IdClash]:
        """The clashes whose newcomer is still refused."""
        return [r[0] for r in self._refused.values()]
