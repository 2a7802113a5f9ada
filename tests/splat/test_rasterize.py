"""Rasterizer: numba vs the torch reference, finite differences, known answers, edge cases."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cgsim.geometry import se3_exp, se3_inverse
from cgsim.splat import raster_gsplat
from cgsim.splat.rasterize import RenderOutput, render

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "colors")
K32 = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])


def random_scene(n: int, dtype=torch.float64, seed: int = 1, grad: bool = False):
    """n Gaussians in front of an identity camera, 1.5-3.5 m away, partly off screen."""
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g) * 1.5 - 0.75,
                         torch.rand(n, generator=g) * 2 + 1.5], -1)
    m = SimpleNamespace(means=means, quats=torch.randn(n, 4, generator=g),
                        log_scales=torch.rand(n, 3, generator=g) * 1.5 - 3.5,
                        opacity_logits=torch.randn(n, generator=g) * 2,
                        colors=torch.rand(n, 3, generator=g))
    for k in PARAMS:
        setattr(m, k, getattr(m, k).to(dtype).requires_grad_(grad))
    return m


def weighted_loss(out: RenderOutput, seed: int = 5) -> torch.Tensor:
    """A random linear functional of all three outputs (exercises every gradient path)."""
    g = torch.Generator().manual_seed(seed)
    dt = out.color.dtype
    return ((out.color * torch.rand(out.color.shape, generator=g, dtype=dt)).sum()
            + (out.depth * torch.rand(out.depth.shape, generator=g, dtype=dt)).sum()
            + (out.opacity * torch.rand(out.opacity.shape, generator=g, dtype=dt)).sum())


def grads(scene, backend, pose=None, T=None, **kw):
    xi = torch.zeros(6, dtype=scene.means.dtype) if pose is None else pose.clone()
    xi.requires_grad_(True)
    out = render(scene, np.eye(4) if T is None else T, K32, 32, 24, backend=backend,
                 pose_delta=xi, **kw)
    loss = weighted_loss(out)
    inputs = [xi] + ([] if kw.get("pose_only") else [getattr(scene, k) for k in PARAMS])
    return out, torch.autograd.grad(loss, inputs)


# ---------------------------------------------------------------- numba vs torch

def test_forward_matches_torch_reference_float32():
    scene = random_scene(200, torch.float32)
    bg = torch.tensor([0.1, 0.2, 0.3])
    a = render(scene, np.eye(4), K32, 32, 24, backend="torch", background=bg)
    b = render(scene, np.eye(4), K32, 32, 24, backend="numba", background=bg)
    assert b.color.dtype == torch.float32 and b.color.shape == (24, 32, 3)
    assert b.depth.shape == (24, 32) and b.opacity.shape == (24, 32)
    assert float(a.opacity.max()) > 0.9  # the scene really occludes (early termination runs)
    for k in ("color", "depth", "opacity"):
        torch.testing.assert_close(getattr(b, k), getattr(a, k), atol=2e-5, rtol=1e-5)
    assert torch.equal(a.visible, b.visible) and torch.equal(a.radii, b.radii)
    assert 0 < int(b.visible.sum()) < 200  # some are culled, most are not
    assert b.n_alpha_evals > 0


def test_gradients_match_torch_reference_float64():
    scene = random_scene(200, torch.float64, grad=True)
    pose = torch.tensor([0.02, -0.01, 0.03, 0.01, -0.02, 0.015], dtype=torch.float64)
    oa, ga = grads(scene, "torch", pose)
    ob, gb = grads(scene, "numba", pose)
    torch.testing.assert_close(ob.color, oa.color, atol=1e-8, rtol=1e-8)
    for name, x, y in zip(("pose_delta",) + PARAMS, ga, gb):
        rel = float((x - y).abs().max() / x.abs().max().clamp_min(1e-30))
        assert rel <= 1e-4, f"{name}: relative error {rel:.2e}"
        assert float(x.abs().max()) > 0, name


def test_pose_only_gradient_equals_full_path():
    scene = random_scene(200, torch.float64, grad=True)
    pose = torch.tensor([0.01, 0.02, -0.01, 0.02, 0.01, -0.01], dtype=torch.float64)
    _, g_full = grads(scene, "numba", pose)
    _, g_pose = grads(scene, "numba", pose, pose_only=True)
    torch.testing.assert_close(g_pose[0], g_full[0], atol=1e-12, rtol=1e-10)
    # pose_only also leaves the map out of the graph
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    out = render(scene, np.eye(4), K32, 32, 24, backend="numba", pose_delta=xi, pose_only=True)
    assert out.color.requires_grad
    out.color.sum().backward()
    assert scene.means.grad is None and xi.grad is not None


# ---------------------------------------------------------------- finite differences

def _tiny_scene():
    """Three overlapping Gaussians that are well inside an 8x6 image."""
    m = SimpleNamespace(
        means=torch.tensor([[0.0, 0.0, 2.0], [0.08, 0.05, 2.3], [-0.06, 0.02, 2.6]], dtype=torch.float64),
        quats=torch.tensor([[0.9, 0.1, 0.2, 0.3], [0.7, -0.2, 0.1, 0.4], [1.0, 0.0, 0.3, -0.1]],
                           dtype=torch.float64),
        log_scales=torch.tensor([[-2.6, -2.9, -2.4], [-2.8, -2.5, -2.7], [-2.3, -2.6, -3.0]],
                                dtype=torch.float64),
        opacity_logits=torch.tensor([0.3, 1.0, -0.2], dtype=torch.float64),
        colors=torch.tensor([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9]], dtype=torch.float64))
    return m


K8 = np.array([[20.0, 0.0, 3.6], [0.0, 20.0, 2.4], [0.0, 0.0, 1.0]])


def _tiny_loss(backend, xi, *params):
    m = SimpleNamespace(**dict(zip(PARAMS, params)))
    out = render(m, np.eye(4), K8, 8, 6, backend=backend, pose_delta=xi,
                 background=torch.tensor([0.2, 0.1, 0.3], dtype=torch.float64))
    return weighted_loss(out, seed=3)


def test_torch_reference_gradcheck():
    m = _tiny_scene()
    xi = torch.tensor([0.01, -0.02, 0.01, 0.02, -0.01, 0.01], dtype=torch.float64)
    inputs = tuple(t.clone().requires_grad_(True) for t in (xi, *[getattr(m, k) for k in PARAMS]))
    assert torch.autograd.gradcheck(lambda *a: _tiny_loss("torch", *a), inputs, eps=1e-6, atol=1e-6)


def test_numba_backward_central_differences():
    m = _tiny_scene()
    xi = torch.tensor([0.01, -0.02, 0.01, 0.02, -0.01, 0.01], dtype=torch.float64)
    inputs = [t.clone().requires_grad_(True) for t in (xi, *[getattr(m, k) for k in PARAMS])]
    analytic = torch.autograd.grad(_tiny_loss("numba", *inputs), inputs)
    eps = 1e-6
    with torch.no_grad():
        for name, x, g in zip(("pose_delta",) + PARAMS, inputs, analytic):
            flat = x.view(-1)
            num = torch.empty_like(flat)
            for i in range(flat.numel()):
                old = float(flat[i])
                flat[i] = old + eps
                lp = float(_tiny_loss("numba", *inputs))
                flat[i] = old - eps
                lm = float(_tiny_loss("numba", *inputs))
                flat[i] = old
                num[i] = (lp - lm) / (2 * eps)
            err = float((num - g.view(-1)).abs().max())
            scale = float(num.abs().max())
            assert err <= 1e-5 * max(scale, 1.0), f"{name}: |fd - analytic| = {err:.2e} (scale {scale:.2e})"


# ---------------------------------------------------------------- known answers

@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("logit", [0.5, 8.0])
def test_single_isotropic_gaussian_known_answer(backend, logit):
    f, s, z = 100.0, 0.05, 2.0
    m = SimpleNamespace(means=torch.tensor([[0.0, 0.0, z]]), quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
                        log_scales=torch.full((1, 3), math.log(s)),
                        opacity_logits=torch.tensor([logit]), colors=torch.tensor([[0.2, 0.5, 0.8]]))
    K = np.array([[f, 0, 15.0], [0, f, 10.0], [0, 0, 1.0]])  # the mean lands on pixel (15, 10)
    out = render(m, np.eye(4), K, 31, 21, backend=backend)
    o = 1.0 / (1.0 + math.exp(-logit))
    assert float(out.opacity[10, 15]) == pytest.approx(min(0.99, o), rel=1e-6)
    torch.testing.assert_close(out.color[10, 15], min(0.99, o) * m.colors[0], rtol=1e-5, atol=1e-6)
    assert float(out.depth[10, 15]) == pytest.approx(z, rel=1e-6)
    # Footprint: alpha(d) = o exp(-d^2 / (2 sigma'^2)), sigma'^2 = (f s / z)^2 + 0.3 (dilation).
    a4 = float(out.opacity[10, 19])
    a0 = o  # the unclamped centre value
    sigma2 = -0.5 * 16.0 / math.log(a4 / a0)
    assert math.sqrt(sigma2 - 0.3) == pytest.approx(f * s / z, rel=1e-4)
    assert float(out.opacity[14, 15]) == pytest.approx(a4, rel=1e-5)  # isotropic
    assert int(out.radii[0]) > 0 and bool(out.visible[0])


def test_pose_delta_is_left_perturbation_of_world_to_camera():
    scene = random_scene(60, torch.float64)
    T_wc = np.eye(4)
    T_wc[:3, 3] = [0.05, -0.02, 0.1]
    xi = np.array([0.03, -0.02, 0.05, 0.02, -0.03, 0.01])
    T_cw_new = se3_exp(xi) @ se3_inverse(T_wc)
    a = render(scene, se3_inverse(T_cw_new), K32, 32, 24, backend="numba")
    b = render(scene, T_wc, K32, 32, 24, backend="numba", pose_delta=torch.tensor(xi))
    torch.testing.assert_close(b.color, a.color, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(b.depth, a.depth, atol=1e-9, rtol=1e-9)


def test_depth_is_expected_depth_and_zero_where_empty():
    m = SimpleNamespace(means=torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]]),
                        quats=torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]),
                        log_scales=torch.full((2, 3), math.log(0.02)),
                        opacity_logits=torch.tensor([0.0, 0.0]), colors=torch.ones(2, 3))
    K = np.array([[50.0, 0, 10.0], [0, 50.0, 10.0], [0, 0, 1.0]])
    for backend in ("numba", "torch"):
        out = render(m, np.eye(4), K, 21, 21, backend=backend)
        # centre: w1 = 0.5, w2 = 0.5 * 0.5 -> (0.5 * 2 + 0.25 * 3) / 0.75
        assert float(out.depth[10, 10]) == pytest.approx(1.75 / 0.75, rel=1e-5)
        assert float(out.opacity[10, 10]) == pytest.approx(0.75, rel=1e-5)
        assert float(out.depth[0, 0]) == 0.0 and float(out.opacity[0, 0]) == 0.0


# ---------------------------------------------------------------- edge cases

@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_zero_gaussians_give_background(backend):
    m = SimpleNamespace(means=torch.zeros(0, 3), quats=torch.zeros(0, 4), log_scales=torch.zeros(0, 3),
                        opacity_logits=torch.zeros(0), colors=torch.zeros(0, 3))
    out = render(m, np.eye(4), K32, 32, 24, backend=backend, background=[0.1, 0.2, 0.3])
    torch.testing.assert_close(out.color, torch.tensor([0.1, 0.2, 0.3]).expand(24, 32, 3))
    assert float(out.opacity.abs().max()) == 0 and float(out.depth.abs().max()) == 0
    assert out.visible.shape == (0,)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_all_behind_camera_and_off_screen_are_culled(backend):
    scene = random_scene(50, torch.float32, grad=True)
    with torch.no_grad():
        scene.means[:, 2] *= -1
    xi = torch.zeros(6, requires_grad=True)
    out = render(scene, np.eye(4), K32, 32, 24, backend=backend, pose_delta=xi)
    assert not bool(out.visible.any()) and float(out.opacity.detach().max()) == 0
    out.color.sum().backward()
    assert float(xi.grad.abs().max()) == 0
    # off to the side, in front: culled too; the one in the middle is visible
    m = random_scene(3, torch.float32)
    with torch.no_grad():
        m.means[:] = torch.tensor([[30.0, 0.0, 2.0], [0.0, -30.0, 2.0], [0.0, 0.0, 2.0]])
    out = render(m, np.eye(4), K32, 32, 24, backend=backend)
    assert out.visible.tolist() == [False, False, True]
    assert (out.radii > 0).tolist() == [False, False, True]


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_huge_and_degenerate_scales_and_tiny_image(backend):
    scene = random_scene(20, torch.float32)
    with torch.no_grad():
        scene.log_scales[:5] = 4.0      # 55 m Gaussians: cover the image
        scene.log_scales[5:10] = -40.0  # zero-size: only the 0.3 px^2 dilation is left
        scene.quats[10] = 0.0           # zero quaternion: treated as identity
    K = np.array([[4.0, 0, 1.5], [0, 4.0, 1.0], [0, 0, 1.0]])
    out = render(scene, np.eye(4), K, 4, 3, backend=backend)
    assert out.color.shape == (3, 4, 3)
    for t in (out.color, out.depth, out.opacity):
        assert bool(torch.isfinite(t).all())
    assert float(out.opacity.min()) > 0.5
    ref = render(scene, np.eye(4), K, 4, 3, backend="torch")
    torch.testing.assert_close(out.color, ref.color, atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("field", PARAMS)
def test_nan_in_gaussians_raises_naming_field(field):
    scene = random_scene(10, torch.float32)
    with torch.no_grad():
        getattr(scene, field).view(-1)[3] = float("nan")
    with pytest.raises(ValueError, match=field):
        render(scene, np.eye(4), K32, 32, 24)


def test_bad_camera_inputs_raise_naming_field():
    scene = random_scene(10, torch.float32)
    T = np.eye(4)
    T[0, 3] = np.inf
    with pytest.raises(ValueError, match="T_world_cam"):
        render(scene, T, K32, 32, 24)
    K = K32.copy()
    K[0, 0] = np.nan
    with pytest.raises(ValueError, match="K"):
        render(scene, np.eye(4), K, 32, 24)
    with pytest.raises(ValueError, match="pose_delta"):
        render(scene, np.eye(4), K32, 32, 24, pose_delta=torch.tensor([0, 0, 0, float("inf"), 0, 0]))
    with pytest.raises(ValueError, match="means"):
        render(SimpleNamespace(**{**vars(scene), "means": scene.means[:, :2]}), np.eye(4), K32, 32, 24)
    with pytest.raises(ValueError, match="colors"):
        render(SimpleNamespace(**{k: v for k, v in vars(scene).items() if k != "colors"}),
               np.eye(4), K32, 32, 24)
    with pytest.raises(ValueError, match="backend"):
        render(scene, np.eye(4), K32, 32, 24, backend="opengl")


def test_camera_intrinsics_render_as_their_matrix():
    from cgsim.types import CameraIntrinsics

    scene = random_scene(10, torch.float32)
    intr = CameraIntrinsics.from_K(K32, 32, 24)
    a, b = render(scene, np.eye(4), K32, 32, 24), render(scene, np.eye(4), intr, 32, 24)
    assert torch.equal(a.color, b.color) and torch.equal(a.depth, b.depth)


def test_gsplat_backend_skips_cleanly_without_cuda():
    scene = random_scene(10, torch.float32)
    assert render(scene, np.eye(4), K32, 32, 24, backend="auto").backend == (
        "gsplat" if (raster_gsplat.available() and scene.means.is_cuda) else "numba")
    if raster_gsplat.available():
        pytest.skip("CUDA + gsplat present: covered by the GPU check")
    with pytest.raises(RuntimeError, match="gsplat"):
        render(scene, np.eye(4), K32, 32, 24, backend="gsplat")


@pytest.mark.skipif(not raster_gsplat.available(), reason="needs CUDA and gsplat")
def test_gsplat_matches_numba_on_cuda():  # pragma: no cover - GPU only
    scene = random_scene(200, torch.float32)
    a = render(scene, np.eye(4), K32, 32, 24, backend="numba")
    cuda = SimpleNamespace(**{k: getattr(scene, k).cuda() for k in PARAMS})
    b = render(cuda, np.eye(4), K32, 32, 24, backend="gsplat")
    torch.testing.assert_close(b.color.cpu(), a.color, atol=2e-3, rtol=0)


# ---------------------------------------------------------------- fast paths (perf work)

from cgsim.geometry import se3_exp_torch  # noqa: E402
from cgsim.splat import raster_numba as rn  # noqa: E402
from cgsim.splat import rasterize as rz  # noqa: E402


def _cast(scene, dtype, grad=False):
    return SimpleNamespace(**{k: getattr(scene, k).detach().to(dtype).requires_grad_(grad)
                              for k in PARAMS})


def test_float32_path_matches_float64_path():
    """float32 maps are read in place (no float64 copies) but computed in float64."""
    s64 = random_scene(200, torch.float64, grad=True)
    s32 = _cast(s64, torch.float32, grad=True)
    pose = torch.tensor([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])
    gen = torch.Generator().manual_seed(5)  # the same loss weights for both dtypes
    wts = [torch.rand(s, generator=gen, dtype=torch.float64) for s in ((24, 32, 3), (24, 32), (24, 32))]

    def run(scene, dt, **kw):
        xi = pose.to(dt).requires_grad_(True)
        out = render(scene, np.eye(4), K32, 32, 24, backend="numba", pose_delta=xi, **kw)
        loss = sum((o * w.to(dt)).sum() for o, w in zip((out.color, out.depth, out.opacity), wts))
        inputs = [xi] + ([] if kw.get("pose_only") else [getattr(scene, k) for k in PARAMS])
        return out, torch.autograd.grad(loss, inputs)

    o64, g64 = run(s64, torch.float64)
    o32, g32 = run(s32, torch.float32)
    assert o32.color.dtype == torch.float32 and o32.depth.dtype == torch.float32
    for k in ("color", "depth", "opacity"):
        torch.testing.assert_close(getattr(o32, k), getattr(o64, k).float(), atol=2e-5, rtol=1e-5)
    assert torch.equal(o32.visible, o64.visible)
    for name, a, b in zip(("pose_delta",) + PARAMS, g64, g32):
        assert b.dtype == torch.float32, name
        rel = float((a.float() - b).abs().max() / a.abs().max().clamp_min(1e-30))
        assert rel <= 1e-3, f"{name}: float32 vs float64 relative difference {rel:.2e}"
    # pose-only tracking step on a float32 map
    _, gp = run(s32, torch.float32, pose_only=True)
    torch.testing.assert_close(gp[0], g32[0], atol=1e-6, rtol=1e-5)


def test_float32_forward_matches_torch_reference_with_pose_delta():
    scene = random_scene(200, torch.float32)
    xi = torch.tensor([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])
    a = render(scene, np.eye(4), K32, 32, 24, backend="torch", pose_delta=xi)
    b = render(scene, np.eye(4), K32, 32, 24, backend="numba", pose_delta=xi)
    for k in ("color", "depth", "opacity"):
        torch.testing.assert_close(getattr(b, k), getattr(a, k), atol=5e-5, rtol=1e-4)


@pytest.mark.parametrize("xi", [
    [0.0] * 6,
    [0.1, -0.2, 0.3, 1e-7, -2e-7, 3e-7],            # small-angle branch
    [0.02, -0.01, 0.03, 0.01, -0.02, 0.015],
    [0.5, 0.2, -0.4, 1.2, -0.7, 2.1],               # large rotation
])
def test_numpy_pose_chain_matches_torch_autograd(xi):
    xi_t = torch.tensor(xi, dtype=torch.float64, requires_grad=True)
    E = se3_exp_torch(xi_t)
    R, t = rz.se3_exp_np(np.array(xi))
    np.testing.assert_allclose(R, E[:3, :3].detach().numpy(), atol=1e-15, rtol=0)
    np.testing.assert_allclose(t, E[:3, 3].detach().numpy(), atol=1e-15, rtol=0)
    rng = np.random.default_rng(3)
    gR, gt = rng.normal(size=(3, 3)), rng.normal(size=3)
    ((E[:3, :3] * torch.tensor(gR)).sum() + (E[:3, 3] * torch.tensor(gt)).sum()).backward()
    np.testing.assert_allclose(rz.se3_exp_vjp(np.array(xi), gR, gt), xi_t.grad.numpy(),
                               atol=1e-12, rtol=1e-10)


def test_T_world_cam_tensor_with_grad_takes_the_torch_pose_graph():
    scene = random_scene(100, torch.float64)
    T_wc = torch.eye(4, dtype=torch.float64)
    T_wc[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    grads_ = []
    for backend in ("torch", "numba"):
        T = T_wc.clone().requires_grad_(True)
        out = render(scene, T, K32, 32, 24, backend=backend)
        weighted_loss(out).backward()
        grads_.append(T.grad)
    assert float(grads_[0].abs().max()) > 0
    torch.testing.assert_close(grads_[1], grads_[0], atol=1e-8, rtol=1e-6)


def test_results_do_not_depend_on_thread_count():
    import numba
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has a single thread")
    scene = random_scene(300, torch.float64, grad=True)
    pose = torch.tensor([0.01, 0.02, -0.01, 0.02, 0.01, -0.01], dtype=torch.float64)
    res = []
    try:
        for n, serial in ((1, False), (2, False), (1, True)):
            rn.set_threads(n, serial=serial)
            res.append(grads(scene, "numba", pose))
    finally:
        rn.set_threads(None)
    (o1, g1), (o2, g2), (o3, g3) = res
    for k in ("color", "depth", "opacity"):  # parallel kernels, 1 vs 2 threads: identical
        assert torch.equal(getattr(o1, k), getattr(o2, k)), k
        # the serial compilation (used for 1 thread) may round differently under fastmath
        torch.testing.assert_close(getattr(o3, k), getattr(o1, k), atol=1e-12, rtol=1e-12)
    for a, b, c in zip(g1, g2, g3):
        assert torch.equal(a, b)
        torch.testing.assert_close(c, a, atol=1e-12 * float(a.abs().max()), rtol=1e-10)


def test_thread_default_and_env(monkeypatch):
    import numba
    monkeypatch.setenv(rn.THREADS_ENV, "1")
    assert rn.default_threads() == 1
    monkeypatch.setenv(rn.THREADS_ENV, "64")
    assert rn.default_threads() == numba.config.NUMBA_NUM_THREADS
    monkeypatch.setenv(rn.THREADS_ENV, "two")
    with pytest.raises(ValueError, match=rn.THREADS_ENV):
        rn.default_threads()
    monkeypatch.delenv(rn.THREADS_ENV)
    monkeypatch.setattr(rn.os, "cpu_count", lambda: 2)
    assert rn.default_threads() == 1


def test_out_of_frustum_gaussians_change_nothing():
    """A map padded with Gaussians behind, beside and beyond the camera renders and
    differentiates exactly like the in-view part alone (they are pre-culled)."""
    inner = random_scene(150, torch.float64)
    m = 600
    g = torch.Generator().manual_seed(7)
    far_means = torch.cat([
        torch.randn(m // 3, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, -5.0]),  # behind
        torch.randn(m // 3, 3, generator=g, dtype=torch.float64) * 0.2 + torch.tensor([40.0, 0.0, 3.0]),  # beside
        torch.randn(m - 2 * (m // 3), 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 200.0]),  # beyond far
    ])
    outer = random_scene(m, torch.float64, seed=9)
    outer.means = far_means
    idx = torch.randperm(150 + m, generator=g)
    big = SimpleNamespace(**{k: torch.cat([getattr(inner, k), getattr(outer, k)])[idx].clone()
                             .requires_grad_(True) for k in PARAMS})
    small = SimpleNamespace(**{k: getattr(inner, k).clone().requires_grad_(True) for k in PARAMS})
    pose = torch.tensor([0.01, 0.0, 0.02, 0.0, 0.01, 0.0], dtype=torch.float64)
    ob, gb = grads(big, "numba", pose)
    os_, gs = grads(small, "numba", pose)
    for k in ("color", "depth", "opacity"):
        torch.testing.assert_close(getattr(ob, k), getattr(os_, k), atol=1e-12, rtol=1e-12)
    inv = torch.argsort(idx)  # position of each original row in `big`
    in_rows, out_rows = inv[:150], inv[150:]
    assert not bool(ob.visible[out_rows].any())
    torch.testing.assert_close(gb[0], gs[0], atol=1e-10, rtol=1e-10)
    for a, b in zip(gb[1:], gs[1:]):
        torch.testing.assert_close(a[in_rows], b, atol=1e-12, rtol=1e-10)
        assert float(a[out_rows].abs().max()) == 0.0


def test_replayed_backward_equals_reevaluated_walk():
    scene = random_scene(300, torch.float32)
    a = [getattr(scene, k).numpy() for k in PARAMS]
    R_cw, t_cw = np.eye(3), np.zeros(3)
    st = rn.forward(*a, R_cw, t_cw, 30.0, 30.0, 15.5, 11.5, 32, 24, 0.01, 100.0, 16)
    st_norec = rn.forward(*a, R_cw, t_cw, 30.0, 30.0, 15.5, 11.5, 32, 24, 0.01, 100.0, 16,
                          record=False)
    assert st.log_code is not None and st_norec.log_code is None
    np.testing.assert_array_equal(st.color, st_norec.color)
    rng = np.random.default_rng(0)
    gC, gD, gO = rng.normal(size=(24, 32, 3)), rng.normal(size=(24, 32)), rng.normal(size=(24, 32))
    for pose_only in (False, True):
        x = rn.backward(st, gC, gD, gO, pose_only=pose_only)
        y = rn.backward(st, gC, gD, gO, pose_only=pose_only, replay=False)
        z = rn.backward(st_norec, gC, gD, gO, pose_only=pose_only)  # falls back to the walk
        for key in ("R_cw", "t_cw") + (() if pose_only else ("means", "quats", "log_scales", "logits", "colors")):
            scale = max(float(np.abs(y[key]).max()), 1e-30)
            assert float(np.abs(x[key] - y[key]).max()) <= 1e-9 * scale, key
            np.testing.assert_array_equal(z[key], y[key])


def test_renders_in_flight_keep_their_own_buffers():
    """Two forwards before either backward (e.g. two keyframes in one mapping loss): the
    recycled buffers must not be shared between live forward states."""
    s1 = random_scene(200, torch.float64, grad=True, seed=1)
    s2 = random_scene(250, torch.float64, grad=True, seed=2)
    ref = [torch.autograd.grad(weighted_loss(render(s, np.eye(4), K32, 32, 24, backend="numba")),
                               [s.means, s.colors]) for s in (s1, s2)]
    o1 = render(s1, np.eye(4), K32, 32, 24, backend="numba")
    o2 = render(s2, np.eye(4), K32, 32, 24, backend="numba")
    for _ in range(3):  # churn the pool with more renders in between
        render(s2, np.eye(4), K32, 32, 24, backend="numba")
    g2 = torch.autograd.grad(weighted_loss(o2), [s2.means, s2.colors])
    g1 = torch.autograd.grad(weighted_loss(o1), [s1.means, s1.colors])
    for a, b in zip(g1 + g2, ref[0] + ref[1]):
        assert torch.equal(a, b)


def test_in_place_change_between_forward_and_backward_raises():
    scene = random_scene(50, torch.float64, grad=True)
    out = render(scene, np.eye(4), K32, 32, 24, backend="numba")
    with torch.no_grad():
        scene.means.add_(0.01)
    with pytest.raises(RuntimeError, match="inplace"):
        out.color.sum().backward()


def test_no_grad_render_of_trainable_map_writes_no_contribution_log(monkeypatch):
    """needs_input_grad stays True under torch.no_grad(); the backward's log must not be written
    then (it cost ~3 ms per keyframe/evaluation render), and the image must not change."""
    from cgsim.splat import raster_numba as rn
    seen = []
    real = rn.forward

    def spy(*a, **kw):
        seen.append(kw.get("record"))
        return real(*a, **kw)

    monkeypatch.setattr(rn, "forward", spy)
    scene = random_scene(120, torch.float32, grad=True)
    with torch.no_grad():
        a = render(scene, np.eye(4), K32, 32, 24, backend="numba")
    b = render(scene, np.eye(4), K32, 32, 24, backend="numba")
    assert seen == [False, True]
    assert not a.color.requires_grad and b.color.requires_grad
    assert torch.equal(a.color, b.color.detach()) and torch.equal(a.depth, b.depth.detach())
    b.color.sum().backward()  # the grad-mode render still has its log for the backward
    assert scene.means.grad is not None


def test_kernels_release_the_gil_and_concurrent_renders_are_exact():
    """Every kernel is compiled nogil (so a mapping thread overlaps tracking); renders and
    backwards running concurrently in two threads give exactly the sequential results."""
    import threading

    from cgsim.splat import raster_numba as rn
    for name, k in list(rn._PAR.items()) + list(rn._SER.items()):
        assert k.targetoptions.get("nogil"), name
    for k in (rn._bin_gather, rn._bin_fill, rn._reduce_pairs, rn._sum_rows, rn._nonfinite):
        assert k.targetoptions.get("nogil"), k.__name__
    scenes = [random_scene(300, torch.float64, grad=True, seed=s) for s in (3, 4)]

    def run(s):
        out = render(s, np.eye(4), K32, 32, 24, backend="numba")
        return (out.color.detach().clone(),) + torch.autograd.grad(weighted_loss(out), [s.means, s.colors])

    ref = [run(s) for s in scenes]
    got = [None, None]

    def worker(i):
        for _ in range(5):
            got[i] = run(scenes[i])

    th = [threading.Thread(target=worker, args=(i,)) for i in (0, 1)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    for r, g in zip(ref, got):
        for a, b in zip(r, g):
            assert torch.equal(a, b)
