"""What the server keeps on disk, so that a restarted server loses nothing it had received.

Layout of ``state_dir`` (docs/server.md):

    submaps/agent07_submap000000.cgsm   completed Submap payloads, byte-exact as received
                                        (the comms Submap encoding), written tmp + fsync + rename
    rejected/...                        Submap payloads that passed the codec but failed decoding
    encodings.log                       append-only log of every cached keyframe encoding
    registry.json                       agents (Init, liveness), per-agent broadcast progress
    endpoint.json                       reserved sequence / message-id ceilings of the server endpoint
    partials/s07_m00000012.{dat,idx}    fragments of Submap uploads in progress (resume after restart)

Why an append-only log for encodings rather than one npz: a mission produces tens of
thousands of them, arriving continuously; rewriting an npz at every flush is quadratic,
appending a ~1 KB record is constant. A crash can only truncate the last record, which the
reader detects (length prefix + CRC) and drops.
"""

from __future__ import annotations

import json
import logging
import os
import re
import struct
import zlib
from pathlib import Path
from typing import Iterator

from cgsim.comms import MAX_PAYLOAD, SERVER_ID, KeyframeEncoding, PacketHeader, Reassembler, Submap
from cgsim.comms.codec import FLAG_RELIABLE
from cgsim.comms.errors import ProtocolError

log = logging.getLogger(__name__)

__all__ = ["StoreError", "atomic_write", "SubmapStore", "EncodingLog", "CounterReservation",
           "SpoolingReassembler", "read_json", "write_json"]


class StoreError(RuntimeError):
    """The state directory holds something this version cannot read (the message names the file)."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one.

    tmp file in the same folder -> flush (+ fsync) -> os.replace -> fsync of the folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if fsync:
        _fsync_dir(path.parent)


def write_json(path: str | Path, obj, *, fsync: bool = True) -> None:
    atomic_write(path, json.dumps(obj, indent=1, sort_keys=True).encode(), fsync=fsync)


def read_json(path: str | Path, default=None):
    """The parsed file, ``default`` if it does not exist; StoreError if it is not JSON."""
    path = Path(path)
    if not path.exists():
        return default
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StoreError(f"{path}: not readable JSON ({exc})") from exc


# --------------------------------------------------------------------------------------------
_SUBMAP_NAME = re.compile(r"agent(\d+)_submap(\d+)\.cgsm")


class SubmapStore:
    """Completed submaps on disk, keyed by (agent node id, submap id).

    The file is the comms Submap payload exactly as it was reassembled, so what is stored can
    be compared byte for byte with what the agent sent, and decoding happens in one place.
    """

    def __init__(self, root: str | Path, *, max_rejected: int = 16) -> None:
        self.root = Path(root)
        self.dir = self.root / "submaps"
        self.rejected_dir = self.root / "rejected"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_rejected = max_rejected

    def path(self, agent_id: int, submap_id: int) -> Path:
        return self.dir / f"agent{agent_id:02d}_submap{submap_id:06d}.cgsm"

    def has(self, agent_id: int, submap_id: int) -> bool:
        return self.path(agent_id, submap_id).exists()

    def put(self, agent_id: int, submap_id: int, payload: bytes) -> Path:
        """Persist a completed submap payload (atomic; overwrites an identical key)."""
        p = self.path(agent_id, submap_id)
        atomic_write(p, payload)
        return p

    def get(self, agent_id: int, submap_id: int) -> bytes:
        return self.path(agent_id, submap_id).read_bytes()

    def keys(self) -> list[tuple[int, int]]:
        out = []
        for p in sorted(self.dir.glob("agent*_submap*.cgsm")):
            m = _SUBMAP_NAME.fullmatch(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2))))
        return out

    def load(self, agent_id: int, submap_id: int) -> Submap:
        """The stored submap as a comms message (StoreError if the file does not decode)."""
        p = self.path(agent_id, submap_id)
        try:
            return Submap.decode(p.read_bytes())
        except (OSError, ProtocolError) as exc:
            raise StoreError(f"{p}: not a valid Submap payload ({exc})") from exc

    def put_rejected(self, agent_id: int, submap_id: int, payload: bytes, reason: str) -> None:
        """Keep a payload that failed decoding, for forensics (the newest ``max_rejected``)."""
        self.rejected_dir.mkdir(exist_ok=True)
        stem = f"agent{agent_id:02d}_submap{submap_id:06d}"
        atomic_write(self.rejected_dir / f"{stem}.cgsm", payload, fsync=False)
        (self.rejected_dir / f"{stem}.txt").write_text(reason + "\n")
        files = sorted(self.rejected_dir.glob("*.cgsm"), key=lambda q: q.stat().st_mtime)
        for old in files[:-self.max_rejected]:
            old.unlink(missing_ok=True)
            old.with_suffix(".txt").unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
_REC = struct.Struct("<IIdd")  # payload length, crc32(payload), received_at, reserved


class EncodingLog:
    """Append-only file of (received_at, KeyframeEncoding) records.

    Record: length u32 | crc32 u32 | received_at f64 | reserved f64 | KeyframeEncoding payload.
    ``append`` buffers; ``flush`` pushes to the OS (and fsyncs when asked).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = None
        self.dropped_tail = 0

    def read(self) -> Iterator[tuple[float, KeyframeEncoding]]:
        """Every intact record; a truncated or corrupt tail (a crash mid-write) is dropped and
        the file truncated to the last good record so that appends continue cleanly."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        off = good = 0
        while off + _REC.size <= len(data):
            n, crc, t, _ = _REC.unpack_from(data, off)
            body = data[off + _REC.size: off + _REC.size + n]
            if len(body) != n or zlib.crc32(body) != crc:
                break
            try:
                msg = KeyframeEncoding.decode(body)
            except ProtocolError:
                break
            off += _REC.size + n
            good = off
            yield t, msg
        if good != len(data):
            self.dropped_tail = len(data) - good
            log.warning("%s: dropped %d bytes of a truncated tail", self.path, self.dropped_tail)
            with open(self.path, "r+b") as f:
                f.truncate(good)

    def append(self, received_at: float, msg: KeyframeEncoding) -> None:
        if self._f is None:
            self._f = open(self.path, "ab")
        body = msg.encode()
        self._f.write(_REC.pack(len(body), zlib.crc32(body), float(received_at), 0.0) + body)

    def flush(self, fsync: bool = False) -> None:
        if self._f is not None:
            self._f.flush()
            if fsync:
                os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self.flush(fsync=True)
            self._f.close()
            self._f = None


# --------------------------------------------------------------------------------------------
class CounterReservation:
    """Keeps a node's sequence and message-id counters monotonic across restarts.

    A restarted node must start its counters above every value it used before, or its peers'
    replay windows and done-message records reject or swallow its packets (docs/protocol.md).
    Writing the live counters on every datagram is too slow, so the file holds a *ceiling*:
    ``reserve`` more than the current value. :meth:`check` (called every step) writes a new
    ceiling, synchronously, once the live counter has used half of the reserve; a restart
    starts at the stored ceiling, which is above anything sent.
    """

    def __init__(self, path: str | Path, reserve: int = 1 << 20) -> None:
        self.path = Path(path)
        self.reserve = int(reserve)
        d = read_json(self.path, {}) or {}
        self.seq_ceiling = int(d.get("sequence_ceiling", 0))
        self.mid_ceiling = int(d.get("message_id_ceiling", 0))

    def initial(self) -> tuple[int, int]:
        """(initial_sequence, initial_message_id) for a (re)started endpoint."""
        return self.seq_ceiling, self.mid_ceiling % (1 << 32)

    def check(self, next_sequence: int, next_message_id: int) -> bool:
        """Advance the ceilings if the live counters came within half a reserve; True if written."""
        half = self.reserve // 2
        if next_sequence + half < self.seq_ceiling and next_message_id + half < self.mid_ceiling:
            return False
        self.seq_ceiling = max(self.seq_ceiling, next_sequence + self.reserve)
        self.mid_ceiling = max(self.mid_ceiling, next_message_id + self.reserve)
        write_json(self.path, {"sequence_ceiling": self.seq_ceiling, "message_id_ceiling": self.mid_ceiling})
        return True


def endpoint_counters(endpoint) -> tuple[int, int]:
    """(next sequence, next message id) of a ReliableEndpoint.

    The message-id counter has no public accessor in cgsim.comms yet; read the attribute and
    fall back to the sequence (which is always >= the message id: every message uses a datagram).
    """
    seq = int(endpoint.next_sequence)
    return seq, int(getattr(endpoint, "_next_message_id", seq))


# --------------------------------------------------------------------------------------------
_IDX = struct.Struct("<II")  # fragment index, length
_IDX_HEAD = struct.Struct("<4sBI")  # magic, msg_type, fragment count
_IDX_MAGIC = b"CGSP"
_PART_NAME = re.compile(r"s(\d+)_m(\d+)\.idx")


class SpoolingReassembler(Reassembler):
    """A Reassembler that also writes fragments of large messages (Submap uploads) to disk.

    After a server restart :meth:`restore` feeds the spooled fragments back, so the agent's
    TransferQuery / next Ack shows everything that arrived before the restart and the upload
    continues where it stopped. Only message types in ``spool_types`` with more than one
    fragment are spooled: encodings and control messages are small and retransmitted anyway.

    Files per (sender, message id): ``.dat`` holds fragment i at offset i * max_fragment_payload;
    ``.idx`` a header (magic, type, count) then one (index, length) record per fragment,
    appended after the data is written, so a torn record is simply missing on restore.
    """

    def __init__(self, spool_dir: str | Path, spool_types: tuple[int, ...] = (Submap.TYPE_ID,), **kw) -> None:
        super().__init__(**kw)
        self.spool_dir = Path(spool_dir)
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        self.spool_types = frozenset(spool_types)
        self._open: dict[tuple[int, int], tuple] = {}
        self.spool_errors = 0

    def _paths(self, key) -> tuple[Path, Path]:
        stem = f"s{key[0]:02d}_m{key[1]:08d}"
        return self.spool_dir / f"{stem}.dat", self.spool_dir / f"{stem}.idx"

    def add(self, header: PacketHeader, payload: bytes, now: float) -> bytes | None:
        before = self.stats.fragments_accepted
        out = super().add(header, payload, now)
        if header.msg_type in self.spool_types and header.fragment_count > 1:
            key = (header.sender, header.message_id)
            if out is not None:
                self._remove(key)  # complete: the store now owns it
            elif self.stats.fragments_accepted > before:
                self._spool(key, header, payload)
        return out

    def _spool(self, key, header: PacketHeader, payload: bytes) -> None:
        try:
            files = self._open.get(key)
            if files is None:
                dat, idx = self._paths(key)
                fresh = not idx.exists()
                # Unbuffered: a fragment acked to the agent is in the OS even if this process is
                # killed (only a power loss can lose it; fsync per fragment would be too slow).
                fd = open(dat, "r+b" if dat.exists() else "w+b", buffering=0)
                fi = open(idx, "ab", buffering=0)
                if fresh:
                    fi.write(_IDX_HEAD.pack(_IDX_MAGIC, header.msg_type, header.fragment_count))
                files = self._open[key] = (fd, fi)
                while len(self._open) > 64:  # bound open file handles
                    old = next(iter(self._open))
                    for f in self._open.pop(old):
                        f.close()
            fd, fi = files
            fd.seek(header.fragment_index * self.max_fragment_payload)
            fd.write(payload)
            fi.write(_IDX.pack(header.fragment_index, len(payload)))
        except OSError as exc:  # a full disk must not stop the upload itself
            self.spool_errors += 1
            log.warning("spool %s: %s", key, exc)

    def _remove(self, key) -> None:
        for f in self._open.pop(key, ()):
            f.close()
        for p in self._paths(key):
            p.unlink(missing_ok=True)

    def _drop(self, key) -> None:
        # Evicted or expired partials (and completed ones) leave the spool too.
        part = self._partials.get(key)
        spooled = part is not None and part.msg_type in self.spool_types and part.count > 1
        super()._drop(key)
        if spooled:
            self._remove(key)

    def discard(self, sender: int, message_id: int) -> bool:
        found = super().discard(sender, message_id)
        self._remove((sender, message_id))
        return found

    def flush(self) -> None:
        for fd, fi in self._open.values():
            fd.flush()
            fi.flush()

    def close(self) -> None:
        for key in list(self._open):
            for f in self._open.pop(key):
                f.close()

    def restore(self, now: float, dst: int = SERVER_ID) -> int:
        """Re-add every spooled fragment; returns the number of fragments restored."""
        n = 0
        for idx_path in sorted(self.spool_dir.glob("s*_m*.idx")):
            m = _PART_NAME.fullmatch(idx_path.name)
            if not m:
                continue
            key = (int(m.group(1)), int(m.group(2)))
            dat_path = idx_path.with_suffix(".dat")
            try:
                raw = idx_path.read_bytes()
                magic, msg_type, count = _IDX_HEAD.unpack_from(raw)
                if magic != _IDX_MAGIC or not dat_path.exists():
                    raise ValueError("bad header")
                data = dat_path.read_bytes()
                recs = []
                for off in range(_IDX_HEAD.size, len(raw) - _IDX.size + 1, _IDX.size):
                    recs.append(_IDX.unpack_from(raw, off))
            except (OSError, ValueError, struct.error) as exc:
                log.warning("spool %s unreadable (%s); dropped", idx_path, exc)
                self._remove(key)
                continue
            self._remove_handles_only(key)
            restored = []
            for i, length in recs:
                start = i * self.max_fragment_payload
                frag = data[start:start + length]
                if len(frag) != length or i >= count:
                    continue
                restored.append((i, frag))
            # Re-adding would re-spool the same bytes: keep the files, suppress writing.
            spool, self.spool_types = self.spool_types, frozenset()
            try:
                for i, frag in restored:
                    h = PacketHeader(key[0], dst, msg_type, FLAG_RELIABLE, 0, key[1], i, count)
                    try:
                        if Reassembler.add(self, h, frag, now) is not None:
                            log.warning("spool %s restored complete; handled as a fresh upload", key)
                    except ProtocolError:
                        break
                    n += 1
            finally:
                self.spool_types = spool
        return n

    def _remove_handles_only(self, key) -> None:
        for f in self._open.pop(key, ()):
            f.close()


def spooled_partials(spool_dir: str | Path) -> list[tuple[int, int]]:
    """(sender, message id) of every spooled partial upload."""
    out = []
    for p in sorted(Path(spool_dir).glob("s*_m*.idx")):
        m = _PART_NAME.fullmatch(p.name)
        if m:
            out.append((int(m.group(1)), int(m.group(2))))
    return out


def make_spooling_reassembler(spool_dir: str | Path, timeout_s: float = 600.0) -> SpoolingReassembler:
    """The server's reassembler: per-type size limits from the message registry, spooled Submaps."""
    from cgsim.comms.messages import max_message_size

    return SpoolingReassembler(spool_dir, type_limit=max_message_size, max_fragment_payload=MAX_PAYLOAD,
                               timeout_s=timeout_s)

