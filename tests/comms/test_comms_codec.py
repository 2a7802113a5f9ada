"""Datagram framing: header bit layout, CRC/HMAC verification, replay window, fuzzing."""

import struct

import numpy as np
import pytest

from cgsim.comms import (
    BROADCAST_ID,
    MAX_AGENT_ID,
    MAX_DATAGRAM,
    MAX_PAYLOAD,
    OVERHEAD,
    AuthenticationError,
    IntegrityError,
    MalformedError,
    OversizedError,
    PacketCodec,
    PacketHeader,
    ProtocolError,
    SERVER_ID,
    ReplayError,
    ReplayWindow,
    TruncatedError,
    UnsupportedVersionError,
)
from cgsim.comms.codec import HEADER_SIZE

KEY = bytes(range(32))


def header(**kw):
    base = dict(sender=3, dst=SERVER_ID, msg_type=2, flags=1, sequence=7, message_id=11, fragment_index=0,
                fragment_count=1)
    base.update(kw)
    return PacketHeader(**base)


def test_first_word_is_the_papers_layout():
    h = header(sender=0b10101, msg_type=0b01110)  # agent 21 -> server (destination 32)
    dgram = PacketCodec(KEY).seal(h, b"abc")
    (word, size) = struct.unpack(">HH", dgram[:4])
    assert word == 0b10101_100000_01110
    assert size == 3
    assert len(dgram) == OVERHEAD + 3
    # server -> agent 31: the sender field is 0, the destination says who it is for
    down = PacketCodec(KEY).seal(header(sender=SERVER_ID, dst=0b11111, msg_type=0b01110), b"")
    assert struct.unpack(">H", down[:2])[0] == 0b00000_011111_01110


def test_all_32_agent_ids_round_trip_both_ways():
    codec = PacketCodec(KEY)
    for aid in range(MAX_AGENT_ID + 1):
        up = header(sender=aid)
        down = header(sender=SERVER_ID, dst=aid)
        assert codec.open(codec.seal(up, b"u")).header == up
        assert codec.open(codec.seal(down, b"d")).header == down
    bc = header(sender=SERVER_ID, dst=BROADCAST_ID)
    assert codec.open(codec.seal(bc, b"b")).header == bc


def _raw(word, payload=b"x", key=KEY):
    import hmac
    import zlib
    body = struct.pack(">HHBBIIII", word, len(payload), 2, 0, 1, 1, 0, 1) + payload
    return body + struct.pack(">I", zlib.crc32(body)) + hmac.digest(key, body, "sha256")[:16]


@pytest.mark.parametrize("word, field", [
    ((4 << 11) | (7 << 5) | 2, "sender"),      # to agent 7 (so from the server) with sender field 4
    ((4 << 11) | (40 << 5) | 2, "dst"),        # reserved destination 33..62
    ((0 << 11) | (BROADCAST_ID << 5) | 0, "msg_type"),
])
def test_decoder_is_strict_about_direction(word, field):
    with pytest.raises(MalformedError) as info:
        PacketCodec(KEY).open(_raw(word))
    assert info.value.field == field


def test_seal_open_round_trip_and_limits():
    codec = PacketCodec(KEY)
    payload = bytes(range(256)) * 4 + b"x" * (MAX_PAYLOAD - 1024)
    h = header(sender=SERVER_ID, dst=BROADCAST_ID, fragment_index=4, fragment_count=9, sequence=2**32 - 1)
    dgram = codec.seal(h, payload)
    assert len(dgram) == MAX_DATAGRAM
    pkt = codec.open(dgram)
    assert pkt.header == h and pkt.payload == payload
    with pytest.raises(OversizedError):
        codec.seal(h, payload + b"!")


@pytest.mark.parametrize("kw, field", [
    (dict(sender=33), "sender"), (dict(dst=64), "dst"), (dict(msg_type=0), "msg_type"),
    (dict(dst=5), "dst"), (dict(sender=SERVER_ID, dst=SERVER_ID), "dst"), (dict(sender=SERVER_ID, dst=40), "dst"),
    (dict(flags=2), "flags"), (dict(fragment_index=1, fragment_count=1), "fragment_index"),
    (dict(fragment_count=0), "fragment_count"), (dict(sequence=-1), "sequence"),
])
def test_header_validation_names_field(kw, field):
    with pytest.raises(MalformedError) as info:
        header(**kw)
    assert info.value.field == field


def test_wrong_key_and_tampering_are_rejected():
    good, stranger = PacketCodec(KEY), PacketCodec(b"another mission key!")
    forged = stranger.seal(header(), b"I am agent 3")
    with pytest.raises(AuthenticationError):
        good.open(forged)
    # A tamperer who fixes up the CRC still fails the tag.
    dgram = bytearray(good.seal(header(), b"pose 1.0"))
    dgram[HEADER_SIZE] ^= 0x01
    body = bytes(dgram[:-20])
    dgram[-20:-16] = struct.pack(">I", __import__("zlib").crc32(body))
    with pytest.raises(AuthenticationError):
        good.open(bytes(dgram))
    # Line noise (no CRC fix-up) is reported as corruption, not forgery.
    noisy = bytearray(good.seal(header(), b"pose 1.0"))
    noisy[5] ^= 0x80
    with pytest.raises(IntegrityError):
        good.open(bytes(noisy))


def test_version_mismatch_is_reported():
    codec = PacketCodec(KEY)
    dgram = bytearray(codec.seal(header(), b"hi"))
    dgram[4] = 9
    body = bytes(dgram[:HEADER_SIZE + 2])
    import hashlib
    import hmac
    import zlib
    fixed = body + struct.pack(">I", zlib.crc32(body)) + hmac.new(KEY, body, hashlib.sha256).digest()[:16]
    with pytest.raises(UnsupportedVersionError):
        codec.open(fixed)


def test_size_word_must_match_datagram_length():
    codec = PacketCodec(KEY)
    dgram = codec.seal(header(), b"hello")
    with pytest.raises(TruncatedError):
        codec.open(dgram[:-1])
    with pytest.raises(OversizedError):
        codec.open(dgram + b"\0")
    with pytest.raises(TruncatedError):
        codec.open(b"")
    with pytest.raises(OversizedError):
        codec.open(bytes(MAX_DATAGRAM + 1))


def test_short_keys_are_refused():
    with pytest.raises(ValueError, match="key"):
        PacketCodec(b"short")


def test_replay_window():
    w = ReplayWindow(size=64)
    for seq in [50, 48, 60, 49, 100]:
        w.check(seq)
        w.accept(seq)
    for seq in [50, 48, 60, 100]:
        with pytest.raises(ReplayError, match="already"):
            w.check(seq)
    w.check(99)  # inside the window, unseen: fine (reordering)
    with pytest.raises(ReplayError, match="older"):
        w.check(100 - 64)
    w.check(100 - 63)


@pytest.mark.filterwarnings("error")
def test_fuzz_open_raises_only_protocol_errors():
    rng = np.random.default_rng(7)
    codec = PacketCodec(KEY)
    valid = [codec.seal(header(sequence=i, fragment_count=3, fragment_index=i % 3), rng.bytes(int(n)))
             for i, n in enumerate(rng.integers(0, MAX_PAYLOAD, size=20))]
    n = 0
    for _ in range(3000):
        d = bytearray(valid[int(rng.integers(len(valid)))])
        kind = rng.integers(0, 4)
        if kind == 0:
            for pos in rng.integers(0, len(d) * 8, size=rng.integers(1, 4)):
                d[pos >> 3] ^= 1 << (pos & 7)
        elif kind == 1:
            d = d[:rng.integers(0, len(d))]
        elif kind == 2:
            d += rng.bytes(int(rng.integers(1, 50)))
        else:
            d = bytearray(rng.bytes(int(rng.integers(0, 1400))))
        with pytest.raises(ProtocolError):
            codec.open(bytes(d))
        n += 1
    assert n == 3000
