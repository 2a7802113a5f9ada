"""agents/fastops.py: the fused CPU fast paths against their reference formulations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.fastops import MapAdam, dssim_loss_fast, gn_photometric_system
from cgsim.geometry import se3_exp
from cgsim.splat.losses import dssim_loss
from cgsim.types import CameraIntrinsics


def _images(dtype, h=40, w=52, seed=0):
    g = torch.Generator().manual_seed(seed)
    C = torch.rand(h, w, 3, generator=g, dtype=dtype, requires_grad=True)
    obs = (0.7 * C.detach() + 0.3 * torch.rand(h, w, 3, generator=g, dtype=dtype)).clamp(0, 1)
    D = (1.0 + torch.rand(h, w, generator=g, dtype=dtype)).requires_grad_(True)
    O = torch.rand(h, w, generator=g, dtype=dtype)
    d = (1.0 + 2 * D.detach() + 0.1 * torch.rand(h, w, generator=g, dtype=dtype)) \
        * (torch.rand(h, w, generator=g) > 0.2).to(dtype)
    return C, D, O, obs, d


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_dssim_fast_matches_torch_reference(dtype, tol):
    C, _, _, obs, _ = _images(dtype)
    a = dssim_loss(C, obs)
    ga, = torch.autograd.grad(a, C)
    b = dssim_loss_fast(C, obs)
    gb, = torch.autograd.grad(b, C)
    assert b.dtype == dtype
    assert abs(a.item() - b.item()) <= tol
    assert float((ga - gb).abs().max()) <= tol * float(ga.abs().max()) * 10


def _gn_reference(X_t, I_t, T_rel, intr, obs, gx, gy, hd):
    """The tracker's numpy/cv2 formulation of one linearisation (agents/tracker.py)."""
    import cv2

    X = X_t @ T_rel[:3, :3].T + T_rel[:3, 3]
    zc = X[:, 2]
    ok = zc > 1e-3
    izs = 1.0 / np.where(ok, zc, 1.0)
    u = intr.fx * X[:, 0] * izs + intr.cx
    v = intr.fy * X[:, 1] * izs + intr.cy
    ok &= (u >= 0.5) & (u <= intr.width - 1.5) & (v >= 0.5) & (v <= intr.height - 1.5)
    Xo = X[ok]
    mapx, mapy = u[ok].astype(np.float32)[None, :], v[ok].astype(np.float32)[None, :]
    r = cv2.remap(obs, mapx, mapy, cv2.INTER_LINEAR)[0].astype(np.float64) - I_t[ok]
    absr = np.abs(r)
    w = np.minimum(1.0, hd / np.maximum(absr, 1e-12))
    cost = (np.where(absr <= hd, 0.5 * r * r, hd * (absr - 0.5 * hd)).sum() + 0.5 * hd * hd * (len(ok) - ok.sum()))
    gxs = cv2.remap(gx, mapx, mapy, cv2.INTER_LINEAR)[0].astype(np.float64)
    gys = cv2.remap(gy, mapx, mapy, cv2.INTER_LINEAR)[0].astype(np.float64)
    x, y, z = Xo[:, 0], Xo[:, 1], Xo[:, 2]
    iz = izs[ok]
    a, b = gxs * intr.fx * iz, gys * intr.fy * iz
    c = -(a * x + b * y) * iz
    J = np.stack([a, b, c, y * c - z * b, z * a - x * c, x * b - y * a], -1)
    Jw = J * w[:, None]
    hub = np.full(len(ok), np.nan)
    hub[ok] = np.where(absr <= hd, 0.5 * r * r, hd * (absr - 0.5 * hd))
    return Jw.T @ J, Jw.T @ r, int(ok.sum()), cost, absr.sum(), (w * r * r).sum(), w.sum(), hub


def _gn_problem(seed=0, n=3000):
    import cv2

    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    obs = cv2.GaussianBlur(rng.random((48, 64)).astype(np.float32), (0, 0), 2.0)
    gx = cv2.Sobel(obs, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
    gy = cv2.Sobel(obs, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
    vv, uu = rng.integers(0, 48, n), rng.integers(0, 64, n)
    z = rng.uniform(0.5, 3.0, n)
    X_t = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], -1)
    return intr, obs, gx, gy, X_t, rng.random(n)


@pytest.mark.parametrize("xi", [np.zeros(6), np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.015]),
                                np.array([0.0, 0.0, -1.0, 0.0, 0.05, 0.0])])  # the last puts a third behind
def test_gn_system_matches_numpy_cv2_formulation(xi):
    intr, obs, gx, gy, X_t, I_t = _gn_problem()
    T_rel = se3_exp(xi)
    ref = _gn_reference(X_t, I_t, T_rel, intr, obs, gx, gy, 0.1)
    got = gn_photometric_system(X_t, I_t, T_rel, intr, obs, gx, gy, 0.1, point_cost=True)
    assert got[2] == ref[2]
    for a, b in zip(ref[:2], got[:2]):
        assert np.abs(a - b).max() <= 1e-6 * max(np.abs(a).max(), 1e-12)
    for a, b in zip(ref[3:7], got[3:7]):
        assert abs(a - b) <= 1e-6 * max(abs(a), 1e-12)
    np.testing.assert_array_equal(np.isnan(got[7]), np.isnan(ref[7]))
    np.testing.assert_allclose(got[7], ref[7], rtol=1e-5, atol=1e-9, equal_nan=True)
    assert len(gn_photometric_system(X_t, I_t, T_rel, intr, obs, gx, gy, 0.1)) == 7


def test_gn_system_known_answer_zero_residual():
    """Template intensities sampled from the image at the identity warp: r = 0 -> g = 0, cost 0,
    and H is the Gauss-Newton Hessian sum J^T J (symmetric, PSD)."""
    intr, obs, gx, gy, X_t, _ = _gn_problem(seed=1)
    u = intr.fx * X_t[:, 0] / X_t[:, 2] + intr.cx
    v = intr.fy * X_t[:, 1] / X_t[:, 2] + intr.cy
    inside = (u >= 0.5) & (u <= intr.width - 1.5) & (v >= 0.5) & (v <= intr.height - 1.5)
    X_t = X_t[inside]
    x0, y0 = np.floor(u[inside]).astype(int), np.floor(v[inside]).astype(int)
    ax, ay = u[inside] - x0, v[inside] - y0
    I_t = (obs[y0, x0] * (1 - ax) * (1 - ay) + obs[y0, x0 + 1] * ax * (1 - ay)
           + obs[y0 + 1, x0] * (1 - ax) * ay + obs[y0 + 1, x0 + 1] * ax * ay)
    H, g, n_ok, cost, absr, wr2, wsum = gn_photometric_system(X_t, I_t, np.eye(4), intr, obs, gx, gy, 0.1)
    assert n_ok == len(X_t)
    assert np.abs(g).max() < 1e-5 * math.sqrt(np.abs(H).max()) and cost < 1e-10 and absr < 1e-4
    assert wsum == pytest.approx(n_ok)
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-12 * np.abs(H).max())
    assert np.linalg.eigvalsh(H).min() > -1e-9 * np.abs(H).max()


def test_map_adam_matches_torch_adam():
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(0)
    names = ("means", "colors")
    init = {k: torch.rand(30, 3, generator=g, dtype=torch.float64) for k in names}
    lrs = {"means": 0.01, "colors": 0.05}
    gm = SimpleNamespace(**{k: v.clone() for k, v in init.items()})
    gm.parameters = lambda: {k: getattr(gm, k) for k in names}
    opt = MapAdam(gm, lrs)
    ref = {k: v.clone().requires_grad_(True) for k, v in init.items()}
    topt = torch.optim.Adam([{"params": [ref[k]], "lr": lrs[k]} for k in names], eps=1e-15)
    for step in range(5):
        tg = {k: torch.rand(30, 3, generator=g, dtype=torch.float64) - 0.5 for k in names}
        for k in names:
            getattr(gm, k).grad = tg[k].clone()
            ref[k].grad = tg[k].clone()
        opt.step()
        topt.step()
    for k in names:
        torch.testing.assert_close(getattr(gm, k).detach(), ref[k].detach(), rtol=1e-12, atol=1e-14)
