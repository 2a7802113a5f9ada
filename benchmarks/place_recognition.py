"""Place recognition between agents: precision/recall of keyframe-encoding similarity.

    python benchmarks/place_recognition.py [--encoder vlad] [--json OUT]

Scene ``apartment`` (held out of the codebook training), 3 agents on overlapping routes
(profiles ``square``, ``ego-centric``, ``fast-straight`` planned together by
``cgsim.sim.profiles.plan_agents``), one keyframe per ``--kf-dt`` seconds, rendered at
320x240 (RGB + depth). For every keyframe pair of *different* agents the ground truth is
the symmetric covisibility (mean of both directions, ``place_recognition.covisibility``
with 5 % / 10 cm depth agreement); a pair is covisible when it is >= 0.3. Reported:
precision at recall 0.6 (target >= 0.95), the same with the ambiguous band 0.05-0.3
left out, average precision, top-1 precision (each keyframe's best match among the other
agents' keyframes is covisible), bytes per encoding (float16) and per KeyframeEncoding
payload (float16 / int8), encode time per frame at 160x120 and 320x240 (median and IQR over
frames, this machine). Ground-truth checks: the false positives at the recall-0.6
threshold by covisibility band, and precision at recall 0.6 under other definitions
(both directions >= 0.3; only the band 0.1-0.3 left out).

The tuning scenes apartment-4 ... -7 use ``--scene apartment-4`` etc.; the learned
whitening is trained on other scenes (cgsim.models.train_codebook.LW_SCENES).

Scorings (``results["160x120"]["scoring"]``, cgsim.models.sequence_match), each with the
same metrics: ``single`` (the cosine of the pair, what the rest of this file reports),
``seqslam`` (equal-weight window, radius 2, slack 1), ``sequence`` (neighbour support with
weight 0.25, radius 1), ``contextual`` (cosine blended with the correlation of the two
similarity profiles against all keyframes, weight 0.5), ``contextual+sequence``; each also
``_causal`` (only what an agent has received when the later keyframe of the pair arrives).
Keyframe timestamps are the keyframe index times ``--kf-dt`` within each agent.

``--verify`` adds the server's geometric verification as a second stage
(``results["160x120"]["verification"]``, :func:`verification_scores`).

``--map-run DIR`` adds ``map_overlap`` to the scorings: every pair scored by the overlap that
the server's merged map predicts (benchmarks/place_recognition_map.py). DIR is a run folder of
the benchmark's routes as a mission; when it has no mission.yaml yet the mission is run there
first (three SLAM agents over the duration: ~8 min for 60 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cgsim.models.encoder import encoding_from_bytes, encoding_to_bytes, get_encoder  # noqa: E402
from cgsim.models.place_recognition import (  # noqa: E402
    covisibility_symmetric,
    precision_at_recall,
    precision_recall,
    similarity_matrix,
)
from cgsim.models.sequence_match import contextual_similarity_matrix, sequence_scores_by_agent  # noqa: E402

COVISIBLE = 0.3
AMBIGUOUS = (0.05, 0.3)


def render_sequence(scene_name: str, profiles: list[str], duration: float, kf_dt: float, seed: int):
    """rgb [N, 240, 320, 3], depth, T_world_cam [N, 4, 4], agent [N], K [3, 3], pairs [M, 2], cov [M].

    The same protocol the learned whitening is trained with (on other scenes):
    :func:`cgsim.models.train_codebook.render_covisibility_sequence`, plus the directional
    covisibilities (cov_ab, cov_ba) of every pair for the ground-truth checks.
    """
    from cgsim.models.train_codebook import render_covisibility_sequence

    return render_covisibility_sequence(scene_name, profiles, duration, kf_dt, seed)


def _precision_at(s, pos, keep=None, recall=0.6):
    if keep is not None:
        s, pos = s[keep], pos[keep]
    return precision_at_recall(s, pos, recall)


SEQSLAM = dict(radius=2, slack=1, weight=4.0)      # equal-weight SeqSLAM window (weight = 2 * radius)
SEQUENCE = dict(radius=1, slack=0, weight=0.25)    # neighbour support, chosen on the design scenes
CONTEXT_WEIGHT = 0.5                               # contextual_similarity weight, chosen on the design scenes
OPERATING = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4)


def scorings(Zw, agent, t, sequence=None, context_weight=CONTEXT_WEIGHT):
    """name -> [N, N] pair scores: the single-pair cosine and the sequence / contextual variants."""
    sequence = SEQUENCE if sequence is None else sequence
    S = similarity_matrix(Zw, Zw).astype(np.float64)
    out = {"single": S}
    for causal in (False, True):
        sfx = "_causal" if causal else ""
        out["seqslam" + sfx] = sequence_scores_by_agent(S, agent, t, causal=causal, **SEQSLAM)
        out["sequence" + sfx] = sequence_scores_by_agent(S, agent, t, causal=causal, **sequence)
        ctx = contextual_similarity_matrix(Zw, context_weight, t, causal=causal)
        out["contextual" + sfx] = ctx
        out["contextual+sequence" + sfx] = sequence_scores_by_agent(ctx, agent, t, causal=causal, **sequence)
    return out


def pair_metrics(M, pairs, cov, agent, C):
    """Strict P, P*, AP, top-1, recall at P* 0.95, FPs at recall 0.6 by band, fixed-threshold points."""
    pos = cov >= COVISIBLE
    amb = (cov > AMBIGUOUS[0]) & (cov < AMBIGUOUS[1])
    s = M[pairs[:, 0], pairs[:, 1]]
    p06, th06 = precision_at_recall(s, pos, 0.6)
    p06c, th06c = precision_at_recall(s[~amb], pos[~amb], 0.6)
    fp = (s >= th06) & ~pos
    bands = [0.0, 0.05, 0.1, 0.2, COVISIBLE]
    fp_bands = {f"{lo:g}-{hi:g}": int(np.sum(fp & (cov >= lo) & (cov < hi))) for lo, hi in zip(bands[:-1], bands[1:])}
    pk, rk, _ = precision_recall(s[~amb], pos[~amb])
    ok95 = pk >= 0.95
    p, r, _ = precision_recall(s, pos)
    n = len(M)
    S_other = np.where(agent[:, None] != agent[None, :], M, -np.inf)
    best = np.argmax(S_other, axis=1)
    has_pos = (C >= COVISIBLE).any(axis=1)
    ops = {}
    for th in OPERATING:
        sel = s >= th
        tp = int(np.sum(sel & pos))
        ops[f"{th:g}"] = {"precision": tp / max(int(sel.sum()), 1), "recall": tp / int(pos.sum()),
                          "precision_without_ambiguous": tp / max(int(np.sum(sel & ~amb)), 1)}
    return {
        "precision_at_recall_0.6": p06, "threshold_at_recall_0.6": th06,
        "precision_at_recall_0.6_without_ambiguous": p06c, "threshold_at_recall_0.6_without_ambiguous": th06c,
        "recall_at_precision_0.95_without_ambiguous": float(rk[ok95].max()) if ok95.any() else 0.0,
        "average_precision": float(np.sum(np.diff(np.r_[0.0, r]) * p)),
        "top1_precision": float(np.mean(C[np.arange(n), best][has_pos] >= COVISIBLE)),
        "false_positives_at_recall_0.6_by_covisibility": fp_bands,
        "at_threshold": ops,
    }


def query_metrics(S, C, agent, recall: float = 0.6) -> dict:
    """Loop-closure style PR over queries (each keyframe's best other-agent match):
    :func:`cgsim.models.place_recognition.query_precision_recall`."""
    from cgsim.models.place_recognition import query_precision_recall

    return query_precision_recall(S, C, agent, COVISIBLE, recall)


def verification_scores(small, depth, pairs, cov, Zw, seed: int) -> dict:
    """Place recognition as the server does it: the encoding's cosine, then the geometric
    verification of server/candidates.py (SIFT, essential-matrix RANSAC, 3D-3D consensus on the
    *simulated* metric depth at 160x120, what agents have). Scorings of every cross-agent pair:
    ``verified_then_cosine`` (verified pairs first, by cosine, then the rest by cosine),
    ``inliers_plus_cosine`` (epipolar inliers + 50 x cosine, a soft combination) and
    ``verified_then_overlap`` (verified pairs by the covisibility that their estimated relative
    pose and the estimated depths predict, then the rest by cosine). Differences from the server:
    no 0.3 m minimum depth (the server's rendered keyframe depth has one), all pairs verified
    instead of each keyframe's best proposals."""
    import cv2

    from cgsim.models.depth import get_depth_model
    from cgsim.types import CameraIntrinsics
    from server.align_config import CandidateConfig
    from server.candidates import extract_features, verify_pair

    t0 = time.perf_counter()
    n = len(small)
    h, w = small.shape[1:3]
    intr = CameraIntrinsics.from_fov(w, h, 60.0)
    dm = get_depth_model("simulated", seed=seed)
    dgt = [cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in depth]
    dest = [dm.estimate(small[i], intr.K, gt_depth=dgt[i]).depth for i in range(n)]
    S = similarity_matrix(Zw, Zw)  # Zw: the wire-form encodings of ``small``
    cfg = CandidateConfig()
    F = [extract_features(im, cfg.feature, cfg.max_features, cfg.min_width) for im in small]
    ok, n_in, est = np.zeros(len(pairs), bool), np.zeros(len(pairs)), np.full(len(pairs), -1.0)
    for k, (i, j) in enumerate(pairs):
        v = verify_pair(small[i], small[j], intr, intr, dest[i], dest[j], cfg, feats=(F[i], F[j]))
        ok[k], n_in[k] = v.ok, v.n_inliers
        if v.ok and v.T_ca_cb is not None:
            est[k] = covisibility_symmetric(np.eye(4), dest[i], v.T_ca_cb, dest[j], intr.K, stride=4)
    s = S[pairs[:, 0], pairs[:, 1]].astype(np.float64)
    pos = cov >= COVISIBLE
    amb = (cov > AMBIGUOUS[0]) & (cov < AMBIGUOUS[1])
    out = {"verified_pairs": int(ok.sum()), "verified_covisible_pairs": int(np.sum(ok & pos)),
           "recall_of_verification": float(np.sum(ok & pos) / max(int(pos.sum()), 1)),
           "precision_of_verification": float(np.sum(ok & pos) / max(int(ok.sum()), 1)), "seconds": 0.0,
           "by_covisibility": {}}
    edges = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.01]
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = (cov >= lo) & (cov < hi)
        out["by_covisibility"][f"{lo:g}-{min(hi, 1.0):g}"] = {
            "pairs": int(band.sum()), "verified_fraction": float(ok[band].mean()) if band.any() else float("nan"),
            "median_epipolar_inliers": float(np.median(n_in[band])) if band.any() else float("nan")}
    for name, sc in (("verified_then_cosine", np.where(ok, 2.0 + s, s)),
                     ("inliers_plus_cosine", n_in + 50.0 * s),
                     ("verified_then_overlap", np.where(ok, 2.0 + est, s))):
        p06, _ = precision_at_recall(sc, pos, 0.6)
        p06c, _ = precision_at_recall(sc[~amb], pos[~amb], 0.6)
        p03, _ = precision_at_recall(sc, pos, 0.3)   # inside the verified head (recall 0.37)
        pr, rc, _ = precision_recall(sc, pos)
        out[name] = {"precision_at_recall_0.6": p06, "precision_at_recall_0.6_without_ambiguous": p06c,
                     "precision_at_recall_0.3": p03, "average_precision": float(np.sum(np.diff(np.r_[0.0, rc]) * pr))}
    out["seconds"] = time.perf_counter() - t0
    print(f"verification: {out['verified_pairs']} pairs verified, {out['verified_covisible_pairs']} covisible "
          f"(recall {out['recall_of_verification']:.3f}, precision {out['precision_of_verification']:.3f}), "
          f"{out['seconds']:.0f} s")
    for name in ("verified_then_cosine", "inliers_plus_cosine", "verified_then_overlap"):
        print(f"  {name:24} P@R0.6 {out[name]['precision_at_recall_0.6']:.3f}  "
              f"P* {out[name]['precision_at_recall_0.6_without_ambiguous']:.3f}  "
              f"P@R0.3 {out[name]['precision_at_recall_0.3']:.3f}  AP {out[name]['average_precision']:.3f}")
    for band, v in out["by_covisibility"].items():
        print(f"  covisibility {band:9} {v['pairs']:5d} pairs, verified {v['verified_fraction']:.3f}, "
              f"median epipolar inliers {v['median_epipolar_inliers']:.0f}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--encoder", default="vlad")
    ap.add_argument("--encoder-path", default=None, help="weights/artifact path for the encoder")
    ap.add_argument("--scene", default="apartment")
    ap.add_argument("--profiles", nargs="+", default=["square", "ego-centric", "fast-straight"])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--kf-dt", type=float, default=1.0, help="seconds between keyframes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--seq-radius", type=int, default=SEQUENCE["radius"], help="'sequence' scoring: neighbours each side")
    ap.add_argument("--seq-slack", type=int, default=SEQUENCE["slack"], help="'sequence' scoring: speed slack (keyframes)")
    ap.add_argument("--seq-weight", type=float, default=SEQUENCE["weight"], help="'sequence' scoring: neighbour weight")
    ap.add_argument("--context-weight", type=float, default=CONTEXT_WEIGHT, help="'contextual' scoring weight")
    ap.add_argument("--verify", action="store_true",
                    help="also score every pair with the server's geometric verification (~3 min)")
    ap.add_argument("--map-run", default=None, metavar="DIR",
                    help="also score every pair by the overlap the merged map of this run predicts (the routes' "
                         "mission is run into DIR first when DIR has no mission.yaml)")
    a = ap.parse_args(argv)
    if a.map_run is not None:
        import place_recognition_map as prm

        if (Path(a.map_run) / "mission.yaml").is_file():
            prm.check_run(Path(a.map_run), a.scene, a.profiles, a.duration, a.seed)
        else:
            prm.run_routes(Path(a.map_run), a.scene, a.profiles, a.duration, a.seed)

    import cv2

    seq = dict(radius=a.seq_radius, slack=a.seq_slack, weight=a.seq_weight)
    kw = {"path": a.encoder_path} if a.encoder_path else {}
    enc = get_encoder(a.encoder, **kw)
    t0 = time.perf_counter()
    rgb, depth, T, agent, K, pairs, cov = render_sequence(a.scene, a.profiles, a.duration, a.kf_dt, a.seed)
    t_render = time.perf_counter() - t0
    n = len(rgb)
    t0 = time.perf_counter()
    # directional covisibilities for the ground-truth checks (cov is their mean)
    cov_min = np.array([covisibility_symmetric(T[i], depth[i], T[j], depth[j], K, mode="min", stride=4)
                        for i, j in pairs])
    t_cov = time.perf_counter() - t0
    pos = cov >= COVISIBLE
    amb = (cov > AMBIGUOUS[0]) & (cov < AMBIGUOUS[1])

    small = np.stack([cv2.resize(x, (160, 120), interpolation=cv2.INTER_AREA) for x in rgb])
    results = {}
    for res_name, imgs in (("160x120", small), ("320x240", rgb)):
        times, Z = [], []
        for im in imgs:
            t1 = time.perf_counter()
            Z.append(enc.encode(im))
            times.append((time.perf_counter() - t1) * 1e3)
        Z = np.stack(Z)
        Zw = np.stack([encoding_from_bytes(encoding_to_bytes(z), enc.dim) for z in Z])   # what travels
        S = similarity_matrix(Zw, Zw)
        s = np.array([S[i, j] for i, j in pairs])
        p06, th06 = precision_at_recall(s, pos, 0.6)
        p06c, th06c = precision_at_recall(s[~amb], pos[~amb], 0.6)
        # where the false positives at the recall-0.6 threshold lie in covisibility
        fp = (s >= th06) & ~pos
        bands = [0.0, 1e-9, 0.01, 0.05, 0.1, 0.2, COVISIBLE]
        fp_bands = {f"{lo:g}-{hi:g}" if lo else "0": int(np.sum(fp & (cov >= lo) & (cov < hi)) if lo else np.sum(fp & (cov < hi)))
                    for lo, hi in zip(bands[:-1], bands[1:])}
        # other ground-truth definitions: both directions >= 0.3 (min), ambiguous band 0.1-0.3 only
        p06_min, _ = _precision_at(s, cov_min >= COVISIBLE)
        p06_min_c, _ = _precision_at(s, cov_min >= COVISIBLE, ~((cov_min > AMBIGUOUS[0]) & (cov_min < COVISIBLE)))
        p06_c10, _ = _precision_at(s, pos, ~((cov > 0.1) & (cov < COVISIBLE)))
        # operating point for "ambiguous left out": precision >= 0.95 reached at which recall / threshold
        pk, rk, tk = precision_recall(s[~amb], pos[~amb])
        ok95 = pk >= 0.95
        r95 = float(rk[ok95].max()) if ok95.any() else 0.0
        t95 = float(tk[ok95][np.argmax(rk[ok95])]) if ok95.any() else float("nan")
        p, r, _ = precision_recall(s, pos)
        ap_ = float(np.sum(np.diff(np.r_[0.0, r]) * p))
        # top-1: each keyframe's best match among the other agents' keyframes
        C = np.zeros((n, n))
        for (i, j), c in zip(pairs, cov):
            C[i, j] = C[j, i] = c
        S_other = np.where(agent[:, None] != agent[None, :], S, -np.inf)
        best = np.argmax(S_other, axis=1)
        has_pos = (C >= COVISIBLE).any(axis=1)
        top1 = float(np.mean(C[np.arange(n), best][has_pos] >= COVISIBLE))
        q = np.percentile(times, [25, 50, 75])
        results[res_name] = {
            "precision_at_recall_0.6": p06, "threshold_at_recall_0.6": th06,
            "precision_at_recall_0.6_without_ambiguous": p06c, "threshold_at_recall_0.6_without_ambiguous": th06c,
            "recall_at_precision_0.95_without_ambiguous": r95, "threshold_at_precision_0.95_without_ambiguous": t95,
            "false_positives_at_recall_0.6_by_covisibility": fp_bands,
            "precision_at_recall_0.6_gt_min_both_directions": p06_min,
            "precision_at_recall_0.6_gt_min_both_directions_without_ambiguous": p06_min_c,
            "precision_at_recall_0.6_ambiguous_0.1_0.3_left_out": p06_c10,
            "average_precision": ap_,
            "top1_precision": top1, "encode_ms_median": float(q[1]), "encode_ms_iqr": [float(q[0]), float(q[2])],
        }
        if res_name == "160x120":      # the encoder area-resizes: 320x240 gives the same encodings
            Zw_small = Zw
            kf_t = np.zeros(n)
            for g in np.unique(agent):
                kf_t[agent == g] = np.arange(int(np.sum(agent == g))) * a.kf_dt
            results[res_name]["scoring"] = {k: pair_metrics(M, pairs, cov, agent, C)
                                            for k, M in scorings(Zw, agent, kf_t, seq, a.context_weight).items()}
            if a.map_run is not None:
                from cgsim.types import CameraIntrinsics

                M, info = prm.map_overlap_matrix(Path(a.map_run), agent, a.kf_dt,
                                                 CameraIntrinsics.from_fov(160, 120, 60.0))  # the missions' camera
                results[res_name]["scoring"]["map_overlap"] = pair_metrics(M, pairs, cov, agent, C)
                results[res_name]["map_overlap_run"] = info
            results[res_name]["query"] = query_metrics(S.astype(np.float64), C, agent)
    if a.verify:
        results["160x120"]["verification"] = verification_scores(small, depth, pairs, cov, Zw_small, a.seed)
    from cgsim.comms.messages import KeyframeEncoding

    wire = {q: len(KeyframeEncoding(0, 0, 0.0, Z[0], q).encode()) for q in ("float16", "int8")}
    out = {
        "encoder": enc.name, "dim": int(enc.dim), "bytes_per_encoding": int(len(encoding_to_bytes(Z[0]))),
        "keyframe_encoding_payload_bytes": wire,
        "scene": a.scene, "profiles": a.profiles, "duration_s": a.duration, "kf_dt_s": a.kf_dt, "seed": a.seed,
        "keyframes": int(n), "pairs": len(pairs), "covisible_pairs": int(pos.sum()), "ambiguous_pairs": int(amb.sum()),
        "covisible_threshold": COVISIBLE, "covisibility": "mean of both directions, 5 %/10 cm depth agreement",
        "covisible_pairs_min_both_directions": int((cov_min >= COVISIBLE).sum()),
        "scoring_parameters": {"seqslam": SEQSLAM, "sequence": seq, "context_weight": a.context_weight},
        "results": results, "render_s": t_render, "covisibility_s": t_cov,
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__},
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": __import__("os").cpu_count()},
    }
    if hasattr(enc, "meta"):
        out["encoder_meta"] = enc.meta
    print(f"place recognition, {a.scene}, agents {a.profiles}, {n} keyframes, {len(pairs)} cross-agent pairs "
          f"({pos.sum()} covisible >= {COVISIBLE}, {amb.sum()} ambiguous)")
    print(f"encoder {enc.name}: dim {enc.dim}, {out['bytes_per_encoding']} bytes/encoding (float16)")
    print(f"KeyframeEncoding payload: {wire['float16']} B (float16), {wire['int8']} B (int8)")
    print(f"{'input':>8} | {'P@R0.6':>7} | {'P@R0.6 no-amb':>13} | {'AP':>6} | {'top-1':>6} | {'ms/frame (IQR)':>18}")
    for k, v in results.items():
        print(f"{k:>8} | {v['precision_at_recall_0.6']:7.3f} | {v['precision_at_recall_0.6_without_ambiguous']:13.3f} | "
              f"{v['average_precision']:6.3f} | {v['top1_precision']:6.3f} | "
              f"{v['encode_ms_median']:6.1f} ({v['encode_ms_iqr'][0]:.1f}-{v['encode_ms_iqr'][1]:.1f})")
    v = results["160x120"]
    print(f"160x120: threshold at R0.6 {v['threshold_at_recall_0.6']:.3f} (no-amb {v['threshold_at_recall_0.6_without_ambiguous']:.3f}); "
          f"no-amb recall at P0.95 {v['recall_at_precision_0.95_without_ambiguous']:.3f} (threshold "
          f"{v['threshold_at_precision_0.95_without_ambiguous']:.3f})")
    print(f"false positives at R0.6 by covisibility: {v['false_positives_at_recall_0.6_by_covisibility']}")
    print(f"P@R0.6 with GT min(both directions) >= 0.3: {v['precision_at_recall_0.6_gt_min_both_directions']:.3f} "
          f"(band 0.05-0.3 left out: {v['precision_at_recall_0.6_gt_min_both_directions_without_ambiguous']:.3f}); "
          f"mean-GT with only 0.1-0.3 left out: {v['precision_at_recall_0.6_ambiguous_0.1_0.3_left_out']:.3f}")
    q = v["query"]
    print(f"per query (each keyframe's best other-agent match, loop-closure PR): P@R0.6 "
          f"{q['precision_at_recall_0.6']:.3f} (threshold {q['threshold_at_recall_0.6']:.3f}), "
          f"R@P0.95 {q['recall_at_precision_0.95']:.3f}, R@P1.0 {q['recall_at_precision_1.0']:.3f}, "
          f"top-1 {q['top1_precision']:.3f} ({q['queries_with_a_covisible_keyframe']} of {q['queries']} queries have one)")
    print(f"scoring (160x120) {'':14} | {'P@R0.6':>6} | {'P*':>5} | {'AP':>5} | {'top-1':>5} | FPs @ R0.6 by covisibility")
    for k, m in v["scoring"].items():
        print(f"  {k:28} | {m['precision_at_recall_0.6']:6.3f} | {m['precision_at_recall_0.6_without_ambiguous']:5.3f} | "
              f"{m['average_precision']:5.3f} | {m['top1_precision']:5.3f} | {m['false_positives_at_recall_0.6_by_covisibility']}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
