"""Alignment on real MuJoCo renders: two agents in the procedural apartment (cgsim.sim.World),
128x96 keyframes, simulated monocular depth (per-frame scale error, noise), submaps whose
Gaussians are back-projected from that depth at drifting local poses, and no depth uploaded
(the server renders it from the Gaussians, as with real agents' submaps)."""

import functools

import numpy as np
import pytest

from cgsim.geometry import se3_exp, se3_inverse
from server.align_config import AlignConfig
from server.merge import GlobalMap, align_submaps, pose_error

pytestmark = pytest.mark.slow


TRUE_DEPTH: dict = {}
"""(drift, seed) -> per agent the rendered true depth [K, H, W] of its keyframes (for scoring)."""


@functools.lru_cache(maxsize=None)
def real_submaps(drift=(0.003, 0.1), seed=0):
    from cgsim.models.depth import get_depth_model
    from cgsim.models.encoder import get_encoder
    from cgsim.sim.world import AgentSpec, World, WorldConfig
    from cgsim.splat.gaussian_map import GaussianMap
    from server.submap import Submap

    # Two "square" walkers 20 cm apart: same room, overlapping views, different submap frames.
    agents = (AgentSpec("agent_0", "square", start_xy=(4.9, 3.7), start_yaw_deg=0.0),
              AgentSpec("agent_1", "square", start_xy=(4.6, 3.5), start_yaw_deg=30.0))
    world = World(WorldConfig(scene="apartment", agents=agents, duration_s=3.0, width=128, height=96,
                              fps=5.0, seed=seed))
    intr, enc, rng = world.intrinsics, get_encoder("vlad"), np.random.default_rng(seed)
    out = []
    for a in range(len(agents)):
        dm = get_depth_model("simulated", seed=a)
        frames = [world.frame(a, k) for k in range(world.n_frames)]
        imgs = [f.rgb for f, _ in frames]
        Tgt = np.stack([g.T_world_cam for _, g in frames])
        deps = [dm.estimate(f.rgb, intr.K, gt_depth=g.depth).depth for f, g in frames]
        TRUE_DEPTH.setdefault((drift, seed), []).append(np.stack([g.depth for _, g in frames]))
        T = [se3_inverse(Tgt[0]) @ Tgt[0]]  # submap frame = first camera, drifting odometry
        for k in range(1, len(Tgt)):
            n = np.r_[rng.normal(0, drift[0], 3), np.deg2rad(rng.normal(0, drift[1], 3))]
            T.append(T[-1] @ se3_inverse(Tgt[k - 1]) @ Tgt[k] @ se3_exp(n))
        T = np.stack(T)
        P, C = [], []
        v, u = np.mgrid[0:intr.height:2, 0:intr.width:2]
        for img, d, Tk in zip(imgs, deps, T):
            z = np.asarray(d)[v, u]
            ok = np.isfinite(z) & (z > 0.3) & (z < 8.0)
            X = np.c_[(u[ok] - intr.cx) / intr.fx * z[ok], (v[ok] - intr.cy) / intr.fy * z[ok], z[ok]]
            P.append(X @ Tk[:3, :3].T + Tk[:3, 3])
            C.append(img[v[ok], u[ok]] / 255.0)
        g = GaussianMap.from_points(np.concatenate(P), np.concatenate(C), 0.02, opacity=0.9)
        E = np.stack([enc.encode(im) for im in imgs]).astype(np.float32)
        E /= np.linalg.norm(E, axis=1, keepdims=True)
        out.append(Submap(agents[a].name, g, np.arange(len(imgs)), np.array([f.t for f, _ in frames]), T,
                          np.stack(imgs), intr, E, None, Tgt))
    return tuple(out)


def test_real_renders_merge_within_targets():
    s0, s1 = real_submaps()
    assert not s0.has_depth and not s1.has_depth  # like agents' uploads: depth rendered server-side
    r = align_submaps(s0, s1, AlignConfig())
    assert r.merged, r.reason
    assert r.n_candidates >= 1
    assert r.trans_err_m < 0.10 and r.rot_err_deg < 2.0, (r.trans_err_m, r.rot_err_deg)
    gm = GlobalMap()
    gm.add(s0)
    gm.add(s1)
    assert gm.merged == ["agent_0", "agent_1"]
    ate = gm.global_ate().rmse
    assert ate < 0.10, ate


def test_rendered_depth_matches_submap_geometry():
    s0, _ = real_submaps()
    d = s0.keyframe_depth(0)
    assert d.shape == s0.images.shape[1:3] and (d > 0).mean() > 0.8
    assert np.all((d == 0) | (d >= 0.3))


def test_overlap_graph_of_real_renders_agrees_with_the_true_covisibility():
    # the merged poses and the depth rendered from each submap's Gaussians predict which
    # keyframe pairs of the two agents see the same surfaces (ground truth: true poses, depth)
    from cgsim.models.covisibility import symmetric_covisibility_matrix
    from cgsim.models.place_recognition import precision_recall

    s0, s1 = real_submaps()
    gm = GlobalMap()
    gm.add(s0)
    gm.add(s1)
    g = gm.overlap_graph()
    D0, D1 = TRUE_DEPTH[((0.003, 0.1), 0)]
    G = symmetric_covisibility_matrix(s0.T_world_cam_gt, D0, s0.intrinsics, s1.T_world_cam_gt, D1, s1.intrinsics,
                                      stride=4)
    P = np.zeros_like(G)
    for a, ta, b, tb, o in zip(g.agent_a, g.t_a, g.agent_b, g.t_b, g.overlap):
        assert (a, b) == ("agent_0", "agent_1")
        P[np.argmin(abs(s0.timestamps - ta)), np.argmin(abs(s1.timestamps - tb))] = o
    positive = G >= 0.3
    assert 5 <= positive.sum() < positive.size, positive.sum()
    sel = P >= gm.config.overlap.threshold
    assert (sel & positive).sum() / sel.sum() >= 0.9      # precision of the overlapping cut
    assert (sel & positive).sum() / positive.sum() >= 0.8  # and its recall
    p, r, _ = precision_recall(P.ravel(), positive.ravel())
    assert p[r >= 0.6].max() >= 0.9
    assert np.corrcoef(P.ravel(), G.ravel())[0, 1] > 0.95


def test_saved_overlaps_name_the_submaps_keyframes(tmp_path):
    # what a mission's scoring matches: every row of overlaps.csv names keyframe stamps of the
    # two submaps exactly as stamp_key writes them
    from server.overlap import read_overlaps, stamp_key

    s0, s1 = real_submaps()
    gm = GlobalMap()
    gm.add(s0)
    gm.add(s1)
    summary = gm.save(tmp_path)
    g = read_overlaps(tmp_path / "overlaps.csv")
    assert summary["overlaps"]["pairs"] == len(g) > 0 and summary["overlaps"]["seconds"] > 0
    keys = {n: {stamp_key(t) for t in s.timestamps} for n, s in (("agent_0", s0), ("agent_1", s1))}
    for a, ta, b, tb in zip(g.agent_a, g.t_a, g.agent_b, g.t_b):
        assert stamp_key(ta) in keys[a] and stamp_key(tb) in keys[b]
    # switched off: no file, and none left from the save before
    import dataclasses

    gm.config = dataclasses.replace(gm.config, overlap=dataclasses.replace(gm.config.overlap, enabled=False))
    assert "overlaps" not in gm.save(tmp_path) and not (tmp_path / "overlaps.csv").exists()


def test_the_overlap_graph_prefers_the_servers_own_keyframe_depth():
    # depth on the server: the depth the server computed for a keyframe's image replaces the
    # depth rendered from the (possibly drift-distorted) submap; here zeros make that visible
    import dataclasses

    s0, s1 = real_submaps()
    base = GlobalMap()
    base.add(s0)
    base.add(s1)
    assert len(base.overlap_graph()) > 0
    blind = {k: np.zeros(s1.images.shape[1:3], np.float32) for k in range(len(s1))}
    s1b = dataclasses.replace(s1, estimated_depths=blind)
    gm = GlobalMap()
    gm.add(s0)
    gm.add(s1b)
    assert gm.merged == ["agent_0", "agent_1"]  # the alignment still uses the rendered depth
    assert len(gm.overlap_graph()) == 0          # the overlaps use the given one
    truth = dict(enumerate(TRUE_DEPTH[((0.003, 0.1), 0)][1]))
    gm2 = GlobalMap()
    gm2.add(s0)
    gm2.add(dataclasses.replace(s1, estimated_depths=truth))
    assert len(gm2.overlap_graph()) > 0
