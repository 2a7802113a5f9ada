"""Candidate keyframe pairs across two submaps: encoding similarity, then geometric verification.

The paper pairs keyframes whose NetVLAD encodings are similar. Procedural apartments repeat
rooms and textures, so a similar encoding alone is not proof of overlap: each candidate is
verified with local features (OpenCV SIFT/ORB), Lowe's ratio test and an essential-matrix
RANSAC, and -- when both submaps carry metric depth -- a 3D-3D rigid consensus of the matches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cgsim.geometry import se3_inverse
from cgsim.types import CameraIntrinsics

from .align_config import CandidateConfig


@dataclass(frozen=True, slots=True)
class Features:
    """Keypoints [N, 2] (pixels, OpenCV convention) and descriptors [N, D]."""

    keypoints: np.ndarray
    descriptors: np.ndarray | None
    kind: str


@dataclass(frozen=True, slots=True)
class Verification:
    """Result of verifying one image pair.

    n_matches: ratio-test matches; n_inliers: essential-matrix inliers; n_depth_inliers:
    3D-3D rigid inliers among them (-1 when not checked); matches [n_inliers, 2] index pairs of
    the inliers; ok: all thresholds passed; reason: why not.
    """

    n_matches: int
    n_inliers: int
    n_depth_inliers: int
    matches: np.ndarray
    ok: bool
    reason: str = ""
    T_ca_cb: np.ndarray | None = None
    """Rigid camera-b -> camera-a transform of the 3D-3D consensus (None when not checked)."""
    points_a: np.ndarray | None = None
    """[n_depth_inliers, 3] the 3D-consistent matches in camera a (metres); points_b likewise."""
    points_b: np.ndarray | None = None

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(self.n_matches, 1)


@dataclass(frozen=True, slots=True)
class CandidatePair:
    """A verified keyframe pair: index ``i`` in submap a, ``j`` in submap b."""

    i: int
    j: int
    similarity: float
    n_matches: int
    n_inliers: int
    n_depth_inliers: int
    T_a_b: np.ndarray | None = field(default=None, compare=False, repr=False)
    """This pair's own estimate of T_Sa_Sb (from the 3D-3D consensus and both keyframe poses)."""
    points_a: np.ndarray | None = field(default=None, compare=False, repr=False)
    """[n, 3] the 3D-consistent matches in submap a's frame; points_b: the same in submap b's."""
    points_b: np.ndarray | None = field(default=None, compare=False, repr=False)
    uv_a: np.ndarray | None = field(default=None, compare=False, repr=False)
    """[m, 2] pixels in keyframe i of every epipolar-inlier match; uv_b: the same in keyframe j."""
    uv_b: np.ndarray | None = field(default=None, compare=False, repr=False)
    X_a: np.ndarray | None = field(default=None, compare=False, repr=False)
    """[m, 3] those matches lifted with keyframe i's depth into submap a's frame (NaN rows where
    the depth is unknown); X_b: with keyframe j's depth into submap b's frame."""
    X_b: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def score(self) -> float:
        """Ranking key: inliers (3D-consistent ones when checked)."""
        return float(self.n_depth_inliers if self.n_depth_inliers >= 0 else self.n_inliers)

    def to_dict(self) -> dict:
        return {"i": self.i, "j": self.j, "similarity": self.similarity, "n_matches": self.n_matches,
                "n_inliers": self.n_inliers, "n_depth_inliers": self.n_depth_inliers}


# ----------------------------------------------------------------------------- features

def _gray(img: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(img)
    if img.ndim == 3:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def upsample_factor(width: int, min_width: int) -> int:
    """Integer factor that brings an image of ``width`` to at least ``min_width`` (>= 1)."""
    return max(1, int(np.ceil(min_width / max(int(width), 1)))) if min_width > 0 else 1


def extract_features(image: np.ndarray, kind: str = "sift", max_features: int = 2000,
                     min_width: int = 0) -> Features:
    """Detect and describe local features of an RGB uint8 image [H, W, 3].

    ``min_width`` > 0 upsamples small images (bicubic, integer factor) before detection, so
    that 64x48 or 128x96 keyframes yield enough SIFT features; keypoints are returned in the
    original image's pixel coordinates.
    """
    import cv2

    if kind == "sift":
        det = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)
    elif kind == "orb":
        det = cv2.ORB_create(nfeatures=max_features)
    else:
        raise ValueError(f"extract_features: feature must be 'sift' or 'orb', got {kind!r}")
    g = _gray(image)
    f = upsample_factor(g.shape[1], min_width)
    if f > 1:
        g = cv2.resize(g, (g.shape[1] * f, g.shape[0] * f), interpolation=cv2.INTER_CUBIC)
    kps, desc = det.detectAndCompute(g, None)
    pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    if f > 1:  # pixel centres: x_orig = (x_up + 0.5) / f - 0.5
        pts = (pts + 0.5) / f - 0.5
    return Features(pts, desc, kind)


def match_features(fa: Features, fb: Features, ratio: float = 0.8) -> np.ndarray:
    """Mutual-nearest + ratio-test matches -> [M, 2] int (index in a, index in b)."""
    import cv2

    if fa.descriptors is None or fb.descriptors is None or len(fa.keypoints) < 2 or len(fb.keypoints) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    norm = cv2.NORM_L2 if fa.kind == "sift" else cv2.NORM_HAMMING
    bf = cv2.BFMatcher(norm)
    knn = bf.knnMatch(fa.descriptors, fb.descriptors, k=2)
    fwd = {}
    for m in knn:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            fwd[m[0].queryIdx] = m[0].trainIdx
    back = bf.match(fb.descriptors, fa.descriptors)
    best_b = {m.queryIdx: m.trainIdx for m in back}
    out = [(a, b) for a, b in fwd.items() if best_b.get(b) == a]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def normalized(points: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Pixels [N, 2] -> normalised image coordinates [N, 2]."""
    return np.c_[(points[:, 0] - intr.cx) / intr.fx, (points[:, 1] - intr.cy) / intr.fy]


def essential_inliers(pa: np.ndarray, pb: np.ndarray, ia: CameraIntrinsics, ib: CameraIntrinsics,
                      px: float = 2.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Essential-matrix RANSAC on matched pixels [N, 2] -> (inlier mask [N], E or None).

    Works in normalised coordinates so the two cameras may differ; the threshold is
    ``px`` pixels divided by the mean focal length.
    """
    import cv2

    n = len(pa)
    if n < 8:
        return np.zeros(n, dtype=bool), None
    na, nb = normalized(pa, ia), normalized(pb, ib)
    f = 0.25 * (ia.fx + ia.fy + ib.fx + ib.fy)
    cv2.setRNGSeed(seed)
    try:
        # USAC (deterministic, own seeded RNG): ~10x faster than cv2.RANSAC's 5-point loop.
        method = getattr(cv2, "USAC_DEFAULT", cv2.RANSAC)
        E, mask = cv2.findEssentialMat(na, nb, np.eye(3), method=method, prob=0.999, threshold=px / f)
    except cv2.error:  # degenerate input (e.g. identical points from a camera that did not move)
        return np.zeros(n, dtype=bool), None
    if E is None or mask is None:
        return np.zeros(n, dtype=bool), None
    if E.shape[0] > 3:  # several solutions: keep the first (the one the mask refers to)
        E = E[:3]
    return mask.ravel().astype(bool), E


def backproject(points: np.ndarray, depth: np.ndarray, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] + z-depth image -> camera-frame points [N, 3] and a valid mask [N].

    Depth is read at the nearest pixel; 0 (unknown) gives invalid.
    """
    h, w = depth.shape
    u = np.clip(np.round(points[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(points[:, 1]).astype(int), 0, h - 1)
    z = depth[v, u].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    n = normalized(points, intr)
    return np.c_[n * z[:, None], z], valid


def _kabsch_batch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fits B ~ R A + t for a batch of point sets [M, n, 3] -> R [M, 3, 3], t [M, 3]."""
    ca, cb = A.mean(1, keepdims=True), B.mean(1, keepdims=True)
    H = np.swapaxes(A - ca, 1, 2) @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.tile(np.eye(3), (len(A), 1, 1))
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    t = cb[:, 0] - np.einsum("mij,mj->mi", R, ca[:, 0])
    return R, t


def rigid_ransac(A: np.ndarray, B: np.ndarray, thresh: np.ndarray | float, iters: int = 200,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC rigid transform with B ~ R A + t on [N, 3] pairs -> (T [4, 4], inlier mask).

    Minimal 3-point samples, all hypotheses fitted and scored at once (vectorised Kabsch);
    the best consensus is refitted on its inliers twice (least squares, then re-scored).
    """
    from cgsim.geometry import umeyama_alignment

    A = np.asarray(A, dtype=np.float64).reshape(-1, 3)
    B = np.asarray(B, dtype=np.float64).reshape(-1, 3)
    n = len(A)
    best = np.zeros(n, dtype=bool)
    T_best = np.eye(4)
    if n < 3:
        return T_best, best
    rng = np.random.default_rng(seed)
    thresh = np.broadcast_to(np.asarray(thresh, dtype=np.float64), (n,))
    idx = np.stack([rng.choice(n, 3, replace=False) for _ in range(iters)])
    # Degenerate (near-collinear) samples give arbitrary rotations; they just score badly.
    R, t = _kabsch_batch(A[idx], B[idx])
    r = np.linalg.norm(np.einsum("mij,nj->mni", R, A) + t[:, None] - B[None], axis=-1)
    inl = r < thresh[None]
    # Ties broken by the smaller summed residual of the inliers.
    score = inl.sum(1) - 1e-3 * np.where(inl, r / thresh[None], 0).sum(1) / max(n, 1)
    m = int(np.argmax(score))
    best = inl[m]
    T_best[:3, :3], T_best[:3, 3] = R[m], t[m]
    for _ in range(2):
        if best.sum() < 3:
            break
        try:
            T = umeyama_alignment(A[best], B[best], with_scale=False)
        except ValueError:
            break
        res = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1)
        new = res < thresh
        if new.sum() < best.sum():
            break
        best, T_best = new, T
    return T_best, best


# ----------------------------------------------------------------------------- verification

def verify_pair(img_a: np.ndarray, img_b: np.ndarray, intr_a: CameraIntrinsics, intr_b: CameraIntrinsics,
                depth_a: np.ndarray | None = None, depth_b: np.ndarray | None = None,
                config: CandidateConfig = CandidateConfig(), feats: tuple[Features, Features] | None = None,
                epipolar: Verification | None = None) -> Verification:
    """Geometric verification of one keyframe pair (see module docstring).

    ``epipolar``: a passed depth-free verification of the same pair (same features) whose
    matches are reused, so that only the 3D-3D consensus is computed."""
    cfg = config
    if epipolar is not None and epipolar.ok:
        return _depth_check(feats[0], feats[1], epipolar.n_matches, epipolar.matches, intr_a, intr_b,
                            depth_a, depth_b, cfg)
    fa, fb = feats if feats is not None else (
        extract_features(img_a, cfg.feature, cfg.max_features, cfg.min_width),
        extract_features(img_b, cfg.feature, cfg.max_features, cfg.min_width))
    m = match_features(fa, fb, cfg.ratio)
    empty = np.zeros((0, 2), dtype=np.int64)
    if len(m) < max(cfg.min_inliers, 8):
        return Verification(len(m), 0, -1, empty, False, f"only {len(m)} ratio-test matches")
    pa, pb = fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]]
    inl, _ = essential_inliers(pa, pb, intr_a, intr_b, cfg.ransac_px)
    n_in = int(inl.sum())
    mi = m[inl]
    if n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * len(m):
        return Verification(len(m), n_in, -1, mi, False,
                            f"{n_in}/{len(m)} epipolar inliers (need {cfg.min_inliers} and "
                            f"{cfg.min_inlier_ratio:.0%})")
    return _depth_check(fa, fb, len(m), mi, intr_a, intr_b, depth_a, depth_b, cfg)


def _depth_check(fa, fb, n_matches, mi, intr_a, intr_b, depth_a, depth_b, cfg) -> Verification:
    m = np.zeros(n_matches)  # only its length is used below
    n_in = len(mi)
    n_d = -1
    if cfg.depth_check and depth_a is not None and depth_b is not None:
        Xa, va = backproject(fa.keypoints[mi[:, 0]], depth_a, intr_a)
        Xb, vb = backproject(fb.keypoints[mi[:, 1]], depth_b, intr_b)
        v = va & vb
        thr = cfg.depth_inlier_m + cfg.depth_inlier_rel * Xa[v, 2]
        T_ab, d_in = rigid_ransac(Xb[v], Xa[v], thr)
        n_d = int(d_in.sum())
        if n_d < cfg.min_depth_inliers or n_d < cfg.min_depth_inlier_ratio * n_in:
            return Verification(len(m), n_in, n_d, mi, False,
                                f"{n_d}/{n_in} matches agree in 3D (need {cfg.min_depth_inliers} and "
                                f"{cfg.min_depth_inlier_ratio:.0%})")
        return Verification(len(m), n_in, n_d, mi, True, "", T_ab, Xa[v][d_in], Xb[v][d_in])
    return Verification(len(m), n_in, n_d, mi, True)


def encoding_candidates(enc_a: np.ndarray, enc_b: np.ndarray, top_k: int = 5, min_similarity: float = 0.5,
                        mutual: bool = False, per_keyframe: int = 0, mask: np.ndarray | None = None
                        ) -> list[tuple[int, int, float]]:
    """Keyframe pairs by cosine similarity of L2-normalised encodings [Ka, D], [Kb, D].

    Returns up to ``top_k`` (i, j, similarity), best first, all >= ``min_similarity``; with
    ``mutual`` only pairs that are each other's best match. ``per_keyframe`` > 0 first keeps
    only pairs that are among the ``per_keyframe`` most similar of their row (a keyframe of a)
    or of their column (a keyframe of b): a relative criterion, because the absolute
    similarities of weak encoders are low and scene dependent (docs/place_recognition.md), so
    every keyframe proposes its best partners and geometric verification decides.
    ``mask`` [Ka, Kb] bool: pairs where it is False are never proposed (loop search within one
    submap masks out keyframes close in time).
    """
    ea, eb = np.asarray(enc_a, np.float64), np.asarray(enc_b, np.float64)
    if ea.ndim != 2 or eb.ndim != 2 or ea.shape[1] != eb.shape[1]:
        raise ValueError(f"encoding_candidates: encodings must be [Ka, D] and [Kb, D], got {ea.shape}, {eb.shape}")
    S = ea @ eb.T
    if mask is not None:
        S = np.where(np.asarray(mask, dtype=bool), S, -np.inf)
    keep = S >= min_similarity
    if per_keyframe > 0:
        kr, kc = min(per_keyframe, S.shape[1]), min(per_keyframe, S.shape[0])
        rank = np.zeros_like(keep)
        rows = np.argsort(-S, axis=1, kind="stable")[:, :kr]
        rank[np.arange(S.shape[0])[:, None], rows] = True
        cols = np.argsort(-S, axis=0, kind="stable")[:kc]
        rank[cols, np.arange(S.shape[1])[None]] = True
        keep &= rank
    ii, jj = np.nonzero(keep)
    if mutual:
        keep = (S.argmax(1)[ii] == jj) & (S.argmax(0)[jj] == ii)
        ii, jj = ii[keep], jj[keep]
    order = np.argsort(-S[ii, jj], kind="stable")[:top_k]
    return [(int(ii[o]), int(jj[o]), float(S[ii[o], jj[o]])) for o in order]


def find_candidates(sa, sb, config: CandidateConfig = CandidateConfig(), cache: dict | None = None,
                    mask: np.ndarray | None = None) -> list[CandidatePair]:
    """Verified candidate pairs between submaps ``sa`` and ``sb`` (server.submap.Submap), best first.

    ``cache`` (optional dict) memoises features per (agent, keyframe index) across calls.
    An empty list means "no verified candidate pair": the submaps are not merged.
    ``mask`` [Ka, Kb]: only pairs where it is True are proposed (encoding_candidates).
    """
    cfg = config
    cache = {} if cache is None else cache
    proposals = list(encoding_candidates(sa.encodings, sb.encodings, cfg.top_k, cfg.min_similarity, cfg.mutual,
                                         cfg.per_keyframe, mask))
    # Features of the next ``prefetch`` proposals are extracted in worker threads while the
    # calling thread verifies (OpenCV releases the GIL). Keyframe depth stays on demand in the
    # calling thread, only for pairs that pass the epipolar check: a speculative render is
    # wasted on a pair that fails, and numba's workqueue layer aborts on concurrent renders.
    # Every result is what the serial code computes (features are consumed in proposal order).
    pool = None
    if cfg.workers > 1 and len(proposals) > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=int(cfg.workers), thread_name_prefix="candidates")
    jobs: dict = {}  # feature cache key -> Future

    def fkey(s, k):
        return (s.agent, int(k), cfg.feature, cfg.max_features, cfg.min_width)

    def _extract(s, k):
        return extract_features(s.images[k], cfg.feature, cfg.max_features, cfg.min_width)

    def prefetch(n):
        if pool is None or n >= len(proposals):
            return
        i, j, _ = proposals[n]
        for s, k in ((sa, i), (sb, j)):
            key = fkey(s, k)
            if key not in cache and key not in jobs:
                jobs[key] = pool.submit(_extract, s, k)

    def feats(s, k):
        key = fkey(s, k)
        if key not in cache:
            f = jobs.pop(key, None)
            cache[key] = f.result() if f is not None else _extract(s, k)
        return cache[key]

    def depth(s, k):
        if not cfg.depth_check:
            return None
        return s.keyframe_depth(k, cfg.min_depth_m, source=cfg.depth_source)

    def lift(s, k, uv, d):
        T = s.T_submap_cam[k]
        if d is None:
            return np.full((len(uv), 3), np.nan)
        X, ok = backproject(uv, d, s.intrinsics)
        X = X @ T[:3, :3].T + T[:3, 3]
        X[~ok] = np.nan
        return X

    out = []
    try:
        for n in range(min(cfg.prefetch, len(proposals))):
            prefetch(n)
        for n, (i, j, sim) in enumerate(proposals):
            prefetch(n + max(cfg.prefetch, 0))
            if _verify_proposal(sa, sb, i, j, sim, cfg, feats, depth, lift, out):
                break
    finally:
        if pool is not None:
            for f in jobs.values():
                f.cancel()
            pool.shutdown(wait=True)
    out.sort(key=lambda c: -c.score)
    return out


def _verify_proposal(sa, sb, i, j, sim, cfg, feats, depth, lift, out) -> bool:
    """Verify one proposal (i, j) and append it to ``out`` if it passes; True = stop (enough)."""
    fa, fb = feats(sa, i), feats(sb, j)
    # Epipolar check first; depth (rendered on demand, cached) only for pairs that pass it.
    v = verify_pair(sa.images[i], sb.images[j], sa.intrinsics, sb.intrinsics, None, None, cfg, feats=(fa, fb))
    da = db = None
    if v.ok and cfg.depth_check:
        da, db = depth(sa, i), depth(sb, j)
        if da is not None and db is not None:
            v = verify_pair(sa.images[i], sb.images[j], sa.intrinsics, sb.intrinsics, da, db, cfg,
                            feats=(fa, fb), epipolar=v)
    if v.ok:
        T_ab = pa = pb = None
        Ta, Tb = sa.T_submap_cam[i], sb.T_submap_cam[j]
        if v.T_ca_cb is not None:
            T_ab = Ta @ v.T_ca_cb @ se3_inverse(Tb)
            pa = v.points_a @ Ta[:3, :3].T + Ta[:3, 3]
            pb = v.points_b @ Tb[:3, :3].T + Tb[:3, 3]
        uva, uvb = fa.keypoints[v.matches[:, 0]], fb.keypoints[v.matches[:, 1]]
        out.append(CandidatePair(i, j, sim, v.n_matches, v.n_inliers, v.n_depth_inliers, T_ab, pa, pb,
                                 uva, uvb, lift(sa, i, uva, da), lift(sb, j, uvb, db)))
        if cfg.max_verified and len(out) >= cfg.max_verified:
            return True
    return False


def find_loop_candidates(s, config: CandidateConfig = CandidateConfig(), cache: dict | None = None,
                         min_gap_s: float = 3.0, top_k: int = 24, max_verified: int = 8) -> list[CandidatePair]:
    """Verified revisits within one submap: keyframe pairs (i, j) with t_j - t_i >= ``min_gap_s``,
    proposed by encoding similarity and verified exactly like pairs across submaps (an agent's
    own loop closures; the paper has none). Best first."""
    from dataclasses import replace

    t = np.asarray(s.timestamps, dtype=np.float64)
    mask = (t[None, :] - t[:, None]) >= min_gap_s
    if not mask.any():
        return []
    cfg = replace(config, top_k=top_k, max_verified=max_verified)
    return find_candidates(s, s, cfg, cache, mask=mask)


def best_candidate(sa, sb, config: CandidateConfig = CandidateConfig(), cache: dict | None = None
                   ) -> CandidatePair | None:
    """The best verified pair, or None ("not merged: no verified candidate pair")."""
    c = find_candidates(sa, sb, config, cache)
    return c[0] if c else None
