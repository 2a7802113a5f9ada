"""cgsim.comms: the agent <-> server wire protocol, its codec, and the channels it runs on.

Layers, bottom up (docs/protocol.md describes the bytes):
  channel.py / simlink.py / udp.py   move opaque datagrams (simulated lossy network, UDP)
  codec.py                           datagram header, CRC32, HMAC tag, replay window
  messages.py                        the message dataclasses and their payload layouts
  fragment.py                        splitting messages into datagrams, bounded reassembly
  reliable.py                        ReliableEndpoint: all of the above + selective-repeat ARQ
  scenario.py                        scripted traffic (a submap upload with encodings) for tests and benchmarks

Typical use::

    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=0, default=LinkConfig(loss=0.1, latency_s=0.02))
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), key, clock)
    agent = ReliableEndpoint(1, net.endpoint(1), key, clock)
    agent.send(Init(...), SERVER_ID)
    while ...: clock.advance(0.005); agent.poll(); received = server.poll()
"""

from cgsim.comms.channel import Channel, Clock, LinkStats, ManualClock
from cgsim.comms.codec import (
    BROADCAST_ID,
    MAX_AGENT_ID,
    MAX_DATAGRAM,
    MAX_PAYLOAD,
    MIN_AGENT_ID,
    OVERHEAD,
    PROTOCOL_VERSION,
    SERVER_ID,
    Packet,
    PacketCodec,
    PacketHeader,
    ReplayWindow,
)
from cgsim.comms.errors import (
    AuthenticationError,
    ConfigError,
    FragmentError,
    IntegrityError,
    InvalidMessageError,
    MalformedError,
    OversizedError,
    ProtocolError,
    QueueFullError,
    ReplayError,
    TruncatedError,
    UnknownTypeError,
    UnsupportedVersionError,
)
from cgsim.comms.fragment import FragmentStatus, Reassembler, fragment_count, split_payload
from cgsim.comms.messages import (
    Ack,
    AlignmentTrigger,
    Bye,
    DepthReply,
    DepthRequest,
    Heartbeat,
    Init,
    KeyframeEncoding,
    Message,
    PoseUpdate,
    REFUSAL_ID_IN_USE,
    REFUSAL_ID_STALE,
    REFUSAL_SUBMAP_CONFLICT,
    Submap,
    TransferQuery,
    decode_message,
    encode_message,
    message_class,
    registered_types,
)
from cgsim.comms.impair import ImpairedChannel
from cgsim.comms.reliable import EndpointStats, Received, ReliableConfig, ReliableEndpoint, TransferStatus
from cgsim.comms.simlink import LinkConfig, SimEndpoint, SimulatedLink, SimulatedNetwork
from cgsim.comms.udp import UdpEndpoint

import types as _types

__all__ = sorted(n for n, v in globals().items() if not n.startswith("_") and not isinstance(v, _types.ModuleType))
