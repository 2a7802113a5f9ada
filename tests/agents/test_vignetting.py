"""Online vignetting estimation and compensation (agents/tracker.py VignetteEstimator,
tracking.vignetting_compensation): a known radial vignette is recovered from raw frame pairs, the
vignetted frame tracks to the pose of the clean one, and an unvignetted sequence gives ~0."""

import numpy as np
import pytest
import torch

from agents.config import TrackingConfig
from agents.tracker import Tracker, VignetteEstimator, radius2_map, to_gray
from cgsim.geometry import se3_exp, se3_inverse, so3_log
from cgsim.splat.rasterize import render
from cgsim.types import CameraIntrinsics
from test_tracker import textured_room  # the same synthetic textured room

INTR = CameraIntrinsics.from_fov(96, 72, 60.0)
TRUE = (-0.20, 0.02)  # log V(r) = a r^2 + b r^4: the corner keeps exp(-0.18) = 84 %


def _poses(n=14):
    """Walking forward 0.7 m with a slow yaw sway: points move across image radii."""
    return [se3_exp(np.array([0.05 + 0.01 * k, -0.02, -0.3 + 0.05 * k, 0.02, -0.03 + 0.08 * np.sin(0.5 * k), 0.01]))
            for k in range(n)]


@pytest.fixture(scope="module")
def sequence():
    torch.set_flush_denormal(True)
    g = textured_room()
    frames = []
    for T in _poses():
        with torch.no_grad():
            out = render(g, T, INTR.K, INTR.width, INTR.height)
        frames.append((T, out.color.numpy().clip(0, 1).astype(np.float32), out.depth.numpy(),
                       out.opacity.numpy()))
    return g, frames


def _vignette(rgb, params, gain=1.0):
    """8-bit frame with the vignette exp(a r^2 + b r^4) and an exposure gain applied."""
    r2 = radius2_map(INTR)
    v = np.exp(params[0] * r2 + params[1] * r2 * r2)[..., None] * gain
    return (np.clip(rgb * v, 0, 1) * 255).round().astype(np.uint8)


def _world_points(T_wc, depth, op):
    vv, uu = np.nonzero((op > 0.99) & (depth > 1e-3))
    z = depth[vv, uu].astype(np.float64)
    X = np.stack([(uu - INTR.cx) / INTR.fx * z, (vv - INTR.cy) / INTR.fy * z, z], -1)
    return X @ T_wc[:3, :3].T + T_wc[:3, 3]


def _estimate(frames, params):
    est = VignetteEstimator(INTR, lag=4)
    for k, (T, rgb, dep, op) in enumerate(frames):
        gain = 1.0 + 0.1 * np.sin(k)  # exposure changes between frames: the per-pair offset
        raw = to_gray(_vignette(rgb, params, gain))
        est.observe(raw, se3_inverse(T), _world_points(T, dep, op), np.where(op > 0.5, dep, 0.0))
    return est


def _corner_logv(params):
    return params[0] + params[1]


def test_estimator_recovers_known_vignette(sequence):
    _, frames = sequence
    est = _estimate(frames, TRUE)
    assert est.pairs >= 8
    # log V at the corner within 0.03 of the truth (-0.18), and at mid radius (r^2 = 0.5) too
    assert _corner_logv(est.params) == pytest.approx(_corner_logv(TRUE), abs=0.03), est.params
    mid = est.params[0] * 0.5 + est.params[1] * 0.25
    assert mid == pytest.approx(TRUE[0] * 0.5 + TRUE[1] * 0.25, abs=0.02), est.params


def test_estimator_no_vignette_no_correction(sequence):
    _, frames = sequence
    est = _estimate(frames, (0.0, 0.0))
    assert est.pairs >= 8
    # a small bias remains (-0.015 at the corner here: nearer texture is less blurred, so the mean
    # log intensity of points that move outward as the camera advances drops a little)
    assert abs(_corner_logv(est.params)) < 0.025, est.params
    assert abs(est.params[0] * 0.5 + est.params[1] * 0.25) < 0.015, est.params


def _errors(T, T_ref):
    return (np.linalg.norm(T[:3, 3] - T_ref[:3, 3]),
            np.rad2deg(np.linalg.norm(so3_log(T[:3, :3].T @ T_ref[:3, :3]))))


def test_vignetted_frame_tracks_like_the_clean_one(sequence):
    """With the vignette removed (the true model, or the one estimated from the sequence) a
    vignetted frame tracks to (near) the pose of the clean frame; without the compensation the
    radial darkening reads as motion. Tracking on this small, smoothly textured scene is very
    sensitive to intensity errors (about 5 mm per 1 % at the corner), hence the tolerances."""
    g, frames = sequence
    est = _estimate(frames, TRUE)
    T, rgb, _, _ = frames[10]
    offset = np.array([0.012, -0.008, 0.006, 0.006, -0.004, 0.005])  # 1.5 cm, 0.5 deg
    T0 = T @ se3_exp(offset)
    vig = _vignette(rgb, TRUE)
    off_cfg = TrackingConfig(method="gauss_newton", downscale=1, vignetting_compensation=False)
    ec = _errors(Tracker(off_cfg, INTR).track(g, (rgb * 255).round().astype(np.uint8), T0).T_world_cam, T)[0]
    eb = _errors(Tracker(off_cfg, INTR).track(g, vig, T0).T_world_cam, T)[0]
    on = Tracker(TrackingConfig(method="gauss_newton", downscale=1, vignetting_compensation=True), INTR)
    assert on.vignette is not None and np.all(on.vignette.params == 0.0)
    on.vignette.params = np.array(TRUE)
    res = on.track(g, vig, T0)
    assert res.vignetting == pytest.approx(TRUE)
    et, er = _errors(res.T_world_cam, T)
    assert et < max(1.5 * ec, 2e-3) and er < 0.1, (et, er, ec)
    on.vignette.params = est.params.copy()
    ee, _ = _errors(on.track(g, vig, T0).T_world_cam, T)
    assert ee < 0.015 and ee < 0.35 * eb, (ee, eb, ec)
    assert eb > 0.02, eb  # the test can fail: uncompensated, the vignette moves the pose by > 2 cm
    # keyframe correction: the devignetted frame is the clean one within 8-bit rounding
    on.vignette.params = np.array(TRUE)
    corr = on.photometric_correction(vig).astype(np.float32)
    truth = (rgb * 255).astype(np.float32)
    inner = truth.max(-1) < 250
    assert np.median(np.abs(corr - truth)[inner]) < 1.5
    assert np.median(np.abs(vig.astype(np.float32) - truth)[inner]) > 5.0
