"""Scripted traffic on a SimulatedNetwork: one agent uploads a submap while it keeps sending
keyframe encodings, as agents do at the end of a mission. Used by the congestion-control tests
(tests/comms/test_comms_congestion.py) and benchmark (benchmarks/comms.py ``--cc``), so that
both measure the same thing. Everything runs on simulation time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cgsim.comms.channel import ManualClock
from cgsim.comms.codec import SERVER_ID
from cgsim.comms.messages import KeyframeEncoding, Submap
from cgsim.comms.reliable import ReliableConfig, ReliableEndpoint, TransferStatus
from cgsim.comms.simlink import LinkConfig, SimulatedNetwork
from cgsim.types import CameraIntrinsics

__all__ = ["UploadRun", "blob_submap", "upload_with_encodings"]

AGENT_ID = 1


def blob_submap(size: int, seed: int, intrinsics: CameraIntrinsics) -> tuple[bytes, Submap]:
    """A Submap whose Gaussian payload is ``size`` seeded random bytes (and nothing else)."""
    blob = np.random.default_rng(seed).bytes(size)
    return blob, Submap(AGENT_ID, 0, blob, (), np.zeros((0, 4, 4), np.float32), np.zeros(0), intrinsics,
                        np.zeros((0, 0), np.float16))


@dataclass
class UploadRun:
    """What :func:`upload_with_encodings` saw. ``ok``: the submap arrived byte for byte;
    ``sent_at`` / ``latency``: per encoding id, the send time and its delivery delay (s)."""

    clock: ManualClock
    net: SimulatedNetwork
    agent: ReliableEndpoint
    status: TransferStatus
    ok: bool
    encodings: int
    sent_at: dict[int, float] = field(default_factory=dict)
    latency: dict[int, float] = field(default_factory=dict)


def upload_with_encodings(link: LinkConfig, congestion_control: str, key: bytes, intrinsics: CameraIntrinsics,
                          size: int, seed: int, encoding_seed: int, enc_every: float = 0.25, dt: float = 0.002,
                          max_s: float = 600.0) -> UploadRun:
    """Agent 1 uploads a ``size``-byte submap to the server over ``link`` (both directions) and,
    from 0.5 s on and while the upload is still sending, one encoding (int8 976-d: one datagram,
    as agents send them) every ``enc_every`` s. Stepped by ``dt`` until the upload and every
    encoding are delivered, or ``max_s`` of simulation time."""
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=seed, default=link)
    rcfg = ReliableConfig(congestion_control=congestion_control)
    agent = ReliableEndpoint(AGENT_ID, net.endpoint(AGENT_ID), key, clock, config=rcfg)
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), key, clock, config=rcfg)
    blob, msg = blob_submap(size, seed, intrinsics)
    mid = agent.send(msg, SERVER_ID)
    rng = np.random.default_rng(encoding_seed)
    sent_at, latency, ok = {}, {}, False
    next_enc, k = 0.5, 0
    while clock.now < max_s:
        if agent.transfer_status(mid, SERVER_ID).state == "sending" and clock.now >= next_enc:
            sent_at[k] = clock.now
            agent.send(KeyframeEncoding(AGENT_ID, k, clock.now, rng.normal(size=976), "int8"), SERVER_ID)
            k, next_enc = k + 1, next_enc + enc_every
        clock.advance(dt)
        agent.poll()
        for r in server.poll():
            if isinstance(r.message, KeyframeEncoding):
                latency[r.message.keyframe_id] = clock.now - sent_at[r.message.keyframe_id]
            else:
                ok = r.message.gaussians == blob
        if agent.pending_transfers == 0 and len(latency) == k:
            break
    return UploadRun(clock, net, agent, agent.transfer_status(mid, SERVER_ID), ok, k, sent_at, latency)
