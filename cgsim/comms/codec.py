"""Datagram framing: header layout, CRC32, HMAC tag, replay window, and bounded byte readers.

One datagram on the wire (byte offsets; docs/protocol.md has the full description)::

    0   u16  word      sender(5 bits) | destination(6 bits) | type(5 bits)   -- the paper's word
                       (destination 32 = server: sender is the agent 0..31; destination 0..31
                       or 63 = broadcast: from the server, sender field 0)
    2   u16  size      payload bytes in *this* datagram                      -- the paper's size
    4   u8   version   PROTOCOL_VERSION
    5   u8   flags     bit 0: RELIABLE (receiver acks); other bits must be 0
    6   u32  sequence  per-sender datagram counter, for the replay window
    10  u32  msg id    per-sender message counter; all fragments of a message share it
    14  u32  frag idx  0 .. count-1
    18  u32  frag cnt  >= 1
    22  ...  payload   `size` bytes (one fragment of the encoded message)
    22+size  u32       CRC32 of bytes [0, 22+size)
    26+size  16 bytes  HMAC-SHA256(key, bytes [0, 22+size))[:16]

The header is in network byte order (big-endian). Message payloads are little-endian (see
messages.py): their bulk arrays then need no byte swapping on any platform we run on.
"""

from __future__ import annotations

import hmac
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from cgsim.comms.errors import (
    AuthenticationError,
    IntegrityError,
    InvalidMessageError,
    MalformedError,
    OversizedError,
    ReplayError,
    TruncatedError,
    UnsupportedVersionError,
)

PROTOCOL_VERSION = 2  # 2: node ids 0..31 agents, 32 server (docs/protocol.md)

# Node id space (docs/protocol.md "Node ids"). The paper's word has a 5-bit sender and a 6-bit
# destination field. All 32 sender values are agents; the server and broadcast live in the
# destination's upper half, which only a destination can name. The topology is a star (agents
# talk only to the server), so the destination alone says which way a datagram goes:
#   destination SERVER_ID          -> from the agent in the sender field;
#   destination 0..31 or BROADCAST -> from the server, and the sender field must be 0.
MIN_AGENT_ID = 0
MAX_AGENT_ID = 31
SERVER_ID = 32  # destination only on the wire; a node id everywhere else
BROADCAST_ID = 63  # destination only

FLAG_RELIABLE = 0x01
KNOWN_FLAGS = FLAG_RELIABLE

# 1200 bytes of UDP payload fits the IPv6 minimum MTU (1280 - 40 IPv6 - 8 UDP = 1232) with room
# for a tunnel header, so no datagram is ever IP-fragmented (losing one IP fragment loses the
# whole datagram, which multiplies the loss rate). QUIC picked the same number (RFC 9000 14.1).
MAX_DATAGRAM = 1200

_HEADER = struct.Struct(">HHBBIIII")
HEADER_SIZE = _HEADER.size  # 22
CRC_SIZE = 4
# 128-bit tag: forging one needs ~2^128 tries; RFC 4868 (IPsec HMAC-SHA-256-128) truncates to
# the same length. 16 extra bytes is 1.3% of a full datagram.
TAG_SIZE = 16
OVERHEAD = HEADER_SIZE + CRC_SIZE + TAG_SIZE  # 42
MAX_PAYLOAD = MAX_DATAGRAM - OVERHEAD  # 1158 payload bytes per datagram
MIN_KEY_BYTES = 16

_U32 = 0xFFFFFFFF


@dataclass(frozen=True, slots=True)
class PacketHeader:
    """The fields of one datagram header (the payload size is derived from the payload)."""

    sender: int
    dst: int
    msg_type: int
    flags: int
    sequence: int
    message_id: int
    fragment_index: int
    fragment_count: int

    def __post_init__(self) -> None:
        # Checked on construction so the sender can never emit a header the receiver rejects.
        _check_range("sender", self.sender, 0, SERVER_ID)
        _check_range("dst", self.dst, 0, BROADCAST_ID)
        if self.sender == SERVER_ID:
            if not (self.dst <= MAX_AGENT_ID or self.dst == BROADCAST_ID):
                raise MalformedError(f"dst: the server sends to agents 0..{MAX_AGENT_ID} or broadcast "
                                     f"{BROADCAST_ID}, got {self.dst}", field="dst")
        elif self.dst != SERVER_ID:
            raise MalformedError(f"dst: agent {self.sender} may only send to the server ({SERVER_ID}), "
                                 f"got {self.dst}", field="dst")
        _check_range("msg_type", self.msg_type, 1, 31)
        if self.flags & ~KNOWN_FLAGS or not 0 <= self.flags <= 0xFF:
            raise MalformedError(f"flags: unknown bits in {self.flags:#04x}", field="flags")
        _check_range("sequence", self.sequence, 0, _U32)
        _check_range("message_id", self.message_id, 0, _U32)
        _check_range("fragment_count", self.fragment_count, 1, _U32)
        _check_range("fragment_index", self.fragment_index, 0, self.fragment_count - 1)

    @property
    def reliable(self) -> bool:
        return bool(self.flags & FLAG_RELIABLE)

    def word(self) -> int:
        """The paper's first 16-bit word: sender | destination | type (server as sender: field 0)."""
        field = 0 if self.sender == SERVER_ID else self.sender
        return (field << 11) | (self.dst << 5) | self.msg_type


def _check_range(field: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise MalformedError(f"{field}: expected an integer in [{lo}, {hi}], got {value!r}", field=field)


_HEADER_FIELDS = ("sender", "dst", "msg_type", "flags", "sequence", "message_id", "fragment_index",
                  "fragment_count")


def _trusted_header(*values: int) -> PacketHeader:
    """Build a PacketHeader from fields open() has already range-checked (skips __post_init__)."""
    h = object.__new__(PacketHeader)
    for name, v in zip(_HEADER_FIELDS, values):
        object.__setattr__(h, name, v)
    return h


@dataclass(frozen=True, slots=True)
class Packet:
    """An authenticated datagram: header and the fragment payload it carried."""

    header: PacketHeader
    payload: bytes


class PacketCodec:
    """Seals payloads into datagrams and opens datagrams, checking CRC and HMAC.

    key: the per-mission shared secret (at least 16 bytes). Every node of a mission holds it;
    a node without it can neither inject nor alter packets (see docs/protocol.md for what a
    shared group key does *not* protect against).
    """

    __slots__ = ("_key",)

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
            raise ValueError(f"key: expected at least {MIN_KEY_BYTES} bytes")
        self._key = bytes(key)

    def seal(self, header: PacketHeader, payload: bytes) -> bytes:
        """Header + payload + CRC32 + tag, as one datagram of at most MAX_DATAGRAM bytes."""
        if len(payload) > MAX_PAYLOAD:
            raise OversizedError(f"payload: {len(payload)} bytes > MAX_PAYLOAD {MAX_PAYLOAD}", field="payload")
        head = _HEADER.pack(header.word(), len(payload), PROTOCOL_VERSION, header.flags, header.sequence,
                            header.message_id, header.fragment_index, header.fragment_count)
        body = head + payload
        tag = hmac.digest(self._key, body, "sha256")[:TAG_SIZE]
        return body + struct.pack(">I", zlib.crc32(body)) + tag

    def open(self, datagram: bytes) -> Packet:
        """Parse and verify one datagram. Raises a ProtocolError subclass on any defect.

        Order matters: length first (never index past the end), then the CRC (cheap, and it
        separates line noise from forgery in the counters), then the HMAC, and only then are
        header fields interpreted, so field errors come from key holders only.
        """
        n = len(datagram)
        if n < OVERHEAD:
            raise TruncatedError(f"datagram: {n} bytes < minimum {OVERHEAD}", field="datagram")
        if n > MAX_DATAGRAM:
            raise OversizedError(f"datagram: {n} bytes > MAX_DATAGRAM {MAX_DATAGRAM}", field="datagram")
        word, size, version, flags, seq, msg_id, frag_idx, frag_cnt = _HEADER.unpack_from(datagram, 0)
        if n != OVERHEAD + size:
            cls = TruncatedError if n < OVERHEAD + size else OversizedError
            raise cls(f"size: header declares {size} payload bytes, datagram carries {n - OVERHEAD}",
                      field="size")
        body_end = HEADER_SIZE + size
        body = bytes(datagram[:body_end])
        (crc,) = struct.unpack_from(">I", datagram, body_end)
        if zlib.crc32(body) != crc:
            raise IntegrityError("crc32: checksum mismatch (corrupted datagram)", field="crc32")
        tag = datagram[body_end + CRC_SIZE:]
        if not hmac.compare_digest(hmac.digest(self._key, body, "sha256")[:TAG_SIZE], tag):
            raise AuthenticationError("tag: HMAC mismatch (wrong key or forged datagram)", field="tag")
        if version != PROTOCOL_VERSION:
            raise UnsupportedVersionError(f"version: expected {PROTOCOL_VERSION}, got {version}", field="version")
        msg_type = word & 0x1F
        # Bit masks already bound sender/dst/type and struct bounds the u32s; these are the
        # only checks left, done inline because this runs for every datagram.
        if msg_type == 0:
            raise MalformedError("msg_type: 0 is not a valid message type", field="msg_type")
        if flags & ~KNOWN_FLAGS:
            raise MalformedError(f"flags: unknown bits in {flags:#04x}", field="flags")
        if frag_cnt == 0 or frag_idx >= frag_cnt:
            raise MalformedError(f"fragment_index: {frag_idx} not below fragment_count {frag_cnt}",
                                 field="fragment_index")
        sender, dst = word >> 11, (word >> 5) & 0x3F
        if dst != SERVER_ID:
            if not (dst <= MAX_AGENT_ID or dst == BROADCAST_ID):
                raise MalformedError(f"dst: {dst} is a reserved destination", field="dst")
            if sender != 0:
                raise MalformedError(f"sender: a datagram to {dst} comes from the server and must carry "
                                     f"sender field 0, got {sender}", field="sender")
            sender = SERVER_ID
        header = _trusted_header(sender, dst, msg_type, flags, seq, msg_id, frag_idx, frag_cnt)
        return Packet(header, body[HEADER_SIZE:])


class ReplayWindow:
    """Anti-replay sliding window over one sender's sequence numbers (as in IPsec, RFC 4303).

    A sequence is accepted once; anything at or below ``highest - size`` is rejected as too old.
    The window is wide (1024) because a bandwidth-limited, jittery link reorders whole bursts
    and a legitimate late datagram must not be mistaken for a replay.
    Call :meth:`check` before and :meth:`accept` only after the datagram authenticated, so a
    forged datagram cannot move the window.
    """

    __slots__ = ("size", "_highest", "_mask")

    def __init__(self, size: int = 1024) -> None:
        if size < 1:
            raise ValueError("size: expected >= 1")
        self.size = size
        self._highest = -1
        self._mask = 0  # bit i set <=> sequence (highest - i) seen

    def check(self, seq: int) -> None:
        """Raise ReplayError if ``seq`` was seen or is older than the window."""
        if seq > self._highest:
            return
        offset = self._highest - seq
        if offset >= self.size:
            raise ReplayError(f"sequence: {seq} older than window (highest {self._highest})", field="sequence")
        if (self._mask >> offset) & 1:
            raise ReplayError(f"sequence: {seq} already received", field="sequence")

    def accept(self, seq: int) -> None:
        """Record ``seq`` as seen (after check() passed and the datagram authenticated)."""
        if seq > self._highest:
            shift = seq - self._highest
            self._mask = ((self._mask << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self._highest = seq
        else:
            self._mask |= 1 << (self._highest - seq)


class Reader:
    """Bounded little-endian cursor over a payload; every read names its field on failure.

    All lengths read from the wire are checked against the bytes actually present *before*
    anything is allocated, so a lying length field costs nothing.
    """

    __slots__ = ("_buf", "_pos", "_context")

    def __init__(self, buf: bytes, context: str) -> None:
        self._buf = buf
        self._pos = 0
        self._context = context

    @property
    def remaining(self) -> int:
        return len(self._buf) - self._pos

    def _take(self, n: int, field: str) -> int:
        if n < 0 or self._pos + n > len(self._buf):
            raise TruncatedError(f"{self._context}.{field}: needs {n} bytes at offset {self._pos}, "
                                 f"{self.remaining} left", field=field)
        pos = self._pos
        self._pos += n
        return pos

    def _unpack(self, fmt: struct.Struct, field: str):
        return fmt.unpack_from(self._buf, self._take(fmt.size, field))[0]

    def u8(self, field: str) -> int:
        return self._unpack(_U8, field)

    def u16(self, field: str) -> int:
        return self._unpack(_U16, field)

    def u32(self, field: str) -> int:
        return self._unpack(_U32S, field)

    def f32(self, field: str) -> float:
        return self._unpack(_F32, field)

    def f64(self, field: str) -> float:
        return self._unpack(_F64, field)

    def finite_f64(self, field: str) -> float:
        v = self.f64(field)
        if not np.isfinite(v):
            raise MalformedError(f"{self._context}.{field}: expected a finite number, got {v}", field=field)
        return v

    def raw(self, n: int, field: str) -> bytes:
        pos = self._take(n, field)
        return bytes(self._buf[pos:pos + n])

    def string(self, field: str, max_bytes: int) -> str:
        """u8 length + UTF-8 bytes."""
        n = self.u8(field)
        if n > max_bytes:
            raise OversizedError(f"{self._context}.{field}: {n} bytes > limit {max_bytes}", field=field)
        data = self.raw(n, field)
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MalformedError(f"{self._context}.{field}: invalid UTF-8 ({exc.reason})", field=field) from None

    def array(self, dtype: str, count: int, field: str) -> np.ndarray:
        """``count`` items of little-endian ``dtype`` (e.g. '<f2'), copied into a new array."""
        dt = np.dtype(dtype)
        pos = self._take(count * dt.itemsize, field)
        return np.frombuffer(self._buf, dtype=dt, count=count, offset=pos).copy()

    def expect_end(self) -> None:
        if self.remaining:
            raise OversizedError(f"{self._context}: {self.remaining} unexpected trailing bytes", field="payload")


_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32S = struct.Struct("<I")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")


def pack_string(value: str, field: str, max_bytes: int) -> bytes:
    """u8 length + UTF-8 bytes; raises InvalidMessageError if it does not fit."""
    data = value.encode("utf-8")
    if len(data) > max_bytes:
        raise InvalidMessageError(f"{field}: {len(data)} UTF-8 bytes > limit {max_bytes}", field=field)
    return _U8.pack(len(data)) + data
