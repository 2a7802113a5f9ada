"""Matching keyframe encodings, and the ground truth to judge them by.

Matching (what an agent or the server runs, no ground truth):

- :func:`similarity_matrix` — cosine similarities of two sets of L2-normalised encodings.
- :func:`best_matches` — the database entries most similar to one query, above a threshold.
- Scoring a pair with more than its own cosine (temporal neighbours, SeqSLAM-style; the
  correlation of similarity profiles): :mod:`cgsim.models.sequence_match`. Measured in
  docs/place_recognition.md; not used by agents or the server (it did not clearly help).

Ground truth (for tests and benchmarks only; ``cgsim.eval``-side use, never inside an agent):

- :func:`covisibility` — the fraction of camera a's pixels (back-projected with a's metric
  z-depth) that land inside camera b's image and agree with b's depth (not occluded).
- :func:`covisibility_symmetric` — the mean (or min / max) of the two directions.

Poses are ``T_world_cam`` 4x4 (OpenCV camera: x right, y down, z forward), depth is metric
z-depth in metres with 0 = unknown (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Match",
    "similarity_matrix",
    "best_matches",
    "covisibility",
    "covisibility_symmetric",
    "precision_recall",
    "precision_at_recall",
]


@dataclass(frozen=True, slots=True)
class Match:
    """A database entry matched by a query: its row ``index`` and cosine ``score``."""

    index: int
    score: float


def _as_2d(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected encodings [N, D] or [D], got shape {np.shape(x)}")
    return a


def similarity_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Cosine similarity of every pair: A [N, D], B [M, D] -> S [N, M] float32 in [-1, 1].

    Encodings from :mod:`cgsim.models.encoder` are already L2-normalised, so this is the dot
    product; rows are re-normalised anyway so float16-transported encodings compare exactly
    like the originals (zero rows give similarity 0).
    """
    A = _as_2d(A, "A")
    B = _as_2d(B, "B")
    if A.shape[1] != B.shape[1]:
        raise ValueError(f"encoding sizes differ: A has D={A.shape[1]}, B has D={B.shape[1]}")
    A = A / np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-12)
    B = B / np.maximum(np.linalg.norm(B, axis=1, keepdims=True), 1e-12)
    return np.clip(A @ B.T, -1.0, 1.0).astype(np.float32)


def best_matches(query: np.ndarray, database: np.ndarray, threshold: float, k: int = 1,
                 exclude_recent: int = 0) -> list[Match]:
    """Up to ``k`` database rows most similar to ``query``, best first, with score >= threshold.

    query [D]; database [M, D] in insertion order (oldest first). ``exclude_recent``: ignore
    the last n rows — for matching against one's *own* keyframes, where the latest ones are
    trivially similar (temporal neighbours, not a revisit). Matching against other agents'
    encodings uses 0. An empty database gives [].
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if exclude_recent < 0:
        raise ValueError(f"exclude_recent must be >= 0, got {exclude_recent}")
    q = _as_2d(query, "query")
    if q.shape[0] != 1:
        raise ValueError(f"query: expected one encoding [D], got shape {np.shape(query)}")
    db = np.asarray(database, dtype=np.float32)
    if db.size == 0:
        return []
    db = _as_2d(db, "database")
    m = db.shape[0] - exclude_recent
    if m <= 0:
        return []
    s = similarity_matrix(q, db[:m])[0]
    order = np.argsort(-s, kind="stable")[:k]
    return [Match(int(i), float(s[i])) for i in order if s[i] >= threshold]


# ---------------------------------------------------------------- ground truth covisibility

def covisibility(T_world_cam_a: np.ndarray, depth_a: np.ndarray, T_world_cam_b: np.ndarray,
                 depth_b: np.ndarray, K: np.ndarray, K_b: np.ndarray | None = None,
                 rel_tol: float = 0.05, abs_tol: float = 0.10, stride: int = 1) -> float:
    """Fraction of camera a's valid pixels that camera b also sees (directional, in [0, 1]).

    Every pixel of a with depth > 0 (sampled every ``stride`` pixels) is back-projected with
    ``depth_a`` [Ha, Wa] (metric z-depth), moved into b's frame with ``T_world_cam_b^-1 @
    T_world_cam_a``, and counts as covisible when it lies in front of b, projects inside b's
    image (size of ``depth_b`` [Hb, Wb]) and its z agrees with b's depth at the nearest pixel
    within ``max(rel_tol * z, abs_tol)`` (5 % / 10 cm: an occluder in front of it, or a
    surface behind it that b sees through a gap, fails). ``K`` [3, 3] is a's calibration and
    b's too unless ``K_b`` is given. Pixels of b with unknown depth (0) never confirm.
    Returns 0.0 when a has no valid depth.
    """
    Ta = np.asarray(T_world_cam_a, dtype=np.float64)
    Tb = np.asarray(T_world_cam_b, dtype=np.float64)
    if Ta.shape != (4, 4) or Tb.shape != (4, 4):
        raise ValueError(f"poses must be 4x4, got {Ta.shape} and {Tb.shape}")
    da = np.asarray(depth_a, dtype=np.float64)
    db = np.asarray(depth_b, dtype=np.float32)
    if da.ndim != 2 or db.ndim != 2:
        raise ValueError(f"depths must be [H, W], got {da.shape} and {db.shape}")
    Ka = np.asarray(K, dtype=np.float64)
    Kb = Ka if K_b is None else np.asarray(K_b, dtype=np.float64)
    if Ka.shape != (3, 3) or Kb.shape != (3, 3):
        raise ValueError("K and K_b must be 3x3")
    s = max(int(stride), 1)
    vv, uu = np.mgrid[0:da.shape[0]:s, 0:da.shape[1]:s]
    z = da[vv, uu]
    ok = np.isfinite(z) & (z > 0)
    if not ok.any():
        return 0.0
    u, v, z = uu[ok].astype(np.float64), vv[ok].astype(np.float64), z[ok]
    x = (u - Ka[0, 2]) / Ka[0, 0] * z
    y = (v - Ka[1, 2]) / Ka[1, 1] * z
    p_a = np.stack([x, y, z], axis=0)                            # [3, P] in a's camera frame
    T_b_a = np.linalg.inv(Tb) @ Ta
    p_b = T_b_a[:3, :3] @ p_a + T_b_a[:3, 3:4]                   # [3, P] in b's camera frame
    zb = p_b[2]
    front = zb > 1e-6
    ub = np.full_like(zb, -1.0)
    vb = np.full_like(zb, -1.0)
    ub[front] = Kb[0, 0] * p_b[0, front] / zb[front] + Kb[0, 2]
    vb[front] = Kb[1, 1] * p_b[1, front] / zb[front] + Kb[1, 2]
    # pixel centres at integers (OpenCV): pixel i covers [i - 0.5, i + 0.5)
    iu = np.floor(ub + 0.5).astype(np.int64)
    iv = np.floor(vb + 0.5).astype(np.int64)
    Hb, Wb = db.shape
    inside = front & (iu >= 0) & (iu < Wb) & (iv >= 0) & (iv < Hb)
    seen = np.zeros(zb.shape, dtype=bool)
    if inside.any():
        d_obs = db[iv[inside], iu[inside]].astype(np.float64)
        tol = np.maximum(rel_tol * zb[inside], abs_tol)
        seen[inside] = (d_obs > 0) & (np.abs(d_obs - zb[inside]) <= tol)
    return float(seen.sum() / z.size)


def covisibility_symmetric(T_world_cam_a: np.ndarray, depth_a: np.ndarray, T_world_cam_b: np.ndarray,
                           depth_b: np.ndarray, K: np.ndarray, mode: str = "mean", **kw) -> float:
    """Both directions of :func:`covisibility` combined: ``mode`` = "mean" | "min" | "max"."""
    ab = covisibility(T_world_cam_a, depth_a, T_world_cam_b, depth_b, K, **kw)
    ba = covisibility(T_world_cam_b, depth_b, T_world_cam_a, depth_a, K, **kw)
    if mode == "mean":
        return 0.5 * (ab + ba)
    if mode == "min":
        return min(ab, ba)
    if mode == "max":
        return max(ab, ba)
    raise ValueError(f"mode must be 'mean', 'min' or 'max', got {mode!r}")


# ---------------------------------------------------------------- precision / recall

def precision_recall(scores: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision/recall of "score >= t" against boolean labels, for every distinct t.

    scores [P], positive [P] bool -> (precision [T], recall [T], thresholds [T]), thresholds
    decreasing (recall increasing). Ties are resolved together (one point per distinct score).
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(positive, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in size")
    if s.size == 0 or not y.any():
        raise ValueError("precision/recall needs at least one positive pair")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]      # last index of each distinct score
    tp, fp = tp[last], fp[last]
    return tp / (tp + fp), tp / y.sum(), s[last]


def precision_at_recall(scores: np.ndarray, positive: np.ndarray, recall: float) -> tuple[float, float]:
    """Best precision at a recall >= ``recall`` and the threshold that gives it."""
    p, r, t = precision_recall(scores, positive)
    ok = r >= recall - 1e-12
    i = int(np.argmax(np.where(ok, p, -1.0)))
    return float(p[i]), float(t[i])


def query_precision_recall(S: np.ndarray, C: np.ndarray, group: np.ndarray, positive: float = 0.3,
                           recall: float = 0.6) -> dict:
    """Loop-closure style precision/recall over *queries* (the usual place-recognition PR curve,
    e.g. Lowry et al., "Visual place recognition: a survey", 2016).

    Every item i is a query whose single best match j among the items of *other* groups
    (``group`` [N], e.g. the agent of each keyframe; ties go to the lowest index) is accepted
    when its similarity ``S[i, j]`` clears a threshold. Precision = accepted matches with
    ``C[i, j] >= positive`` / accepted; recall = correct accepted matches / queries that have
    any item with ``C >= positive``. This is what dynamic keyframing does with an incoming
    encoding (its best match against a threshold); the pair scoring of :func:`precision_recall`
    instead has to find every covisible pair. S, C: [N, N] similarity and ground-truth
    covisibility. Queries with equal scores are accepted together (one point per distinct
    score), as in :func:`precision_recall`.

    Returns queries, queries_with_a_covisible_keyframe, precision_at_recall_<recall> (the best
    precision at a recall >= it, as :func:`precision_at_recall`; 0 if no threshold reaches it),
    threshold_at_recall_<recall> (None then), recall_at_precision_0.95,
    recall_at_precision_1.0 and top1_precision (= recall@1: the fraction of the queries with a
    covisible item whose best match is covisible).
    """
    S = np.asarray(S, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    g = np.asarray(group).ravel()
    n = len(g)
    if S.shape != (n, n) or C.shape != (n, n):
        raise ValueError(f"query_precision_recall: S {S.shape} and C {C.shape} must both be [{n}, {n}]")
    other = g[:, None] != g[None, :]
    if not other.any():
        raise ValueError("query_precision_recall: needs items of at least two groups")
    S_other = np.where(other, S, -np.inf)
    best = np.argmax(S_other, axis=1)
    score = S_other[np.arange(n), best]
    ok = (C[np.arange(n), best] >= positive) & np.isfinite(score)
    has_pos = ((C >= positive) & other).any(axis=1)
    if not has_pos.any():
        raise ValueError("query_precision_recall: no query has a covisible item")
    order = np.argsort(-score, kind="stable")
    sc, y = score[order], ok[order]
    last = np.r_[np.nonzero(np.diff(sc))[0], n - 1]     # last query of each distinct score
    tp = np.cumsum(y)[last]
    prec = tp / (last + 1.0)
    rec = tp / int(has_pos.sum())
    thr = sc[last]
    reach = rec >= recall - 1e-12
    k = int(np.argmax(np.where(reach, prec, -1.0))) if reach.any() else None

    def best_recall(p_min: float) -> float:
        sel = prec >= p_min
        return float(rec[sel].max()) if sel.any() else 0.0

    return {"queries": int(n), "queries_with_a_covisible_keyframe": int(has_pos.sum()),
            f"precision_at_recall_{recall:g}": float(prec[k]) if k is not None else 0.0,
            f"threshold_at_recall_{recall:g}": float(thr[k]) if k is not None and np.isfinite(thr[k]) else None,
            "recall_at_precision_0.95": best_recall(0.95), "recall_at_precision_1.0": best_recall(1.0),
            "top1_precision": float(ok[has_pos].mean())}
