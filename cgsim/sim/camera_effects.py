"""Camera realism: what a real image sensor does to the ideal render.

:class:`CameraPipeline` turns the ideal render of a frame into what a phone camera
delivers, knob by knob (:class:`cgsim.sim.realism.CameraEffects`; docs/realism.md):

1. **Exposure** in linear light. Motion blur and rolling shutter are rendered, not faked:
   the pipeline asks a ``render_at(t)`` callback for images at times spread over the
   exposure window (and the readout), and row r of the output is the time-weighted mean of
   those renders over *its own* exposure interval
   ``[t + tau_r - E/2, t + tau_r + E/2]``, ``tau_r = (r / (H - 1) - 0.5) * readout``. So
   the image centre row at the frame time t is the reference: **ground truth (pose,
   depth) of a frame is the pose at t, the middle of the centre row's exposure.** The
   number of time samples adapts to the true motion (:meth:`CameraPipeline.exposure_plan`,
   :class:`PoseDepthSource.motion_px`): consecutive samples at most ``max_step_px`` apart
   in the image, one for a still camera, at most the knobs' count. Each sample is one
   render (method "render") or a reprojection of the frame's render through its
   ground-truth depth (method "warp", cheaper but measurably less faithful:
   docs/realism.md "Cost").
2. **Illumination and auto-exposure**: a shared, seeded illumination level
   (piecewise-constant, 2**N(0, stops) after each Poisson step) times a per-agent gain
   from a first-order loop on the previous frame's mean brightness.
3. **Vignetting**: V(r) = (1 + a r^2)^-2, r = 1 at the corners.
4. **Sensor noise**: Poisson shot noise on the collected electrons plus Gaussian read
   noise, clipped at the full well; the gain amplifies both (a dark scene is noisy).
5. Gamma (sRGB-like power 2.2) and 8-bit rounding, then **JPEG** (OpenCV).
6. **Frame drops / duplicates** and **time stamps** (offset + ppm drift) are decided per
   frame index by :meth:`CameraPipeline.status` and :meth:`CameraPipeline.stamp`.

Randomness: every draw comes from ``np.random.default_rng([seed, agent, k, tag])`` for
frame k, so results do not depend on the order frames are asked for. The one piece of
state, the auto-exposure loop, is computed forward from frame 0 (re-rendering the meter
image of frames not seen yet), so random access gives the same images as streaming.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from ..types import CameraIntrinsics
from .realism import CameraEffects

GAMMA = 2.2
_TAG_NOISE, _TAG_STATUS, _TAG_LIGHT = 0xC0153, 0xD209, 0x11647
_LIGHT_BLOCK_S = 10.0
_MAX_RENDERS = 32
_STILL_PX = 0.01  # image motion (px) over the window below which one sample is exact

_TO_LINEAR = ((np.arange(256) / 255.0) ** GAMMA).astype(np.float32)


def to_linear(rgb: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] (gamma-encoded) -> float32 linear light in [0, 1]."""
    return _TO_LINEAR[rgb]


def to_srgb(lin: np.ndarray) -> np.ndarray:
    """float linear light (clipped to [0, 1]) -> uint8 gamma-encoded."""
    return np.round(np.clip(lin, 0.0, 1.0) ** (1.0 / GAMMA) * 255.0).astype(np.uint8)


def vignetting_map(width: int, height: int, strength: float, cx: float | None = None,
                   cy: float | None = None) -> np.ndarray:
    """float32 [H, W] gain, 1 at the principal point and 1 - strength at the farthest corner."""
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    rmax = max(math.hypot(px - cx, py - cy) for px in (0, width - 1) for py in (0, height - 1))
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / rmax ** 2
    a = (1.0 - strength) ** -0.5 - 1.0
    return (1.0 / (1.0 + a * r2) ** 2).astype(np.float32)


_POISSON_EXACT_BELOW_E = 20.0


def add_sensor_noise(lin: np.ndarray, gain: float, full_well_e: float, read_noise_e: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Poisson-Gaussian noise on a linear image [H, W, 3] that already includes ``gain``:
    electrons = lin / gain * full_well (clipped to the well), shot + read noise, back.

    Pixels with fewer than 20 expected electrons draw an exact Poisson count; brighter ones
    draw shot + read noise as one Gaussian of the same mean and variance (e + read^2):
    the Poisson skewness there is below 0.23, and the Gaussian draw is several times cheaper than
    numpy's Poisson sampler.
    """
    e = np.clip(lin / np.float32(gain), 0.0, 1.0).astype(np.float32) * np.float32(full_well_e)
    z = rng.standard_normal(e.shape, dtype=np.float32)
    noisy = e + np.sqrt(e + np.float32(read_noise_e) ** 2) * z
    dim = e < _POISSON_EXACT_BELOW_E
    if dim.any():
        noisy[dim] = rng.poisson(e[dim]).astype(np.float32) + np.float32(read_noise_e) * z[dim]
    return np.clip(noisy, 0.0, full_well_e) * np.float32(gain / full_well_e)


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """uint8 RGB -> JPEG at ``quality`` -> uint8 RGB (OpenCV stores BGR: converted here)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a JPEG")
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


def exposure_count(exposure_s: float, readout_s: float, blur_samples: int = 5, strips: int = 9) -> int:
    """The most time samples the knobs allow: ``blur_samples`` over the exposure alone;
    with a rolling shutter, samples one blur slot (or one strip) apart over readout +
    exposure, at most 32."""
    E, R = float(exposure_s), float(readout_s)
    if R <= 0:
        return max(int(blur_samples), 1)
    delta = E / max(int(blur_samples), 1) if E > 0 else R / (max(int(strips), 2) - 1)
    return min(_MAX_RENDERS, int(math.ceil((R + E) / delta - 1e-9)) + 1)


def exposure_weights(height: int, exposure_s: float, readout_s: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Render times and per-row weights for ``m`` time samples.

    Returns (taus [m] s relative to the frame time, weights [H, m], rows sum to 1). Row r
    integrates over [tau_r - E/2, tau_r + E/2], tau_r = (r / (H - 1) - 0.5) * R. Without
    a rolling shutter the m samples are the midpoints of m equal slots of the exposure.
    With one, they are spread evenly over readout + exposure; each stands for a slot of
    their spacing delta, and a row's weight on it is the overlap of that slot with the
    row's interval (widened to one slot when E < delta, so each row blends the nearest
    samples). m = 1 is one image at the frame time (no motion to resolve).
    """
    E, R, m = float(exposure_s), float(readout_s), max(int(m), 1)
    if m == 1:
        return np.zeros(1), np.ones((height, 1))
    if R <= 0:
        taus = -E / 2 + (np.arange(m) + 0.5) * E / m
        return taus, np.full((height, m), 1.0 / m)
    taus = np.linspace(-(R + E) / 2, (R + E) / 2, m)
    delta = taus[1] - taus[0]
    e_eff = max(E, delta)
    tau_r = (np.arange(height) / max(height - 1, 1) - 0.5) * R
    lo = np.maximum(taus[None, :] - delta / 2, tau_r[:, None] - e_eff / 2)
    hi = np.minimum(taus[None, :] + delta / 2, tau_r[:, None] + e_eff / 2)
    w = np.clip(hi - lo, 0.0, None)
    return taus, w / w.sum(axis=1, keepdims=True)


def exposure_sampling(height: int, exposure_s: float, readout_s: float, blur_samples: int = 5,
                      strips: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Times and row weights at the knobs' full count (:func:`exposure_count`), see
    :func:`exposure_weights`."""
    return exposure_weights(height, exposure_s, readout_s,
                            exposure_count(exposure_s, readout_s, blur_samples, strips))


def adaptive_count(path_px: float, max_step_px: float, cap: int, rolling: bool) -> int:
    """Samples needed so that consecutive ones are at most ``max_step_px`` apart along a
    motion of ``path_px`` pixels over the sampled window (cap: the knobs' count)."""
    if max_step_px <= 0 or not np.isfinite(path_px):
        return cap
    if path_px < _STILL_PX:  # a still camera: the image at the frame time is the exposure
        return 1
    n = int(math.ceil(path_px / max_step_px - 1e-9))
    need = n + 1 if rolling else n  # linspace points vs slot midpoints
    return int(min(cap, max(need, 2)))  # even sub-pixel motion softens edges: at least 2


class ExposureSource:
    """Where the exposure's time samples come from; the default renders each one.

    ``motion_px(t, lo, hi)``: the longest image-space path (pixels) of any pixel between
    times t + lo and t + hi (inf: unknown, so no adaptive sampling).
    ``linear_images(t, taus, lin0)``: linear-light images [H, W, 3] float32 at t + tau
    (``lin0`` is the frame's own image at t, reused for tau = 0).
    """

    def __init__(self, render_at: Callable[[float], np.ndarray]):
        self.render_at = render_at

    def motion_px(self, t: float, lo: float, hi: float) -> float:
        return math.inf

    def linear_images(self, t: float, taus: np.ndarray, lin0: np.ndarray) -> list[np.ndarray]:
        return [lin0 if abs(tau) < 1e-12 else to_linear(self.render_at(t + tau)) for tau in taus]


_FAR_M = 1.0e4  # depth given to pixels with no hit (background): they move with rotation only


def pixel_rays(K: CameraIntrinsics) -> np.ndarray:
    """float64 [H, W, 3]: (x/z, y/z, 1) of each pixel centre (OpenCV camera)."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    return np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)


def _project(K: CameraIntrinsics, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = X[..., 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    return K.fx * X[..., 0] / zs + K.cx, K.fy * X[..., 1] / zs + K.cy, ok


def warp_maps(rays: np.ndarray, depth: np.ndarray, K: CameraIntrinsics,
              T_ref_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps that make the image of a camera at pose T_ref_cam (the new camera in
    the reference camera's frame, [4, 4]) from the reference image.

    rays [H, W, 3] (:func:`pixel_rays`), depth [H, W] z-depth (m, 0 = no hit) of the
    reference. Backward warp: pixel p of the new image is taken to see the point at the
    reference's depth *at p* (exact for pure rotation; for translation, exact up to how
    much the depth changes across the image motion, i.e. wrong only in a band of that
    width at depth edges). Returns (map_x, map_y) float32 [H, W] reference pixel coords.
    """
    d = np.where(depth > 0, depth, _FAR_M).astype(np.float64)
    R, t = T_ref_cam[:3, :3], T_ref_cam[:3, 3]
    X = (rays * d[..., None]) @ R.T + t
    u, v, ok = _project(K, X)
    if not ok.all():
        u = np.where(ok, u, rays[..., 0] * K.fx + K.cx)
        v = np.where(ok, v, rays[..., 1] * K.fy + K.cy)
    return u.astype(np.float32), v.astype(np.float32)


class PoseDepthSource(ExposureSource):
    """Exposure time samples from the true camera motion and the ground-truth depth.

    pose_at(times [n]) -> T_world_cam [n, 4, 4] (times in mission seconds); nominal(t) ->
    (depth [H, W], T_world_cam [4, 4]) of the frame's ideal render at t (the frame being
    processed is passed in ``known`` so it is not rendered twice). method "warp" reprojects
    the frame's own image (:func:`warp_maps`, bilinear, borders replicated: at most the
    image motion wide); "render" renders every sample through ``render_at``.
    ``motion_px`` follows the frame's depth-map points (every 4th pixel) through 5 poses
    across the window and returns the longest path: translation parallax and rotation both
    count, and so does back-and-forth shake inside the window.
    """

    def __init__(self, K: CameraIntrinsics, render_at: Callable[[float], np.ndarray],
                 pose_at: Callable[[np.ndarray], np.ndarray],
                 nominal: Callable[[float], tuple[np.ndarray, np.ndarray]], method: str = "warp",
                 known: dict[float, tuple[np.ndarray, np.ndarray]] | None = None,
                 rays: np.ndarray | None = None):
        super().__init__(render_at)
        self.K, self.pose_at, self._nominal, self.method = K, pose_at, nominal, method
        self._known = dict(known or {})
        self.rays = pixel_rays(K) if rays is None else rays

    def nominal(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if t not in self._known:
            self._known[t] = self._nominal(t)
        return self._known[t]

    def motion_px(self, t: float, lo: float, hi: float) -> float:
        depth, T0 = self.nominal(t)
        d = depth[::4, ::4]
        d = np.where(d > 0, d, _FAR_M)
        X0 = self.rays[::4, ::4] * d[..., None]
        Xw = X0 @ T0[:3, :3].T + T0[:3, 3]
        Ts = self.pose_at(t + np.linspace(lo, hi, 5))
        path = np.zeros(d.shape)
        prev = None
        for T in Ts:
            Xs = (Xw - T[:3, 3]) @ T[:3, :3]  # world -> camera: R^T (X - p)
            u, v, ok = _project(self.K, Xs)
            if prev is not None:
                step = np.hypot(u - prev[0], v - prev[1])
                path += np.where(ok & prev[2], step, 0.0)
            prev = (u, v, ok)
        return float(path.max())

    def linear_images(self, t: float, taus: np.ndarray, lin0: np.ndarray) -> list[np.ndarray]:
        if self.method == "render":
            return super().linear_images(t, taus, lin0)
        import cv2

        depth, T0 = self.nominal(t)
        T0_inv = np.linalg.inv(T0)
        out = []
        for tau, T in zip(taus, self.pose_at(t + np.asarray(taus, float))):
            if abs(tau) < 1e-12:
                out.append(lin0)
                continue
            mx, my = warp_maps(self.rays, depth, self.K, T0_inv @ T)
            out.append(cv2.remap(lin0, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        return out


class CameraPipeline:
    """The camera effects of one agent (see the module docstring).

    effects: the knobs; intrinsics: the camera; fps: frame rate (frame k at k / fps);
    seed, agent: the randomness keys.
    """

    def __init__(self, effects: CameraEffects, intrinsics: CameraIntrinsics, fps: float, seed: int, agent: int):
        self.fx = effects
        self.K = intrinsics
        self.fps = float(fps)
        self.seed = int(seed)
        self.agent = int(agent)
        W, H = intrinsics.width, intrinsics.height
        self._vignette = (vignetting_map(W, H, effects.vignetting.strength, intrinsics.cx, intrinsics.cy)[..., None]
                          if effects.vignetting else None)
        mb, rs = effects.motion_blur, effects.rolling_shutter
        E = mb.exposure_s if mb else 0.0
        R = rs.readout_s if rs else 0.0
        self.readout_s = R
        self._cap = exposure_count(E, R, mb.samples if mb else 1, rs.strips if rs else 9) if (E > 0 or R > 0) else 0
        steps = [k.max_step_px for k in (mb, rs) if k is not None]
        self.max_step_px = 0.0 if not steps or min(steps) <= 0 else float(min(steps))
        self.method = "render" if any(k is not None and k.method == "render" for k in (mb, rs)) else "warp"
        self._sampling: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # m -> (taus, weights)
        self.last_samples = 0  # time samples of the last processed frame (for profiling)
        self.exposure_s = E
        self._linear = any(getattr(effects, k) is not None for k in
                           ("motion_blur", "rolling_shutter", "auto_exposure", "vignetting", "sensor_noise"))
        self._meter: dict[int, float] = {}  # frame -> mean linear brightness of its nominal render
        self._gain: list[float] = []       # AE gain of frames 0, 1, ... (computed forward)
        self._light_blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cache: dict[int, np.ndarray] = {}  # delivered images of recent frames (duplicates)

    # ---------------------------------------------------------------- per-frame decisions
    def _rng(self, k: int, tag: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.agent, int(k), tag])

    def status(self, k: int) -> str:
        """"ok", "dropped" or "duplicate" for frame k (frame 0 is always "ok")."""
        fd = self.fx.frame_drops
        if fd is None or k <= 0:
            return "ok"
        u = self._rng(k, _TAG_STATUS).random()
        if u < fd.drop_prob:
            return "dropped"
        if u < fd.drop_prob + fd.duplicate_prob:
            return "duplicate"
        return "ok"

    def stamp(self, t: float) -> float:
        """Time stamp (camera clock, s) of a frame taken at true time t."""
        ts = self.fx.time_sync
        return float(t) if ts is None else float(t * (1.0 + ts.drift_ppm * 1e-6) + ts.offset_s)

    # ---------------------------------------------------------------- illumination / AE
    def illumination(self, t: float) -> float:
        """Scene illumination factor at time t (1 before the first step); shared by all agents."""
        ae = self.fx.auto_exposure
        if ae is None or ae.step_rate_hz <= 0 or t < 0:
            return 1.0
        b = int(t // _LIGHT_BLOCK_S)
        level = None
        while b >= 0 and level is None:  # the last step at or before t, searching back by block
            times, levels = self._light_block(b)
            sel = times <= t
            if np.any(sel):
                level = float(levels[np.nonzero(sel)[0][-1]])
            b -= 1
        return 1.0 if level is None else float(2.0 ** level)

    def _light_block(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        if b not in self._light_blocks:
            ae = self.fx.auto_exposure
            rng = np.random.default_rng([self.seed, b, _TAG_LIGHT])  # no agent: the world's lights
            n = int(rng.poisson(ae.step_rate_hz * _LIGHT_BLOCK_S))
            times = np.sort(rng.uniform(b * _LIGHT_BLOCK_S, (b + 1) * _LIGHT_BLOCK_S, n))
            self._light_blocks[b] = (times, rng.normal(0.0, ae.step_stops, n))
        return self._light_blocks[b]

    def gain(self, k: int, meter: Callable[[int], float]) -> float:
        """AE gain of frame k; ``meter(j)`` gives the mean linear brightness of frame j's
        nominal render (called only for frames whose brightness is not known yet)."""
        ae = self.fx.auto_exposure
        if ae is None:
            return 1.0
        lo, hi = ae.gain_range
        alpha = 1.0 - math.exp(-1.0 / (self.fps * ae.time_constant_s))
        while len(self._gain) <= k:
            j = len(self._gain)
            if j == 0:  # converged at the start
                m = self._meter_of(0, meter) * self.illumination(0.0)
                self._gain.append(float(np.clip(ae.target / max(m, 1e-6), lo, hi)))
                continue
            g = self._gain[-1]
            seen = g * self._meter_of(j - 1, meter) * self.illumination((j - 1) / self.fps)
            log_g = math.log(g) + alpha * (math.log(ae.target) - math.log(max(seen, 1e-6)))
            self._gain.append(float(np.clip(math.exp(log_g), lo, hi)))
        return self._gain[k]

    def _meter_of(self, j: int, meter: Callable[[int], float]) -> float:
        if j not in self._meter:
            self._meter[j] = float(meter(j))
        return self._meter[j]

    # ---------------------------------------------------------------- the image
    def capture(self, k: int, t: float, rgb: np.ndarray, render_at: Callable[[float], np.ndarray],
                source: ExposureSource | None = None) -> tuple[np.ndarray, dict]:
        """Delivered image of frame k (uint8 [H, W, 3]) from its ideal render ``rgb`` at
        time t; ``render_at(t')`` renders the same camera's RGB at mission time t'.
        ``source`` makes the exposure's time samples (default: :class:`ExposureSource`
        over ``render_at``, one render each, no adaptive count). Returns (image, info)
        with info: exposure_s, gain, illumination, samples (exposure time samples used)."""
        source = source or ExposureSource(render_at)
        status = self.status(k)
        if status == "duplicate":
            src = k - 1
            while src > 0 and self.status(src) != "ok":
                src -= 1
            if src not in self._cache:
                self._cache[src] = self._process(src, src / self.fps, render_at(src / self.fps), render_at,
                                                 source)[0]
            out, info = self._cache[src], {"duplicate_of": src}
        else:
            out, info = self._process(k, t, rgb, render_at, source)
        if status == "ok":
            self._cache = {j: v for j, v in self._cache.items() if j >= k - 8}
            self._cache[k] = out
        return out, info

    def exposure_plan(self, t: float, source: ExposureSource) -> tuple[np.ndarray, np.ndarray]:
        """(taus [m], row weights [H, m]) for the frame at t: the knobs' count, or fewer
        when the source reports slow motion (adaptive sampling)."""
        E = self.exposure_s
        R = self.readout_s
        m = self._cap
        if self.max_step_px > 0 and m > 1:
            half = (R + E) / 2 if R > 0 else E / 2
            m = adaptive_count(source.motion_px(t, -half, half), self.max_step_px, m, R > 0)
        if m not in self._sampling:
            self._sampling[m] = exposure_weights(self.K.height, E, R, m)
        return self._sampling[m]

    def _process(self, k: int, t: float, rgb: np.ndarray, render_at: Callable[[float], np.ndarray],
                 source: ExposureSource) -> tuple[np.ndarray, dict]:
        fx = self.fx
        lin_nominal = to_linear(rgb) if self._linear else None
        if lin_nominal is not None:
            self._meter.setdefault(k, float(lin_nominal.mean()))
        g = self.gain(k, lambda j: float(to_linear(render_at(j / self.fps)).mean()))
        light = self.illumination(t)
        info = {"exposure_s": self.exposure_s, "gain": g, "illumination": light}
        if not self._linear:
            out = rgb
        else:
            if self._cap:
                taus, weights = self.exposure_plan(t, source)
                info["samples"] = self.last_samples = len(taus)
                if len(taus) == 1:
                    lin = lin_nominal.copy()
                else:
                    lin = np.zeros(rgb.shape, np.float32)
                    w32 = weights.astype(np.float32)
                    for j, img in enumerate(source.linear_images(t, taus, lin_nominal)):
                        lin += w32[:, j, None, None] * img
            else:
                lin = lin_nominal.copy()
            lin *= np.float32(g * light)
            if self._vignette is not None:
                lin *= self._vignette
            if fx.sensor_noise is not None:
                lin = add_sensor_noise(lin, g, fx.sensor_noise.full_well_e, fx.sensor_noise.read_noise_e,
                                       self._rng(k, _TAG_NOISE))
            out = to_srgb(lin)
        if fx.jpeg is not None:
            out = jpeg_roundtrip(out, fx.jpeg.quality)
        return out, info
