"""The agents the server knows: who sent an Init, with which camera, and whether they are alive.

Agents are keyed by their node id (0..31, the header's authenticated sender). Each agent may
have its own camera (heterogeneous intrinsics, the paper's reason for the Init message).
Liveness comes from the endpoint's ``last_heard`` (any authenticated datagram counts, acks and
heartbeats included): an agent silent for ``liveness_timeout_s`` is ``silent`` and receives no
broadcasts until it is heard again; ``Bye`` makes it ``left`` until its next Init.
A second Init from a known id is a reconnect (a restarted agent): counted, intrinsics updated.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from cgsim.comms import Init
from cgsim.types import CameraIntrinsics

log = logging.getLogger(__name__)

__all__ = ["AgentRecord", "AgentRegistry", "ACTIVE", "SILENT", "LEFT"]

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
