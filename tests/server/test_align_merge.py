"""End to end: submaps rendered through cgsim's rasterizer, each in its own known frame,
merged by GlobalMap (pairs, a chain of three with a pending retry, the no-candidate case)."""

import dataclasses
import json

import numpy as np
import pytest

from server.align_config import AlignConfig, CandidateConfig, MergeConfig
from server.merge import GlobalMap, align_submaps, pose_error
from test_align_scene import make_submap

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def subs():
    return {n: make_submap(n, i, pose_noise=0.002, seed=i) for i, n in enumerate("ABCD")}


PAPER = dataclasses.replace(AlignConfig(), init="view", render_refine=True)


def test_default_direct_alignment(subs):
    r = align_submaps(subs["A"], subs["B"])
    assert r.merged, r.reason
    assert r.trans_err_m < 0.10 and r.rot_err_deg < 2.0, (r.trans_err_m, r.rot_err_deg)
    assert [s.name for s in r.stages] == ["candidates", "direct"]
    assert r.stages[1].info["n_inliers"] >= 20


def test_pair_alignment_and_stage_errors(subs):
    r = align_submaps(subs["A"], subs["B"], PAPER)
    assert r.merged, r.reason
    assert r.trans_err_m < 0.10 and r.rot_err_deg < 2.0, (r.trans_err_m, r.rot_err_deg)
    names = [s.name for s in r.stages]
    assert names == ["candidates", "view_alignment", "procrustes", "pose_refine", "render_refine"]
    assert all(np.isfinite(s.trans_err_m) for s in r.stages[2:])
    d = r.to_dict()
    assert {"a", "b", "trans_err_m", "rot_err_deg", "seconds", "stages", "candidate"} <= set(d)
    json.dumps(d)


def test_ablation_switches(subs):
    cfg = dataclasses.replace(AlignConfig(), init="view", procrustes=False, pose_refine=False, render_refine=False)
    r = align_submaps(subs["A"], subs["B"], cfg)
    assert r.merged and [s.name for s in r.stages][-1] == "single_pair_init"
    assert r.trans_err_m < 0.5


def test_chain_with_pending_retry_and_outputs(subs, tmp_path):
    # Threshold so that C only matches B: C arrives before B, waits, then chains C -> B -> A.
    cfg = dataclasses.replace(AlignConfig(), candidates=CandidateConfig(min_similarity=0.6))
    gm = GlobalMap(cfg, MergeConfig(prune_duplicates=True))
    gm.add(subs["A"])
    assert gm.status("A") == "reference"
    r = gm.add(subs["C"])
    assert gm.status("C") == "pending" and "no verified candidate" in r[-1].reason
    r = gm.add(subs["B"])
    assert gm.status("B") == "merged" and gm.status("C") == "merged"
    assert [(x.a, x.b) for x in r if x.merged] == [("A", "B"), ("B", "C")]
    T_ref_gt = np.linalg.inv(subs["A"].T_world_submap_gt())
    for n in "BC":
        et, er = pose_error(gm.T_ref_sub[n], T_ref_gt @ subs[n].T_world_submap_gt())
        assert et < 0.10 and er < 2.0, (n, et, er)
    a = gm.global_ate()
    assert a.rmse < 0.10
    before = sum(b for b, _ in gm.sizes.values())
    after = sum(f for _, f in gm.sizes.values())
    assert after < before and len(gm.gaussians) == after
    summary = gm.save(tmp_path)
    assert (tmp_path / "global_map.ply").is_file()
    assert set(summary["agent_files"]) == {"A", "B", "C"}
    for f in summary["agent_files"].values():
        lines = [l for l in (tmp_path / f).read_text().splitlines() if not l.startswith("#")]
        assert len(lines) == 7
    pairs = json.loads((tmp_path / "pairs.json").read_text())
    assert [p["merged"] for p in pairs] == [False, True, True]
    # the overlap graph: the merged poses predict what the true poses and depths give
    from cgsim.models.place_recognition import covisibility_symmetric
    from server.overlap import read_overlaps

    g = read_overlaps(tmp_path / "overlaps.csv")
    assert summary["overlaps"]["pairs"] == len(g) > 0
    assert np.all(np.diff(g.overlap) <= 0)  # largest first
    oc = cfg.overlap
    for a, ta, b, tb, o in zip(g.agent_a, g.t_a, g.agent_b, g.t_b, g.overlap):
        assert a != b
        i, j = int(round(ta / 0.5)), int(round(tb / 0.5))
        sa, sb = subs[a], subs[b]
        want = covisibility_symmetric(sa.T_world_cam_gt[i], sa.depths[i], sb.T_world_cam_gt[j], sb.depths[j],
                                      sa.intrinsics.K, rel_tol=oc.rel_tol, abs_tol=oc.abs_tol_m, stride=oc.stride)
        assert o == pytest.approx(want, abs=0.1), (a, ta, b, tb)


def test_default_direct_alignment_reports_a_small_depth_sensitivity(subs):
    r = align_submaps(subs["A"], subs["B"])
    assert r.merged and r.depth_sensitivity_m < 0.1, r.depth_sensitivity_m
    assert r.to_dict()["depth_sensitivity_m"] == pytest.approx(r.depth_sensitivity_m)
    assert r.stages[1].info["depth_sensitivity_m"] == pytest.approx(r.depth_sensitivity_m)


def test_an_undetermined_translation_is_not_merged(subs):
    cfg = dataclasses.replace(AlignConfig(), max_depth_sensitivity_m=0.0)
    r = align_submaps(subs["A"], subs["B"], cfg)
    assert not r.merged and "does not determine the translation" in r.reason, r.reason
    places = next(s.info["places"] for s in r.stages if s.name == "direct")
    assert len(places) == cfg.max_pairs_tried  # every place of the overlap was tried ...
    assert len({tuple(p["anchor"]) for p in places}) == len(places)  # ... each a different one
    # a limit that the first place misses and a later one meets: that later one is merged
    sens = [p["depth_sensitivity_m"] for p in places]
    assert min(sens[1:]) < sens[0], sens  # this scene's first place is not its best-determined
    lim = 0.5 * (min(sens[1:]) + sens[0])
    k = next(i for i, v in enumerate(sens) if v <= lim)
    r2 = align_submaps(subs["A"], subs["B"], dataclasses.replace(AlignConfig(), max_depth_sensitivity_m=lim))
    assert r2.merged and [r2.candidate.i, r2.candidate.j] == places[k]["anchor"]
    assert r2.depth_sensitivity_m == pytest.approx(sens[k])
    gm = GlobalMap(cfg)
    gm.add(subs["A"])
    gm.add(subs["B"])
    assert gm.pending == ["B"] and "does not determine" in gm.pending_reason["B"]


def test_no_candidate_is_reported_not_merged(subs):
    gm = GlobalMap()
    gm.add(subs["A"])
    r = gm.add(subs["D"])
    assert not r[0].merged and r[0].reason == "not merged: no verified candidate pair"
    assert gm.pending == ["D"] and gm.merged == ["A"]
    with pytest.raises(ValueError, match="already received"):
        gm.add(subs["D"])


def test_pose_graph_merge_deforms_and_scores(subs, tmp_path):
    cfg = dataclasses.replace(AlignConfig(), pose_graph=True, loop_closure=True)
    gm = GlobalMap(cfg)
    gm.add(subs["A"])
    r = gm.add(subs["B"])[0]
    assert r.merged, r.reason
    names = [s.name for s in r.stages]
    assert names[-2:] == ["loop_closure", "pose_graph"]
    info = r.stages[-1].info
    assert info["n_edges"]["odom"] == len(subs["A"]) + len(subs["B"]) - 2 and info["n_edges"]["inter"] >= 1
    assert info["cost_final"] <= info["cost_init"]
    assert set(gm.T_ref_kf) == {"A", "B"}
    assert gm.global_ate().rmse < 0.10
    assert len(gm.gaussians) == len(subs["A"].gaussians) + len(subs["B"].gaussians)
    # the local error at the matched pair and the pair's timestamps are recorded
    assert np.isfinite(r.trans_err_local_m) and r.trans_err_local_m < 0.10 and r.t_a is not None
    summary = gm.save(tmp_path)
    assert summary["pose_graph"]["n_edges"]["inter"] >= 1
    assert json.loads((tmp_path / "pairs.json").read_text())[0]["stages"][-1]["name"] == "pose_graph"
