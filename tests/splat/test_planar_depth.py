"""``render(..., depth_mode="planar")``: each flat Gaussian reports its own plane's depth.

Known answers: a floor of flat splats seen at a grazing angle (the hall's floor) has the
analytic depth z = h fy / (v - cy); the expected centre depth of opaque splats is biased
short there, the planar depth is exact. Colour and opacity are untouched, Gaussians that are
not flat keep their centre depth, and the mode refuses to be differentiated.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cgsim.geometry import se3_exp
from cgsim.splat.rasterize import render
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(80, 60, 60.0)


def floor_of_splats(height: float = 1.5, spacing: float = 0.1, z_far: float = 12.0, flat: float = 0.2,
                    seed: int = 0) -> SimpleNamespace:
    """Opaque splats on the plane y = ``height`` (camera y points down: a floor), jittered grid."""
    rng = np.random.default_rng(seed)
    xs, zs = np.meshgrid(np.arange(-3.0, 3.0, spacing), np.arange(0.8, z_far, spacing))
    n = xs.size
    means = np.stack([xs.ravel() + rng.uniform(-spacing / 3, spacing / 3, n), np.full(n, height),
                      zs.ravel() + rng.uniform(-spacing / 3, spacing / 3, n)], 1)
    s = 0.75 * spacing
    return SimpleNamespace(
        means=torch.tensor(means), quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1).double(),
        log_scales=torch.tensor(np.log([[s, s * flat, s]])).repeat(n, 1),
        opacity_logits=torch.full((n,), 3.0, dtype=torch.float64),
        colors=torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))


def floor_depth(height: float, K: np.ndarray, w: int, h: int) -> np.ndarray:
    v = np.arange(h, dtype=np.float64)[:, None] * np.ones((1, w))
    return np.where(v > K[1, 2] + 0.5, height * K[1, 1] / np.maximum(v - K[1, 2], 1e-9), 0.0)


def _both(g, T=np.eye(4)):
    with torch.no_grad():
        e = render(g, T, INTR.K, INTR.width, INTR.height, backend="numba")
        p = render(g, T, INTR.K, INTR.width, INTR.height, backend="numba", depth_mode="planar")
    return e, p


def test_grazing_floor_planar_depth_is_exact_expected_depth_is_short():
    g = floor_of_splats()
    e, p = _both(g)
    zt = floor_depth(1.5, INTR.K, INTR.width, INTR.height)
    m = (e.opacity.numpy() > 0.99) & (zt > 0) & (zt < 10.0)
    assert m.sum() > 500
    r_exp = e.depth.numpy()[m] / zt[m]
    r_pl = p.depth.numpy()[m] / zt[m]
    assert np.median(r_exp) < 0.985            # the bias this mode exists for (3 % here)
    assert abs(np.median(r_pl) - 1.0) < 1e-3
    assert np.percentile(np.abs(r_pl - 1.0), 95) < 5e-3
    # colour and opacity are the same render
    assert torch.equal(e.color, p.color) and torch.equal(e.opacity, p.opacity)


def test_planar_depth_is_exact_on_a_floor_seen_from_a_rotated_camera():
    # the floor splats seen by a camera yawed 20 deg and pitched 10 deg, 0.3 m to the side
    g = floor_of_splats(height=1.2)
    T = se3_exp(np.array([0.3, 0.0, 0.0, np.radians(-10.0), np.radians(20.0), 0.0]))
    e, p = _both(g, T)
    # ground truth: intersect every pixel ray with the plane y = 1.2 (world = the splats' frame)
    K = INTR.K
    v, u = np.mgrid[0:INTR.height, 0:INTR.width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = T[:3, :3], T[:3, 3]
    dy = rays @ R[1]                                   # world y of the ray direction per unit z
    with np.errstate(divide="ignore", invalid="ignore"):
        zt = (1.2 - t[1]) / dy
    m = (p.opacity.numpy() > 0.99) & np.isfinite(zt) & (zt > 0) & (zt < 9.0)
    assert m.sum() > 300
    assert np.percentile(np.abs(p.depth.numpy()[m] / zt[m] - 1.0), 95) < 5e-3
    assert np.median(e.depth.numpy()[m] / zt[m]) < 0.99


def test_round_gaussians_keep_their_centre_depth():
    g = floor_of_splats(flat=1.0)       # not flat: no plane to speak of
    e, p = _both(g)
    assert torch.equal(e.depth, p.depth)


def test_fronto_parallel_plane_is_unchanged():
    # splats on z = 3 facing the camera: plane depth = centre depth = 3 at every pixel
    n = 400
    rng = np.random.default_rng(1)
    means = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), np.full(n, 3.0)]
    g = SimpleNamespace(means=torch.tensor(means), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1).double(),
                        log_scales=torch.tensor(np.log([[0.12, 0.12, 0.01]])).repeat(n, 1),
                        opacity_logits=torch.full((n,), 3.0, dtype=torch.float64),
                        colors=torch.rand(n, 3, dtype=torch.float64))
    e, p = _both(g)
    m = p.opacity.numpy() > 0.5
    assert m.sum() > 100
    np.testing.assert_allclose(p.depth.numpy()[m], 3.0, rtol=1e-9)
    np.testing.assert_allclose(e.depth.numpy()[m], 3.0, rtol=1e-9)


def test_planar_mode_refuses_gradients_and_other_backends():
    g = floor_of_splats(z_far=3.0)
    g.means.requires_grad_(True)
    with pytest.raises(ValueError, match="not differentiable"):
        render(g, np.eye(4), INTR.K, INTR.width, INTR.height, backend="numba", depth_mode="planar")
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    g.means.requires_grad_(False)
    with pytest.raises(ValueError, match="not differentiable"):
        render(g, np.eye(4), INTR.K, INTR.width, INTR.height, backend="numba", depth_mode="planar",
               pose_delta=xi)
    T = torch.eye(4, dtype=torch.float64, requires_grad=True)
    with pytest.raises(ValueError, match="not differentiable"):
        render(g, T, INTR.K, INTR.width, INTR.height, backend="numba", depth_mode="planar")
    with pytest.raises(ValueError, match="numba"):
        render(g, np.eye(4), INTR.K, INTR.width, INTR.height, backend="torch", depth_mode="planar")
    with pytest.raises(ValueError, match="depth_mode"):
        render(g, np.eye(4), INTR.K, INTR.width, INTR.height, depth_mode="median")
    from cgsim.splat import raster_numba as rn
    with pytest.raises(ValueError, match="record=False"):
        rn.forward(*(getattr(g, k).detach().numpy() for k in ("means", "quats", "log_scales", "opacity_logits",
                                                               "colors")),
                   np.eye(3), np.zeros(3), *INTR.K[[0, 1, 0, 1], [0, 1, 2, 2]], INTR.width, INTR.height,
                   0.01, 100.0, planar_depth=True, record=True)
    args = [getattr(g, k).detach().numpy() for k in ("means", "quats", "log_scales", "opacity_logits", "colors")]
    cam = (np.eye(3), np.zeros(3), *INTR.K[[0, 1, 0, 1], [0, 1, 2, 2]], INTR.width, INTR.height, 0.01, 100.0)
    for bad in ({"flat_max": -0.5}, {"flat_max": 0.0}, {"reach": -1.0}):
        with pytest.raises(ValueError, match="flat_max > 0 and reach >= 0"):
            rn.forward(*args, *cam, planar_depth=True, record=False, **bad)
    st = rn.forward(*args, *cam, planar_depth=True, record=False)
    h, w = INTR.height, INTR.width
    with pytest.raises(ValueError, match="planar depth"):
        rn.backward(st, np.zeros((h, w, 3)), np.zeros((h, w)), np.zeros((h, w)))
