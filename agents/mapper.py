"""Gaussian map construction and sliding-window optimisation with local BA (paper sec. 3.2.2).

- First keyframe: every ``init_stride``-th pixel with a valid metric depth is back-projected
  into one isotropic Gaussian of radius ``depth / f * stride`` (one sampled pixel).
- Later keyframes: new Gaussians only where the map is not yet opaque (rendered opacity
  < ``add_opacity_threshold``) or where the depth estimate is well in front of the rendered
  depth (a surface the map misses).
- Optimisation: ``iterations_per_keyframe`` Adam steps over the sliding window (half on the
  newest keyframe, half on random window keyframes) on
  ``lambda_C L1 + lambda_S D-SSIM + lambda_D (1 - Pearson(D_est, D_render))``; densify every
  ``densify_interval`` steps and prune every ``prune_interval`` steps (3DGS rules); local BA
  refines the window's keyframe poses (the oldest in the window is held fixed, so is the
  first keyframe of the map: the gauge).

Densification needs the view-space positional gradient; the render contract does not expose
the projected means, so we recover it from the world-space gradient of the means through
the projection Jacobian (pseudo-inverse), and express it in 3DGS's NDC units (x W/2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cgsim.geometry import se3_exp, se3_inverse
from cgsim.types import CameraIntrinsics

from .config import MappingConfig
from .fastops import MapAdam, TwistAdam, dssim_loss_fast
from .keyframer import backproject_depth

__all__ = ["Keyframe", "Mapper", "MappingStats"]


@dataclass
class Keyframe:
    """Runtime state of one keyframe (mutable: local BA moves ``T_world_cam``).

    rgb [H, W, 3] uint8; depth [H, W] float32 metres (0 = unknown); confidence [H, W] or None.
    """

    index: int
    t: float
    T_world_cam: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray | None = None
    depth_scale: float = 1.0
    """Factor the depth estimate was multiplied by to match the map (``mapping.align_depth_scale``)."""
    gravity_cam: np.ndarray | None = None
    """Unit gravity direction [3] in this camera's frame measured by the IMU, or None
    (``mapping.lambda_gravity``)."""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def targets(self, factor: int = 1):
        """(rgb [h, w, 3] float tensor 0..1, depth [h, w] float tensor) at 1/``factor`` resolution, cached."""
        hit = self._cache.get(factor)
        if hit is None:
            rgb = self.rgb.astype(np.float32) / 255.0
            d = self.depth.astype(np.float32)
            if factor > 1:
                import cv2

                h, w = d.shape[0] // factor, d.shape[1] // factor
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
                # depth: mean of the valid children (0 stays unknown)
                hh, ww = h * factor, w * factor
                blk = d[:hh, :ww].reshape(h, factor, w, factor)
                valid = (blk > 0).sum((1, 3))
                d = np.where(valid == factor * factor, blk.sum((1, 3)) / np.maximum(valid, 1), 0.0)
            hit = (torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)),
                   torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32)))
            self._cache[factor] = hit
        return hit


@dataclass
class MappingStats:
    steps: int = 0
    added: int = 0
    densified: int = 0
    pruned: int = 0
    last_loss: float = float("nan")
    losses: list = field(default_factory=list)


def low_alpha_depth(gmap, T_world_cam, intr: CameraIntrinsics, backend: str, depth: np.ndarray,
                    logit_shift: float = 4.0, max_rel_diff: float = 0.1) -> np.ndarray:
    """Rendered depth with every opacity made small (logit clamped to <= 0, minus ``logit_shift``),
    used where it agrees with ``depth`` (the normal render) within ``max_rel_diff``.

    Why (ours): the expected depth sum_i w_i z_i / O uses each Gaussian's centre depth, and with
    opaque Gaussians the front-to-back weights favour the nearest overlapping splat, so a slanted
    surface renders short (3 % for fresh stride-2 seeds on the hall floor, 10 % once the splats
    seeded from afar are seen up close). Without transmittance the weights are the splats'
    footprints alone, symmetric around the pixel, and on a locally planar surface the weighted
    centre depth is the surface depth. Where another surface is behind (the two renders disagree)
    the normal depth is kept."""
    from cgsim.splat.gaussian_map import GaussianMap
    from cgsim.splat.rasterize import render

    g = gmap.detach()
    low = GaussianMap(g.means, g.quats, g.log_scales, g.opacity_logits.clamp(max=0.0) - logit_shift, g.colors)
    with torch.no_grad():
        out = render(low, np.asarray(T_world_cam, dtype=np.float64), intr.K, intr.width, intr.height,
                     backend=backend)
    d2 = out.depth.cpu().numpy()
    ok = (d2 > 0) & np.isfinite(d2) & (np.abs(d2 - depth) <= max_rel_diff * np.abs(depth))
    return np.where(ok, d2, depth).astype(np.float32)


def depth_normals(depth: np.ndarray, intr: CameraIntrinsics, max_rel_step: float = 0.1):
    """Camera-frame unit normals [H, W, 3] of a depth map (central differences of the
    back-projected points, facing the camera) and their validity [H, W] (all four neighbours
    valid and within ``max_rel_step`` relative depth of the centre: no occlusion boundary)."""
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    vv, uu = np.mgrid[0:h, 0:w]
    P = np.stack([(uu - intr.cx) / intr.fx * d, (vv - intr.cy) / intr.fy * d, d], -1)
    n = np.zeros((h, w, 3))
    ok = np.zeros((h, w), bool)
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    c = d[1:-1, 1:-1]
    nb = np.stack([d[1:-1, 2:], d[1:-1, :-2], d[2:, 1:-1], d[:-2, 1:-1]], -1)
    good = (c > 0) & (nb > 0).all(-1) & (np.abs(nb - c[..., None]) <= max_rel_step * np.maximum(c, 1e-9)[..., None]).all(-1)
    cr = np.cross(du, dv)
    nrm = np.linalg.norm(cr, axis=-1)
    good &= nrm > 1e-12
    cr = cr / np.maximum(nrm, 1e-12)[..., None]
    ray = P[1:-1, 1:-1] / np.maximum(np.linalg.norm(P[1:-1, 1:-1], axis=-1), 1e-12)[..., None]
    cr = np.where(((cr * ray).sum(-1) > 0)[..., None], -cr, cr)  # face the camera
    n[1:-1, 1:-1] = cr
    ok[1:-1, 1:-1] = good
    return n, ok


def _seed_gaussians(kf: Keyframe, intr: CameraIntrinsics, mask: np.ndarray | None, cfg: MappingConfig):
    from cgsim.geometry import rotmat_to_quat
    from cgsim.splat.gaussian_map import GaussianMap

    d = np.where((kf.depth >= cfg.depth_min_m) & (kf.depth <= cfg.depth_max_m), kf.depth, 0.0)
    X, vu = backproject_depth(d, intr, mask, max(cfg.init_stride, 1))
    if len(X) == 0:
        return None
    T = np.asarray(kf.T_world_cam, dtype=np.float64)
    Pw = X @ T[:3, :3].T + T[:3, 3]
    cols = kf.rgb[vu[:, 0], vu[:, 1]].astype(np.float32) / 255.0
    f = 0.5 * (intr.fx + intr.fy)
    s = np.maximum(cfg.init_scale_factor * cfg.init_stride * X[:, 2] / f, 1e-4)
    if cfg.init_flat_ratio <= 0 or cfg.init_flat_ratio >= 1:
        return GaussianMap.from_points(Pw.astype(np.float32), cols, s.astype(np.float32),
                                       opacity=float(np.clip(cfg.init_opacity, 1e-3, 1 - 1e-3)))
    # surface-aligned discs (ours): thin along the depth map's normal, the in-plane axis along
    # the ray's footprint stretched by 1/|cos(incidence)| so a grazing surface stays opaque
    N, okn = depth_normals(d, intr)
    n = N[vu[:, 0], vu[:, 1]]
    ok = okn[vu[:, 0], vu[:, 1]]
    ray = X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
    cosi = np.abs((n * ray).sum(1))
    a1 = ray - (ray * n).sum(1, keepdims=True) * n  # ray projected into the plane
    a1n = np.linalg.norm(a1, axis=1)
    ok &= a1n > 1e-6
    a1 = a1 / np.maximum(a1n, 1e-12)[:, None]
    a2 = np.cross(n, a1)
    Rc = np.stack([a1, a2, n], -1)  # columns: body axes in the camera frame
    Rw = T[:3, :3][None] @ Rc
    stretch = 1.0 / np.maximum(cosi, 1.0 / max(cfg.init_max_stretch, 1.0))
    sc = np.stack([s * stretch, s, s * cfg.init_flat_ratio], -1)
    sc = np.where(ok[:, None], sc, s[:, None])
    g = GaussianMap.from_points(Pw.astype(np.float32), cols, sc.astype(np.float32),
                                opacity=float(np.clip(cfg.init_opacity, 1e-3, 1 - 1e-3)))
    q = rotmat_to_quat(Rw[ok])
    with torch.no_grad():
        g.quats[torch.from_numpy(np.nonzero(ok)[0])] = torch.from_numpy(q).float()
    return g


class Mapper:
    """Owns the Gaussian map and the keyframes; synchronous and deterministic for a fixed seed."""

    def __init__(self, config: MappingConfig, intrinsics: CameraIntrinsics, backend: str = "auto",
                 lambda_depth: float | None = None, seed: int = 0):
        from cgsim.splat.gaussian_map import GaussianMap

        self.cfg = config
        self.intr = intrinsics
        self.backend = backend
        self.gmap = GaussianMap.empty()
        self.keyframes: list[Keyframe] = []
        self.stats = MappingStats()
        self._rng = np.random.default_rng(seed)
        self._gen = torch.Generator().manual_seed(int(seed))
        self._opt = None
        self._dstats = None
        self.scene_extent = 1.0
        self.gravity_world: np.ndarray | None = None
        """Unit gravity direction [3] in the map frame (the agent sets it from its IMU prior)."""
        self._render_bias: list[float] = []
        self._scale_log: list[float] = []
        """log(map depth / depth-model depth) of every aligned keyframe (``mapping.scale_anchor``)."""

    # ---------------------------------------------------------------- helpers

    def _render(self, T_world_cam, intr: CameraIntrinsics | None = None, **kw):
        from cgsim.splat.rasterize import render

        intr = intr or self.intr
        return render(self.gmap, np.asarray(T_world_cam, dtype=np.float64), intr.K, intr.width,
                      intr.height, backend=self.backend, **kw)

    @property
    def planar_depth_available(self) -> bool:
        """Can this map's backend render the planar depth (numba only)?"""
        from cgsim.splat.rasterize import planar_depth_available

        return planar_depth_available(self.backend, self.gmap.means.device)

    def render(self, T_world_cam, planar: bool | None = None):
        """Render the current map (no grad) -> RenderOutput; its depth is the planar depth with
        ``planar`` (default ``mapping.planar_depth``) where the backend has it."""
        planar = self.cfg.planar_depth if planar is None else planar
        kw = {"depth_mode": "planar"} if planar and self.planar_depth_available else {}
        with torch.no_grad():
            return self._render(T_world_cam, **kw)

    def _ensure_optimizer(self):
        from cgsim.splat.densify import DensifyStats

        if self._opt is None:
            c = self.cfg
            lrs = {"means": c.lr_means, "quats": c.lr_rotation, "log_scales": c.lr_scaling,
                   "opacity_logits": c.lr_opacity, "colors": c.lr_colors}
            self._opt = MapAdam(self.gmap, lrs)
            self.gmap = self._opt.gmap
            self._dstats = DensifyStats(len(self.gmap))
        return self._opt

    def window(self) -> list[Keyframe]:
        return self.keyframes[-self.cfg.window_size:]

    # ---------------------------------------------------------------- keyframes

    def add_keyframe(self, kf: Keyframe, optimize: bool = True) -> int:
        """Insert ``kf``: seed Gaussians where the map is missing, then optimise the window.

        Returns the number of Gaussians added.
        """
        c = self.cfg
        if len(self.gmap) == 0:
            mask = None
        else:
            out = self.render(kf.T_world_cam)
            op = out.opacity.cpu().numpy()
            dr = out.depth.cpu().numpy()
            if c.low_alpha_depth and not c.planar_depth:   # they remove the same bias; no stacking
                dr = low_alpha_depth(self.gmap, kf.T_world_cam, self.intr, self.backend, dr)
            if c.align_depth_scale:
                self._align_depth(kf, op, dr)
            front = (kf.depth > 0) & (dr > 0) & (kf.depth < dr * (1.0 - c.add_depth_rel_error))
            mask = (op < c.add_opacity_threshold) | front
        added = 0
        room = c.max_gaussians - len(self.gmap)
        new = _seed_gaussians(kf, self.intr, mask, c) if room > 0 else None
        if new is not None:
            if len(new) > room:
                new = new.select(torch.arange(room))
            if self._opt is None:
                from cgsim.splat.gaussian_map import GaussianMap

                self.gmap = GaussianMap.concat([self.gmap.detach(), new]) if len(self.gmap) else new
            else:
                self.gmap = self._opt.add_gaussians(new)
                self._dstats.reset(len(self.gmap))
            added = len(new)
        self.keyframes.append(kf)
        self.stats.added += added
        if len(self.keyframes) == 1:
            d = kf.depth[kf.depth > 0]
            self.scene_extent = float(max(np.median(d) if d.size else 1.0, 0.5))
        if optimize and c.iterations_per_keyframe > 0 and len(self.gmap):
            self.optimize(c.iterations_per_keyframe)
        return added

    def _align_depth(self, kf: Keyframe, op: np.ndarray, dr: np.ndarray) -> None:
        """Median scale alignment of a new keyframe's depth estimate to the map's rendered depth
        (ours, beyond the paper): a metric MDE's per-frame scale error (5 % in the simulated
        model) would otherwise be baked into each keyframe's new Gaussians and drift the map's
        scale. Only opaque, co-visible pixels vote; the correction is clamped."""
        c = self.cfg
        m = (op > c.add_opacity_threshold) & (kf.depth > 0) & (dr > 0)
        if m.sum() < c.align_min_fraction * m.size:
            return
        ratio = dr[m] / kf.depth[m]
        # the rendered expected depth is biased short (front-to-back weights favour the nearer
        # Gaussians on slanted surfaces, ~1-2 %); aligning to it as is would shrink every new
        # keyframe by that much and the map scale would drift. Divide by the bias measured on
        # the last keyframes at their own poses (note_render).
        bias = float(np.median(self._render_bias[-5:])) if self._render_bias else 1.0
        s = float(np.median(ratio)) / bias
        if not np.isfinite(s):
            return
        beyond = abs(np.log(s)) > np.log1p(c.align_max_correction)
        if not beyond:
            self._scale_log.append(float(np.log(s)))   # mapping.scale_anchor
        if c.align_reject and beyond:
            # far beyond the depth model's scale error: the map or the pose is wrong here, not
            # the estimate; trust the metric estimate as is (ours)
            kf.depth_scale = 1.0
            return
        s = float(np.clip(s, 1.0 - c.align_max_correction, 1.0 + c.align_max_correction))
        s = float(np.exp(c.align_gain * np.log(s)))
        kf.depth = (kf.depth * s).astype(np.float32)
        kf.depth_scale = s
        kf._cache.clear()

    def take_scale_anchor(self) -> float | None:
        """The world rescale factor the scale anchor asks for now (``mapping.scale_anchor``), or
        None. The caller applies it (``SlamAgent._apply_scale_correction``, which reports every
        world rescale back through :meth:`note_world_rescale`)."""
        c = self.cfg
        if not c.scale_anchor or len(self._scale_log) < max(c.scale_anchor_min_keyframes, 1):
            return None
        centre = np.median if c.scale_anchor_statistic == "median" else np.mean
        corr = -float(c.scale_anchor_gain) * float(centre(self._scale_log))
        if not np.isfinite(corr) or abs(corr) < 1e-4:
            return None
        return float(np.exp(corr))

    def note_world_rescale(self, s: float) -> None:
        """The world (map, keyframes, trajectory) was scaled by ``s``: the recorded map-vs-model
        log-scales move with it."""
        ls = float(np.log(s))
        self._scale_log = [x + ls for x in self._scale_log]

    @property
    def render_depth_bias(self) -> float:
        """median(D_render / D_keyframe) over the last 5 keyframes at their own poses (1 if none)."""
        return float(np.median(self._render_bias[-5:])) if self._render_bias else 1.0

    def note_render(self, kf: Keyframe, depth_r: np.ndarray, opacity: np.ndarray) -> None:
        """Record the rendered-depth bias median(rendered / keyframe depth) at a keyframe's own
        pose after its mapping (used by the depth scale alignment)."""
        c = self.cfg
        if c.low_alpha_depth and not c.planar_depth and len(self.gmap):
            depth_r = low_alpha_depth(self.gmap, kf.T_world_cam, self.intr, self.backend, depth_r)
        m = (opacity > c.add_opacity_threshold) & (kf.depth > 0) & (depth_r > 0)
        if m.sum() < c.align_min_fraction * m.size:
            return
        b = float(np.median(depth_r[m] / kf.depth[m]))
        if np.isfinite(b) and abs(b - 1.0) < 0.2:
            self._render_bias.append(b)

    # ---------------------------------------------------------------- optimisation

    def _loss(self, out, kf: Keyframe, factor: int = 1):
        from cgsim.splat.losses import pearson_depth_loss

        c = self.cfg
        obs, d = kf.targets(factor)
        loss = c.lambda_color * (out.color - obs).abs().mean()
        if c.lambda_ssim > 0 and min(obs.shape[:2]) >= 11:
            loss = loss + c.lambda_ssim * dssim_loss_fast(out.color, obs)
        m = (d > 0) & (out.opacity.detach() > 0.5)      # pixels both depth terms compare
        if c.lambda_depth > 0:
            loss = loss + c.lambda_depth * pearson_depth_loss(d, out.depth, m)
        if c.lambda_depth_metric > 0 and bool(m.any()):
            r = torch.log(out.depth[m].clamp_min(1e-3)) - torch.log(d[m])
            loss = loss + c.lambda_depth_metric * r.abs().mean()
        return loss

    def _gravity_term(self, kf: Keyframe, phi: torch.Tensor) -> torch.Tensor:
        """|R_cw' g_w - u_c|^2 (~ the squared tilt error in rad^2) of a keyframe whose rotation is
        refined by ``phi`` (R_cw' = exp(phi) R_cw); 0 without a measurement or a map gravity."""
        g_w, u = self.gravity_world, kf.gravity_cam
        if g_w is None or u is None:
            return phi.sum() * 0.0
        v = torch.as_tensor(se3_inverse(kf.T_world_cam)[:3, :3] @ g_w, dtype=phi.dtype)
        # exp(phi) v to second order: BA refines a rotation by well under 0.1 rad per window
        pv = torch.linalg.cross(phi, v)
        est = v + pv + 0.5 * torch.linalg.cross(phi, pv)
        r = est - torch.as_tensor(u, dtype=phi.dtype)
        return (r * r).sum()

    def _view_grad_norm(self, T_world_cam: np.ndarray, intr: CameraIntrinsics | None = None) -> torch.Tensor:
        """||dL/d mean2d|| per Gaussian (NDC units) recovered from dL/d means through the projection."""
        g = self.gmap.means.grad
        n = len(self.gmap)
        if g is None:
            return torch.zeros(n)
        intr = intr or self.intr
        T_cw = torch.as_tensor(se3_inverse(T_world_cam), dtype=torch.float32)
        R, t = T_cw[:3, :3], T_cw[:3, 3]
        Xc = self.gmap.means.detach() @ R.T + t
        gc = g.detach() @ R.T  # gradient in camera coordinates
        iz = 1.0 / Xc[:, 2].clamp_min(1e-3)
        # J = [[a, 0, b], [0, c, d]] (d uv / d X_cam);  g_c = J^T g_uv  ->  g_uv = (J J^T)^-1 J g_c
        a = intr.fx * iz
        b = -intr.fx * Xc[:, 0] * iz * iz
        cc = intr.fy * iz
        d = -intr.fy * Xc[:, 1] * iz * iz
        p = a * gc[:, 0] + b * gc[:, 2]
        q = cc * gc[:, 1] + d * gc[:, 2]
        m00, m01, m11 = a * a + b * b + 1e-9, b * d, cc * cc + d * d + 1e-9
        det = m00 * m11 - m01 * m01
        gu = (m11 * p - m01 * q) / det
        gv = (m00 * q - m01 * p) / det
        return torch.sqrt(gu * gu + gv * gv) * 0.5 * intr.width

    def optimize(self, iterations: int, keyframes: list[Keyframe] | None = None, step_hook=None,
                 should_stop=None) -> float:
        """Run ``iterations`` mapping steps over the window (or the given keyframes); returns the mean loss.

        ``step_hook()`` is called after every step (the threaded agent publishes a map snapshot);
        ``should_stop()``, when given, after every step too: True ends the schedule there (the
        steps done so far, local BA included, are kept; ``mapping.threaded_preempt``)."""
        from cgsim.splat.densify import densify_and_prune, prune

        if len(self.gmap) == 0 or iterations <= 0:
            return float("nan")
        c = self.cfg
        win = keyframes if keyframes is not None else self.window()
        opt = self._ensure_optimizer()
        fixed = {id(win[0]), id(self.keyframes[0])}
        pose_params: dict[int, torch.Tensor] = {}
        pose_opt = None
        if c.bundle_adjust and len(win) > 1:
            groups = []
            for kf in win:
                if id(kf) in fixed:
                    continue
                rho = torch.zeros(3, requires_grad=True)
                phi = torch.zeros(3, requires_grad=True)
                pose_params[id(kf)] = (rho, phi)
                groups += [(rho, c.lr_cam_translation), (phi, c.lr_cam_rotation)]
            pose_opt = TwistAdam([g[0] for g in groups], [g[1] for g in groups]) if groups else None
        n_coarse = int(round(c.coarse_fraction * iterations)) \
            if c.coarse_factor > 1 and self.intr.width // c.coarse_factor >= c.coarse_min_width else 0
        intr_c = self.intr.scaled(1.0 / c.coarse_factor) if n_coarse else None
        losses = []
        for it in range(iterations):
            if self.stats.steps >= c.max_steps:
                break
            kf = win[-1] if (it % 2 == 0 or len(win) == 1) else win[int(self._rng.integers(0, len(win)))]
            opt.zero_grad(set_to_none=True)
            if pose_opt is not None:
                pose_opt.zero_grad(set_to_none=True)
            pp = pose_params.get(id(kf))
            delta = torch.cat(pp) if pp is not None else None
            coarse = it < n_coarse
            intr = intr_c if coarse else self.intr
            out = self._render(kf.T_world_cam, intr, pose_delta=delta)
            loss = self._loss(out, kf, c.coarse_factor if coarse else 1)
            if pp is not None and c.lambda_gravity > 0:
                loss = loss + c.lambda_gravity * self._gravity_term(kf, pp[1])
            loss.backward()
            for prm in self.gmap.parameters().values():
                if prm.grad is not None:
                    prm.grad.nan_to_num_(0.0)
            self._dstats.update(self._view_grad_norm(kf.T_world_cam, intr), out.visible.detach())
            opt.step()
            if pose_opt is not None:
                pose_opt.step()
            losses.append(float(loss.detach()))
            self.stats.steps += 1
            step = self.stats.steps
            if c.densify_interval > 0 and step % c.densify_interval == 0 and len(self.gmap) < c.max_gaussians:
                res = densify_and_prune(self.gmap, self._dstats, scene_extent=self.scene_extent,
                                        grad_threshold=c.densify_grad_threshold,
                                        min_opacity=c.prune_min_opacity, generator=self._gen)
                self.gmap = opt.remap(res.gmap, res.source_index, res.fresh)
                self._dstats.reset(len(self.gmap))
                self.stats.densified += res.n_cloned + 2 * res.n_split
                self.stats.pruned += res.n_pruned
            if c.prune_interval > 0 and step % c.prune_interval == 0:
                with torch.no_grad():
                    mask = self.gmap.opacities < c.prune_min_opacity
                if bool(mask.any()):
                    res = prune(self.gmap, mask)
                    self.gmap = opt.remap(res.gmap, res.source_index, res.fresh)
                    self._dstats.reset(len(self.gmap))
                    self.stats.pruned += res.n_pruned
            if step_hook is not None:
                step_hook()
            if should_stop is not None and should_stop():
                break
        # fold the BA updates into the keyframe poses: T_cam_world' = exp(delta) T_cam_world
        for kf in win:
            pp = pose_params.get(id(kf))
            if pp is None:
                continue
            xi = torch.cat(pp).detach().double().numpy()
            if np.all(np.isfinite(xi)):
                kf.T_world_cam = se3_inverse(se3_exp(xi) @ se3_inverse(kf.T_world_cam))
        self.stats.last_loss = float(np.mean(losses)) if losses else float("nan")
        self.stats.losses.append(self.stats.last_loss)
        return self.stats.last_loss

    def photometric_loss(self, kf: Keyframe) -> float:
        """L1 between the rendered map and a keyframe's image (no grad)."""
        out = self.render(kf.T_world_cam)
        obs, _ = kf.targets(1)
        return float((out.color - obs).abs().mean())
