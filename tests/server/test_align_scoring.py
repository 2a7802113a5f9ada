"""Pair scoring definitions (cgsim.mission.rescore.score_global, docs/metrics.md) on a synthetic
run folder with known drift, and the masked candidate proposals used for loop search."""

from __future__ import annotations

import json

import numpy as np

from cgsim.datasets.tum import write_tum_trajectory
from cgsim.geometry import se3_exp, se3_from_rt, se3_inverse, so3_exp
from cgsim.mission.rescore import score_global
from server.candidates import encoding_candidates


def _line(n, start, yaw_deg):
    R = so3_exp(np.array([0.0, np.deg2rad(yaw_deg), 0.0]))
    return np.stack([se3_from_rt(R, np.asarray(start) + np.array([0.1 * k, 0.0, 0.0])) for k in range(n)])


def _drifting(T_gt, yaw_per_step_deg):
    """The agent's own estimate, in its submap frame (first camera = identity), with a yaw drift."""
    out = [np.eye(4)]
    for k in range(1, len(T_gt)):
        step = se3_inverse(T_gt[k - 1]) @ T_gt[k]
        out.append(out[-1] @ step @ se3_from_rt(so3_exp(np.array([0.0, np.deg2rad(yaw_per_step_deg), 0.0])),
                                                 np.zeros(3)))
    return np.stack(out)


def _run_folder(tmp_path, T_ab_mode):
    n = 20
    t = np.arange(n) * 0.5
    G = {"a": _line(n, [0.0, 0.0, 0.0], 0.0), "b": _line(n, [1.0, 0.0, 0.5], 20.0)}
    S = {"a": _drifting(G["a"], 0.5), "b": _drifting(G["b"], -0.4)}
    for name in "ab":
        (tmp_path / "agents" / name).mkdir(parents=True)
        (tmp_path / "gt").mkdir(exist_ok=True)
        write_tum_trajectory(tmp_path / "agents" / name / "keyframes.txt", t, S[name])
        write_tum_trajectory(tmp_path / "gt" / f"{name}.txt", t, G[name])
    i, j = 15, 12  # the matched pair
    local = S["a"][i] @ se3_inverse(G["a"][i]) @ G["b"][j] @ se3_inverse(S["b"][j])
    T_ab = local if T_ab_mode == "local" else local @ se3_exp(np.r_[0.05, 0, 0, 0, 0, 0])
    pairs = [{"a": "a", "b": "b", "merged": True, "T_a_b": T_ab.tolist(), "candidate": {"i": i, "j": j},
              "t_a": float(t[i]), "t_b": float(t[j]), "seconds": 1.0, "stages": []}]
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    (tmp_path / "summary.json").write_text(json.dumps({"reference": "a", "merged": ["a", "b"], "agent_files": {}}))
    return tmp_path


def test_local_error_is_zero_for_the_locally_right_transform(tmp_path):
    g = score_global(_run_folder(tmp_path, "local"), ["a", "b"])
    p = g["pairs"][0]
    assert p["error_definition"] == "local"
    assert p["trans_err_m"] == p["trans_err_local_m"] and p["rot_err_deg"] == p["rot_err_local_deg"]
    assert p["trans_err_local_m"] < 1e-6 and p["rot_err_local_deg"] < 1e-4
    assert p["matched_t"] == [7.5, 6.0]
    # the drift makes the all-keyframe fit and the first-frame definitions disagree with it
    assert p["trans_err_fit_m"] > 0.05 and p["rot_err_fit_deg"] > 1.0
    assert p["rot_err_origin_deg"] > 5.0  # 15 x 0.5 + 12 x 0.4 = 12.3 deg of yaw drift in total
    np.testing.assert_allclose(p["rot_err_origin_deg"], 15 * 0.5 + 12 * 0.4, atol=1e-3)


def test_local_error_measures_an_offset(tmp_path):
    p = score_global(_run_folder(tmp_path, "offset"), ["a", "b"])["pairs"][0]
    # the 5 cm offset applied in submap b's frame, seen from submap a at the matched pair
    np.testing.assert_allclose(p["trans_err_m"], 0.05, atol=1e-6)  # at the matched camera of b
    assert p["rot_err_deg"] < 1e-4


def test_encoding_candidates_mask():
    rng = np.random.default_rng(0)
    E = rng.normal(size=(6, 8))
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    t = np.arange(6.0)
    mask = (t[None] - t[:, None]) >= 3.0  # loop search: only pairs at least 3 s apart, j after i
    c = encoding_candidates(E, E, top_k=20, min_similarity=-1.0, mask=mask)
    assert c and all(j - i >= 3 for i, j, _ in c)
    assert len(c) == int(mask.sum())
