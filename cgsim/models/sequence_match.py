"""Scoring keyframe pairs with more than one similarity: sequences and similarity profiles.

Agents exchange only fixed-size encodings, but every keyframe's encoding of every agent is
broadcast in time order with its timestamp, so an agent (and the server) holds *sequences*
of encodings and a growing set of everybody's encodings. Two ways to use that, both on top
of the cosine matrix of :func:`cgsim.models.place_recognition.similarity_matrix`:

- :func:`sequence_scores` (SeqSLAM, Milford & Wyeth 2012): a pair (i of agent A, j of agent
  B) is scored by its own similarity *and* the similarities of its temporal neighbours
  (i +- k against j +- k, either direction of travel, a slack of a few keyframes for
  different speeds). The hope is that an isolated look-alike is suppressed while a real
  revisit, whose neighbours also look alike, is kept.
- :func:`contextual_similarity` (second-order similarity, as in "query expansion" /
  "contextual dissimilarity" retrieval work): two keyframes of one place should also look
  alike *to every other keyframe*; the Pearson correlation of their similarity profiles
  against a reference set (all encodings known) is blended with their cosine.

Measured on the held-out design apartments (docs/place_recognition.md, benchmark
``benchmarks/place_recognition.py``): with one keyframe per second, consecutive keyframes
of one agent are barely more similar (cosine 0.25-0.43) than a cross-agent match at the
operating threshold (0.2), so temporal neighbours carry little evidence: the equal-weight
SeqSLAM window *lowers* strict precision at recall 0.6 (0.859 -> 0.70 for radius 2, slack
1), and a small neighbour weight gains +0.003. The similarity profile gains +0.021 (0.859 ->
0.880 non-causal, 0.874 causal) on the design scenes. On the held-out ``apartment`` neither
raises strict precision (0.844 single, 0.844 sequence, 0.840 contextual) and neither is
near 0.95: most remaining false positives are partially covisible pairs (0.1-0.3). So
neither is used by the agents or the server; they are here measured and reusable.

Both functions return scores on the cosine scale (weighted means of cosines /
correlations in [-1, 1]), deterministic (no randomness, stable order), numpy only.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "sequence_scores",
    "sequence_scores_by_agent",
    "similarity_profiles",
    "contextual_similarity",
    "contextual_similarity_matrix",
]


def _times(t, n: int, name: str) -> np.ndarray:
    if t is None:
        return np.arange(n, dtype=np.float64)
    a = np.asarray(t, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected {n} timestamps, got shape {np.shape(t)}")
    if np.any(np.diff(a) < 0):
        raise ValueError(f"{name}: timestamps must be in time order (non-decreasing)")
    return a


def sequence_scores(S: np.ndarray, *, radius: int = 1, slack: int = 0, weight: float = 0.25,
                    directions: tuple[int, ...] = (1, -1), t_a=None, t_b=None,
                    causal: bool = False) -> np.ndarray:
    """Sequence-aware score of every pair of two keyframe sequences (SeqSLAM-style).

    S [N, M]: similarities of sequence A's keyframes (rows, time order) with sequence B's
    (columns, time order). For a pair (i, j) and a direction of travel d (+1: both agents
    move along the place the same way, -1: opposite ways), the *support* is the mean over
    the offsets k = +-1 ... +-radius that exist of ``max_{|e| <= slack} S[i + k, j + d k + e]``
    (the slack lets the two agents move at different speeds); the support of the pair is the
    best over ``directions``. The score is the weighted mean

        score = (S[i, j] + weight * support) / (1 + weight)

    so it stays on the cosine scale. ``weight = 2 * radius`` is SeqSLAM's equal-weight window
    sum (up to scale); a pair without any usable neighbour (sequence of length 1, or causal at
    the start) keeps its own similarity.

    causal: only neighbours already received when the pair is scored may be used. The pair
    is scored when the later of its two keyframes arrives, at T = max(t_a[i], t_b[j]); a
    neighbour (i', j') counts when t_a[i'] <= T and t_b[j'] <= T (``t_a``, ``t_b``: the
    keyframe timestamps, default their indices). In effect the window is one-sided for the
    newer keyframe.

    Returns [N, M] float64.
    """
    S = np.asarray(S, dtype=np.float64)
    if S.ndim != 2:
        raise ValueError(f"S: expected [N, M], got shape {S.shape}")
    if radius < 0 or slack < 0 or weight < 0:
        raise ValueError(f"radius, slack and weight must be >= 0, got {radius}, {slack}, {weight}")
    if not directions or any(d not in (-1, 0, 1) for d in directions):
        raise ValueError(f"directions: a non-empty subset of (1, -1, 0), got {directions}")
    n, m = S.shape
    ta, tb = _times(t_a, n, "t_a"), _times(t_b, m, "t_b")
    if n == 0 or m == 0 or radius == 0 or weight == 0:
        return S.copy()
    T = np.maximum(ta[:, None], tb[None, :])
    ii = np.arange(n)[:, None]
    jj = np.arange(m)[None, :]
    support = np.full(S.shape, -np.inf)
    for d in directions:
        total = np.zeros(S.shape)
        count = np.zeros(S.shape)
        for k in [*range(-radius, 0), *range(1, radius + 1)]:
            i2 = ii + k
            ok_i = (i2 >= 0) & (i2 < n)
            i2c = np.clip(i2, 0, n - 1)
            best = np.full(S.shape, -np.inf)
            for e in range(-slack, slack + 1):
                j2 = jj + d * k + e
                ok = ok_i & (j2 >= 0) & (j2 < m)
                j2c = np.clip(j2, 0, m - 1)
                if causal:
                    ok = ok & (ta[i2c] <= T) & (tb[j2c] <= T)
                best = np.maximum(best, np.where(ok, S[i2c, j2c], -np.inf))
            has = np.isfinite(best)
            total += np.where(has, best, 0.0)
            count += has
        mean = np.where(count > 0, total / np.maximum(count, 1), -np.inf)
        support = np.maximum(support, mean)
    support = np.where(np.isfinite(support), support, S)
    return (S + weight * support) / (1.0 + weight)


def sequence_scores_by_agent(S: np.ndarray, agent: np.ndarray, t: np.ndarray, **kw) -> np.ndarray:
    """:func:`sequence_scores` on every cross-agent block of a square similarity matrix.

    S [N, N] over keyframes of several agents (any order), ``agent`` [N] ids, ``t`` [N]
    timestamps: each agent's keyframes are put in time order, every (agent a, agent b) block
    is scored as two sequences, and the result is written back in S's order. Same-agent
    entries are returned unchanged. ``kw``: the options of :func:`sequence_scores` (``t_a`` /
    ``t_b`` are taken from ``t``).
    """
    S = np.asarray(S, dtype=np.float64)
    agent = np.asarray(agent).reshape(-1)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if S.ndim != 2 or S.shape[0] != S.shape[1] or agent.shape != (S.shape[0],) or t.shape != agent.shape:
        raise ValueError(f"S must be [N, N] with agent and t [N]; got {S.shape}, {agent.shape}, {t.shape}")
    out = S.copy()
    ids = np.unique(agent)
    order = {a: (lambda ix: ix[np.argsort(t[ix], kind="stable")])(np.nonzero(agent == a)[0]) for a in ids}
    for a in ids:
        for b in ids:
            if a == b:
                continue
            ia, ib = order[a], order[b]
            out[np.ix_(ia, ib)] = sequence_scores(S[np.ix_(ia, ib)], t_a=t[ia], t_b=t[ib], **kw)
    return out


def similarity_profiles(S_ref: np.ndarray) -> np.ndarray:
    """Rows of S_ref [N, R] (similarities to a reference set) centred and L2-normalised, so
    that a dot product of two rows is the Pearson correlation of the two profiles."""
    X = np.asarray(S_ref, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"S_ref: expected [N, R], got shape {X.shape}")
    if X.shape[1] == 0:
        return X.copy()
    X = X - X.mean(axis=1, keepdims=True)
    nrm = np.linalg.norm(X, axis=1, keepdims=True)
    return np.where(nrm > 1e-12, X / np.maximum(nrm, 1e-12), 0.0)


def contextual_similarity(A: np.ndarray, B: np.ndarray, reference: np.ndarray, weight: float = 0.5) -> np.ndarray:
    """Cosine of A [N, D] x B [M, D], blended with the correlation of their similarity profiles.

    ``reference`` [R, D]: the encodings both are compared with (an agent: every encoding it
    holds, its own and the received ones; the server: those of the submaps it holds). The
    profile of a keyframe is its cosine with each reference encoding; two views of one place
    have correlated profiles, a look-alike pair often not (it resembles different things
    otherwise). Returns ``(cos + weight * corr) / (1 + weight)`` [N, M] float64, in [-1, 1].
    With fewer than 2 reference encodings the correlation is undefined and the cosine is
    returned. ``weight`` 0.5 was chosen on the design scenes (docs/place_recognition.md).
    """
    from .place_recognition import similarity_matrix

    if weight < 0:
        raise ValueError(f"weight must be >= 0, got {weight}")
    S = similarity_matrix(A, B).astype(np.float64)
    ref = np.asarray(reference, dtype=np.float32)
    if ref.ndim != 2 or len(ref) < 2 or weight == 0:
        return S
    Pa = similarity_profiles(similarity_matrix(A, ref))
    Pb = similarity_profiles(similarity_matrix(B, ref))
    return (S + weight * (Pa @ Pb.T)) / (1.0 + weight)


def contextual_similarity_matrix(Z: np.ndarray, weight: float = 0.5, t: np.ndarray | None = None,
                                 causal: bool = False) -> np.ndarray:
    """:func:`contextual_similarity` of every pair of Z [N, D] with all of Z as reference.

    causal (needs ``t`` [N]): the pair (i, j) is scored when the later of the two arrives, at
    T = max(t[i], t[j]), with only the encodings of time <= T as reference (what an agent
    holds at that moment). Returns [N, N] float64 (symmetric).
    """
    from .place_recognition import similarity_matrix

    Z = np.asarray(Z, dtype=np.float32)
    if not causal:
        return contextual_similarity(Z, Z, Z, weight)
    if t is None:
        raise ValueError("causal scoring needs the timestamps t")
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (len(Z),):
        raise ValueError(f"t: expected {len(Z)} timestamps, got shape {t.shape}")
    S = similarity_matrix(Z, Z).astype(np.float64)
    out = S.copy()
    T = np.maximum(t[:, None], t[None, :])
    for tt in np.unique(t):
        known = np.nonzero(t <= tt)[0]
        if len(known) < 2:
            continue
        P = similarity_profiles(S[np.ix_(known, known)])
        C = (S[np.ix_(known, known)] + weight * (P @ P.T)) / (1.0 + weight)
        sel = T[np.ix_(known, known)] == tt
        blk = out[np.ix_(known, known)]
        blk[sel] = C[sel]
        out[np.ix_(known, known)] = blk
    return out
