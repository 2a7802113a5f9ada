"""Candidate pairs: encoding similarity, then geometric verification rejects look-alikes."""

import dataclasses

import numpy as np
import pytest

from server.align_config import CandidateConfig
from server.candidates import encoding_candidates, find_candidates, verify_pair
from test_align_scene import INTR, make_submap, render_agent


def test_encoding_candidates_topk_threshold_mutual():
    a = np.eye(3, dtype=np.float32)
    b = np.array([[1, 0, 0], [0.8, 0.6, 0], [0, 0, 1]], dtype=np.float32)
    c = encoding_candidates(a, b, top_k=10, min_similarity=0.5)
    assert c[0][:2] in ((0, 0), (2, 2)) and c[-1][2] == pytest.approx(0.6)
    assert {(i, j) for i, j, _ in c} == {(0, 0), (2, 2), (0, 1), (1, 1)}
    assert {(i, j) for i, j, _ in encoding_candidates(a, b, 10, 0.5, mutual=True)} == {(0, 0), (2, 2)}
    assert len(encoding_candidates(a, b, top_k=1)) == 1
    with pytest.raises(ValueError, match="encodings"):
        encoding_candidates(a, b[:, :2])


def test_verification_accepts_true_pair_rejects_lookalike():
    _, ia, da, _ = render_agent("A")
    _, ib, db, _ = render_agent("B")
    _, idd, dd, _ = render_agent("D")
    ok = verify_pair(ia[5], ib[0], INTR, INTR, da[5], db[0])
    assert ok.ok and ok.n_inliers >= 25 and ok.n_depth_inliers >= 25
    # Same procedural texture family, different wall: similar looking, geometrically wrong.
    bad = verify_pair(ia[3], idd[3], INTR, INTR, da[3], dd[3])
    assert not bad.ok and bad.reason


def test_forced_similar_encodings_are_rejected_geometrically():
    a, d = make_submap("A", 0), make_submap("D", 3)
    # An encoder fooled by repetitive rooms: give D exactly A's encodings.
    d_fooled = dataclasses.replace(d, encodings=a.encodings.copy())
    assert find_candidates(a, d_fooled, CandidateConfig(top_k=7)) == []
    b = make_submap("B", 1)
    c = find_candidates(a, b)
    assert c and c[0].score >= 25


def test_prefetch_threads_give_the_serial_result():
    """workers > 1 only extracts features ahead: same pairs, same numbers, same order,
    including an early stop at max_verified (the prefetched extra work is discarded)."""
    a, b = make_submap("A", 0), make_submap("B", 1)
    for mv in (0, 2):
        serial = find_candidates(a, b, CandidateConfig(workers=1, max_verified=mv))
        a2, b2 = make_submap("A", 0), make_submap("B", 1)   # fresh depth caches
        threaded = find_candidates(a2, b2, CandidateConfig(workers=2, prefetch=3, max_verified=mv))
        assert [c.to_dict() for c in threaded] == [c.to_dict() for c in serial]
        assert serial and (mv == 0 or len(serial) == mv)
        for s, t in zip(serial, threaded):
            np.testing.assert_array_equal(s.T_a_b, t.T_a_b)
