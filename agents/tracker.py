"""Frame-to-model camera tracking against the fixed Gaussian map (paper sec. 3.2.1).

Two methods, same inputs and outputs (:meth:`Tracker.track`):

``adam`` (the paper): a pose twist ``pose_delta`` (rho, phi) is optimised with Adam through the
differentiable rasterizer (``render(..., pose_delta=..., pose_only=True)``) on
``L = Mask_{O > 0.99}(L1(I, I_render) + lambda_D (1 - Pearson(D_est, D_render)))``, with early
stopping on the relative loss change.

``gauss_newton`` (ours, the default): render-once direct photometric alignment. The map is
rendered once at the motion prior (intensity, expected depth, opacity); the rendered pixels
with opacity > 0.99 are back-projected with their rendered depth, and Gauss-Newton iterates
the 6-DoF warp of these points into the observed image analytically, without re-rendering,
with the Huber-weighted normal equations and analytic Jacobians
``J = grad I_obs(u') * d pi / d X' * [I | -[X']x]`` (left perturbation of T_cam_world, as
``pose_delta``). Coarse-to-fine: the template is 2x2-pooled (a coarse pixel is valid only if
its four children are and lie on one surface) and the observed image area-resized per level.
``gn_renders`` > 1 re-renders at the estimate and refines on the finest level. One render per
frame instead of one forward+backward per Adam step. With an IMU prior (``use_prior``) the
normal equations also hold a pose term pulling the estimate towards the prediction, weighted by
its expected accuracy (``gn_prior_sigma_*``, docs/slam.md).

The depth term: the paper runs the depth model only at keyframes, and the keyframe decision
comes after tracking, so by default tracking is photometric only (``lambda_D`` applies when
a depth estimate is given, i.e. with ``tracking.depth_every_frame``). GN uses no depth term.

Photometric corrections (GN, ours): a global exposure gain against the model
(``tracking.exposure_compensation``) and an online radial vignetting estimate from pairs of raw
frames (:class:`VignetteEstimator`, ``tracking.vignetting_compensation``); frames are tracked and
keyframes inserted corrected (:meth:`Tracker.photometric_correction`), so the map holds radiance.

The pose convention is that of the render contract: the camera used is
``T_cam_world' = se3_exp(delta) @ inv(T_world_cam)``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from cgsim.geometry import se3_exp, se3_inverse
from cgsim.types import CameraIntrinsics

from .config import TrackingConfig
from .keyframer import backproject_depth, project_points

__all__ = ["Tracker", "TrackResult", "KeyframeTemplate", "VignetteEstimator", "opacity_mask", "to_gray", "resize_image",
           "radius2_map"]


@dataclass(frozen=True, slots=True)
class KeyframeTemplate:
    """The last keyframe as a Gauss-Newton template (``tracking.gn_template="keyframe"``):
    T_world_kf [4, 4], gray [H, W] float32 (the keyframe image as the map holds it), depth [H, W]
    at the keyframe's pose (``tracking.gn_keyframe_depth``), mask [H, W] bool (pixels to warp),
    all at the tracking resolution."""

    T_world_kf: np.ndarray
    gray: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True, slots=True)
class TrackResult:
    """T_world_cam [4, 4] tracked pose; loss: final loss; iterations run; renders: rasterizer calls."""

    T_world_cam: np.ndarray
    loss: float
    iterations: int
    renders: int
    converged: bool
    exposure_gain: float = 1.0
    """Gain that maps this frame's intensities onto the map's (``tracking.exposure_compensation``)."""
    coverage: float = float("nan")
    """Fraction of the image the map covers at the prior pose (the tracking mask of the first
    render, gauss_newton): how much of the view the map explains; drives
    ``keyframe.min_map_coverage``."""
    vignetting: tuple = (0.0, 0.0)
    """(a, b) of the vignetting estimate ``log V(r) = a r^2 + b r^4`` this frame was tracked with
    (``tracking.vignetting_compensation``)."""


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 or float 0..1 -> [H, W] float32 0..1 (Rec. 601 luma)."""
    x = np.asarray(rgb)
    x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
    return (0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]).astype(np.float32)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` [H, W] sampled at pixel coordinates (u, v) inside [0, W-1] x [0, H-1], bilinear."""
    h, w = img.shape
    x0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
    fx, fy = u - x0, v - y0
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def _overlap(warp) -> float:
    """Fraction of a :meth:`Tracker._warp_template` result's pixels inside the frame (0 if none)."""
    inside = warp[3]
    return float(np.mean(inside)) if len(inside) else 0.0


def resize_image(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-averaging resize (float32 in, float32 out); no-op at the same size."""
    import cv2

    if img.shape[1] == width and img.shape[0] == height:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def opacity_mask(opacity, threshold: float, min_fraction: float):
    """The paper's tracking mask ``opacity > threshold`` (0.99). When fewer than ``min_fraction``
    of the covered pixels (opacity > 0.5) pass, as with a young, sparse map, fall back to the
    covered pixels so tracking keeps enough constraints (ours). Works on numpy or torch."""
    m = opacity > threshold
    covered = opacity > 0.5
    n_cov = int(covered.sum())
    if n_cov > 0 and int(m.sum()) < min_fraction * n_cov:
        return covered
    return m


def _render(gmap, T_world_cam, intr: CameraIntrinsics, backend: str, **kw):
    from cgsim.splat.rasterize import render

    return render(gmap, np.asarray(T_world_cam, dtype=np.float64), intr.K, intr.width, intr.height,
                  backend=backend, **kw)


def planar_neighbourhood(depth: np.ndarray, valid: np.ndarray, tol: float, radius: int = 2) -> np.ndarray:
    """[H, W] bool: every pixel of the (2 radius + 1)^2 window is valid and the inverse depth
    w = 1/z is linear over it: the rms residual of a least-squares plane w ~ a + b x + c y over
    the window is <= tol * w at the centre.

    The inverse depth of a plane is linear in the pixel coordinates, so this keeps slanted
    surfaces however steeply their depth changes (a floor at a grazing angle), and drops pixels
    within ``radius`` of a hard depth jump. Limit: a rendered occlusion edge blended by large
    splats over several pixels is a ramp nearly linear in 1/z, which depth alone cannot tell
    from a steep slanted plane, so its mixed pixels are kept (the "spread" test drops them; a
    per-pixel depth variance from the rasterizer would separate the two). Border pixels are
    dropped. The fit uses box sums (cv2), ~1 ms at 160x120."""
    import cv2

    d = np.asarray(depth, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(d) & (d > 0)
    w = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    k = 2 * int(radius) + 1
    n = float(k * k)
    off = np.arange(k, dtype=np.float64) - radius
    ones = np.ones(k)
    sxx = float(k * (off ** 2).sum())            # sum of x^2 over the window (= sum of y^2)

    def corr(img, kx, ky):
        return cv2.sepFilter2D(img, cv2.CV_64F, kx, ky, borderType=cv2.BORDER_CONSTANT)

    cnt = corr(ok.astype(np.float64), ones, ones)
    s0 = corr(w, ones, ones)
    sx = corr(w, off, ones)
    sy = corr(w, ones, off)
    s2 = corr(w * w, ones, ones)
    resid = np.maximum(s2 - s0 * s0 / n - sx * sx / sxx - sy * sy / sxx, 0.0)
    rms = np.sqrt(resid / n)
    out = ok & (cnt > n - 0.5) & (rms <= tol * w)
    out[:radius], out[-radius:], out[:, :radius], out[:, -radius:] = False, False, False, False
    return out


def radius2_map(intr: CameraIntrinsics, width: int | None = None, height: int | None = None) -> np.ndarray:
    """[H, W] float32 squared radius from the principal point, 1 at the farthest image corner
    (the vignetting model's r^2); ``width``/``height`` other than the intrinsics' rescale them."""
    w, h = width or intr.width, height or intr.height
    sx, sy = w / intr.width, h / intr.height
    cx, cy = intr.cx * sx, intr.cy * sy
    rmax2 = max((px - cx) ** 2 + (py - cy) ** 2 for px in (0, w - 1) for py in (0, h - 1))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return (((xx - cx) ** 2 + (yy - cy) ** 2) / rmax2).astype(np.float32)


class VignetteEstimator:
    """Online radial vignetting ``log V(r) = a r^2 + b r^4`` from pairs of raw frames (ours).

    For the surface points of a frame's template (rendered depth at the prior, back-projected to
    the world), the raw intensities in this frame and in the frame ``lag`` earlier (both at their
    tracked poses) satisfy ``log I_k - log I_j = log(g_k / g_j) + f(r_k) - f(r_j)``: linear in
    (a, b) with a per-pair offset (the exposure change), which is eliminated by centring each
    pair's regressors and targets (its Schur complement). Robust (median / MAD, Huber, 4-sigma
    cut) and weighted against image gradients (where a small pose error changes the sampled
    intensity). Each pair's information is capped at ``n_eff`` independent points (neighbouring
    residuals share pose and depth errors); the normal equations accumulate over the whole run
    with a zero-mean prior. Nothing here reads the map's colours.
    """

    def __init__(self, intr: CameraIntrinsics, lag: int = 4, prior_sigma: float = 0.1, n_eff: float = 200.0,
                 grad_scale: float = 0.03, stride: int = 2):
        self.intr = intr
        self.lag = max(int(lag), 1)
        self.H = np.eye(2) / max(prior_sigma, 1e-6) ** 2
        self.g = np.zeros(2)
        self.params = np.zeros(2)
        self.n_eff = n_eff
        self.grad_scale = grad_scale
        self.stride = max(int(stride), 1)
        self.pairs = 0
        self._hist: deque = deque(maxlen=self.lag)
        self._r2 = radius2_map(intr)

    def log_v(self, r2: np.ndarray, params=None) -> np.ndarray:
        a, b = self.params if params is None else params
        return (a * r2 + b * r2 * r2).astype(np.float32)

    def correction(self, width: int | None = None, height: int | None = None, params=None) -> np.ndarray:
        """[H, W] float32 factor 1 / V(r) that devignettes an image of that size."""
        r2 = self._r2 if width in (None, self.intr.width) and height in (None, self.intr.height) \
            else radius2_map(self.intr, width, height)
        return np.exp(-self.log_v(r2, params)).astype(np.float32)

    def _sample(self, img, gm, P_w, T_cw):
        """Project world points P_w [N, 3] with T_cw; bilinear samples of img and gm, r^2, valid."""
        u, v, _, ok = project_points(P_w, T_cw, self.intr)
        h, w = img.shape
        ok &= (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
        u, v = np.where(ok, u, 1.0), np.where(ok, v, 1.0)
        cx, cy = self.intr.cx, self.intr.cy
        rmax2 = max((px - cx) ** 2 + (py - cy) ** 2 for px in (0, w - 1) for py in (0, h - 1))
        r2 = ((u - cx) ** 2 + (v - cy) ** 2) / rmax2
        return _bilinear(img, u, v), _bilinear(gm, u, v), r2, ok

    @staticmethod
    def _rel_grad(gray):
        import cv2

        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
        return (np.sqrt(gx * gx + gy * gy) / np.maximum(gray, 0.02)).astype(np.float32)

    def observe(self, gray_raw: np.ndarray, T_cw: np.ndarray, P_w: np.ndarray | None,
                depth: np.ndarray | None = None, T_cw_depth: np.ndarray | None = None) -> bool:
        """Add the pair (this frame, the frame ``lag`` earlier); P_w [N, 3] world points of this
        frame's template. ``depth`` [H, W] (rendered at ``T_cw_depth``, default ``T_cw``) lets
        later frames drop points this one does not see (occlusion test, 3 %). Returns whether a
        pair was added. Then remember this frame."""
        gray_raw = np.asarray(gray_raw, np.float32)
        if gray_raw.shape != (self.intr.height, self.intr.width):
            return False
        gm = self._rel_grad(gray_raw)
        added = False
        if P_w is not None and len(P_w) >= 200 and len(self._hist) == self.lag:
            added = self._add_pair(gray_raw, gm, T_cw, *self._hist[0], P_w)
        T_cw = np.asarray(T_cw, np.float64).copy()
        self._hist.append((gray_raw, gm, T_cw, None if depth is None else np.asarray(depth, np.float32),
                           T_cw if T_cw_depth is None else np.asarray(T_cw_depth, np.float64).copy()))
        return added

    def rescale(self, s: float) -> None:
        """The world was scaled by ``s`` about its origin: scale the remembered frames' poses and
        depths with it (``SlamAgent._apply_scale_correction``)."""
        out = deque(maxlen=self.lag)
        for gray_raw, gm, T_cw, depth, T_cw_depth in self._hist:
            T_cw, T_cw_depth = T_cw.copy(), T_cw_depth.copy()
            T_cw[:3, 3] *= s
            T_cw_depth[:3, 3] *= s
            out.append((gray_raw, gm, T_cw, None if depth is None else depth * np.float32(s), T_cw_depth))
        self._hist = out

    def _visible(self, P_w, depth, T_cw):
        """Points whose depth in the view ``T_cw`` agrees with the rendered ``depth`` there (3 %)."""
        intr = self.intr
        Xc = P_w @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = Xc[:, 2]
        zs = np.where(z > 1e-3, z, 1.0)
        u = np.rint(intr.fx * Xc[:, 0] / zs + intr.cx).astype(np.int64)
        v = np.rint(intr.fy * Xc[:, 1] / zs + intr.cy).astype(np.int64)
        h, w = depth.shape
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = depth[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]
        return inside & (d > 1e-3) & (np.abs(z / np.maximum(d, 1e-3) - 1.0) < 0.03)

    def _add_pair(self, img_k, gm_k, T_k, img_j, gm_j, T_j, dep_j, T_dep_j, P_w) -> bool:
        Ik, Gk, r2k, okk = self._sample(img_k, gm_k, P_w, T_k)
        Ij, Gj, r2j, okj = self._sample(img_j, gm_j, P_w, T_j)
        ok = okk & okj & (Ik > 0.03) & (Ik < 0.97) & (Ij > 0.03) & (Ij < 0.97)
        if dep_j is not None:
            ok &= self._visible(P_w, dep_j, T_dep_j)
        if ok.sum() < 200:
            return False
        d = np.log(Ik[ok]) - np.log(Ij[ok])
        X = np.stack([r2k[ok] - r2j[ok], r2k[ok] ** 2 - r2j[ok] ** 2], -1)
        wg = 1.0 / (1.0 + (Gk[ok] ** 2 + Gj[ok] ** 2) / self.grad_scale ** 2)
        # robust scale of the residual against the current estimate (offset removed by the median)
        e = d - X @ self.params
        e = e - np.median(e)
        sig = max(1.4826 * float(np.median(np.abs(e))), 1e-3)
        k = 1.5 * sig
        ae = np.abs(e)
        w = wg * np.where(ae <= k, 1.0, k / np.maximum(ae, 1e-12)) * (ae < 4.0 * sig)
        ws = float(w.sum())
        if ws <= 1e-6:
            return False
        Xc = X - (w @ X) / ws
        dc = d - float(w @ d) / ws
        Hp = (Xc * w[:, None]).T @ Xc
        gp = (Xc * w[:, None]).T @ dc
        # information of this pair: weighted LSQ / sigma^2, scaled to n_eff independent points
        scale = min(1.0, self.n_eff / float(ok.sum())) / sig ** 2
        self.H += scale * Hp
        self.g += scale * gp
        self.params = np.linalg.solve(self.H, self.g)
        self.pairs += 1
        return True


class Tracker:
    """Pose tracking (see module docstring). ``intrinsics`` are those of the full-size images."""

    def __init__(self, config: TrackingConfig, intrinsics: CameraIntrinsics, backend: str = "auto"):
        self.cfg = config
        self.intr = intrinsics
        self.backend = backend
        self.vignette = (VignetteEstimator(intrinsics, config.vignetting_lag_frames, config.vignetting_prior_sigma)
                         if config.vignetting_compensation else None)
        self._vig_obs = None  # (raw gray, world points of the last template) for the estimator

    def photometric_correction(self, rgb: np.ndarray, gain: float = 1.0, params=None) -> np.ndarray:
        """``rgb`` [H, W, 3] (uint8 or float 0..1) with the exposure ``gain`` and the vignetting
        estimate (or ``params`` (a, b)) removed: the keyframe as the map should hold it."""
        x = np.asarray(rgb)
        f = np.float32(gain)
        if self.vignette is not None:
            f = self.vignette.correction(x.shape[1], x.shape[0], params)[..., None] * f
        if np.all(f == 1.0):
            return x
        if x.dtype == np.uint8:
            return np.clip(x.astype(np.float32) * f + 0.5, 0, 255).astype(np.uint8)
        return np.clip(x * f, 0.0, 1.0).astype(x.dtype)

    def _level_intrinsics(self, factor: int) -> CameraIntrinsics:
        return self.intr if factor == 1 else self.intr.scaled(1.0 / factor)

    # ------------------------------------------------------------------ public

    def track(self, gmap, rgb: np.ndarray, T_init: np.ndarray, depth_est: np.ndarray | None = None,
              method: str | None = None, use_prior: bool = False, depth_bias: float = 1.0,
              keyframe: KeyframeTemplate | None = None, motion_prior: bool = False) -> TrackResult:
        """Optimise T_world_cam of image ``rgb`` [H, W, 3] from ``T_init`` against the fixed map.

        depth_est [H, W] metres (0 = unknown) enables the Pearson term (adam only).
        use_prior: ``T_init`` is an IMU prediction; GN adds the prior pose term
        (``gn_prior_sigma_*``) to its normal equations.
        motion_prior: ``T_init`` is a motion-model prediction (constant velocity, or an IMU
        without a gyroscope); GN adds the pose term with ``gn_motion_prior_sigma_*`` (off at 0).
        depth_bias: the rendered expected depth's bias median(D_render / D_true) measured by the
        mapper; GN divides the template depth by it (``gn_correct_depth_bias``).
        keyframe: the last keyframe's template; GN aligns the frame to it instead of to the map
        rendered at ``T_init`` when ``gn_template="keyframe"``.
        """
        method = method or self.cfg.method
        if len(gmap) == 0:
            return TrackResult(np.asarray(T_init, dtype=np.float64).copy(), float("nan"), 0, 0, False)
        if method == "adam":
            res = self._track_adam(gmap, rgb, T_init, depth_est)
        elif method == "gauss_newton":
            b = float(depth_bias) if self.cfg.gn_correct_depth_bias and np.isfinite(depth_bias) else 1.0
            kt = keyframe if self.cfg.gn_template == "keyframe" else None
            prior_w = (self._prior_weights() if use_prior else
                       self._prior_weights(inertial=False) if motion_prior else None)
            res = self._track_gn(gmap, rgb, T_init, prior_w,
                                 depth_scale=1.0 / float(np.clip(b, 0.8, 1.2)), keyframe=kt)
        else:
            raise ValueError(f"tracking.method: unknown {method!r} (expected 'gauss_newton' or 'adam')")
        dev = np.linalg.norm(res.T_world_cam[:3, 3] - np.asarray(T_init)[:3, 3])
        rdev = float(np.arccos(np.clip((np.trace(np.asarray(T_init)[:3, :3].T @ res.T_world_cam[:3, :3]) - 1.0)
                                       / 2.0, -1.0, 1.0))) if np.all(np.isfinite(res.T_world_cam)) else np.inf
        if (not np.all(np.isfinite(res.T_world_cam)) or dev > self.cfg.max_prior_deviation_m
                or rdev > self.cfg.max_prior_deviation_rad):
            res = TrackResult(np.asarray(T_init, dtype=np.float64).copy(), res.loss, res.iterations,
                              res.renders, False, res.exposure_gain, res.coverage, res.vignetting)
        if self.vignette is not None and self._vig_obs is not None:
            gray_raw, P_w, dep, T_cw_dep = self._vig_obs
            self.vignette.observe(gray_raw, se3_inverse(res.T_world_cam), P_w, dep, T_cw_dep)
        self._vig_obs = None
        return res

    # ------------------------------------------------------------------ adam (paper)

    def _track_adam(self, gmap, rgb, T_init, depth_est) -> TrackResult:
        from cgsim.splat.losses import pearson_depth_loss

        cfg = self.cfg
        ds = cfg.downscale
        intr = self._level_intrinsics(ds)
        obs = np.asarray(rgb, dtype=np.float32) / (255.0 if np.asarray(rgb).dtype == np.uint8 else 1.0)
        obs = torch.from_numpy(resize_image(obs, intr.width, intr.height))
        d_est = None
        if depth_est is not None and cfg.lambda_depth > 0:
            import cv2

            d = cv2.resize(np.asarray(depth_est, np.float32), (intr.width, intr.height),
                           interpolation=cv2.INTER_NEAREST)
            d_est = torch.from_numpy(d)
        gmap = gmap.detach()
        rho = torch.zeros(3, dtype=torch.float32, requires_grad=True)
        phi = torch.zeros(3, dtype=torch.float32, requires_grad=True)
        opt = torch.optim.Adam([{"params": [rho], "lr": cfg.lr_translation},
                                {"params": [phi], "lr": cfg.lr_rotation}])
        history: list[float] = []
        best = (float("inf"), torch.zeros(6))
        it = 0
        for it in range(1, cfg.iterations + 1):
            opt.zero_grad(set_to_none=True)
            delta = torch.cat([rho, phi])
            out = _render(gmap, T_init, intr, self.backend, pose_delta=delta, pose_only=True)
            mask = opacity_mask(out.opacity.detach(), cfg.opacity_threshold, cfg.min_mask_fraction)
            m3 = mask[..., None].expand_as(obs)
            loss = (out.color - obs).abs()[m3].mean() if bool(mask.any()) else out.color.sum() * 0.0
            if d_est is not None:
                dm = mask & (d_est > 0)
                loss = loss + cfg.lambda_depth * pearson_depth_loss(d_est, out.depth, dm)
            lv = float(loss.detach())
            if lv < best[0]:
                best = (lv, delta.detach().clone())
            loss.backward()
            with torch.no_grad():
                for prm in (rho, phi):
                    if prm.grad is not None:
                        prm.grad.nan_to_num_(0.0)
            opt.step()
            history.append(lv)
            # stop when the best loss has not improved by early_stop_rel for `patience` steps
            p = cfg.early_stop_patience
            if len(history) > p:
                before = min(history[:-p])
                if before > 0 and (before - min(history[-p:])) / before < cfg.early_stop_rel:
                    break
        T_cw = se3_exp(best[1].double().numpy()) @ se3_inverse(T_init)
        return TrackResult(se3_inverse(T_cw), best[0], it, it, True)

    # ------------------------------------------------------------------ gauss-newton (ours)

    def _template(self, gmap, T_cw: np.ndarray, intr: CameraIntrinsics):
        """Render the model at ``T_cw`` once -> (gray [h, w] f32, depth, valid mask)."""
        cfg = self.cfg
        from cgsim.splat.rasterize import planar_depth_available

        planar = cfg.gn_planar_depth and planar_depth_available(self.backend, gmap.means.device)
        kw = {"depth_mode": "planar"} if planar else {}
        with torch.no_grad():
            out = _render(gmap, se3_inverse(T_cw), intr, self.backend, **kw)
        op = out.opacity.numpy()
        dep = out.depth.numpy()
        if cfg.low_alpha_depth and not planar:     # planar depth removes the same bias; they do not stack
            from .mapper import low_alpha_depth

            dep = low_alpha_depth(gmap, se3_inverse(T_cw), intr, self.backend, dep)
        return to_gray(out.color.numpy()), dep, self._template_mask(dep, op)

    def keyframe_template(self, T_world_kf: np.ndarray, rgb: np.ndarray, depth: np.ndarray,
                          opacity: np.ndarray) -> "KeyframeTemplate":
        """A keyframe's own image as the Gauss-Newton template (``gn_template="keyframe"``):
        ``rgb`` as inserted into the map (photometrically corrected), ``depth``/``opacity`` the map
        rendered at the keyframe's pose ``T_world_kf``; pixels the map does not cover opaquely
        and occlusion edges are dropped as in the rendered template."""
        dep = np.asarray(depth, dtype=np.float32)
        op = np.asarray(opacity)
        gray = to_gray(rgb)
        intr0 = self._level_intrinsics(self.cfg.downscale)
        if gray.shape != (intr0.height, intr0.width):   # tracking.downscale > 1
            import cv2

            size = (intr0.width, intr0.height)
            gray = resize_image(gray, intr0.width, intr0.height)
            dep = cv2.resize(dep, size, interpolation=cv2.INTER_NEAREST)
            op = cv2.resize(op.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
        return KeyframeTemplate(np.asarray(T_world_kf, dtype=np.float64).copy(), gray, dep,
                                self._template_mask(dep, op))

    def _template_mask(self, dep: np.ndarray, op: np.ndarray) -> np.ndarray:
        """Template pixels to warp: opaque in the map, a valid depth, not on an occlusion edge."""
        cfg = self.cfg
        m = opacity_mask(op, cfg.opacity_threshold, cfg.min_mask_fraction) & (dep > 1e-3) & np.isfinite(dep)
        if cfg.gn_depth_edge > 0:
            # expected depth mixes surfaces at occlusion boundaries: such a pixel back-projects to
            # empty space and, warped from a template rendered at the wrong pose, biases the pose
            import cv2

            if cfg.gn_edge_test == "planar":
                m &= planar_neighbourhood(dep, m, cfg.gn_depth_edge)
            elif cfg.gn_edge_test != "spread":
                raise ValueError(f"tracking.gn_edge_test must be 'spread' or 'planar', got {cfg.gn_edge_test!r}")
            else:
                k = np.ones((3, 3), np.uint8)
                d = np.where(m, dep, 0).astype(np.float32)
                dmax = cv2.dilate(d, k)
                dmin = cv2.erode(np.where(m, dep, np.inf).astype(np.float32), k)
                with np.errstate(over="ignore", invalid="ignore"):
                    m &= dmax <= (1.0 + cfg.gn_depth_edge) * dmin
        return m

    @staticmethod
    def _pool_template(gray, dep, m, coplanar: float = 0.0):
        """2x2 pyramid step of a rendered template: area-averaged intensity and depth; a coarse
        pixel is valid only if its 4 children are and they lie on one surface: depth spread
        < 10 %, or with ``coplanar`` > 0 (``gn_edge_test="planar"``) inverse depths on one
        plane, |w00 + w11 - w01 - w10| <= coplanar x mean w."""
        h, w = gray.shape[0] // 2 * 2, gray.shape[1] // 2 * 2

        def blocks(a):
            return a[:h, :w].reshape(h // 2, 2, w // 2, 2).transpose(0, 2, 1, 3).reshape(h // 2, w // 2, 4)

        gb, db, mb = blocks(gray), blocks(dep), blocks(m)
        ok = mb.all(-1)
        if coplanar > 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                iw = 1.0 / np.maximum(db, 1e-6)
            ok &= np.abs(iw[..., 0] + iw[..., 3] - iw[..., 1] - iw[..., 2]) <= coplanar * iw.mean(-1)
            # the area-averaged depth of a slanted block is not its centre's: average 1/z (exact
            # at the block centre on a plane) instead
            return gb.mean(-1).astype(np.float32), (1.0 / iw.mean(-1)).astype(np.float32), ok
        dmin, dmax = db.min(-1), db.max(-1)
        ok &= dmax < 1.1 * np.maximum(dmin, 1e-6)
        return gb.mean(-1).astype(np.float32), db.mean(-1).astype(np.float32), ok

    def _coplanar_tol(self) -> float:
        c = self.cfg
        return float(c.gn_depth_edge) if c.gn_edge_test == "planar" and c.gn_depth_edge > 0 else 0.0

    def _prior_weights(self, inertial: bool = True) -> np.ndarray | None:
        """diag(W) of the prior pose term [6] (rho, phi) in 1/m^2, 1/rad^2; None when disabled.
        ``inertial``: the IMU's sigmas (``gn_prior_sigma_*``), else the motion model's
        (``gn_motion_prior_sigma_*``)."""
        c = self.cfg
        st, sr = ((c.gn_prior_sigma_translation_m, c.gn_prior_sigma_rotation_rad) if inertial else
                  (c.gn_motion_prior_sigma_translation_m, c.gn_motion_prior_sigma_rotation_rad))
        if st <= 0 or sr <= 0:
            return None
        return np.array([1 / st ** 2] * 3 + [1 / sr ** 2] * 3, dtype=np.float64)

    def _track_gn(self, gmap, rgb, T_init, prior_w: np.ndarray | None = None,
                  depth_scale: float = 1.0, keyframe: KeyframeTemplate | None = None) -> TrackResult:
        """Render-once direct alignment (module docstring): one render at the prior per pass.

        prior_w [6]: diag of the prior pose term's information (``_prior_weights``), or None.
        keyframe: align to this keyframe template (one pass, no render) instead; the map is
        rendered at the prior only when the keyframe covers too little of it.
        """
        import cv2

        from cgsim.geometry import se3_log

        from .fastops import gn_photometric_system

        cfg = self.cfg
        gray_full = to_gray(rgb)
        gray_raw = gray_full
        vig = (0.0, 0.0)
        if self.vignette is not None:
            vig = tuple(float(x) for x in self.vignette.params)
            if vig != (0.0, 0.0) and gray_full.shape == (self.intr.height, self.intr.width):
                gray_full = (gray_full * self.vignette.correction()).astype(np.float32)
        T_cw = se3_inverse(np.asarray(T_init, dtype=np.float64))
        T_wc_prior = np.asarray(T_init, dtype=np.float64)  # inverse of the prior T_cw
        gmap = gmap.detach()
        renders = 0
        iters = 0
        loss = float("nan")
        converged = False
        n_levels = max(cfg.gn_levels, 1)
        intr0 = self._level_intrinsics(cfg.downscale)
        obs_pyr = {}
        gain = 1.0
        kf_warp = None  # the keyframe's pixels warped into the frame at the prior
        if keyframe is not None and (keyframe.gray.shape == (intr0.height, intr0.width)
                                     and keyframe.mask.mean() >= cfg.min_keyframe_template_fraction):
            kf_warp = self._warp_template(keyframe.depth, keyframe.mask, T_cw @ keyframe.T_world_kf, intr0)
        if kf_warp is None or _overlap(kf_warp) < cfg.min_keyframe_template_overlap:
            keyframe = None
        n_ok_fine = None
        for pass_ in range(1 if keyframe is not None else max(cfg.gn_renders, 1)):
            if keyframe is not None:
                tmpl = (keyframe.gray, keyframe.depth, keyframe.mask)
                T_cw_t = se3_inverse(keyframe.T_world_kf)
            else:
                tmpl = self._template(gmap, T_cw, intr0)
                T_cw_t = T_cw.copy()
                renders += 1
            if depth_scale != 1.0 and keyframe is None:   # the bias is the expected render's
                tmpl = (tmpl[0], tmpl[1] * np.float32(depth_scale), tmpl[2])
            if pass_ == 0:
                coverage = float(np.mean(tmpl[2]))
                if self.vignette is not None:
                    self._vig_obs = (gray_raw, self._world_points(tmpl, T_cw_t, intr0),
                                     tmpl[1] if tmpl[1].shape == gray_raw.shape else None, T_cw_t.copy())
            if pass_ == 0 and cfg.exposure_compensation:
                if keyframe is not None:
                    # the keyframe was seen from elsewhere: compare the same surface points
                    gain = self._exposure_gain_warped(gray_full, tmpl, None, intr0, warp=kf_warp)
                else:
                    gain = self._exposure_gain(gray_full, tmpl[0], tmpl[2])
                if gain != 1.0:
                    gray_full = (gray_full * np.float32(gain)).astype(np.float32)
            pyr = [tmpl]
            for _ in range(1, n_levels):
                pyr.append(self._pool_template(*pyr[-1], coplanar=self._coplanar_tol()))
            # a re-render pass refines on the finest level only
            levels = list(reversed(range(n_levels))) if pass_ == 0 else [0]
            for level in levels:
                factor = cfg.downscale * (2 ** level)
                intr = self._level_intrinsics(factor)
                t_gray, t_dep, t_m = pyr[level]
                if t_gray.shape != (intr.height, intr.width):
                    intr = self.intr.scaled(t_gray.shape[1] / self.intr.width)
                if intr.width < cfg.gn_min_width or intr.height < 8 or t_m.sum() < 12:
                    continue
                if level not in obs_pyr:
                    obs = resize_image(gray_full, intr.width, intr.height)
                    gx = cv2.Sobel(obs, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
                    gy = cv2.Sobel(obs, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
                    obs_pyr[level] = (obs, gx, gy)
                obs, gx, gy = obs_pyr[level]
                fx, fy, cx, cy = intr.fx, intr.fy, intr.cx, intr.cy
                vv, uu = np.nonzero(t_m)
                z = t_dep[vv, uu].astype(np.float64)
                X_t = np.stack([(uu - cx) / fx * z, (vv - cy) / fy * z, z], -1)
                I_t = t_gray[vv, uu].astype(np.float64)
                n_it = cfg.gn_iterations if pass_ == 0 else cfg.gn_refine_iterations
                lam = cfg.gn_damping
                prev = None  # (cost, T_cw) of the last accepted linearisation point
                Wp = None  # prior information in photometric units, fixed per level
                for _k in range(n_it + 3):
                    T_rel = T_cw @ se3_inverse(T_cw_t)
                    e_p = se3_log(T_cw @ T_wc_prior) if prior_w is not None else None
                    # one fused pass (agents/fastops.py): warp, sample, Huber, normal equations
                    Hm, g, n_ok, hsum, absr_sum, wr2, wsum, hub_all = gn_photometric_system(
                        X_t, I_t, T_rel, intr, obs, gx, gy, cfg.gn_huber_delta, point_cost=True)
                    if n_ok < 12:
                        if prev is not None:
                            T_cw = prev[1]
                        break
                    if level == 0:
                        n_ok_fine = n_ok
                    ok = np.isfinite(hub_all)
                    hd = cfg.gn_huber_delta
                    if prior_w is not None and Wp is None:
                        # photometric noise variance: Huber-weighted mean squared residual
                        sig2 = float(np.clip(wr2 / max(wsum, 1e-9), 1e-4, hd * hd))
                        Wp = np.diag(prior_w * sig2 * cfg.gn_prior_pixel_correlation)
                    if cfg.gn_common_cost:
                        # compare costs on the points inside the image at both poses: counting the
                        # points that leave the image as outliers penalises forward motion (the
                        # floor leaves through the bottom edge) and biased tracked steps short
                        cvec = hub_all
                        if prev is not None:
                            both = np.isfinite(prev[4]) & ok
                            nb = max(int(both.sum()), 1)
                            cost = float(cvec[both].sum()) / nb
                            pcost = float(prev[4][both].sum()) / nb
                        else:
                            cost = pcost = hsum / max(n_ok, 1)
                        if Wp is not None:
                            cost += 0.5 * float(e_p @ Wp @ e_p) / len(ok)
                            if prev is not None:
                                pcost += prev[5]
                    else:
                        cvec = None
                        cost = hsum  # the kernel already adds 0.5 hd^2 per point that left the image
                        if Wp is not None:
                            cost += 0.5 * float(e_p @ Wp @ e_p)
                        cost /= len(ok)
                        pcost = prev[0] if prev is not None else cost
                    if prev is not None and cost > pcost:
                        # Levenberg-Marquardt: reject the step, damp more, retry from the last point
                        T_cw = prev[1]
                        lam *= 10.0
                        if lam > 1e3:
                            break
                        xi = -np.linalg.solve(prev[2] + lam * np.diag(np.diag(prev[2]) + 1e-9), prev[3])
                        T_cw = se3_exp(xi) @ T_cw
                        continue
                    loss = absr_sum / n_ok
                    if Wp is not None:
                        # prior pose term: d e / d xi = I (left perturbation, small e)
                        Hm = Hm + Wp
                        g = g + Wp @ e_p
                    pterm = 0.5 * float(e_p @ Wp @ e_p) / len(ok) if Wp is not None else 0.0
                    prev = (cost, T_cw.copy(), Hm, g, cvec, pterm)
                    lam = max(lam / 3.0, cfg.gn_damping)
                    if _k >= n_it:
                        break
                    try:
                        xi = -np.linalg.solve(Hm + lam * np.diag(np.diag(Hm) + 1e-9), g)
                    except np.linalg.LinAlgError:
                        break
                    if not np.all(np.isfinite(xi)):
                        break
                    T_cw = se3_exp(xi) @ T_cw
                    iters += 1
                    if np.linalg.norm(xi) < cfg.gn_min_update:
                        converged = True
                        break
        if keyframe is not None and n_ok_fine is not None:
            # the view's map coverage (keyframe decision): keyframe pixels that land in this image
            coverage = min(float(n_ok_fine) / gray_full.size, coverage)
        return TrackResult(se3_inverse(T_cw), loss, iters, renders, converged, gain, coverage, vig)

    @staticmethod
    def _warp_template(depth: np.ndarray, mask: np.ndarray, T_rel: np.ndarray, intr: CameraIntrinsics):
        """A template's ``mask`` pixels back-projected with ``depth`` and moved by ``T_rel``
        (template camera -> frame camera) -> (vu [N, 2] template pixels, u, v in the frame,
        inside: in front of the camera and within the image)."""
        X, vu = backproject_depth(depth, intr, mask)
        u, v, _, ok = project_points(X, T_rel, intr)
        inside = ok & (u >= 0) & (u <= intr.width - 1) & (v >= 0) & (v <= intr.height - 1)
        return vu, u, v, inside

    def _keyframe_overlap(self, kt: KeyframeTemplate, T_cw: np.ndarray, intr: CameraIntrinsics) -> float:
        """Fraction of the keyframe template's pixels that land inside the image at ``T_cw``
        (in front of the camera): how much of the keyframe a frame at the prior still sees."""
        return _overlap(self._warp_template(kt.depth, kt.mask, T_cw @ kt.T_world_kf, intr))

    def _world_points(self, tmpl, T_cw, intr: CameraIntrinsics):
        """World points [N, 3] of every ``stride``-th template pixel (vignetting estimator), or None
        when the template is not at the images' resolution."""
        gray, dep, m = tmpl
        if gray.shape != (self.intr.height, self.intr.width) or self.vignette is None:
            return None
        st = self.vignette.stride
        mm = np.zeros_like(m)
        mm[::st, ::st] = m[::st, ::st]
        vv, uu = np.nonzero(mm)
        z = dep[vv, uu].astype(np.float64)
        Xc = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], -1)
        T_wc = se3_inverse(T_cw)
        return Xc @ T_wc[:3, :3].T + T_wc[:3, 3]

    def _exposure_gain(self, gray_full: np.ndarray, t_gray: np.ndarray, t_m: np.ndarray) -> float:
        """Global gain g with g * frame ~ model over the template's opaque pixels: the ratio of
        their mean intensities. A mean over a region barely changes under the small pose error
        of the prior (unlike per-pixel ratios), so this needs no alignment first."""
        if t_m.sum() < 0.05 * t_m.size:
            return 1.0
        obs = gray_full if gray_full.shape == t_gray.shape else resize_image(gray_full, t_gray.shape[1],
                                                                             t_gray.shape[0])
        return self._gain_from_means(float(obs[t_m].mean()), float(t_gray[t_m].mean()))

    def _exposure_gain_warped(self, gray_full: np.ndarray, tmpl, T_rel: np.ndarray | None,
                              intr: CameraIntrinsics, warp=None) -> float:
        """:meth:`_exposure_gain` for a keyframe template seen from another pose: its pixels are
        warped into the frame with ``T_rel`` (template camera -> frame camera, at the prior; or
        ``warp``, :meth:`_warp_template`'s result for it) and the frame is sampled there, so both
        means are over the same surface points."""
        t_gray, dep, m = tmpl
        if m.sum() < 0.05 * m.size or gray_full.shape != t_gray.shape:
            return 1.0
        vu, u, v, ok = warp if warp is not None else self._warp_template(dep, m, T_rel, intr)
        if ok.sum() < 0.05 * m.size:
            return 1.0
        return self._gain_from_means(float(_bilinear(gray_full, u[ok], v[ok]).mean()),
                                     float(t_gray[vu[ok, 0], vu[ok, 1]].mean()))

    def _gain_from_means(self, mo: float, mt: float) -> float:
        """Gain g with g * frame ~ model from the two means, clamped and with the dead band."""
        if not (mo > 1e-3 and np.isfinite(mt) and mt > 1e-3):
            return 1.0
        g = float(np.clip(mt / mo, self.cfg.exposure_gain_min, self.cfg.exposure_gain_max))
        return 1.0 if abs(g - 1.0) <= self.cfg.exposure_deadband else g
