"""Score a run's cross-agent overlap graph (the server's overlaps.csv) against ground truth.

The ground truth is the place-recognition benchmark's formula (docs/place_recognition.md):
symmetric covisibility from the true keyframe poses and the rendered true depth, 5 % / 10 cm
depth agreement, every 4th pixel (of the mission's camera; the benchmark renders 320x240); a
pair of keyframes of two different agents is covisible at >= 0.3. Keyframes without true
depth (a dataset without depth) are left out and named.
Every cross-agent pair of the agents with ground truth counts, merged or not: a pair the server
never predicted scores 0, so an agent left unmerged costs recall. For comparison the same pairs
are also ranked by the cosine of the agents' keyframe encodings (appearance alone).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["score_overlaps", "COVISIBLE"]

COVISIBLE = 0.3
"""Ground-truth symmetric covisibility at which a keyframe pair counts as covisible."""


def _ranking(scores: np.ndarray, positive: np.ndarray) -> dict:
    from cgsim.models.place_recognition import precision_at_recall, precision_recall

    p06, t06 = precision_at_recall(scores, positive, 0.6)
    p, r, _ = precision_recall(scores, positive)
    good = p >= 0.95
    return {"precision_at_recall_0.6": p06, "threshold_at_recall_0.6": t06,
            "recall_at_precision_0.95": float(r[good].max()) if good.any() else 0.0,
            "average_precision": float(np.sum(np.diff(np.r_[0.0, r]) * p))}


def _agent_keyframes(run_dir: Path, name: str, gt_at) -> dict | None:
    """Keyframe stamps, true poses, true depth and encodings of one agent, or None without them."""
    kp = run_dir / "agents" / name / "keyframes.npz"
    gp = run_dir / "gt" / f"{name}_keyframes.npz"
    if not kp.is_file() or not gp.is_file():
        return None
    from cgsim.mission.rescore import _load_npz

    z = _load_npz(kp, ("index", "t"))
    g = _load_npz(gp, ("index", "depth"))
    depth = np.asarray(g["depth"], dtype=np.float32)
    if depth.ndim != 3 or len(depth) != len(g["index"]):
        raise ValueError(f"{gp}: depth has shape {depth.shape}, expected one [H, W] map per index "
                         f"({len(g['index'])})")
    # the true depth may cover only some keyframes (a dataset without depth has none): score those
    keep = np.isin(z["index"], g["index"])
    pos = {int(k): i for i, k in enumerate(g["index"])}
    t = np.asarray(z["t"], dtype=np.float64)[keep]
    depth = depth[[pos[int(k)] for k in np.asarray(z["index"])[keep]]] if keep.any() else depth[:0]
    dropped = int((~keep).sum())
    try:
        enc = np.asarray(_load_npz(kp, ("encodings",))["encodings"], dtype=np.float64)
    except ValueError:  # no encodings (an agent without encoder): no cosine baseline
        enc = None
    if enc is not None and (enc.ndim != 2 or len(enc) != len(keep)):
        enc = None
    if enc is not None:
        enc = enc[keep]
    if len(t) == 0:
        return None
    T = gt_at(run_dir, name, t)
    if T is None:
        return None
    return {"t": t, "T": T, "depth": depth, "enc": enc, "dropped": dropped}


def score_overlaps(run_dir: str | Path, names: list[str], cameras: dict, threshold: float = COVISIBLE) -> dict:
    """Precision/recall of overlaps.csv (``threshold``: the server's overlapping cut) and of its
    ranking (precision at recall 0.6, recall at precision 0.95, AP) over every cross-agent
    keyframe pair; ``cameras``: per agent the run.json camera mapping (its ``K``)."""
    from cgsim.mission.rescore import _gt_at
    from cgsim.models.covisibility import symmetric_covisibility_matrix
    from server.overlap import read_overlaps, stamp_key

    run_dir = Path(run_dir)
    path = run_dir / "overlaps.csv"
    sp = run_dir / "summary.json"
    written = json.loads(sp.read_text()).get("overlaps") if sp.is_file() else None
    if not path.is_file() or not isinstance(written, dict):
        return {"note": "no overlaps.csv from this merge (no merge, an older run, or overlap.enabled off)"}
    if "error" in written:
        return {"error": f"the server could not compute the overlap graph: {written['error']}"}
    graph = read_overlaps(path)
    kf = {}
    for n in names:
        d = _agent_keyframes(run_dir, n, _gt_at)
        if d is not None:
            kf[n] = d
    if len(kf) < 2:
        return {"note": "fewer than two agents with keyframes and ground truth"}
    agents = list(kf)
    index = {n: {stamp_key(t): i for i, t in enumerate(kf[n]["t"])} for n in agents}
    blocks = {}
    for ia, a in enumerate(agents):
        for b in agents[ia + 1:]:
            A, B = kf[a], kf[b]
            Ka, Kb = np.asarray(cameras[a]["K"], float), np.asarray(cameras[b]["K"], float)
            G = symmetric_covisibility_matrix(A["T"], A["depth"], Ka, B["T"], B["depth"], Kb, stride=4)
            blocks[(a, b)] = (G, np.zeros_like(G))
    found = 0
    for a, ta, b, tb, o in zip(graph.agent_a, graph.t_a, graph.agent_b, graph.t_b, graph.overlap):
        if (a, b) not in blocks:
            a, ta, b, tb = b, tb, a, ta
        i, j = index.get(a, {}).get(stamp_key(ta)), index.get(b, {}).get(stamp_key(tb))
        if (a, b) in blocks and i is not None and j is not None:
            blocks[(a, b)][1][i, j] = o
            found += 1
    gt = [G.ravel() for G, _ in blocks.values()]
    pred = [P.ravel() for _, P in blocks.values()]
    cos = [(kf[a]["enc"] @ kf[b]["enc"].T).ravel() for a, b in blocks
           if kf[a]["enc"] is not None and kf[b]["enc"] is not None and kf[a]["enc"].shape[1] == kf[b]["enc"].shape[1] > 0]
    gt, pred = np.concatenate(gt), np.concatenate(pred)
    positive = gt >= COVISIBLE
    out: dict = {"file": "overlaps.csv", "agents": agents, "pairs": int(gt.size), "covisible": int(positive.sum()),
                 "predicted_pairs": len(graph), "predicted_pairs_matched": int(found), "threshold": float(threshold),
                 "ground_truth": f"symmetric covisibility (mean of both directions) >= {COVISIBLE}, true poses "
                                 "and depth, 5 % / 10 cm depth agreement, stride 4"}
    notes = []
    if found < len(graph):
        notes.append(f"{len(graph) - found} rows of overlaps.csv name keyframes or agents this run's files do not "
                     "have (ignored)")
    notes += [f"{n}: {kf[n]['dropped']} keyframes without true depth left out" for n in agents if kf[n]["dropped"]]
    if notes:
        out["note"] = "; ".join(notes)
    sel = pred >= threshold
    tp = int(np.sum(sel & positive))
    fp = int(np.sum(sel & ~positive))
    out["at_threshold"] = {"true_positives": tp, "false_positives": fp,
                           "precision": tp / (tp + fp) if tp + fp else math.nan,
                           "recall": tp / int(positive.sum()) if positive.any() else math.nan}
    if positive.any():
        out.update(_ranking(pred, positive))
        if len(cos) == len(blocks):  # every agent has encodings: the appearance-only ranking of the same pairs
            out["cosine"] = _ranking(np.concatenate(cos), positive)
    return out
