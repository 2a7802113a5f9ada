"""Known-answer tests of the hall fixes: surface normals from a depth map, surface-aligned disc
seeding, the transmittance-free ("low alpha") rendered depth on a slanted plane, and the
Gauss-Newton step test that compares costs on the points inside the image at both poses."""

import numpy as np
import torch

from agents.config import MappingConfig, TrackingConfig
from agents.mapper import Keyframe, Mapper, depth_normals, low_alpha_depth
from agents.tracker import Tracker
from cgsim.geometry import quat_to_rotmat, se3_exp
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(80, 60, 60.0)


def _plane_depth(n, d, intr=INTR, zmax=15.0):
    """z-depth of the plane n.X = d seen from the origin (0 where it is behind or far)."""
    vv, uu = np.mgrid[0:intr.height, 0:intr.width]
    rays = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones(uu.shape)], -1)
    den = rays @ n
    z = np.where(den > 1e-3, d / np.maximum(den, 1e-9), 0.0)
    return np.where(z < zmax, z, 0.0).astype(np.float32)


FLOOR_N = np.array([0.0, 1.0, 0.3]) / np.linalg.norm([0.0, 1.0, 0.3])  # a floor seen at a grazing angle


def test_depth_normals_of_a_plane():
    z = _plane_depth(FLOOR_N, 1.5)
    n, ok = depth_normals(z, INTR)
    assert ok.mean() > 0.5
    # every valid normal is the plane's (facing the camera: n . ray < 0, the plane normal points away)
    dots = n[ok] @ (-FLOOR_N)
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)
    # an occlusion boundary (depth jump) is not a valid normal
    z2 = z.copy()
    z2[:, INTR.width // 2:] *= 0.5
    _, ok2 = depth_normals(z2, INTR)
    assert not ok2[40, INTR.width // 2 - 1] and not ok2[40, INTR.width // 2]


def test_seeded_discs_lie_in_the_surface():
    z = _plane_depth(FLOOR_N, 1.5)
    rgb = (np.random.default_rng(0).random((INTR.height, INTR.width, 3)) * 255).astype(np.uint8)
    m = Mapper(MappingConfig(iterations_per_keyframe=0, init_flat_ratio=0.2), INTR)
    m.add_keyframe(Keyframe(0, 0.0, np.eye(4), rgb, z))
    g = m.gmap
    R = quat_to_rotmat(g.unit_quats.detach().double().numpy())
    s = g.scales.detach().double().numpy()
    thin = s[:, 2] < 0.5 * s[:, 1]
    assert thin.mean() > 0.75  # all but the image border and the far cut-off row (isotropic fallbacks)
    # the thin (third) body axis is the plane normal, the first lies in the plane
    np.testing.assert_allclose(np.abs(R[thin][:, :, 2] @ FLOOR_N), 1.0, atol=1e-5)
    np.testing.assert_allclose(R[thin][:, :, 0] @ FLOOR_N, 0.0, atol=1e-5)
    np.testing.assert_allclose(s[thin, 2] / s[thin, 1], 0.2, rtol=1e-5)
    # the centres are on the plane
    np.testing.assert_allclose(g.means.detach().double().numpy() @ FLOOR_N, 1.5, atol=1e-4)


def test_low_alpha_depth_removes_the_front_bias_on_a_slanted_plane():
    torch.set_flush_denormal(True)
    z = _plane_depth(FLOOR_N, 1.5)
    rgb = (np.random.default_rng(1).random((INTR.height, INTR.width, 3)) * 255).astype(np.uint8)
    for flat in (0.0, 0.2):
        m = Mapper(MappingConfig(iterations_per_keyframe=0, init_flat_ratio=flat, planar_depth=False), INTR)
        m.add_keyframe(Keyframe(0, 0.0, np.eye(4), rgb, z))
        out = m.render(np.eye(4))
        d = out.depth.numpy()
        sel = (out.opacity.numpy() > 0.99) & (z > 0)
        biased = np.median(d[sel] / z[sel])
        d2 = low_alpha_depth(m.gmap, np.eye(4), INTR, "auto", d)
        fixed = np.median(d2[sel] / z[sel])
        assert biased < 0.985, biased  # the expected depth of opaque splats renders short
        assert abs(fixed - 1.0) < 0.005, fixed
    # a fronto-parallel plane is exact either way
    zf = np.full((INTR.height, INTR.width), 2.0, np.float32)
    m = Mapper(MappingConfig(iterations_per_keyframe=0, planar_depth=False), INTR)
    m.add_keyframe(Keyframe(0, 0.0, np.eye(4), rgb, zf))
    out = m.render(np.eye(4))
    d2 = low_alpha_depth(m.gmap, np.eye(4), INTR, "auto", out.depth.numpy())
    sel = out.opacity.numpy() > 0.99
    np.testing.assert_allclose(np.median(d2[sel]), 2.0, rtol=1e-3)


def test_gn_recovers_forward_motion_over_a_textured_floor():
    """Forward motion over a floor (points leave the image through the bottom edge): the default
    tracker recovers the 12 cm step to 1 cm. A known answer for the defaults only: with these
    fine stride-1 seeds the old step test / normal depth also pass (12.2 cm), it does not
    discriminate them."""
    torch.set_flush_denormal(True)
    intr = CameraIntrinsics.from_fov(96, 72, 60.0)
    rng = np.random.default_rng(2)
    z = _plane_depth(FLOOR_N, 1.5, intr, zmax=12.0)
    # a smooth random texture, rendered once from the map as the "observed" image of both poses
    tex = rng.random((intr.height // 4 + 1, intr.width // 4 + 1, 3)).astype(np.float32)
    import cv2

    rgb0 = (cv2.resize(tex, (intr.width, intr.height), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    m = Mapper(MappingConfig(iterations_per_keyframe=0, init_stride=1, init_scale_factor=0.9), intr)
    m.add_keyframe(Keyframe(0, 0.0, np.eye(4), rgb0, z))
    # the observed image 12 cm forward: the map rendered there (self-consistent data)
    T1 = np.eye(4)
    T1[:3, 3] = [0.0, 0.0, 0.12]
    with torch.no_grad():
        obs = (m.render(T1).color.numpy().clip(0, 1) * 255).astype(np.uint8)
    tr = Tracker(TrackingConfig(gn_iterations=10, low_alpha_depth=True), intr)  # common-set cost, low-alpha depth
    res = tr.track(m.gmap, obs, np.eye(4))
    step = res.T_world_cam[2, 3]
    assert abs(step - 0.12) < 0.012, step
