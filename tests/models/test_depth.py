"""Depth models: oracle exact, simulated error statistics, registry errors, transformers path."""

import json

import numpy as np
import pytest

from cgsim.models.depth import DepthEstimator, depth_metrics, get_depth_model


def room_depth(W=160, H=120, near_box=False):
    """z-depth of a camera inside a 5 x 2.7 x 4 m room with two boxes (ray-cast analytically)."""
    f = 0.5 * W / np.tan(np.deg2rad(35))
    u, v = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
    dirs = np.stack([u / f, v / f, np.ones_like(u)], -1)
    c = np.array([0.0, 0.3, 0.0])
    best = np.full((H, W), np.inf)
    for ax, val in [(0, -2.5), (0, 2.5), (1, -1.2), (1, 1.5), (2, 4.0)]:
        t = (val - c[ax]) / dirs[..., ax]
        t[t <= 0] = np.inf
        best = np.minimum(best, t)
    boxes = [((-1.5, 0.5, 1.5), (-0.5, 1.5, 2.5)), ((0.8, -0.2, 2.5), (1.6, 1.5, 3.2))]
    if near_box:
        boxes.append(((0.12, 0.1, 0.3), (0.3, 0.4, 0.45)))
    for lo, hi in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (np.array(lo) - c) / dirs
            t2 = (np.array(hi) - c) / dirs
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        best = np.where((tmax >= tmin) & (tmin > 0), np.minimum(best, tmin), best)
    return best.astype(np.float32)


RGB = np.zeros((120, 160, 3), np.uint8)
K = np.array([[114.0, 0, 79.5], [0, 114.0, 59.5], [0, 0, 1]])


def test_oracle_is_exact_and_labelled():
    gt = room_depth()
    m = get_depth_model("oracle")
    assert isinstance(m, DepthEstimator) and m.uses_ground_truth
    np.testing.assert_array_equal(m.estimate(RGB, K, gt_depth=gt).depth, gt)


def test_simulated_statistics_in_documented_range():
    gt = room_depth()
    m = get_depth_model("simulated", seed=3)
    assert m.uses_ground_truth
    stats = [depth_metrics(m.estimate(RGB, K, gt_depth=gt).depth, gt) for _ in range(20)]
    abs_rel = np.mean([s["abs_rel"] for s in stats])
    d1 = np.mean([s["delta1"] for s in stats])
    print(json.dumps({"abs_rel": abs_rel, "delta1": d1}))
    assert 0.04 <= abs_rel <= 0.09
    assert d1 >= 0.95


def test_simulated_deterministic_per_seed_and_varies_per_frame():
    gt = room_depth()
    a, b, c = (get_depth_model("simulated", seed=s) for s in (1, 1, 2))
    d_a = [a.estimate(RGB, K, gt_depth=gt).depth for _ in range(2)]
    d_b = [b.estimate(RGB, K, gt_depth=gt).depth for _ in range(2)]
    np.testing.assert_array_equal(d_a[0], d_b[0])
    np.testing.assert_array_equal(d_a[1], d_b[1])
    assert not np.array_equal(d_a[0], d_a[1])
    assert not np.array_equal(d_a[0], c.estimate(RGB, K, gt_depth=gt).depth)


def test_close_range_failure():
    gt = room_depth(near_box=True)
    near = gt < 0.45
    assert near.mean() > 0.05
    m = get_depth_model("simulated", seed=0)
    ratios = []
    for _ in range(6):
        d = m.estimate(RGB, K, gt_depth=gt).depth
        ratios.append(np.median(d[near] / gt[near]))
    r = np.array(ratios)
    # every frame fails grossly near the camera (a collapse below 0.6 or a blow-up above 1.6)
    assert np.all((r < 0.6) | (r > 1.6)), r


def test_errors_are_clear():
    with pytest.raises(KeyError, match="known: .*oracle"):
        get_depth_model("midas")
    with pytest.raises(ValueError, match="needs gt_depth"):
        get_depth_model("simulated").estimate(RGB, K)
    with pytest.raises(ValueError, match="unknown parameter"):
        get_depth_model("simulated", scale_sgima=0.1)


def test_transformers_missing_path_is_a_clear_error(tmp_path):
    from cgsim.models.depth_transformers import DepthModelUnavailable

    with pytest.raises(DepthModelUnavailable, match="depth.path"):
        get_depth_model("depth-pro")
    with pytest.raises(DepthModelUnavailable, match="not a transformers model directory"):
        get_depth_model("depth-anything-v2", path=tmp_path / "nope")


def test_transformers_tiny_random_depth_anything(tmp_path):
    transformers = pytest.importorskip("transformers")
    backbone = transformers.Dinov2Config(image_size=32, patch_size=16, num_channels=3, hidden_size=4,
                                         num_hidden_layers=2, num_attention_heads=2, intermediate_size=8,
                                         out_indices=[1, 2], reshape_hidden_states=False)
    cfg = transformers.DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=4, patch_size=16,
                                           neck_hidden_sizes=[2, 2], fusion_hidden_size=6,
                                           depth_estimation_type="metric", max_depth=20)
    transformers.DepthAnythingForDepthEstimation(cfg).save_pretrained(tmp_path)
    transformers.DPTImageProcessor(size={"height": 32, "width": 32}, keep_aspect_ratio=False,
                                   ensure_multiple_of=16).save_pretrained(tmp_path)
    m = get_depth_model("depth-anything-v2", path=str(tmp_path))
    assert not m.uses_ground_truth
    est = m.estimate(np.random.default_rng(0).integers(0, 255, (24, 40, 3), dtype=np.uint8), K)
    assert est.depth.shape == (24, 40) and est.depth.dtype == np.float32
    assert np.all(np.isfinite(est.depth))


def test_depth_model_from_config_passes_seed_and_the_local_path():
    # the one place every runner (slam, mission, distributed, cgsim agent) builds its model
    from agents.config import DepthConfig
    from cgsim.models.depth import SimulatedDepth, depth_model_from_config
    from cgsim.models.depth_transformers import DepthModelUnavailable

    m = depth_model_from_config(DepthConfig(model="simulated", seed=3))
    assert isinstance(m, SimulatedDepth)
    with pytest.raises(DepthModelUnavailable, match="/no/such/dir"):
        depth_model_from_config(DepthConfig(model="depth-pro", path="/no/such/dir"))
