"""Small CPU fast paths of the agent (ours): an SSIM loss with an analytic backward, and a plain
Adam over a GaussianMap that never imports ``torch._dynamo``.

Why: profiling the agent on a 160x120 office sequence (docs/slam.md, "Speed") showed that

- ``cgsim.splat.losses.dssim_loss`` through autograd costs ~46 ms CPU per call with one torch
  thread (and ~370 ms with two threads on this shared 2-core VM: intra-op threads spin), more
  than the rasterizer's forward pass. :func:`dssim_loss_fast` computes the same value (valid
  padding, 11-tap Gaussian window, sigma 1.5, population covariance, mean over channels and
  pixels) with ``cv2.sepFilter2D`` and its exact gradient in closed form: ~3 ms.
- the first ``torch.optim.Adam`` construction/step imports ``torch._dynamo`` (~2 s CPU once),
  a quarter of an 8 s sequence's real-time budget. :class:`MapAdam` is the same update rule as
  ``torch.optim.Adam`` (bias-corrected, eps outside the square root, one step count per group,
  moments carried row by row on remap as :class:`cgsim.splat.optim.GaussianOptimizer`).

December 2026 speed pass (issue 4; docs/rasterizer.md "Agent workload"):

- SSIM: the ~30 numpy temporaries on strided crops are one numba pass (``_ssim_map_terms``)
  and the blurs run in the images' dtype (float32 for the mapper). In-process A/B on the
  office agent map: loss + backward of a mapping step 29.6 -> 24.1 ms CPU; gradients equal to
  the float64 version to 1e-5 relative (float32 noise).
- :func:`gn_photometric_system`: one Gauss-Newton linearisation of the tracker's render-once
  alignment in one numba pass (warp, bilinear sample as cv2.remap, Huber weights, normal
  equations); 3.9 -> 1.1 ms CPU for 15k template points. Not yet called by agents/tracker.py
  (a proposed patch is in the issue note).
- Tried and dropped: a fused L1 + D-SSIM + Pearson loss node (no gain over the composed loss
  once SSIM was fast: 24 vs 32 ms per step in the same A/B) and a numba Adam step (0.76 vs
  0.74 ms for torch's in-place ops at 15k Gaussians).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

__all__ = ["dssim_loss_fast", "MapAdam", "TwistAdam", "gn_photometric_system"]

_WIN = 11
_SIGMA = 1.5


def _gauss1d() -> np.ndarray:
    x = np.arange(_WIN, dtype=np.float64) - (_WIN - 1) / 2.0
    g = np.exp(-x * x / (2 * _SIGMA * _SIGMA))
    return g / g.sum()


_G = _gauss1d()


def _blur_same(z: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.sepFilter2D(z, -1, _G, _G, borderType=cv2.BORDER_CONSTANT)


@njit(cache=True, nogil=True, error_model="numpy")
def _ssim_map_terms(mx, my, sxx, syy, sxy, p, d_mu, d_sxx, d_sxy):
    """Over the valid region (``p`` pixels in from each border) of the 'same'-blurred moments
    [H, W, C]: returns sum of the SSIM map and writes, zero elsewhere, the adjoint seeds of
    D-SSIM = (1 - mean S) / 2 with respect to the blurred mean, second moment and cross moment
    (one pass instead of ~30 numpy temporaries on strided crops)."""
    h, w, nc = mx.shape
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    k = -0.5 / ((h - 2 * p) * (w - 2 * p) * nc)  # dL/dS per SSIM-map entry
    d_mu[:] = 0.0
    d_sxx[:] = 0.0
    d_sxy[:] = 0.0
    tot = 0.0
    for i in range(p, h - p):
        for j in range(p, w - p):
            for c in range(nc):
                ux, uy = mx[i, j, c], my[i, j, c]
                a1 = 2.0 * ux * uy + c1
                a2 = 2.0 * (sxy[i, j, c] - ux * uy) + c2
                b1 = ux * ux + uy * uy + c1
                b2 = (sxx[i, j, c] - ux * ux) + (syy[i, j, c] - uy * uy) + c2
                sv = a1 * a2 / (b1 * b2)
                tot += sv
                d_mu[i, j, c] = k * sv * (2.0 * uy / a1 - 2.0 * uy / a2 - 2.0 * ux / b1 + 2.0 * ux / b2)
                d_sxx[i, j, c] = k * (-sv / b2)
                d_sxy[i, j, c] = k * (2.0 * sv / a2)
    return tot


def _ssim_forward(x: np.ndarray, y: np.ndarray):
    """Mean SSIM of [H, W, C] images (valid region) and the seeds its gradient needs.

    The blurs run in the images' dtype (float32 for the mapper: 3.5x faster in cv2 than
    float64, and the same precision as the float32 torch reference, whose moments are float32
    too); the SSIM map and its seeds are float64."""
    dt = np.float32 if (x.dtype == np.float32 and y.dtype == np.float32) else np.float64
    x = np.ascontiguousarray(x, dtype=dt)
    y = np.ascontiguousarray(y, dtype=dt)
    p = _WIN // 2
    h, w, nc = x.shape
    d_mu, d_sxx, d_sxy = (np.empty(x.shape, np.float64) for _ in range(3))
    tot = _ssim_map_terms(_blur_same(x), _blur_same(y), _blur_same(x * x), _blur_same(y * y),
                          _blur_same(x * y), p, d_mu, d_sxx, d_sxy)
    return tot / ((h - 2 * p) * (w - 2 * p) * nc), (x, y, d_mu, d_sxx, d_sxy)


def _dssim_grad(saved) -> np.ndarray:
    """d[(1 - SSIM) / 2]/dx [H, W, C] from :func:`_ssim_forward`'s saved arrays, in the images'
    dtype: the adjoint of blur-then-crop is zero-pad-then-blur (symmetric kernel; the seeds are
    already zero outside the valid region)."""
    x, y, d_mu, d_sxx, d_sxy = saved
    dt = x.dtype
    b = [_blur_same(a.astype(dt)) for a in (d_mu, d_sxx, d_sxy)]
    return b[0] + 2 * x * b[1] + y * b[2]


class _DssimFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor):
        val, saved = _ssim_forward(a.detach().cpu().numpy(), b.detach().cpu().numpy())
        ctx.save_for_backward(a, b)
        ctx.np = (saved, a.dtype)
        return a.new_tensor((1.0 - val) / 2.0)

    @staticmethod
    def backward(ctx, g_out):
        saved, dt = ctx.np
        gx = _dssim_grad(saved)
        ga = torch.from_numpy(np.ascontiguousarray(gx)).to(dtype=dt) * g_out
        return ga, None


def dssim_loss_fast(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM(a, b)) / 2 for [H, W, C] images (H, W >= 11), differentiable in ``a`` only.

    Same value as ``cgsim.splat.losses.dssim_loss(a, b)`` (default valid padding)."""
    if a.shape != b.shape or a.ndim != 3 or min(a.shape[:2]) < _WIN:
        raise ValueError(f"dssim_loss_fast: need equal [H, W, C] shapes with H, W >= {_WIN}, "
                         f"got {tuple(a.shape)} / {tuple(b.shape)}")
    return _DssimFn.apply(a, b.detach())


class MapAdam:
    """Adam on a GaussianMap's attributes, one learning rate per attribute (3DGS style).

    Drop-in for the subset of :class:`cgsim.splat.optim.GaussianOptimizer` the mapper uses:
    ``step``, ``zero_grad``, ``remap``, ``add_gaussians``, ``gmap``. The map's tensors are
    replaced in place by leaves that require grad. ``eps`` 1e-15 as 3DGS.
    """

    def __init__(self, gmap, lrs: dict[str, float], betas=(0.9, 0.999), eps: float = 1e-15):
        self.lrs = dict(lrs)
        self.b1, self.b2 = betas
        self.eps = eps
        self.gmap = gmap
        self.steps = {}
        self.m: dict[str, torch.Tensor] = {}
        self.v: dict[str, torch.Tensor] = {}
        for name, t in gmap.parameters().items():
            leaf = t.detach().clone().requires_grad_(True)
            setattr(gmap, name, leaf)
            self.m[name] = torch.zeros_like(leaf)
            self.v[name] = torch.zeros_like(leaf)
            self.steps[name] = 0

    def zero_grad(self, set_to_none: bool = True) -> None:
        for t in self.gmap.parameters().values():
            t.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for name, p in self.gmap.parameters().items():
            g = p.grad
            lr = self.lrs.get(name, 0.0)
            if g is None or lr == 0.0:
                continue
            self.steps[name] += 1
            t = self.steps[name]
            m, v = self.m[name], self.v[name]
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            bc1 = 1 - self.b1 ** t
            bc2 = 1 - self.b2 ** t
            denom = (v.sqrt() / math.sqrt(bc2)).add_(self.eps)
            p.addcdiv_(m, denom, value=-lr / bc1)

    @torch.no_grad()
    def remap(self, new_map, source_index, fresh=None):
        """Switch to ``new_map``; moments of row i come from old row ``source_index[i]`` (zero if fresh)."""
        src = torch.as_tensor(source_index).long().reshape(-1)
        m = len(new_map)
        fr = torch.zeros(m, dtype=torch.bool) if fresh is None else torch.as_tensor(fresh).bool().reshape(-1)
        carried = ~fr
        for name, t in new_map.parameters().items():
            leaf = t.detach().clone().requires_grad_(True)
            for store in (self.m, self.v):
                old = store.get(name)
                moved = torch.zeros_like(leaf)
                if old is not None and carried.any():
                    moved[carried] = old[src[carried]]
                store[name] = moved
            self.steps.setdefault(name, 0)
            setattr(new_map, name, leaf)
        self.gmap = new_map
        return new_map

    @torch.no_grad()
    def add_gaussians(self, part):
        from cgsim.splat.gaussian_map import GaussianMap

        n = len(self.gmap)
        new_map = GaussianMap.concat([self.gmap.detach(), part.detach()])
        src = torch.cat([torch.arange(n), torch.zeros(len(part), dtype=torch.long)])
        fresh = torch.cat([torch.zeros(n, dtype=torch.bool), torch.ones(len(part), dtype=torch.bool)])
        return self.remap(new_map, src, fresh)


class TwistAdam:
    """Adam on a list of small pose-twist tensors with per-tensor learning rates (local BA)."""

    def __init__(self, params: list[torch.Tensor], lrs: list[float], betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lrs = params, lrs
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = [0] * len(params)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            g = p.grad.nan_to_num(0.0)
            self.t[i] += 1
            self.m[i].mul_(self.b1).add_(g, alpha=1 - self.b1)
            self.v[i].mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            bc1, bc2 = 1 - self.b1 ** self.t[i], 1 - self.b2 ** self.t[i]
            p.addcdiv_(self.m[i], (self.v[i].sqrt() / math.sqrt(bc2)).add_(self.eps), value=-self.lrs[i] / bc1)


# ---------------------------------------------------------------- Gauss-Newton tracking: one pass

@njit(cache=True, nogil=True, error_model="numpy")
def _bilinear_cv(img, sx, sy):
    """Bilinear sample of ``img`` [h, w] at (sx, sy), as cv2.remap(INTER_LINEAR) with float32
    maps (OpenCV 5 blends with the exact fractional weights: measured 6.6e-8 max difference on
    float32 images, i.e. cv2's own float32 rounding). Callers keep (sx, sy) inside
    [0, w - 1] x [0, h - 1] (the tracker's 0.5 px margin); indices are clamped anyway."""
    h, w = img.shape
    fx0, fy0 = math.floor(sx), math.floor(sy)
    ax, ay = sx - fx0, sy - fy0
    x0 = min(max(int(fx0), 0), w - 1)
    y0 = min(max(int(fy0), 0), h - 1)
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    top = float(img[y0, x0]) * (1.0 - ax) + float(img[y0, x1]) * ax
    bot = float(img[y1, x0]) * (1.0 - ax) + float(img[y1, x1]) * ax
    return top * (1.0 - ay) + bot * ay


@njit(cache=True, nogil=True, error_model="numpy")
def _gn_system(X_t, I_t, R, t, fx, fy, cx, cy, width, height, obs, gx, gy, hd, H, g, pc):
    n = X_t.shape[0]
    for a in range(6):
        g[a] = 0.0
        for b in range(6):
            H[a, b] = 0.0
    n_ok = 0
    cost = 0.0
    absr_sum = 0.0
    wr2 = 0.0
    wsum = 0.0
    J = np.empty(6)
    for i in range(n):
        x = R[0, 0] * X_t[i, 0] + R[0, 1] * X_t[i, 1] + R[0, 2] * X_t[i, 2] + t[0]
        y = R[1, 0] * X_t[i, 0] + R[1, 1] * X_t[i, 1] + R[1, 2] * X_t[i, 2] + t[1]
        z = R[2, 0] * X_t[i, 0] + R[2, 1] * X_t[i, 1] + R[2, 2] * X_t[i, 2] + t[2]
        if pc.shape[0]:
            pc[i] = np.nan
        if not (z > 1e-3):
            continue
        iz = 1.0 / z
        u = fx * x * iz + cx
        v = fy * y * iz + cy
        if not (u >= 0.5 and u <= width - 1.5 and v >= 0.5 and v <= height - 1.5):
            continue
        n_ok += 1
        # the tracker hands cv2.remap float32 maps: sample at the same rounded coordinates
        su, sv = float(np.float32(u)), float(np.float32(v))
        r = _bilinear_cv(obs, su, sv) - I_t[i]
        ar = abs(r)
        absr_sum += ar
        w = min(1.0, hd / max(ar, 1e-12))
        wr2 += w * r * r
        wsum += w
        hub = 0.5 * r * r if ar <= hd else hd * (ar - 0.5 * hd)
        cost += hub
        if pc.shape[0]:
            pc[i] = hub
        ga = _bilinear_cv(gx, su, sv) * fx * iz
        gb = _bilinear_cv(gy, su, sv) * fy * iz
        gc = -(ga * x + gb * y) * iz
        J[0], J[1], J[2] = ga, gb, gc
        J[3], J[4], J[5] = y * gc - z * gb, z * ga - x * gc, x * gb - y * ga
        for a in range(6):
            wa = w * J[a]
            g[a] += wa * r
            for b in range(a, 6):
                H[a, b] += wa * J[b]
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    cost += 0.5 * hd * hd * (n - n_ok)
    return n_ok, cost, absr_sum, wr2, wsum


def gn_photometric_system(X_t: np.ndarray, I_t: np.ndarray, T_rel: np.ndarray, intr, obs: np.ndarray,
                          gx: np.ndarray, gy: np.ndarray, huber_delta: float, point_cost: bool = False):
    """One Gauss-Newton linearisation of the tracker's render-once photometric alignment, fused
    into a single pass (agents/tracker.py ``_track_gn`` computes the same with ~25 numpy calls).

    X_t [n, 3] template points (template camera, m); I_t [n] their intensities; T_rel [4, 4]
    template camera -> current camera; intr: CameraIntrinsics of this pyramid level; obs, gx, gy
    [h, w] float32 observed intensity and its Sobel/8 gradients. Points are warped, kept when
    z > 1 mm and 0.5 <= u <= w - 1.5, 0.5 <= v <= h - 1.5, sampled exactly as cv2.remap
    INTER_LINEAR does with float32 maps, Huber-weighted with ``huber_delta``.

    Returns (H [6, 6], g [6], n_ok, cost_sum, absr_sum, wr2_sum, w_sum): the normal equations
    sum w J^T J and sum w J^T r for the twist (rho, phi) of a left update of T_cw; the Huber cost
    summed over the kept points plus 0.5 delta^2 for each point that left the image; sum |r|;
    sum w r^2 and sum w (for the photometric variance). With ``point_cost`` an eighth item, the
    Huber cost of every template point [n] (NaN where it left the image), for the tracker's
    ``gn_common_cost`` step test.
    """
    X_t = np.ascontiguousarray(X_t, dtype=np.float64)
    I_t = np.ascontiguousarray(I_t, dtype=np.float64)
    T_rel = np.asarray(T_rel, dtype=np.float64)
    H = np.empty((6, 6))
    g = np.empty(6)
    pc = np.empty(X_t.shape[0] if point_cost else 0)
    res = _gn_system(X_t, I_t, np.ascontiguousarray(T_rel[:3, :3]), np.ascontiguousarray(T_rel[:3, 3]),
                     float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width),
                     int(intr.height), np.ascontiguousarray(obs, dtype=np.float32),
                     np.ascontiguousarray(gx, dtype=np.float32), np.ascontiguousarray(gy, dtype=np.float32),
                     float(huber_delta), H, g, pc)
    n_ok, cost, absr, wr2, wsum = res
    out = (H, g, int(n_ok), float(cost), float(absr), float(wr2), float(wsum))
    return out + (pc,) if point_cost else out

