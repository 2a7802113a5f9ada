"""Tracker: recover a known pose offset against a fixed, synthetic, textured Gaussian scene."""

import numpy as np
import pytest
import torch

from agents.config import TrackingConfig
from agents.tracker import Tracker, opacity_mask
from cgsim.geometry import se3_exp, so3_log
from cgsim.splat.gaussian_map import GaussianMap
from cgsim.splat.rasterize import render
from cgsim.types import CameraIntrinsics


def textured_room(seed=0, spacing=0.05):
    """A closed box room around the origin (camera y down) plus a box face at z=1.6 m."""
    rng = np.random.default_rng(seed)
    a = lambda lo, hi: np.arange(lo, hi + 1e-9, spacing)  # noqa: E731

    def plane(ax, val, r1, r2):
        A, B = np.meshgrid(a(*r1), a(*r2))
        cols = [None, None, None]
        o = [i for i in range(3) if i != ax]
        cols[ax], cols[o[0]], cols[o[1]] = np.full_like(A, val), A, B
        return np.stack(cols, -1).reshape(-1, 3)

    P = np.concatenate([plane(2, 3.0, (-2, 2), (-1.5, 0.9)), plane(0, -2.0, (-1.5, 0.9), (-1, 3)),
                        plane(0, 2.0, (-1.5, 0.9), (-1, 3)), plane(1, 0.9, (-2, 2), (-1, 3)),
                        plane(1, -1.5, (-2, 2), (-1, 3)), plane(2, 1.6, (-1.0, -0.3), (-0.4, 0.3))])
    col = np.zeros((len(P), 3))
    for c in range(3):
        for _ in range(6):
            col[:, c] += np.sin(P @ rng.normal(0, 2.5, 3) + rng.uniform(0, 2 * np.pi))
    col = np.clip(0.5 + 0.18 * col, 0.02, 0.98)
    return GaussianMap.from_points(P.astype(np.float32), col.astype(np.float32),
                                   np.full(len(P), spacing * 0.7, np.float32), opacity=0.95)


INTR = CameraIntrinsics.from_fov(64, 48, 60.0)
T_A = se3_exp(np.array([0.05, -0.02, 0.1, 0.02, -0.03, 0.01]))


@pytest.fixture(scope="module")
def scene():
    torch.set_flush_denormal(True)
    g = textured_room()
    with torch.no_grad():
        out = render(g, T_A, INTR.K, INTR.width, INTR.height)
    rgb = (out.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
    return g, rgb


def _errors(T, T_ref):
    return (np.linalg.norm(T[:3, 3] - T_ref[:3, 3]),
            np.rad2deg(np.linalg.norm(so3_log(T[:3, :3].T @ T_ref[:3, :3]))))


def test_gauss_newton_recovers_offset(scene):
    g, rgb = scene
    T0 = T_A @ se3_exp(np.array([0.02, -0.015, 0.01, 0.01, -0.008, 0.012]))  # 2.7 cm, 0.9 deg
    # render-once (default): one render at the prior; from this large an offset the warped
    # template's disocclusions leave a few mm (measured 3.7 mm / 0.07 deg)
    res = Tracker(TrackingConfig(method="gauss_newton", downscale=1), INTR).track(g, rgb, T0)
    et, er = _errors(res.T_world_cam, T_A)
    assert res.renders == 1
    assert et < 6e-3 and er < 0.15, (et, er)
    # re-linearising twice more at the estimate converges (measured 0.87 mm / 0.006 deg)
    res = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_renders=3), INTR).track(g, rgb, T0)
    et, er = _errors(res.T_world_cam, T_A)
    assert res.renders == 3
    assert et < 1.5e-3 and er < 0.05, (et, er)


def test_adam_recovers_offset(scene):
    g, rgb = scene
    T0 = T_A @ se3_exp(np.array([0.006, -0.004, 0.004, 0.003, -0.002, 0.003]))  # 8 mm, 0.3 deg
    cfg = TrackingConfig(method="adam", downscale=1, iterations=80, lr_translation=0.002, lr_rotation=0.002)
    res = Tracker(cfg, INTR).track(g, rgb, T0)
    et, er = _errors(res.T_world_cam, T_A)
    assert et < 1e-3 and er < 0.1, (et, er)


def test_empty_map_returns_prior(scene):
    T0 = se3_exp(np.array([0.1, 0, 0, 0, 0, 0]))
    res = Tracker(TrackingConfig(), INTR).track(GaussianMap.empty(), scene[1], T0)
    np.testing.assert_allclose(res.T_world_cam, T0)


def test_unknown_method_raises(scene):
    with pytest.raises(ValueError, match="tracking.method"):
        Tracker(TrackingConfig(), INTR).track(scene[0], scene[1], T_A, method="lbfgs")


def test_opacity_mask_falls_back_when_sparse():
    op = np.full((4, 4), 0.9)
    op[0, 0] = 0.999
    assert opacity_mask(op, 0.99, 0.25).sum() == 16  # too few pass: use all covered pixels
    op[:2] = 0.999
    assert opacity_mask(op, 0.99, 0.25).sum() == 8


def test_gauss_newton_prior_term(scene):
    """The IMU prior pose term: on a textured view a good prior barely changes the estimate;
    on a textureless (flat grey) view the estimate stays at the prior instead of wandering;
    a very strong prior pins it there; a 30 deg jump from the prior is rejected."""
    g, rgb = scene
    T0 = T_A @ se3_exp(np.array([0.01, -0.008, 0.005, 0.001, -0.001, 0.0015]))  # 1.4 cm, 0.12 deg (< sigma_r)
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1), INTR)
    res = trk.track(g, rgb, T0, use_prior=True)
    et, er = _errors(res.T_world_cam, T_A)
    assert et < 6e-3 and er < 0.15, (et, er)
    strong = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_prior_sigma_translation_m=1e-5,
                                    gn_prior_sigma_rotation_rad=1e-6), INTR)
    res = strong.track(g, rgb, T0, use_prior=True)
    et, er = _errors(res.T_world_cam, T0)
    assert et < 1e-3 and er < 0.02, (et, er)
    flat = GaussianMap.from_points(g.means.detach().numpy(), np.full((len(g), 3), 0.5, np.float32),
                                   np.full(len(g), 0.035, np.float32), opacity=0.95)
    grey = np.full_like(rgb, 128)
    res = trk.track(flat, grey, T0, use_prior=True)
    et, er = _errors(res.T_world_cam, T0)
    assert et < 1e-3 and er < 0.05, (et, er)
    # rotation sanity check: keep the prior when tracking lands 30 deg away from it
    cfg = TrackingConfig(method="gauss_newton", downscale=1, max_prior_deviation_rad=0.1)
    T_far = T_A @ se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.2]))
    res = Tracker(cfg, INTR).track(g, rgb, T_far)
    assert _errors(res.T_world_cam, T_far)[1] < np.rad2deg(0.1) + 1e-6


def test_gauss_newton_compensates_a_global_exposure_change(scene):
    # an auto-exposure step darkens the frame by 40 %: the gain is estimated against the model
    # and the pose is recovered as from the unchanged frame (tracking.exposure_compensation)
    g, rgb = scene
    dark = (rgb.astype(np.float32) * 0.6).round().astype(np.uint8)
    T0 = T_A @ se3_exp(np.array([0.01, -0.008, 0.005, 0.005, -0.004, 0.006]))
    res = Tracker(TrackingConfig(method="gauss_newton", downscale=1), INTR).track(g, dark, T0)
    assert res.exposure_gain == pytest.approx(1 / 0.6, rel=0.05)
    et, er = _errors(res.T_world_cam, T_A)
    ref = Tracker(TrackingConfig(method="gauss_newton", downscale=1), INTR).track(g, rgb, T0)
    et0, _ = _errors(ref.T_world_cam, T_A)
    assert ref.exposure_gain == 1.0  # inside the dead band: unchanged frames are not touched
    assert et < max(2 * et0, 3e-3) and er < 0.15, (et, er, et0)
    off = Tracker(TrackingConfig(method="gauss_newton", downscale=1, exposure_compensation=False), INTR)
    assert off.track(g, dark, T0).exposure_gain == 1.0


def test_gauss_newton_reports_map_coverage(scene):
    """TrackResult.coverage is the tracked fraction of the view; a map of its left half covers less."""
    g, rgb = scene
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1), INTR)
    full = trk.track(g, rgb, T_A).coverage
    T_cw = np.linalg.inv(T_A)
    x_cam = g.means.detach().numpy().astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    keep = torch.from_numpy(x_cam[:, 0] < 0.0)       # the left half of the view only
    sparse = GaussianMap(g.means[keep], g.quats[keep], g.log_scales[keep], g.opacity_logits[keep], g.colors[keep])
    part = trk.track(sparse, rgb, T_A).coverage
    assert 0.5 < full <= 1.0, full
    assert 0.2 * full < part < 0.75 * full, (part, full)


# ---------------------------------------------------------------- slanted surfaces (session 5)

def _grazing_floor(spacing=0.06, height=1.5, seed=0):
    """Opaque flat splats on the floor y = ``height`` (camera y down), textured."""
    rng = np.random.default_rng(seed)
    xs, zs = np.meshgrid(np.arange(-4, 4, spacing), np.arange(0.5, 14, spacing))
    n = xs.size
    P = np.stack([xs.ravel() + rng.uniform(-spacing / 3, spacing / 3, n), np.full(n, height),
                  zs.ravel() + rng.uniform(-spacing / 3, spacing / 3, n)], 1)
    col = np.clip(0.5 + 0.3 * np.sin(P @ rng.normal(0, 2.5, (3, 3))), 0.02, 0.98)
    s = 0.75 * spacing
    return GaussianMap(torch.tensor(P, dtype=torch.float32), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                       torch.tensor(np.log([[s, 0.2 * s, s]]), dtype=torch.float32).repeat(n, 1),
                       torch.full((n,), 3.0), torch.tensor(col, dtype=torch.float32))


def test_planar_neighbourhood_keeps_slanted_planes_and_drops_depth_jumps():
    from agents.tracker import planar_neighbourhood

    K = CameraIntrinsics.from_fov(40, 30, 60.0).K
    v, u = np.mgrid[0:30, 0:40].astype(np.float64)
    # a floor 1.5 m below the camera: depth 1.5 fy / (v - cy) changes by up to 60 % per pixel
    floor = np.where(v > K[1, 2] + 2, 1.5 * K[1, 1] / np.maximum(v - K[1, 2], 1e-9), 0.0)
    ok = planar_neighbourhood(floor, floor > 0, 0.05)
    inner = floor > 0
    inner[:, :2] = inner[:, -2:] = False
    inner[-2:] = False
    inner[:int(K[1, 2]) + 5] = False          # the first floor rows have invalid rows in their window
    assert ok[inner].all()
    # the old spread test drops most of it
    import cv2
    d = floor.astype(np.float32)
    spread_ok = cv2.dilate(d, np.ones((3, 3), np.uint8)) <= 1.05 * cv2.erode(np.where(d > 0, d, 1e9).astype(np.float32),
                                                                              np.ones((3, 3), np.uint8))
    assert spread_ok[inner].mean() < 0.5
    # a box 1 m away in front of the left half of a wall 2 m away: pixels within 2 px of the
    # jump are dropped, both sides' planes kept
    step = np.where(u < 20, 1.0, 2.0)
    ok = planar_neighbourhood(step, np.ones_like(step, bool), 0.05)
    assert not ok[5:-5, 18:22].any()
    assert ok[5:-5, 2:18].all() and ok[5:-5, 22:38].all()
    # the documented limit: the same jump blended over ~4 px, as a render of large splats makes
    # it, is a ramp that is nearly linear in 1/z, i.e. looks like a steep slanted plane in depth
    # alone, and its mixed pixels are kept (the spread test drops them)
    soft = 1.0 + 1.0 / (1.0 + np.exp(-(u - 19.5) / 1.2))
    ok = planar_neighbourhood(soft, np.ones_like(soft, bool), 0.05)
    mixed = (soft > 1.05) & (soft < 1.95)
    assert ok[5:-5][mixed[5:-5]].mean() > 0.9
    # invalid pixels drop their 5x5 neighbourhood
    valid = np.ones_like(step, bool)
    valid[10, 10] = False
    ok = planar_neighbourhood(np.full((30, 40), 2.0), valid, 0.05)
    assert not ok[10, 10] and not ok[8, 10] and not ok[10, 12] and ok[13, 13]


def test_planar_template_depth_on_a_grazing_floor():
    """The tracker's template with ``gn_planar_depth``: the analytic floor depth, where the
    expected depth is short; with ``gn_edge_test="planar"`` most of the floor stays in."""
    intr = CameraIntrinsics.from_fov(80, 60, 60.0)
    g = _grazing_floor()
    T_cw = np.eye(4)
    v = np.arange(intr.height, dtype=np.float64)[:, None] * np.ones((1, intr.width))
    zt = np.where(v > intr.cy + 0.5, 1.5 * intr.fy / np.maximum(v - intr.cy, 1e-9), 0.0)
    res = {}
    for planar in (False, True):
        for test in ("spread", "planar"):
            trk = Tracker(TrackingConfig(gn_planar_depth=planar, gn_edge_test=test), intr)
            res[planar, test] = trk._template(g, T_cw, intr)
    _, dep_e, m_e = res[False, "planar"]
    _, dep_p, m_p = res[True, "planar"]
    m = m_p & m_e & (zt > 0) & (zt < 10)
    assert m.sum() > 0.3 * (zt > 0).sum()
    assert np.median(dep_p[m] / zt[m]) == pytest.approx(1.0, abs=2e-3)
    assert np.median(dep_e[m] / zt[m]) < 0.985
    # the spread test keeps a small part of the floor, the planar test most of it
    assert res[False, "spread"][2].sum() < 0.5 * m_e.sum()


def test_coplanar_pyramid_pooling_averages_inverse_depth():
    intr = CameraIntrinsics.from_fov(40, 30, 60.0)
    v = np.arange(30, dtype=np.float64)[:, None] * np.ones((1, 40))
    floor = np.where(v > intr.cy + 2, 1.5 * intr.fy / np.maximum(v - intr.cy, 1e-9), 0.0).astype(np.float32)
    gray = np.zeros_like(floor)
    m = floor > 0
    _, d2, ok = Tracker._pool_template(gray, floor, m, coplanar=0.05)
    _, d2_old, ok_old = Tracker._pool_template(gray, floor, m)
    # the coarse pixel centre (2y + 0.5) on the floor: its exact depth is the mean of 1/z
    vc = 2 * np.arange(15)[:, None] + 0.5
    exact = np.where(vc > intr.cy, 1.5 * intr.fy / np.maximum(vc - intr.cy, 1e-9), 0.0) * np.ones((1, 20))
    sel = ok & (exact > 0)
    assert sel.sum() > ok_old.sum()
    np.testing.assert_allclose(d2[sel], exact[sel], rtol=1e-4)


# ---------------------------------------------------------------- keyframe template (session 8)

# the keyframe: 1.7 cm behind the frame, 0.3 deg off (from 9 cm, this small room's disocclusions
# leave ~1 cm whatever the template: the render-once tracker with that prior errs the same)
T_KF = T_A @ se3_exp(np.array([0.005, 0.005, -0.015, 0.003, 0.005, 0.0]))


def _keyframe_template(trk, g, T_kf=T_KF):
    with torch.no_grad():
        out = render(g, T_kf, INTR.K, INTR.width, INTR.height)
    rgb = (out.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
    return trk.keyframe_template(T_kf, rgb, out.depth.numpy(), out.opacity.numpy())


def test_keyframe_template_recovers_the_pose_without_a_render(scene):
    """gn_template="keyframe": the frame is aligned to the last keyframe's image warped with the
    map's depth at the keyframe; nothing is rendered per frame."""
    g, rgb = scene
    T0 = T_A @ se3_exp(np.array([0.02, -0.015, 0.01, 0.01, -0.008, 0.012]))  # 2.7 cm, 0.9 deg
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="keyframe"), INTR)
    kt = _keyframe_template(trk, g)
    res = trk.track(g, rgb, T0, keyframe=kt)
    et, er = _errors(res.T_world_cam, T_A)
    assert res.renders == 0
    assert et < 6e-3 and er < 0.15, (et, er)
    # the render template (the paper's) ignores a keyframe template and renders the map at the prior
    ref = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="render"), INTR).track(
        g, rgb, T0, keyframe=kt)
    assert ref.renders == 1
    # the view's coverage (keyframe decision) is the keyframe pixels that land in the frame: close
    # to the rendered map's opaque fraction there, lower when the view moved forward (the
    # keyframe's pixels spread over more of the frame; here 0.48 vs 0.57)
    assert 0.75 * ref.coverage < res.coverage <= ref.coverage, (res.coverage, ref.coverage)


def test_keyframe_template_is_not_pulled_by_unconverged_map_colours(scene):
    """The map's geometry is right but its colours have not converged (flat grey): against the
    rendered map the frame cannot be aligned and stays at the prior; against the keyframe's
    observed image it is recovered."""
    g, rgb = scene
    grey = GaussianMap(g.means, g.quats, g.log_scales, g.opacity_logits, torch.full_like(g.colors, 0.5))
    T0 = T_A @ se3_exp(np.array([0.015, -0.01, 0.01, 0.004, -0.004, 0.006]))  # 2 cm, 0.5 deg
    with torch.no_grad():
        out = render(g, T_KF, INTR.K, INTR.width, INTR.height)   # the keyframe as the camera saw it
    kf_rgb = (out.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
    with torch.no_grad():
        geo = render(grey, T_KF, INTR.K, INTR.width, INTR.height)  # depth/opacity from the grey map
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="keyframe"), INTR)
    kt = trk.keyframe_template(T_KF, kf_rgb, geo.depth.numpy(), geo.opacity.numpy())
    et, er = _errors(trk.track(grey, rgb, T0, keyframe=kt).T_world_cam, T_A)
    assert et < 6e-3 and er < 0.15, (et, er)
    e0, _ = _errors(T0, T_A)
    et_r, _ = _errors(Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="render"), INTR)
                      .track(grey, rgb, T0).T_world_cam, T_A)
    assert et_r > 0.5 * e0, (et_r, e0)


def test_keyframe_template_falls_back_to_the_render_when_it_covers_too_little(scene):
    g, rgb = scene
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="keyframe"), INTR)
    kt = _keyframe_template(trk, g)
    empty = type(kt)(kt.T_world_kf, kt.gray, kt.depth, np.zeros_like(kt.mask))
    res = trk.track(g, rgb, T_A, keyframe=empty)
    assert res.renders == 1
    assert _errors(res.T_world_cam, T_A)[0] < 3e-3
    # a keyframe facing the other way (a turn): almost none of it lands in the frame at the prior
    behind = _keyframe_template(trk, g, T_A @ se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.pi, 0.0])))
    assert trk._keyframe_overlap(behind, np.linalg.inv(T_A), INTR) < 0.1
    assert trk._keyframe_overlap(kt, np.linalg.inv(T_A), INTR) > 0.9
    assert trk.track(g, rgb, T_A, keyframe=behind).renders == 1
    assert trk.track(g, rgb, T_A, keyframe=kt).renders == 0


def test_gn_template_choices_are_validated():
    from agents.config import ConfigError, SlamConfig

    with pytest.raises(ConfigError, match="tracking.gn_template"):
        SlamConfig.from_dict({"tracking": {"gn_template": "model"}})
    with pytest.raises(ConfigError, match="tracking.gn_keyframe_depth"):
        SlamConfig.from_dict({"tracking": {"gn_keyframe_depth": "median"}})
    with pytest.raises(ConfigError, match="tracking.min_keyframe_template_fraction"):
        SlamConfig.from_dict({"tracking": {"min_keyframe_template_fraction": 1.5}})
    with pytest.raises(ConfigError, match="mapping.scale_anchor_gain"):
        SlamConfig.from_dict({"mapping": {"scale_anchor_gain": 0.0}})
    with pytest.raises(ConfigError, match="mapping.scale_anchor_min_keyframes"):
        SlamConfig.from_dict({"mapping": {"scale_anchor_min_keyframes": 0}})
    with pytest.raises(ConfigError, match="mapping.threaded_preempt: needs mapping.threaded"):
        SlamConfig.from_dict({"mapping": {"threaded_preempt": True}})
    with pytest.raises(ConfigError, match="mapping.deferred_insertion: needs mapping.threaded"):
        SlamConfig.from_dict({"mapping": {"deferred_insertion": True}})


def test_the_keyframe_tracking_and_realtime_presets_load():
    from pathlib import Path

    from agents.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[2] / "agents" / "configs" / "keyframe_tracking.yaml")
    assert cfg.tracking.gn_template == "keyframe" and cfg.tracking.gn_keyframe_depth == "estimate"
    assert cfg.mapping.scale_anchor and cfg.mapping.scale_anchor_statistic == "median"
    assert cfg.mapping.align_gain == 1.0 and cfg.mapping.planar_depth
    # realtime.yaml is the same agent with preemptible threaded mapping and deferred keyframe
    # insertion, nothing else
    rt = load_config(Path(__file__).resolve().parents[2] / "agents" / "configs" / "realtime.yaml")
    assert rt.mapping.threaded and rt.mapping.threaded_preempt and rt.mapping.deferred_insertion
    assert not cfg.mapping.threaded
    assert rt.replace(mapping={"threaded": False, "threaded_preempt": False, "deferred_insertion": False}) == cfg


def test_keyframe_template_exposure_gain_compares_the_same_surface_points(scene):
    """With a keyframe template the exposure gain is the mean ratio over the keyframe's pixels
    warped into the frame: the keyframe saw the scene from elsewhere, and where the scene's
    brightness varies across the view the same-pixel means mistake content for exposure."""
    from agents.tracker import to_gray

    g, rgb = scene
    x = g.means.detach()[:, :1]
    two_tone = GaussianMap(g.means, g.quats, g.log_scales, g.opacity_logits,
                           (g.colors.detach() * torch.where(x < 0, 1.0, 0.35)).clamp(0, 1))
    with torch.no_grad():
        out = render(two_tone, T_A, INTR.K, INTR.width, INTR.height)
    frame = (out.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
    dark = to_gray((frame.astype(np.float32) * 0.6).round().astype(np.uint8))
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="keyframe"), INTR)
    for yaw, tol in ((-0.2, 0.01), (-0.35, 0.01), (0.35, 0.1)):   # turned towards the bright / dark half
        kt = _keyframe_template(trk, two_tone, T_A @ se3_exp(np.array([0, 0, 0, 0, yaw, 0])))
        T_rel = np.linalg.inv(T_A) @ kt.T_world_kf
        warped = trk._exposure_gain_warped(dark, (kt.gray, kt.depth, kt.mask), T_rel, INTR)
        same_pixel = trk._exposure_gain(dark, kt.gray, kt.mask)
        # measured: warped 1.664 / 1.667 / 1.822, same-pixel means 2.195 / 2.788 / 1.377 (truth 1.667)
        assert warped == pytest.approx(1 / 0.6, rel=tol), (yaw, warped)
        assert abs(same_pixel - 1 / 0.6) > 1.5 * abs(warped - 1 / 0.6), (yaw, same_pixel, warped)
    # in tracking: the gain is found and the pose recovered; an unchanged frame keeps gain 1
    dark_rgb = (rgb.astype(np.float32) * 0.6).round().astype(np.uint8)
    res = trk.track(g, dark_rgb, T_A @ se3_exp(np.array([0.01, -0.008, 0.005, 0.005, -0.004, 0.006])),
                    keyframe=_keyframe_template(trk, g))
    assert res.exposure_gain == pytest.approx(1 / 0.6, rel=0.03)
    et, er = _errors(res.T_world_cam, T_A)
    assert et < 6e-3 and er < 0.15, (et, er)
    assert trk.track(g, rgb, T_A, keyframe=_keyframe_template(trk, g)).exposure_gain == 1.0


def test_exposure_gain_warped_on_a_large_image_and_vignette_history_rescale():
    """The warped gain samples any number of pixels (640x480 here), and a world rescale scales the
    vignetting estimator's remembered poses and depths instead of dropping them."""
    from agents.tracker import KeyframeTemplate, VignetteEstimator

    intr = CameraIntrinsics.from_fov(640, 480, 60.0)
    trk = Tracker(TrackingConfig(method="gauss_newton", downscale=1, gn_template="keyframe"), intr)
    rng = np.random.default_rng(0)
    gray = rng.uniform(0.2, 0.8, (480, 640)).astype(np.float32)
    kt = KeyframeTemplate(np.eye(4), gray, np.full((480, 640), 2.0, np.float32), np.ones((480, 640), bool))
    assert trk._exposure_gain_warped(gray * np.float32(0.5), (kt.gray, kt.depth, kt.mask), np.eye(4), intr) \
        == pytest.approx(2.0, rel=1e-5)
    vig = VignetteEstimator(INTR, 2, 0.1)
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    vig._hist.append((np.zeros((48, 64), np.float32), None, T.copy(), np.full((48, 64), 1.5, np.float32), T.copy()))
    vig.rescale(2.0)
    _, _, T2, d2, Td2 = vig._hist[0]
    np.testing.assert_allclose(T2[:3, 3], [0.2, -0.4, 0.6])
    np.testing.assert_allclose(Td2[:3, 3], [0.2, -0.4, 0.6])
    np.testing.assert_allclose(T2[:3, :3], np.eye(3))
    assert np.all(d2 == 3.0) and len(vig._hist) == 1
