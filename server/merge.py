"""Submap-pair alignment (the whole pipeline) and the incremental GlobalMap.

    gm = GlobalMap(AlignConfig())
    for s in received_submaps:          # server.submap.Submap, in arrival order
        for r in gm.add(s):
            print(r.a, r.b, r.merged, r.reason)
    gm.save("out/")                      # global_map.ply, global/agent_<i>.txt, pairs.json

The reference frame is the first submap received. A new submap is tried against every merged
one (the best-verified candidate wins); one that cannot be aligned yet stays pending and is
retried whenever another submap is merged, so chains (C -> B -> A) compose.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from cgsim.geometry import se3_inverse, so3_log

from .align_config import AlignConfig, MergeConfig
from .candidates import CandidatePair, find_candidates, rigid_ransac
from .procrustes import two_stage_procrustes
from .refine import (depth_scale_sensitivity, direct_alignment, reprojection_inliers, refine_pose_alignment,
                     refine_render_alignment, rotation_std)
from .submap import Submap
from .view_alignment import ViewAligner, make_view_aligner


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two rigid transforms [4, 4]."""
    dt = float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))
    dr = float(np.rad2deg(np.linalg.norm(so3_log(np.asarray(T_est)[:3, :3].T @ np.asarray(T_gt)[:3, :3]))))
    return dt, dr


def gt_relative(sa: Submap, sb: Submap) -> np.ndarray | None:
    """Ground-truth T_Sa_Sb from both submaps' gt keyframe poses (least squares), or None."""
    Ta, Tb = sa.T_world_submap_gt(), sb.T_world_submap_gt()
    return None if Ta is None or Tb is None else se3_inverse(Ta) @ Tb


def gt_relative_local(sa: Submap, sb: Submap, i: int, j: int) -> np.ndarray | None:
    """Ground-truth T_Sa_Sb *at keyframes i (of a) and j (of b)*: the transform that gives those
    two cameras their true relative pose, T_Sa_ci (Tgt_w_ci^-1 Tgt_w_cj) T_Sb_cj^-1; None without gt.
    Free of both agents' drift elsewhere (docs/metrics.md)."""
    if sa.T_world_cam_gt is None or sb.T_world_cam_gt is None:
        return None
    return (sa.T_submap_cam[i] @ se3_inverse(sa.T_world_cam_gt[i]) @ sb.T_world_cam_gt[j]
            @ se3_inverse(sb.T_submap_cam[j]))


def dr_inliers(s1, s2, cands, *Ts) -> list[int]:
    return [reprojection_inliers(s1, s2, cands, T) for T in Ts]


def pooled_correspondences(s1: Submap, candidates: list[CandidatePair]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The 3D-consistent matches of verified pairs, pooled: (points in S1 [N, 3], the same in S2
    [N, 3], inlier thresholds [N] in metres), or None when no pair carries points.

    Threshold per point: 5 cm plus 5% of its distance to submap 1's keyframe camera (depth
    errors grow with range)."""
    P1, P2, thr = [], [], []
    for c in candidates:
        if c.points_a is None or len(c.points_a) == 0:
            continue
        d = np.linalg.norm(c.points_a - s1.T_submap_cam[c.i][:3, 3], axis=1)
        P1.append(c.points_a)
        P2.append(c.points_b)
        thr.append(0.05 + 0.05 * d)
    if not P1:
        return None
    return np.concatenate(P1), np.concatenate(P2), np.concatenate(thr)


def consensus_score(T: np.ndarray, pool) -> float:
    """Truncated-quadratic agreement of T_S1_S2 with pooled correspondences (higher is better)."""
    P1, P2, thr = pool
    r = np.linalg.norm(P2 @ T[:3, :3].T + T[:3, 3] - P1, axis=1) / thr
    return float(np.clip(1.0 - r ** 2, 0.0, None).sum())


def _direct_pool(s1: Submap, s2: Submap, candidates: list[CandidatePair], cfg: AlignConfig,
                 anchor: int = 0) -> list[CandidatePair]:
    """The verified pairs pooled by the direct estimate around ``candidates[anchor]`` (first):
    of the best ``direct_pairs`` (more when the anchor ranks lower), those within
    ``direct_window_s`` of the anchor on both sides (0 = no restriction). A drifting agent's
    submap is only locally rigid: pooling pairs from places seconds apart gives a compromise
    that is right nowhere; the pose graph takes the other places."""
    c0 = candidates[anchor]
    ranked = candidates[: max(1, cfg.direct_pairs, anchor + 1)]
    pool = [c0] + [c for c in ranked if c is not c0]
    if cfg.direct_window_s > 0:
        ta, tb = s1.timestamps, s2.timestamps
        pool = [c for c in pool if abs(ta[c.i] - ta[c0.i]) <= cfg.direct_window_s
                and abs(tb[c.j] - tb[c0.j]) <= cfg.direct_window_s]
    return pool[: max(1, cfg.direct_pairs)]


def _direct_places(s1: Submap, s2: Submap, candidates: list[CandidatePair], cfg: AlignConfig):
    """Anchors for the direct estimate, best first, each outside the pools of the earlier ones
    (a different place of the overlap), at most ``max_pairs_tried``: yields (anchor, pool).
    Without a window (``direct_window_s`` 0) every pool is the same best pairs: one place."""
    used: set[int] = set()
    tried = 0
    n_places = max(1, cfg.max_pairs_tried) if cfg.direct_window_s > 0 else 1
    for k, c in enumerate(candidates):
        if tried >= n_places:
            return
        if id(c) in used:
            continue
        pool = _direct_pool(s1, s2, candidates, cfg, k)
        used.update(id(p) for p in pool)
        tried += 1
        yield k, pool


@dataclass
class Stage:
    """One pipeline stage: name, seconds, error vs ground truth (NaN without), details."""

    name: str
    seconds: float
    trans_err_m: float = float("nan")
    rot_err_deg: float = float("nan")
    info: dict = field(default_factory=dict)


@dataclass
class PairResult:
    """Outcome of aligning submap ``b`` to submap ``a`` (T_a_b maps b's frame into a's)."""

    a: str
    b: str
    merged: bool
    reason: str = ""
    T_a_b: np.ndarray | None = None
    trans_err_m: float = float("nan")
    rot_err_deg: float = float("nan")
    seconds: float = 0.0
    stages: list[Stage] = field(default_factory=list)
    candidate: CandidatePair | None = None
    n_candidates: int = 0
    t_a: float | None = None
    """Timestamps of the matched keyframes (``candidate.i`` in a, ``candidate.j`` in b): the
    scorer finds the pair by time (docs/metrics.md, local error)."""
    t_b: float | None = None
    trans_err_local_m: float = float("nan")
    """Error against the ground truth *at the matched keyframe pair* (gt_relative_local); the
    translation part is the position error of s2's matched camera mapped into s1."""
    rot_err_local_deg: float = float("nan")
    depth_sensitivity_m: float = float("nan")
    """How far the direct estimate moves under the assumed depth disagreement between the two
    submaps (refine.depth_scale_sensitivity; the smallest over the places tried; NaN when no
    direct estimate was accepted)."""
    rotation_std_deg: float = float("nan")
    """Standard error of the kept direct estimate's rotation for ``AlignConfig.rotation_noise_px``
    keypoint errors (refine.rotation_std, the rotation check: step 1d of docs/alignment.md), and
    ``translation_std_m`` that of the matched camera of submap 2 (reported only); NaN when not
    measured (no direct estimate, or its translation already undetermined)."""
    translation_std_m: float = float("nan")

    def to_dict(self) -> dict:
        d = {"a": self.a, "b": self.b, "merged": self.merged, "reason": self.reason,
             "trans_err_m": self.trans_err_m, "rot_err_deg": self.rot_err_deg, "seconds": self.seconds,
             "T_a_b": None if self.T_a_b is None else np.asarray(self.T_a_b).tolist(),
             "candidate": None if self.candidate is None else self.candidate.to_dict(),
             "n_candidates": self.n_candidates, "t_a": self.t_a, "t_b": self.t_b,
             "trans_err_local_m": self.trans_err_local_m, "rot_err_local_deg": self.rot_err_local_deg,
             "depth_sensitivity_m": self.depth_sensitivity_m,
             "rotation_std_deg": self.rotation_std_deg, "translation_std_m": self.translation_std_m,
             "stages": [asdict(s) for s in self.stages]}
        return _jsonable(d)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def align_submaps(s1: Submap, s2: Submap, config: AlignConfig = AlignConfig(),
                  aligner: ViewAligner | None = None, candidates: list[CandidatePair] | None = None,
                  feature_cache: dict | None = None, candidate_seconds: float = 0.0) -> PairResult:
    """Estimate T_S1_S2 (submap 2 -> submap 1) with the full pipeline.

    candidates: verified pairs (computed when None); the best ``config.max_pairs_tried`` are
    tried in order until the view aligner places the matched keyframes of both sides.
    candidate_seconds: time already spent finding given ``candidates`` (counted in ``seconds``).
    Errors per stage are filled in when both submaps carry ground truth.
    """
    cfg = config
    t_start = time.perf_counter() - candidate_seconds
    aligner = aligner or make_view_aligner(cfg.view_aligner, **cfg.view_aligner_options)
    gt = gt_relative(s1, s2)
    res = PairResult(s1.agent, s2.agent, False)

    def stage(name, t0, T=None, **info):
        st = Stage(name, time.perf_counter() - t0, info=info)
        if T is not None and gt is not None:
            st.trans_err_m, st.rot_err_deg = pose_error(T, gt)
        res.stages.append(st)
        return st

    t0 = time.perf_counter() - candidate_seconds
    if candidates is None:
        candidates = find_candidates(s1, s2, cfg.candidates, feature_cache)
    res.n_candidates = len(candidates)
    stage("candidates", t0, n_verified=len(candidates))
    if not candidates:
        res.reason = "not merged: no verified candidate pair"
        res.seconds = time.perf_counter() - t_start
        return res

    use_depth = cfg.use_depth
    dsrc, dmin = cfg.candidates.depth_source, cfg.candidates.min_depth_m
    T = T_view = T_direct = dr = None
    direct_pool, direct_anchor = candidates[:1], 0
    view_cand = None
    # 1) Direct metric estimate from the verified pairs alone (two-way reprojection, refine.py).
    if cfg.init in ("auto", "direct"):
        t0 = time.perf_counter()
        # The best verified pair's place first; another place of the overlap only when that
        # estimate is accepted but does not determine the translation (far surfaces seen from
        # metres apart: depth_scale_sensitivity) or its rotation (a narrow, near-planar patch at
        # low resolution: rotation_std, step 1d of docs/alignment.md). A failed estimate goes to
        # the view path, as before.
        best, tried, passed = None, [], None
        nan2 = (float("nan"), float("nan"))
        for anchor, pool in _direct_places(s1, s2, candidates, cfg):
            d = direct_alignment(s1, s2, pool, cfg.direct_px)
            if d is None or d.n_inliers < cfg.direct_min_inliers:
                tried.append({"anchor": [pool[0].i, pool[0].j], "n_inliers": 0 if d is None else d.n_inliers,
                              "depth_sensitivity_m": float("nan")})
                if best is None:  # the first place failed: keep it for the render guard
                    dr, direct_pool = d, pool
                break
            at = s2.T_submap_cam[pool[0].j][:3, 3]
            sn = depth_scale_sensitivity(s1, s2, pool, d.T_S1_S2, cfg.depth_disagreement, cfg.direct_px, at=at)
            place = {"anchor": [pool[0].i, pool[0].j], "n_inliers": d.n_inliers, "depth_sensitivity_m": sn}
            tried.append(place)
            sd = nan2
            if sn <= cfg.max_depth_sensitivity_m:  # the rotation check only where the translation is determined
                sd = rotation_std(s1, s2, pool, d.T_S1_S2, cfg.rotation_noise_px, at=at)
                place.update(rotation_std_deg=sd[0], translation_std_m=sd[1])
            if best is None or sn < best[3]:
                best = (d, pool, anchor, sn, sd)
            if sn <= cfg.max_depth_sensitivity_m and not sd[0] > cfg.max_rotation_std_deg:
                passed = (d, pool, anchor, sn, sd)
                break
        sens, sd = float("nan"), nan2
        if best is not None:
            # the place that passed both checks (the last one tried), else the best-determined one
            dr, direct_pool, direct_anchor, sens, sd = passed or best
            T_direct = dr.T_S1_S2
        stage("direct", t0, T_direct, **({"n_inliers": 0, "places": tried} if dr is None else {
            "n_inliers": dr.n_inliers, "n_obs": dr.n_obs, "rms_px": dr.rms_px, "seed": dr.seed,
            "depth_sensitivity_m": sens, "rotation_std_deg": sd[0], "translation_std_m": sd[1], "places": tried}))
        res.depth_sensitivity_m = sens
        res.rotation_std_deg, res.translation_std_m = sd
        if T_direct is not None and sens > cfg.max_depth_sensitivity_m:
            res.reason = (f"not merged: the overlap does not determine the translation (it moves "
                          f"{sens:.2f} m when the two submaps' depths are scaled by +-{cfg.depth_disagreement:.0%}, "
                          f"limit {cfg.max_depth_sensitivity_m:.2f} m; far surfaces seen from cameras far apart?)")
            res.seconds = time.perf_counter() - t_start
            return res
        if T_direct is not None and passed is None:
            res.reason = (f"not merged: the matches do not determine the rotation (standard error "
                          f"{sd[0]:.2f} deg for {cfg.rotation_noise_px:g} px keypoint errors, limit "
                          f"{cfg.max_rotation_std_deg:.2f} deg; {dr.n_obs} observations over a narrow or "
                          f"near-planar overlap at {s1.intrinsics.width}x{s1.intrinsics.height} px?)")
            res.seconds = time.perf_counter() - t_start
            return res
    # 2) The paper's path: view aligner + two-stage Procrustes + pose refinement ("view", or
    #    "auto" when the direct estimate failed).
    run_view = cfg.init == "view" or (cfg.init == "auto" and T_direct is None)
    for cand in (candidates[: max(1, cfg.max_pairs_tried)] if run_view else []):
        t0 = time.perf_counter()
        idx1 = s1.neighbours(cand.i, cfg.n_neighbors)
        idx2 = s2.neighbours(cand.j, cfg.n_neighbors)
        images = [s1.images[k] for k in idx1] + [s2.images[k] for k in idx2]
        intr = [s1.intrinsics] * len(idx1) + [s2.intrinsics] * len(idx2)
        depths = None
        if use_depth:
            depths = ([s1.keyframe_depth(k, dmin, source=dsrc) for k in idx1]
                      + [s2.keyframe_depth(k, dmin, source=dsrc) for k in idx2])
            if any(d is None for d in depths):
                depths = None
        va = aligner.estimate(images, intr, depths)
        n1 = len(idx1)
        v1, v2 = va.valid[:n1], va.valid[n1:]
        k1, k2 = int(np.nonzero(idx1 == cand.i)[0][0]), int(np.nonzero(idx2 == cand.j)[0][0])
        st = stage("view_alignment", t0, aligner=va.aligner, confidence=va.confidence, metric=va.metric,
                   valid=[int(v1.sum()), int(v2.sum())], n_views=[n1, len(idx2)], pair=[cand.i, cand.j])
        if not (v1[k1] and v2[k2] and v1.sum() >= 2 and v2.sum() >= 2):
            st.info["rejected"] = "matched keyframes not both registered with >= 2 views per side"
            continue
        TV1, TS1 = va.T_world_cam[:n1][v1], s1.T_submap_cam[idx1][v1]
        TV2, TS2 = va.T_world_cam[n1:][v2], s2.T_submap_cam[idx2][v2]
        kk1, kk2 = int(v1[:k1].sum()), int(v2[:k2].sum())
        t0 = time.perf_counter()
        if cfg.procrustes:
            pr = two_stage_procrustes(TV1, TS1, kk1, TV2, TS2, kk2, cfg.up_axis, cfg.procrustes_scale_at)
            T_view, T1 = pr.T_S1_S2, pr.T1
            stage("procrustes", t0, T_view, scale1=pr.scale1, scale2=pr.scale2, rms1_m=pr.rms1, rms2_m=pr.rms2)
        else:
            T1 = TS1[kk1] @ se3_inverse(TV1[kk1])
            T_view = T1 @ TV2[kk2] @ se3_inverse(TS2[kk2])
            stage("single_pair_init", t0, T_view)
        view_cand = cand
        if cfg.pose_refine:
            t0 = time.perf_counter()
            Q = T1[None] @ TV2
            sc = np.cbrt(np.linalg.det(Q[:, :3, :3]))
            Q[:, :3, :3] /= sc[:, None, None]
            rr = refine_pose_alignment(T_view, TS2, Q, cfg.pose_iters, cfg.pose_lr_trans, cfg.pose_lr_rot,
                                       cfg.pose_rot_weight)
            T_view = rr.T_S1_S2
            stage("pose_refine", t0, T_view, loss_init=rr.loss_init, loss_final=rr.loss_final, iters=rr.iters)
        break

    T = T_direct if T_direct is not None else T_view
    if T is None:
        res.reason = ("not merged: view aligner could not register the candidate keyframes" if run_view else
                      "not merged: too few reprojection inliers for the direct estimate")
        res.seconds = time.perf_counter() - t_start
        return res
    res.candidate = view_cand if (T_direct is None and view_cand is not None) else candidates[direct_anchor]
    res.t_a, res.t_b = float(s1.timestamps[res.candidate.i]), float(s2.timestamps[res.candidate.j])

    if cfg.render_refine:
        t0 = time.perf_counter()
        views = [s1.T_submap_cam[res.candidate.i]]
        if cfg.render_views >= 2:
            views.append(T @ s2.T_submap_cam[res.candidate.j])
        rr = refine_render_alignment(T, s1.gaussians, s2.gaussians, np.stack(views), s1.intrinsics,
                                     cfg.render_iters, cfg.render_lr, cfg.render_scale, cfg.render_opacity,
                                     cfg.render_max_depth_diff_m)
        info = {}
        if dr is not None and cfg.render_guard:
            # Keep the correction only if the (metric, outlier-free) pooled reprojection
            # evidence does not get worse: render losses are fooled by depth-biased maps.
            n0, n1 = dr_inliers(s1, s2, direct_pool, T, rr.T_S1_S2)
            info = {"reproj_inliers_before": n0, "reproj_inliers_after": n1, "kept": n1 >= n0}
        if info.get("kept", True):
            T = rr.T_S1_S2
        stage("render_refine", t0, rr.T_S1_S2, loss_init_m=rr.loss_init, loss_final_m=rr.loss_final,
              iters=rr.iters, n_pixels=rr.n_pixels, **info)
    res.merged, res.T_a_b = True, T
    if gt is not None:
        res.trans_err_m, res.rot_err_deg = pose_error(T, gt)
    gl = gt_relative_local(s1, s2, res.candidate.i, res.candidate.j)
    if gl is not None:  # translation error at the matched camera of s2 (no lever arm to the origin)
        Tj = s2.T_submap_cam[res.candidate.j]
        res.trans_err_local_m, res.rot_err_local_deg = pose_error(T @ Tj, gl @ Tj)
    res.seconds = time.perf_counter() - t_start
    return res


class GlobalMap:
    """Incremental global map in the frame of the first submap received (see module docstring).

    State: ``submaps`` (all received), ``T_ref_sub`` (merged ones: submap -> reference),
    ``pending`` (received, not aligned yet, with ``pending_reason``), ``results`` (every
    PairResult, in order), ``sizes`` (Gaussians per merged submap before/after pruning).
    """

    def __init__(self, config: AlignConfig = AlignConfig(), merge: MergeConfig = MergeConfig(),
                 aligner: ViewAligner | None = None) -> None:
        self.config, self.merge_config = config, merge
        self._aligner = aligner
        self.reference: str | None = None
        self.submaps: dict[str, Submap] = {}
        self.T_ref_sub: dict[str, np.ndarray] = {}
        self.pending: list[str] = []
        self.pending_reason: dict[str, str] = {}
        self.results: list[PairResult] = []
        self.T_ref_kf: dict[str, np.ndarray] = {}
        """Keyframe poses in the reference frame after the pose graph (empty when it is off)."""
        self.pose_graph_info: dict = {}
        self._sizes: dict[str, tuple[int, int]] = {}
        self._pieces: list | None = []
        self._feature_cache: dict = {}
        self._cand_cache: dict[tuple[str, str], list[CandidatePair]] = {}
        self._edge_cache: dict = {}
        self._overlap_cache: dict = {}

    @property
    def aligner(self) -> ViewAligner:
        if self._aligner is None:
            self._aligner = make_view_aligner(self.config.view_aligner, **self.config.view_aligner_options)
        return self._aligner

    @property
    def merged(self) -> list[str]:
        return list(self.T_ref_sub)

    def status(self, agent: str) -> str:
        if agent == self.reference:
            return "reference"
        if agent in self.T_ref_sub:
            return "merged"
        return "pending" if agent in self.pending else "unknown"

    def add(self, submap: Submap) -> list[PairResult]:
        """Receive a submap; align it (and any pending ones it unlocks). Returns this call's results."""
        if submap.agent in self.submaps:
            raise ValueError(f"GlobalMap.add: a submap of agent {submap.agent!r} was already received")
        self.submaps[submap.agent] = submap
        if self.reference is None:
            self.reference = submap.agent
            self._insert(submap, np.eye(4))
            return []
        # The newcomer is tried first: the pending ones can only have become alignable through it.
        self.pending.insert(0, submap.agent)
        out: list[PairResult] = []
        progress = True
        while progress and self.pending:
            progress = False
            for name in list(self.pending):
                r = self._try_merge(self.submaps[name])
                out.append(r)
                self.results.append(r)
                if r.merged:
                    self.pending.remove(name)
                    self.pending_reason.pop(name, None)
                    progress = True
                else:
                    self.pending_reason[name] = r.reason
        return out

    def _try_merge(self, s: Submap) -> PairResult:
        # Candidates against every merged submap; the best-verified one is aligned first.
        ranked = []
        for m in self.T_ref_sub:
            key = (m, s.agent)
            if key not in self._cand_cache:
                t0 = time.perf_counter()
                c = find_candidates(self.submaps[m], s, self.config.candidates, self._feature_cache)
                self._cand_cache[key] = (c, time.perf_counter() - t0)
            c, secs = self._cand_cache[key]
            if c:
                ranked.append((c[0].score, m, c, secs))
        if not ranked:
            return PairResult(self.reference or "", s.agent, False, "not merged: no verified candidate pair")
        ranked.sort(key=lambda x: -x[0])
        last = None
        for _, m, cands, secs in ranked:
            r = align_submaps(self.submaps[m], s, self.config, self.aligner, cands, candidate_seconds=secs)
            if r.merged:
                T_ref_s = self.T_ref_sub[m] @ r.T_a_b
                self._insert(s, T_ref_s)
                if self.config.pose_graph:
                    self._optimise(r)
                return r
            last = r
        return last

    def _insert(self, s: Submap, T_ref_s: np.ndarray) -> None:
        self.T_ref_sub[s.agent] = T_ref_s
        self._pieces = None  # rebuilt on demand (the pose graph may move earlier submaps too)

    # ------------------------------------------------------------------ pose graph

    def _match_edges(self, sa: Submap, sb: Submap, cands: list[CandidatePair], kind: str) -> list:
        """Edges from verified pairs, each pair's relative pose fitted from its own matches."""
        from .pose_graph import Edge

        key = (sa.agent, sb.agent, kind)
        if key in self._edge_cache:
            return self._edge_cache[key]
        pg = self.config.pose_graph_config
        out = []
        for c in cands[: max(0, pg.max_match_edges)]:
            dr = direct_alignment(sa, sb, [c], self.config.direct_px)
            if dr is None or dr.n_inliers < pg.match_min_inliers:
                continue
            Z = se3_inverse(sa.T_submap_cam[c.i]) @ dr.T_S1_S2 @ sb.T_submap_cam[c.j]
            d = float(np.linalg.norm(Z[:3, 3]))
            out.append(Edge(kind, sa.agent, c.i, sb.agent, c.j, Z, pg.match_sigma_t_m + pg.match_sigma_t_rel * d,
                            np.deg2rad(pg.match_sigma_r_deg + pg.match_sigma_r_per_m * d),
                            {"n_inliers": dr.n_inliers, "rms_px": dr.rms_px}))
        self._edge_cache[key] = out
        return out

    def _spread_candidates(self, sa: Submap, sb: Submap, cands: list[CandidatePair]) -> list[CandidatePair]:
        """More verified pairs for the pose graph, away from the ones found (the candidate stage
        stops at the best few, which tend to sit at one place): keyframe pairs within
        ``spread_gap_s`` of a found pair on both sides are masked out, the rest proposed
        (best similarity first) and verified as usual."""
        from dataclasses import replace

        pg = self.config.pose_graph_config
        key = (sa.agent, sb.agent, "spread")
        if pg.spread_max_verified <= 0:
            return []
        if key not in self._edge_cache:
            ta, tb = np.asarray(sa.timestamps), np.asarray(sb.timestamps)
            mask = np.ones((len(ta), len(tb)), dtype=bool)
            for c in cands:
                mask &= ~((np.abs(ta - ta[c.i])[:, None] < pg.spread_gap_s) & (np.abs(tb - tb[c.j])[None] < pg.spread_gap_s))
            cfg = replace(self.config.candidates, top_k=pg.spread_top_k, max_verified=pg.spread_max_verified,
                          per_keyframe=1)
            self._edge_cache[key] = find_candidates(sa, sb, cfg, self._feature_cache, mask=mask) if mask.any() else []
        return self._edge_cache[key]

    def _loop_edges(self, s: Submap) -> list:
        from .candidates import find_loop_candidates

        key = (s.agent, s.agent, "loop")
        if key not in self._edge_cache:
            pg = self.config.pose_graph_config
            c = find_loop_candidates(s, self.config.candidates, self._feature_cache, pg.loop_min_gap_s,
                                     pg.loop_top_k, pg.loop_max_verified)
            self._edge_cache[key] = self._match_edges(s, s, c, "loop") if c else []
        return self._edge_cache[key]

    def _optimise(self, r: PairResult) -> None:
        """Pose graph over every merged submap's keyframes (server/pose_graph.py), from the rigid
        merges; its time and edge counts are recorded as stages of ``r``."""
        from .pose_graph import odometry_edges, optimise_pose_graph

        pg = self.config.pose_graph_config
        t0 = time.perf_counter()
        edges = []
        for n in self.T_ref_sub:
            sm = self.submaps[n]
            edges += odometry_edges(n, sm.T_submap_cam, sm.timestamps, pg.odom_sigma_t_m, pg.odom_sigma_t_rel,
                                    pg.odom_sigma_r_deg, pg.odom_sigma_r_per_m)
        n_loop, t_loop = 0, 0.0
        if self.config.loop_closure:
            t1 = time.perf_counter()
            for n in self.T_ref_sub:
                L = self._loop_edges(self.submaps[n])
                n_loop += len(L)
                edges += L
            t_loop = time.perf_counter() - t1
            r.stages.append(Stage("loop_closure", t_loop, info={"n_loop_edges": n_loop}))
            r.seconds += t_loop
        t1 = time.perf_counter()
        n_inter = 0
        for (m, b), (cands, _) in self._cand_cache.items():
            if m in self.T_ref_sub and b in self.T_ref_sub and cands:
                cands = cands + self._spread_candidates(self.submaps[m], self.submaps[b], cands)
                E = self._match_edges(self.submaps[m], self.submaps[b], cands, "inter")
                n_inter += len(E)
                edges += E
        t_edges = time.perf_counter() - t1
        poses0 = {n: T[None] @ self.submaps[n].T_submap_cam for n, T in self.T_ref_sub.items()}
        ref = self.reference
        gauge = (ref, int(np.argmin(self.submaps[ref].timestamps)))
        res = optimise_pose_graph(poses0, edges, gauge, pg.robust_scale, pg.max_iters, gate_t_m=pg.gate_t_m,
                                  gate_r_deg=pg.gate_r_deg)
        self.T_ref_kf = res.poses
        moved = {n: float(np.linalg.norm(res.poses[n][:, :3, 3] - poses0[n][:, :3, 3], axis=1).max())
                 for n in poses0}
        self.pose_graph_info = {"n_edges": res.n_edges, "cost_init": res.cost_init, "cost_final": res.cost_final,
                                "nfev": res.nfev, "max_moved_m": moved, "seconds": res.seconds}
        info = dict(self.pose_graph_info, edge_seconds=t_edges)
        info.pop("seconds")
        T_pg = None
        if r.candidate is not None and r.a in res.poses and r.b in res.poses:
            # The pair's relative submap pose implied by the graph at the matched keyframes.
            ia, jb = r.candidate.i, r.candidate.j
            T_pg = (self.submaps[r.a].T_submap_cam[ia] @ se3_inverse(res.poses[r.a][ia]) @ res.poses[r.b][jb]
                    @ se3_inverse(self.submaps[r.b].T_submap_cam[jb]))
        st = Stage("pose_graph", time.perf_counter() - t0 - t_loop, info=info)
        gt = gt_relative(self.submaps[r.a], self.submaps[r.b])
        if T_pg is not None and gt is not None:
            st.trans_err_m, st.rot_err_deg = pose_error(T_pg, gt)
        r.stages.append(st)
        r.seconds += st.seconds
        self._pieces = None

    # ------------------------------------------------------------------ map building

    def _build(self) -> None:
        """Every merged submap's Gaussians in the reference frame (rigidly, or deformed with the
        pose graph's keyframe corrections), optional duplicate pruning in merge order."""
        from .pose_graph import deform_gaussians

        pieces, sizes = [], {}
        for n, T in self.T_ref_sub.items():
            s = self.submaps[n]
            if self.config.pose_graph and n in self.T_ref_kf:
                g = deform_gaussians(s.gaussians, s.T_submap_cam, self.T_ref_kf[n],
                                     self.config.pose_graph_config.anchor_depth_m)
            else:
                g = s.gaussians.detach().transform(T)
            before = len(g)
            if self.merge_config.prune_duplicates and pieces:
                g = self._prune(g, pieces)
            sizes[n] = (before, len(g))
            pieces.append(g)
        self._pieces, self._sizes = pieces, sizes

    @property
    def sizes(self) -> dict[str, tuple[int, int]]:
        """Gaussians per merged submap (before, after duplicate pruning)."""
        if self._pieces is None:
            self._build()
        return self._sizes

    def _prune(self, g, pieces):
        from scipy.spatial import cKDTree

        cfg = self.merge_config
        ref = torch.cat([p.means for p in pieces]).numpy()
        ref_c = torch.cat([p.colors for p in pieces]).numpy()
        tree = cKDTree(ref)
        d, j = tree.query(g.means.numpy(), k=1, distance_upper_bound=cfg.prune_radius_m)
        near = np.isfinite(d)
        dup = np.zeros(len(g), dtype=bool)
        dup[near] = np.abs(ref_c[j[near]] - g.colors.numpy()[near]).max(1) < cfg.prune_color_tol
        return g.prune(torch.as_tensor(dup))

    # ------------------------------------------------------------------ outputs

    @property
    def gaussians(self):
        from cgsim.splat.gaussian_map import GaussianMap

        if self._pieces is None:
            self._build()
        return GaussianMap.concat(self._pieces) if self._pieces else GaussianMap.empty()

    def keyframe_poses(self, name: str) -> np.ndarray:
        """T_ref_kf [K, 4, 4] of a merged submap: the pose graph's, else the rigid merge's."""
        if name in self.T_ref_kf:
            return self.T_ref_kf[name]
        return self.T_ref_sub[name][None] @ self.submaps[name].T_submap_cam

    def trajectories(self, every_frame: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per merged agent: (timestamps [K], T_ref_cam [K, 4, 4]) of its keyframes (or of every
        frame when the submap carries them and ``every_frame``)."""
        out = {}
        for name, T in self.T_ref_sub.items():
            s = self.submaps[name]
            Tk = self.keyframe_poses(name)
            if every_frame and s.frame_poses is not None:
                if name in self.T_ref_kf:  # each frame follows the correction of its nearest keyframe in time
                    C = Tk @ np.stack([se3_inverse(x) for x in s.T_submap_cam])
                    k = np.abs(s.frame_timestamps[:, None] - s.timestamps[None, :]).argmin(1)
                    out[name] = (s.frame_timestamps, C[k] @ s.frame_poses)
                else:
                    out[name] = (s.frame_timestamps, T[None] @ s.frame_poses)
            else:
                out[name] = (s.timestamps, Tk)
        return out

    def global_ate(self):
        """ATE of all merged agents' keyframes together against ground truth, one SE(3)
        alignment for all (how the paper scores a global map); None without ground truth."""
        from cgsim.eval.trajectory import ate

        est, ref = [], []
        for name in self.T_ref_sub:
            s = self.submaps[name]
            if s.T_world_cam_gt is None:
                return None
            est.append(self.keyframe_poses(name))
            ref.append(s.T_world_cam_gt)
        if not est or sum(len(e) for e in est) < 3:
            return None
        return ate(np.concatenate(est), np.concatenate(ref), align="se3")

    def pairs(self) -> list[dict]:
        return [r.to_dict() for r in self.results]

    def overlap_graph(self):
        """Predicted overlap of every keyframe pair of two merged agents (server/overlap.py):
        keyframe poses in the reference frame, depth rendered from each submap's Gaussians."""
        from .overlap import keyframe_overlaps

        names = self.merged
        subs = {n: self.submaps[n] for n in names}
        depths = {n: (np.stack([self._overlap_depth(s, k) for k in range(len(s))]) if len(s)
                      else np.zeros((0,) + s.images.shape[1:3], np.float32)) for n, s in subs.items()}
        if getattr(self, "_overlap_cache", None) is None:  # a GlobalMap pickled before the cache existed
            self._overlap_cache = {}
        cache = self._overlap_cache
        return keyframe_overlaps({n: self.keyframe_poses(n) for n in names}, depths,
                                 {n: s.intrinsics for n, s in subs.items()},
                                 {n: s.timestamps for n, s in subs.items()}, self.config.overlap,
                                 cache=cache, tokens={n: (id(s), s.timestamps.tobytes()) for n, s in subs.items()})

    @staticmethod
    def _overlap_depth(s: Submap, k: int) -> np.ndarray:
        """Keyframe k's depth for the overlap graph: the server's own estimate of its image when
        it has one (depth on the server), else the depth rendered from the submap."""
        d = s.keyframe_depth(k, source="estimated")
        return s.keyframe_depth(k) if d is None else d

    def agent_index(self) -> dict[str, int]:
        """File index per agent: the number in names like 'agent_3', else the arrival order."""
        out, used = {}, set()
        for name in self.submaps:
            m = re.fullmatch(r"agent_?(\d+)", name)
            if m and int(m.group(1)) not in used:
                out[name] = int(m.group(1))
                used.add(out[name])
        nxt = 0
        for name in self.submaps:
            if name not in out:
                while nxt in used:
                    nxt += 1
                out[name], _ = nxt, used.add(nxt)
        return out

    def save(self, out_dir: str | Path) -> dict:
        """Write global_map.ply, global/agent_<i>.txt (TUM, reference frame), pairs.json,
        overlaps.csv (when ``config.overlap.enabled``) and a summary.json (sizes, pending, ATE,
        configs). Returns the summary."""
        from cgsim.datasets.tum import write_tum_trajectory

        out = Path(out_dir)
        (out / "global").mkdir(parents=True, exist_ok=True)
        self.gaussians.to_ply(out / "global_map.ply")
        idx = self.agent_index()
        for name, (t, T) in self.trajectories(every_frame=True).items():
            write_tum_trajectory(out / "global" / f"agent_{idx[name]}.txt", t, T,
                                 header=f"agent {name} in the frame of reference submap {self.reference}")
        a = self.global_ate()
        summary = {"reference": self.reference, "merged": self.merged, "pending": dict(self.pending_reason),
                   "agent_files": {n: f"global/agent_{i}.txt" for n, i in idx.items() if n in self.T_ref_sub},
                   "sizes": {n: {"before": b, "after": f} for n, (b, f) in self.sizes.items()},
                   "n_gaussians": len(self.gaussians),
                   "global_ate_rmse_m": None if a is None else float(a.rmse),
                   "pose_graph": self.pose_graph_info if self.config.pose_graph else None,
                   "align_config": self.config.to_dict(), "merge_config": self.merge_config.to_dict()}
        (out / "pairs.json").write_text(json.dumps(self.pairs(), indent=1))
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1))
        # the overlap graph last: the merge's own outputs are on disk whatever happens to it
        oc = self.config.overlap
        path = out / "overlaps.csv"
        if not oc.enabled:
            path.unlink(missing_ok=True)  # a file from an earlier save would be scored as this one's
            return summary
        from .overlap import OverlapGraph, write_overlaps

        t0 = time.perf_counter()
        try:
            g = self.overlap_graph() if len(self.merged) >= 2 else OverlapGraph.empty()
            write_overlaps(path, g, comment=f"merged agents: {', '.join(self.merged)}")
            summary["overlaps"] = {"file": "overlaps.csv", "pairs": len(g), "overlapping": g.count_at(oc.threshold),
                                   "threshold": oc.threshold, "seconds": time.perf_counter() - t0}
        except Exception as exc:  # noqa: BLE001 - a failed graph must not cost the merge its summary
            path.unlink(missing_ok=True)
            summary["overlaps"] = {"error": f"{type(exc).__name__}: {exc}"}
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1))
        return summary
