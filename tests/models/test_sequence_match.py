"""Sequence (SeqSLAM-style) and contextual scoring of keyframe pairs (cgsim.models.sequence_match)."""

from __future__ import annotations

import numpy as np
import pytest

from cgsim.models.place_recognition import similarity_matrix
from cgsim.models.sequence_match import (
    contextual_similarity,
    contextual_similarity_matrix,
    sequence_scores,
    sequence_scores_by_agent,
    similarity_profiles,
)

N = M = 30
BG = 0.1
PEAK = 0.5


def _background(seed=0):
    rng = np.random.default_rng(seed)
    return BG + 0.02 * rng.standard_normal((N, M))


def _with_run(S, i0, j0, length, step_j=1, value=PEAK):
    S = S.copy()
    for k in range(length):
        S[i0 + k, j0 + step_j * k] = value
    return S


def test_isolated_peak_suppressed_diagonal_run_kept_both_directions():
    S = _background()
    S = _with_run(S, 5, 8, 7, +1)          # same direction of travel
    S = _with_run(S, 14, 27, 7, -1)        # opposite directions: j decreases while i increases
    S[25, 3] = PEAK                        # isolated look-alike, same raw similarity
    out = sequence_scores(S, radius=2, slack=0, weight=1.0)
    iso = out[25, 3]
    fwd = out[8, 11]                       # middle of the forward run
    rev = out[17, 24]                      # middle of the reverse run
    assert fwd > 0.45 and rev > 0.45       # runs keep (almost) their similarity
    assert iso < 0.35                      # the single peak is halved towards the background
    assert fwd - iso > 0.15 and rev - iso > 0.15
    # raw similarities were equal: the ordering comes only from the neighbours
    assert S[25, 3] == S[8, 11] == S[17, 24]


def test_direction_restriction():
    S = _with_run(_background(), 10, 25, 8, -1)
    both = sequence_scores(S, radius=2, weight=1.0)
    fwd_only = sequence_scores(S, radius=2, weight=1.0, directions=(1,))
    assert both[13, 22] > 0.45
    assert fwd_only[13, 22] < 0.35


def test_slack_follows_a_different_speed():
    S = _with_run(_background(), 4, 2, 12, +2)      # agent B twice as fast: j = 2 i
    no_slack = sequence_scores(S, radius=2, slack=0, weight=1.0)
    slack = sequence_scores(S, radius=2, slack=2, weight=1.0)
    i, j = 9, 12
    assert S[i, j] == PEAK
    assert slack[i, j] > no_slack[i, j] + 0.1


def test_sequence_ends_use_the_neighbours_that_exist():
    S = _with_run(_background(), 0, 0, 5, +1)        # run starting at both sequence starts
    S = _with_run(S, N - 5, M - 5, 5, +1)              # and one ending at both ends
    out = sequence_scores(S, radius=2, weight=1.0)
    assert np.all(np.isfinite(out))
    assert out[0, 0] > 0.45 and out[N - 1, M - 1] > 0.45
    # a length-1 sequence has no neighbours: the similarity is kept
    one = np.array([[0.3, 0.7, 0.1]])
    assert np.allclose(sequence_scores(one, radius=2, weight=1.0, directions=(1,)), one)
    assert np.allclose(sequence_scores(one.T, radius=2, weight=1.0, directions=(1,)), one.T)
    assert sequence_scores(np.zeros((0, 4))).shape == (0, 4)


def test_constant_matrix_is_a_fixed_point_and_weight_zero_is_identity():
    S = np.full((7, 9), 0.37)
    assert np.allclose(sequence_scores(S, radius=3, slack=1, weight=2.0), 0.37)
    R = _background(3)
    assert np.array_equal(sequence_scores(R, weight=0.0), R)
    assert np.array_equal(sequence_scores(R, radius=0), R)


def test_causal_ignores_future_keyframes():
    rng = np.random.default_rng(1)
    S = rng.uniform(-0.2, 0.6, (12, 12))
    t = np.arange(12.0)
    out = sequence_scores(S, radius=2, slack=1, weight=1.0, causal=True)
    for i, j in [(5, 5), (7, 3), (2, 9), (11, 11)]:
        T = max(t[i], t[j])
        S2 = S.copy()
        future = (t[:, None] > T) | (t[None, :] > T)
        S2[future] = rng.uniform(-1, 1, future.sum())
        out2 = sequence_scores(S2, radius=2, slack=1, weight=1.0, causal=True)
        assert out2[i, j] == pytest.approx(out[i, j])
    # the non-causal version does look ahead
    nc = sequence_scores(S, radius=2, slack=1, weight=1.0)
    assert not np.allclose(nc, out)
    # the newest keyframe of both sequences: only past neighbours, so the forward run ending there is kept
    R = _with_run(_background(), N - 4, M - 4, 4, +1)
    assert sequence_scores(R, radius=2, weight=1.0, causal=True)[N - 1, M - 1] > 0.45


def test_by_agent_matches_blocks_and_is_order_independent():
    rng = np.random.default_rng(2)
    n_per = 10
    agent = np.repeat([0, 1, 2], n_per)
    t = np.tile(np.arange(n_per, dtype=float), 3)
    Z = rng.standard_normal((3 * n_per, 16)).astype(np.float32)
    S = similarity_matrix(Z, Z).astype(np.float64)
    out = sequence_scores_by_agent(S, agent, t, radius=2, weight=1.0)
    a, b = slice(0, n_per), slice(n_per, 2 * n_per)
    assert np.allclose(out[a, b], sequence_scores(S[a, b], radius=2, weight=1.0))
    assert np.array_equal(out[a, a], S[a, a])                 # same-agent entries unchanged
    perm = rng.permutation(3 * n_per)
    out_p = sequence_scores_by_agent(S[np.ix_(perm, perm)], agent[perm], t[perm], radius=2, weight=1.0)
    assert np.allclose(out_p, out[np.ix_(perm, perm)])
    again = sequence_scores_by_agent(S, agent, t, radius=2, weight=1.0)
    assert np.array_equal(again, out)                         # deterministic


def test_bad_arguments():
    with pytest.raises(ValueError):
        sequence_scores(np.zeros(5))
    with pytest.raises(ValueError):
        sequence_scores(np.zeros((3, 3)), radius=-1)
    with pytest.raises(ValueError):
        sequence_scores(np.zeros((3, 3)), directions=(2,))
    with pytest.raises(ValueError):
        sequence_scores(np.zeros((3, 3)), t_a=[2.0, 1.0, 0.0])
    with pytest.raises(ValueError):
        contextual_similarity_matrix(np.eye(3), causal=True)


def _e(k, d=12):
    v = np.zeros(d, np.float32)
    v[k] = 1
    return v


def _unit(v):
    return v / np.linalg.norm(v)


def test_contextual_prefers_pairs_with_the_same_neighbours():
    ref = np.stack([_e(k) for k in range(1, 7)])               # other keyframes: places 1..6
    A, B = _unit(_e(1) + _e(2) + _e(7)), _unit(_e(1) + _e(2) + _e(8))     # one place, two views
    U, V = _unit(_e(0) + _e(9) + _e(1)), _unit(_e(0) + _e(9) + _e(4))     # look-alikes elsewhere
    assert float(A @ B) == pytest.approx(float(U @ V))          # equal cosine (2/3)
    c_true = contextual_similarity(A, B, ref, weight=0.5)[0, 0]
    c_fake = contextual_similarity(U, V, ref, weight=0.5)[0, 0]
    assert c_true > float(A @ B) > c_fake
    assert c_true == pytest.approx((2 / 3 + 0.5 * 1.0) / 1.5)   # identical profiles: correlation 1
    assert -1.0 <= c_fake <= 1.0


def test_contextual_degenerate_cases():
    rng = np.random.default_rng(4)
    A = rng.standard_normal((3, 8)).astype(np.float32)
    B = rng.standard_normal((4, 8)).astype(np.float32)
    cos = similarity_matrix(A, B)
    assert np.allclose(contextual_similarity(A, B, A[:1]), cos)        # < 2 references: cosine
    assert np.allclose(contextual_similarity(A, B, B, weight=0.0), cos)
    P = similarity_profiles(np.ones((2, 5)))                            # flat profile -> zeros, no NaN
    assert np.all(P == 0)
    with pytest.raises(ValueError):
        contextual_similarity(A, B, B, weight=-1)


def test_contextual_matrix_causal_uses_only_received_encodings():
    rng = np.random.default_rng(5)
    Z = rng.standard_normal((15, 10)).astype(np.float32)
    t = np.repeat(np.arange(5.0), 3)                          # three agents, keyframes at t = 0..4
    C = contextual_similarity_matrix(Z, 0.5, t, causal=True)
    nc = contextual_similarity_matrix(Z, 0.5)
    assert np.allclose(C, C.T) and np.allclose(nc, nc.T)
    assert np.allclose(nc, contextual_similarity(Z, Z, Z, 0.5))
    i, j = 1, 7                                                # T = max(t) = 2
    Z2 = Z.copy()
    Z2[t > 2] = rng.standard_normal((int(np.sum(t > 2)), 10))
    assert contextual_similarity_matrix(Z2, 0.5, t, causal=True)[i, j] == pytest.approx(C[i, j])
    # equals contextual_similarity with the reference received by then
    known = t <= 2
    assert C[i, j] == pytest.approx(contextual_similarity(Z[i], Z[j], Z[known], 0.5)[0, 0], abs=1e-6)
    # at the last time step everything has been received
    last = np.nonzero(t == 4)[0]
    assert np.allclose(C[last], nc[last], atol=1e-6)
    assert np.array_equal(contextual_similarity_matrix(Z, 0.5, t, causal=True), C)   # deterministic
