"""Mapper: first-keyframe seeding and the sliding-window optimisation lower the photometric loss."""

import numpy as np
import pytest
import torch

from agents.config import MappingConfig
from agents.mapper import Keyframe, Mapper
from cgsim.geometry import se3_exp
from cgsim.splat.rasterize import render
from cgsim.types import CameraIntrinsics

from test_tracker import textured_room  # noqa: E402  (same folder, pytest's rootdir import)

INTR = CameraIntrinsics.from_fov(64, 48, 60.0)


def _views(g, poses):
    out = []
    for i, T in enumerate(poses):
        with torch.no_grad():
            r = render(g, T, INTR.K, INTR.width, INTR.height)
        rgb = (r.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
        depth = np.where(r.opacity.numpy() > 0.5, r.depth.numpy(), 0).astype(np.float32)
        out.append(Keyframe(i, 0.1 * i, T, rgb, depth))
    return out


def test_mapping_reduces_photometric_loss_and_seeds_only_new_regions():
    torch.set_flush_denormal(True)
    g = textured_room()
    kfs = _views(g, [np.eye(4), se3_exp(np.array([0.1, 0, 0.05, 0, -0.15, 0]))])
    m = Mapper(MappingConfig(iterations_per_keyframe=0, densify_interval=10, prune_interval=15), INTR, seed=0)
    m.add_keyframe(kfs[0])
    n0 = len(m.gmap)
    assert n0 > 0.8 * (64 // 2) * (48 // 2)  # one Gaussian per stride-2 pixel with depth
    before = m.photometric_loss(kfs[0])
    m.optimize(20)
    after = m.photometric_loss(kfs[0])
    assert after < 0.8 * before, (before, after)
    # the second view turns 8.6 deg: only the newly seen part gets Gaussians
    added = m.add_keyframe(kfs[1], optimize=False)
    assert 0 < added < 0.6 * n0
    m.optimize(10)
    assert m.stats.steps == 30
    assert np.all(np.isfinite(m.gmap.means.detach().numpy()))
    # local BA keeps the oldest keyframe of the window fixed
    np.testing.assert_array_equal(m.keyframes[0].T_world_cam, np.eye(4))


def test_metric_depth_term_is_the_mean_log_depth_error_and_pulls_towards_the_keyframe_depth():
    """``lambda_depth_metric``: the loss grows by exactly lambda * mean |log D_render - log D_kf| on
    the opaque pixels; and unlike the scale-blind Pearson term it pulls a map whose depth
    disagrees with the keyframe's back towards it."""
    from types import SimpleNamespace

    torch.set_flush_denormal(True)
    g = textured_room()
    kf = _views(g, [np.eye(4)])[0]
    cfg0 = MappingConfig(lambda_depth_metric=0.0)
    cfg1 = MappingConfig(lambda_depth_metric=0.1)
    m0, m1 = Mapper(cfg0, INTR, seed=0), Mapper(cfg1, INTR, seed=0)
    obs, d = kf.targets(1)
    # a render whose depth is 10 % long everywhere it is opaque
    out = SimpleNamespace(color=obs.clone(), depth=d * 1.1, opacity=(d > 0).float())
    extra = float(m1._loss(out, kf) - m0._loss(out, kf))
    assert abs(extra - 0.1 * np.log(1.1)) < 1e-6
    # the Pearson term alone does not see a global scale at all
    assert abs(float(m0._loss(out, kf)) - float(m0._loss(SimpleNamespace(color=obs.clone(), depth=d.clone(),
                                                                          opacity=out.opacity), kf))) < 1e-4
    # a map seeded from depth 10 % too long (short), judged against the true keyframe depth: the
    # metric term's gradient moves the Gaussians towards (away from) the camera; +z gradient means
    # gradient descent lowers z

    def z_grad(scale):
        m = Mapper(MappingConfig(lambda_depth_metric=0.1, lambda_color=0.0, lambda_ssim=0.0, lambda_depth=0.0),
                   INTR, seed=0)
        m.add_keyframe(Keyframe(0, 0.0, np.eye(4), kf.rgb, kf.depth * scale), optimize=False)
        gm = m.gmap.requires_grad_(True)
        r = render(gm, np.eye(4), INTR.K, INTR.width, INTR.height)
        m._loss(r, kf).backward()
        return gm.means.grad[:, 2].numpy()

    g_long, g_short = z_grad(1.1), z_grad(0.9)
    assert g_long.sum() > 0 and np.mean(g_long > 0) > 0.6
    assert g_short.sum() < 0 and np.mean(g_short < 0) > 0.6


def test_planar_depth_option_switches_the_mappers_depth_reads():
    """``mapping.planar_depth``: Mapper.render (alignment, seeding test, keyframe covisibility)
    returns the rasterizer's planar depth; colour and opacity are the usual render."""
    from test_tracker import _grazing_floor

    g = _grazing_floor()
    T = np.eye(4)
    m_e, m_p = Mapper(MappingConfig(planar_depth=False), INTR, seed=0), Mapper(MappingConfig(planar_depth=True), INTR, seed=0)
    m_e.gmap = m_p.gmap = g
    with torch.no_grad():
        ref = render(g, T, INTR.K, INTR.width, INTR.height, depth_mode="planar")
    e, p = m_e.render(T), m_p.render(T)
    assert torch.equal(p.depth, ref.depth) and torch.equal(p.color, e.color)
    assert not torch.equal(p.depth, e.depth)


def test_gravity_term_is_the_squared_tilt_and_its_gradient_levels_the_keyframe():
    """``lambda_gravity``: |exp(phi) R_cw g_w - u|^2 equals (2 sin(theta / 2))^2 for a keyframe
    tilted by theta against its measured gravity u; gradient steps on phi remove the tilt and
    leave the rotation about gravity alone; no measurement (or no map gravity) -> 0."""
    from cgsim.geometry import so3_exp

    m = Mapper(MappingConfig(lambda_gravity=100.0), INTR, seed=0)
    g_w = np.array([0.0, 1.0, 0.0])  # OpenCV camera: y down
    theta = np.deg2rad(2.0)
    kf = Keyframe(0, 0.0, np.eye(4), np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32))
    kf.T_world_cam = np.eye(4)
    kf.T_world_cam[:3, :3] = so3_exp(np.array([theta, 0.0, 0.0]))  # pitched about the camera x axis
    kf.gravity_cam = g_w.copy()                                      # the IMU says: level
    phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    assert float(m._gravity_term(kf, phi).detach()) == 0.0            # no map gravity yet
    m.gravity_world = g_w
    val = m._gravity_term(kf, phi).detach()
    assert float(val) == pytest.approx((2 * np.sin(theta / 2)) ** 2, rel=1e-9)
    with torch.no_grad():
        for _ in range(200):
            phi.grad = None
            with torch.enable_grad():
                m._gravity_term(kf, phi).backward()
            phi -= 0.5 * phi.grad
    assert float(m._gravity_term(kf, phi).detach()) < 1e-3 * float(val)
    assert float(phi[0].detach()) == pytest.approx(theta, rel=0.05)  # undoes the pitch
    assert abs(float(phi[1].detach())) < 1e-9        # yaw about gravity: unobservable
    kf.gravity_cam = None
    assert float(m._gravity_term(kf, phi).detach()) == 0.0


def test_gravity_weight_is_validated_by_name():
    from agents.config import ConfigError, from_dict

    for bad in (-1.0, float("nan")):
        with pytest.raises(ConfigError, match="lambda_gravity"):
            from_dict(MappingConfig, {"lambda_gravity": bad})


def test_local_ba_with_the_gravity_term_turns_a_keyframe_to_its_measured_gravity():
    """Wiring: in ``optimize`` the term acts on the refined keyframe's rotation (not on the oldest,
    fixed one): the IMU says keyframe 1 is pitched by 1 deg more than its pose; with
    ``lambda_gravity`` its BA rotation follows, without the term the photometric fit keeps it."""
    from cgsim.geometry import so3_exp

    torch.set_flush_denormal(True)
    g = textured_room()
    g_w = np.array([0.0, 1.0, 0.0])

    def tilt_after(lam):
        kfs = _views(g, [np.eye(4), se3_exp(np.array([0.05, 0, 0.02, 0, -0.05, 0]))])
        m = Mapper(MappingConfig(iterations_per_keyframe=0, lambda_gravity=lam), INTR, seed=0)
        m.gravity_world = g_w
        R_cw1 = kfs[1].T_world_cam[:3, :3].T
        kfs[0].gravity_cam = kfs[0].T_world_cam[:3, :3].T @ g_w
        kfs[1].gravity_cam = so3_exp(np.array([np.deg2rad(1.0), 0.0, 0.0])) @ R_cw1 @ g_w
        m.add_keyframe(kfs[0], optimize=False)
        m.add_keyframe(kfs[1], optimize=False)
        m.optimize(30)
        np.testing.assert_array_equal(m.keyframes[0].T_world_cam, np.eye(4))
        u_est = m.keyframes[1].T_world_cam[:3, :3].T @ g_w
        return np.degrees(np.arccos(np.clip(u_est @ kfs[1].gravity_cam, -1, 1)))

    free, held = tilt_after(0.0), tilt_after(1e4)
    assert free > 0.8, free
    assert held < 0.5 * free, (free, held)


def test_scale_anchor_measures_the_maps_scale_against_the_depth_model_and_asks_to_undo_it():
    """mapping.scale_anchor: each aligned keyframe records log(map depth / estimate); the anchor
    asks for the world rescale that brings their mean to 0 (times its gain) and shifts the record
    as if applied."""
    torch.set_flush_denormal(True)
    g = textured_room()
    kfs = _views(g, [np.eye(4), se3_exp(np.array([0.03, 0, 0.02, 0, -0.03, 0])),
                     se3_exp(np.array([0.05, 0, 0.03, 0, -0.05, 0]))])
    cfg = MappingConfig(iterations_per_keyframe=0, scale_anchor=True, scale_anchor_min_keyframes=2,
                        scale_anchor_statistic="mean")
    control = Mapper(cfg, INTR, seed=0)
    control.add_keyframe(_views(g, [np.eye(4)])[0])
    control.add_keyframe(_views(g, [kfs[1].T_world_cam])[0])   # exact depth: the map's own render bias
    m = Mapper(cfg, INTR, seed=0)
    m.add_keyframe(kfs[0])
    assert m.take_scale_anchor() is None                     # nothing measured yet
    kfs[1].depth = kfs[1].depth / np.float32(1.08)           # the depth model reads 8 % short
    m.add_keyframe(kfs[1])
    assert abs(control._scale_log[0]) < 0.05
    assert m._scale_log[0] - control._scale_log[0] == pytest.approx(np.log(1.08), abs=1e-5)
    assert m.take_scale_anchor() is None                     # below scale_anchor_min_keyframes
    kfs[2].depth = kfs[2].depth / np.float32(1.02)
    m.add_keyframe(kfs[2])
    logs = list(m._scale_log)
    s = m.take_scale_anchor()
    assert s == pytest.approx(np.exp(-np.mean(logs)), rel=1e-9)
    assert 1 / 1.08 < s < 1.0
    assert m.take_scale_anchor() == pytest.approx(s, rel=1e-12)   # asked again until applied
    m.note_world_rescale(s)                                  # what SlamAgent._apply_scale_correction reports
    assert np.mean(m._scale_log) == pytest.approx(0.0, abs=1e-12)
    assert m.take_scale_anchor() is None                     # nothing left to correct
    half = Mapper(MappingConfig(iterations_per_keyframe=0, scale_anchor=True, scale_anchor_min_keyframes=1,
                                scale_anchor_gain=0.5), INTR, seed=0)
    half._scale_log = [np.log(1.1)]
    assert half.take_scale_anchor() == pytest.approx(1.1 ** -0.5, rel=1e-9)
    off = Mapper(MappingConfig(iterations_per_keyframe=0, scale_anchor=False), INTR, seed=0)
    off._scale_log = [np.log(1.1)] * 6
    assert off.take_scale_anchor() is None                   # switched off: a record asks nothing
    med = Mapper(MappingConfig(iterations_per_keyframe=0, scale_anchor_min_keyframes=1), INTR, seed=0)
    med._scale_log = [np.log(1.02), np.log(1.03), np.log(1.5)]   # the default: on, median
    assert med.take_scale_anchor() == pytest.approx(1 / 1.03, rel=1e-9)


def test_should_stop_ends_a_schedule_after_the_step_in_progress_and_keeps_its_ba():
    """mapping.threaded_preempt's hook: optimize stops right after the step at which should_stop
    turns true, counts only the steps run, and still folds the window's BA updates into the poses."""
    torch.set_flush_denormal(True)
    g = textured_room()
    T1 = se3_exp(np.array([0.1, 0, 0.05, 0, -0.15, 0]))
    kfs = _views(g, [np.eye(4), T1])
    kfs[1].T_world_cam = se3_exp(np.array([0.01, -0.01, 0.0, 0.0, 0.01, 0.0])) @ T1  # a pose BA must move
    m = Mapper(MappingConfig(iterations_per_keyframe=0, window_size=3), INTR, seed=0)
    for kf in kfs:
        m.add_keyframe(kf, optimize=False)
    calls = []
    T_before = [kf.T_world_cam.copy() for kf in m.keyframes]
    m.optimize(10, should_stop=lambda: (calls.append(1), len(calls) >= 3)[1])
    assert m.stats.steps == 3 and len(calls) == 3
    np.testing.assert_array_equal(m.keyframes[0].T_world_cam, T_before[0])  # the gauge stays
    assert not np.array_equal(m.keyframes[1].T_world_cam, T_before[1])  # local BA moved the free one
    m.optimize(4, should_stop=lambda: False)
    assert m.stats.steps == 7
