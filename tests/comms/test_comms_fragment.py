"""Fragmentation and bounded, resumable reassembly."""

import numpy as np
import pytest

from cgsim.comms import MAX_PAYLOAD, SERVER_ID, FragmentError, PacketHeader, Reassembler, fragment_count, split_payload


def headers(payload, sender=1, mid=5, msg_type=5, size=MAX_PAYLOAD):
    frags = split_payload(payload, size)
    return [(PacketHeader(sender, SERVER_ID, msg_type, 1, i, mid, i, len(frags)), f) for i, f in enumerate(frags)]


def test_split_sizes():
    assert fragment_count(0) == 1 and split_payload(b"") == [b""]
    frags = split_payload(bytes(2 * MAX_PAYLOAD + 1))
    assert [len(f) for f in frags] == [MAX_PAYLOAD, MAX_PAYLOAD, 1]
    with pytest.raises(ValueError):
        split_payload(b"x", MAX_PAYLOAD + 1)


def test_shuffled_and_duplicated_fragments_reassemble_exactly_once():
    rng = np.random.default_rng(0)
    payload = rng.bytes(200_000)
    pieces = headers(payload)
    stream = pieces + [pieces[i] for i in rng.integers(0, len(pieces), size=60)]  # duplicates
    order = rng.permutation(len(stream))
    r = Reassembler()
    results = [r.add(h, f, now=0.0) for h, f in (stream[i] for i in order)]
    done = [x for x in results if x is not None]
    assert done == [payload]
    assert r.stats.fragments_duplicate == 60
    assert r.buffered_bytes == 0 and r.partial_count() == 0
    # A late retransmission of a finished message is recognised, not redelivered.
    assert r.add(*pieces[3], now=1.0) is None
    assert r.status(1, 5).complete


def test_status_reports_held_fragments_for_resume():
    payload = bytes(50 * MAX_PAYLOAD)
    pieces = headers(payload)
    r = Reassembler()
    held = [0, 1, 2, 3, 7, 8, 20, 49]
    for i in held:
        r.add(*pieces[i], now=0.0)
    st = r.status(1, 5)
    assert st.cumulative == 4 and not st.complete and st.fragment_count == 50
    bits = np.unpackbits(np.frombuffer(st.held_bitmap, np.uint8), bitorder="little")
    assert sorted((np.flatnonzero(bits) + st.bitmap_base).tolist()) == held
    assert r.held_indices(1, 5).tolist() == held
    assert r.status(1, 99) is None


def test_inconsistent_fragments_are_rejected():
    pieces = headers(bytes(5000))
    r = Reassembler()
    r.add(*pieces[0], now=0.0)
    h, f = pieces[1]
    liar = PacketHeader(h.sender, h.dst, h.msg_type, h.flags, h.sequence, h.message_id, 1, h.fragment_count + 1)
    with pytest.raises(FragmentError, match="count"):
        r.add(liar, f, now=0.0)
    with pytest.raises(FragmentError, match="payload"):
        r.add(PacketHeader(1, SERVER_ID, 5, 1, 9, 5, 2, h.fragment_count), b"", now=0.0)  # empty middle fragment


def test_limits_bound_memory():
    # A type limit of 10 kB: a header claiming 10**6 fragments is refused before any state exists.
    r = Reassembler(type_limit=lambda t: 10_000)
    with pytest.raises(FragmentError, match="fragment_count"):
        r.add(PacketHeader(1, SERVER_ID, 5, 1, 0, 1, 0, 10**6), b"x" * 100, now=0.0)
    assert r.partial_count() == 0
    # max_inflight_per_sender: a new partial evicts the least recently updated one.
    r = Reassembler(max_inflight_per_sender=2)
    for mid in range(3):
        r.add(*headers(bytes(3000), mid=mid)[0], now=float(mid))
    assert r.partial_count(1) == 2 and r.status(1, 0) is None and r.stats.messages_evicted == 1
    # max_bytes_per_sender: buffered bytes stay under the cap.
    r = Reassembler(max_message_bytes=100_000, max_bytes_per_sender=20_000)
    for mid in range(5):
        for h, f in headers(bytes(30_000), mid=mid)[:10]:
            r.add(h, f, now=0.0)
        assert r.buffered_bytes <= 20_000 + MAX_PAYLOAD * 10


def test_stale_partials_expire_on_the_injected_clock():
    r = Reassembler(timeout_s=10.0)
    pieces = headers(bytes(5000))
    r.add(*pieces[0], now=0.0)
    assert r.expire(now=9.0) == 0
    r.add(*pieces[1], now=9.0)  # activity refreshes the timeout
    assert r.expire(now=18.0) == 0
    assert r.expire(now=19.5) == 1
    assert r.status(1, 5) is None and r.buffered_bytes == 0
