"""A non-blocking UDP socket as a Channel.

UDP rather than TCP because the protocol already does what TCP would (ordering is not needed,
reliability is selective per message) and TCP's head-of-line blocking would stall a pose
update behind a lost fragment of a 30 MB submap. Binds 127.0.0.1 by default: exposing a
mission to a real network is a deliberate choice of the caller.
"""

from __future__ import annotations

import errno
import socket
from typing import Hashable, Mapping

from cgsim.comms.channel import LinkStats
from cgsim.comms.codec import BROADCAST_ID

Address = tuple[str, int]


class UdpEndpoint:
    """Datagram Channel over one UDP socket.

    bind: local (host, port); port 0 picks a free one (see ``address``). peers: node id ->
    (host, port) of nodes this one may send to; the reliable layer adds more through
    ``register_peer`` once their packets authenticate (how a server learns agent addresses).
    rcvbuf/sndbuf: requested socket buffer sizes (the OS may cap them); a reliable window
    larger than the receive buffer turns into self-inflicted loss.
    max_batch: datagrams read per poll, so one poll can never spin forever under a flood.
    """

    def __init__(self, bind: Address = ("127.0.0.1", 0), peers: Mapping[int, Address] | None = None, *,
                 rcvbuf: int = 4 << 20, sndbuf: int = 1 << 20, max_batch: int = 4096) -> None:
        self.stats = LinkStats()
        self.max_batch = max_batch
        self._peers: dict[int, Address] = dict(peers or {})
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for opt, size in ((socket.SO_RCVBUF, rcvbuf), (socket.SO_SNDBUF, sndbuf)):
                try:
                    self._sock.setsockopt(socket.SOL_SOCKET, opt, size)
                except OSError:
                    pass  # a smaller buffer only costs retransmissions
            self._sock.bind(bind)
            self._sock.setblocking(False)
        except OSError:
            self._sock.close()
            raise

    @property
    def address(self) -> Address:
        """The bound (host, port)."""
        return self._sock.getsockname()[:2]

    def register_peer(self, node_id: int, address: Hashable) -> None:
        """Route datagrams for ``node_id`` to ``address`` (call only for authenticated senders)."""
        self._peers[node_id] = tuple(address)[:2]

    def peers(self) -> dict[int, Address]:
        return dict(self._peers)

    def send(self, datagram: bytes, dst: int) -> None:
        """Best effort; a full socket buffer or an unknown destination is counted, not raised."""
        targets = list(self._peers.values()) if dst == BROADCAST_ID else [self._peers.get(dst)]
        for addr in targets:
            self.stats.packets_sent += 1
            self.stats.bytes_sent += len(datagram)
            if addr is None:
                self.stats.dropped["no_route"] += 1
                continue
            try:
                self._sock.sendto(datagram, addr)
            except BlockingIOError:
                self.stats.dropped["send_buffer_full"] += 1
            except OSError:
                self.stats.dropped["send_error"] += 1

    def send_to(self, datagram: bytes, address: Hashable) -> None:
        """Send to an explicit (host, port), whoever is registered for its node (best effort, as send)."""
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(datagram)
        try:
            self._sock.sendto(datagram, tuple(address)[:2])
        except BlockingIOError:
            self.stats.dropped["send_buffer_full"] += 1
        except OSError:
            self.stats.dropped["send_error"] += 1

    def poll(self, now: float) -> list[tuple[Hashable, bytes]]:
        """All datagrams waiting in the socket (at most ``max_batch``); ``now`` is unused."""
        out = []
        for _ in range(self.max_batch):
            try:
                data, addr = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                # ICMP port-unreachable from an earlier send surfaces here on some systems.
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    self.stats.dropped["icmp_error"] += 1
                    continue
                raise
            self.stats.packets_delivered += 1
            self.stats.bytes_delivered += len(data)
            out.append((addr[:2], data))
        return out

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "UdpEndpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
