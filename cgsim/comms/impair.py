"""Network impairments on a real Channel: a seeded SimulatedLink per destination, on the send path.

Distributed missions run every node as its own process over loopback UDP, which loses nothing.
:class:`ImpairedChannel` puts the mission's per-link conditions (loss, Gilbert-Elliott bursts,
latency and jitter, bandwidth cap with a tail-drop queue, reordering, duplication, corruption)
back on that path: each outgoing datagram first goes through the same
:class:`cgsim.comms.simlink.SimulatedLink` model the deterministic mode uses, on the wall
clock, and is handed to the real socket when its simulated arrival time has come. Each node
impairs only what it *sends*, so an agent applies its "up" link and the server the "down"
link of each agent, and every directed link is impaired exactly once.

Seeded: link (src, dst) draws from ``SeedSequence([seed, src, dst])`` and a fixed 8 numbers per
packet (as in SimulatedNetwork), so the n-th datagram on a link meets the same fate in every
run. What is not reproducible is which datagram is the n-th: that depends on wall-clock timing.

Held datagrams are released whenever the owner calls ``send`` or ``poll``; a loop that polls
every few milliseconds adds at most that much delay (:meth:`next_release` says when the next
one is due, so a server can wait exactly that long).
"""

from __future__ import annotations

import heapq
import json
import time
from pathlib import Path
from typing import Callable, Hashable, Mapping

import numpy as np

from cgsim.comms.codec import BROADCAST_ID
from cgsim.comms.errors import ConfigError
from cgsim.comms.simlink import LinkConfig, SimulatedLink

__all__ = ["ImpairedChannel", "load_impairments", "impairments_to_dict"]


class ImpairedChannel:
    """A Channel whose outgoing datagrams pass through a SimulatedLink per destination.

    inner: the real channel (e.g. UdpEndpoint). node_id: this node (seeds the links).
    links: destination node id -> LinkConfig; others use ``default`` (None: not impaired).
    clock: seconds (time.monotonic for real sockets).
    """

    def __init__(self, inner, node_id: int, links: Mapping[int, LinkConfig] | None = None, *,
                 default: LinkConfig | None = None, seed: int = 0, clock: Callable[[], float] = time.monotonic) -> None:
        self.inner = inner
        self.node_id = int(node_id)
        self.configs = dict(links or {})
        self.default = default
        self.seed = int(seed)
        self.clock = clock
        self._links: dict[int, SimulatedLink] = {}
        self._held: list = []  # heap of (due, tiebreak, dst, datagram)
        self._tiebreak = 0

    # -- Channel ---------------------------------------------------------------------------
    @property
    def stats(self):
        return self.inner.stats

    def link(self, dst: int) -> SimulatedLink | None:
        """The simulated link towards ``dst`` (None if that destination is not impaired)."""
        lk = self._links.get(dst)
        if lk is None:
            cfg = self.configs.get(dst, self.default)
            if cfg is None:
                return None
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.node_id, int(dst)]))
            lk = self._links[dst] = SimulatedLink(cfg, rng, self._make_deliver(dst))
        return lk

    def links(self) -> dict[int, SimulatedLink]:
        return dict(self._links)

    def _make_deliver(self, dst: int):
        def deliver(arrival: float, _link, data: bytes) -> None:
            self._tiebreak += 1
            heapq.heappush(self._held, (arrival, self._tiebreak, dst, data))
        return deliver

    def send(self, datagram: bytes, dst: int) -> None:
        now = self.clock()
        if dst == BROADCAST_ID and hasattr(self.inner, "peers"):
            targets = list(self.inner.peers())  # impair each copy on its own link
        else:
            targets = [dst]
        for d in targets:
            lk = self.link(d)
            if lk is None:
                self.inner.send(datagram, d)
            else:
                lk.transmit(bytes(datagram), now)
        self.release(now)

    def poll(self, now: float):
        self.release(self.clock())
        return self.inner.poll(now)

    def register_peer(self, node_id: int, address: Hashable) -> None:
        self.inner.register_peer(node_id, address)

    def release(self, now: float | None = None) -> int:
        """Hand every held datagram whose arrival time has come to the real channel."""
        now = self.clock() if now is None else now
        n = 0
        held = self._held
        while held and held[0][0] <= now:
            _, _, dst, data = heapq.heappop(held)
            self.inner.send(data, dst)
            n += 1
        return n

    def next_release(self) -> float | None:
        """When the next held datagram is due (clock seconds), or None."""
        return self._held[0][0] if self._held else None

    @property
    def held(self) -> int:
        return len(self._held)

    def __getattr__(self, name):  # address, peers, close, _sock ... of the wrapped channel
        inner = self.__dict__.get("inner")
        if inner is None:  # during construction or unpickling: no recursion through self.inner
            raise AttributeError(name)
        return getattr(inner, name)


# ------------------------------------------------------------------------------ file format
def impairments_to_dict(seed: int, links: Mapping[int, LinkConfig]) -> dict:
    """JSON-able form: {"seed": s, "links": {"<dst node id>": {LinkConfig fields}}}."""
    from dataclasses import asdict

    out = {}
    for dst, cfg in links.items():
        d = asdict(cfg)
        out[str(int(dst))] = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}
    return {"seed": int(seed), "links": out}


def load_impairments(path: str | Path) -> tuple[int, dict[int, LinkConfig]]:
    """Read a file written from :func:`impairments_to_dict` (JSON). ``null`` bandwidth = no cap.

    Raises ConfigError naming the file and field on anything malformed.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{p}: not a readable impairment file ({exc})", field="impair") from None
    if not isinstance(d, dict) or not isinstance(d.get("links", {}), dict):
        raise ConfigError(f"{p}: expected {{'seed': int, 'links': {{node id: LinkConfig fields}}}}", field="links")
    links = {}
    for k, v in d.get("links", {}).items():
        if not str(k).isdigit() or not isinstance(v, dict):
            raise ConfigError(f"{p}: links[{k!r}]: expected a node id and a mapping", field="links")
        v = {f: (float("inf") if f == "bandwidth_bps" and x is None else x) for f, x in v.items()}
        try:
            links[int(k)] = LinkConfig(**v)
        except TypeError as exc:
            raise ConfigError(f"{p}: links[{k}]: {exc}", field="links") from None
    seed = d.get("seed", 0)
    if not isinstance(seed, int):
        raise ConfigError(f"{p}: seed: expected an integer, got {seed!r}", field="seed")
    return seed, links
