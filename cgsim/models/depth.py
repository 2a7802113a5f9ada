"""Metric monocular depth estimators: a Protocol, a registry and three implementations.

- ``oracle``: returns the ground-truth depth (labelled: ``uses_ground_truth = True``).
- ``simulated``: ground truth corrupted by a seeded error model of a metric monocular
  depth network (global scale error, low-frequency distortion, smeared discontinuities,
  range-proportional noise, gross failure at very close range). Also labelled as using
  ground truth: DESIGN.md lets ground truth reach an agent only through a model whose
  name says so.
- ``depth-pro`` / ``depth-anything-v2``: real networks through ``transformers``, loaded from
  a local directory only (``cgsim.models.depth_transformers``); never downloaded.

All depths are metric z-depth, float32 metres, 0 where unknown (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "DepthEstimate",
    "DepthEstimator",
    "OracleDepth",
    "SimulatedDepth",
    "SimulatedDepthParams",
    "get_depth_model",
    "register_depth_model",
    "depth_model_names",
    "depth_metrics",
    "depth_model_from_config",
]


@dataclass(frozen=True, slots=True)
class DepthEstimate:
    """depth [H, W] float32 metres (z-depth, 0 = unknown); confidence [H, W] in [0, 1] or None."""

    depth: np.ndarray
    confidence: np.ndarray | None = None


@runtime_checkable
class DepthEstimator(Protocol):
    """A metric monocular depth model.

    ``estimate(rgb [H, W, 3] uint8, K [3, 3], *, gt_depth [H, W] | None)``. ``gt_depth`` is
    used only by models with ``uses_ground_truth = True``; the agent passes it to no other.
    """

    name: str
    uses_ground_truth: bool

    def estimate(self, rgb: np.ndarray, K: np.ndarray, *, gt_depth: np.ndarray | None = None) -> DepthEstimate:
        ...


class GroundTruthRequired(ValueError):
    """A model that needs ground-truth depth was called without it."""


def _check_gt(name: str, rgb: np.ndarray, gt_depth: np.ndarray | None) -> np.ndarray:
    if gt_depth is None:
        raise GroundTruthRequired(f"depth model {name!r} needs gt_depth (it is an oracle/simulated model)")
    gt = np.asarray(gt_depth, dtype=np.float32)
    if gt.ndim != 2 or gt.shape != tuple(rgb.shape[:2]):
        raise ValueError(f"depth model {name!r}: gt_depth shape {gt.shape} does not match rgb {rgb.shape[:2]}")
    return gt


class OracleDepth:
    """Returns the ground-truth depth unchanged (confidence 1 where valid)."""

    name = "oracle"
    uses_ground_truth = True

    def estimate(self, rgb: np.ndarray, K: np.ndarray, *, gt_depth: np.ndarray | None = None) -> DepthEstimate:
        gt = _check_gt(self.name, rgb, gt_depth)
        d = np.where(np.isfinite(gt) & (gt > 0), gt, 0.0).astype(np.float32)
        return DepthEstimate(d, (d > 0).astype(np.float32))


@dataclass(frozen=True, slots=True)
class SimulatedDepthParams:
    """Error model of a metric monocular depth network; all relative errors are fractions.

    Defaults give AbsRel about 0.065 and delta<1.25 about 0.98 on indoor depth in 0.5-6 m
    (measured in tests/models/test_depth.py), between the published indoor figures of
    ZoeDepth (NYUv2: AbsRel 0.077, delta1 0.951) and metric Depth Anything (NYUv2: 0.056,
    0.984); see docs/slam.md for the sources.
    """

    scale_sigma: float = 0.05
    """Std of the per-frame global log-scale error (lognormal scale, ~4 %)."""

    scale_correlation: float = 0.5
    """AR(1) correlation of the log-scale between consecutive calls (0 = independent)."""

    distortion_sigma: float = 0.05
    """Std of the smooth multiplicative distortion field (log-depth units)."""

    distortion_modes: int = 4
    """Number of random low-frequency cosine modes in the distortion field."""

    distortion_max_cycles: float = 1.5
    """Highest spatial frequency of the distortion field, in cycles per image width."""

    edge_blur_frac: float = 0.006
    """Std of the Gaussian that smears depth discontinuities, as a fraction of image width."""

    noise_rel: float = 0.01
    """Std of the per-pixel noise, proportional to range."""

    near_failure_m: float = 0.5
    """Below this range the estimate fails grossly (collapses or blows up), ramping in from
    ``near_failure_m`` down to half of it (the paper's doorframe failures)."""

    near_factor_range: tuple[float, float] = (2.0, 4.0)
    """The close-range failure multiplies depth by f or 1/f, f drawn uniformly in this range."""

    near_global_coupling: float = 0.5
    """A close object also mis-scales the whole frame: global log-scale gets this times the
    near-pixel fraction times log(f)."""

    min_depth_m: float = 0.05
    """Outputs are clipped to [min_depth_m, max_depth_m]."""

    max_depth_m: float = 80.0
    """Outputs are clipped to [min_depth_m, max_depth_m]. 80 m is the range of Depth Anything V2's
    outdoor metric head (its indoor head stops at 20 m, which would turn the hall's far walls into
    a confident wrong 20 m)."""


class SimulatedDepth:
    """Ground truth + a realistic, seeded metric-monocular error model (see SimulatedDepthParams).

    Deterministic for a given seed and call sequence: the n-th call of two instances with
    the same seed returns the same errors. ``reset()`` restarts the sequence.
    """

    name = "simulated"
    uses_ground_truth = True

    def __init__(self, seed: int = 0, params: SimulatedDepthParams | None = None, **overrides):
        base = params or SimulatedDepthParams()
        if overrides:
            import dataclasses

            unknown = set(overrides) - {f.name for f in dataclasses.fields(SimulatedDepthParams)}
            if unknown:
                raise ValueError(f"simulated depth: unknown parameter(s) {sorted(unknown)}")
            base = dataclasses.replace(base, **overrides)
        self.params = base
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._log_scale = 0.0
        self.calls = 0

    def estimate(self, rgb: np.ndarray, K: np.ndarray, *, gt_depth: np.ndarray | None = None) -> DepthEstimate:
        import cv2

        p = self.params
        gt = _check_gt(self.name, rgb, gt_depth)
        rng = self._rng
        self.calls += 1
        H, W = gt.shape
        valid = np.isfinite(gt) & (gt > 0)
        d = np.where(valid, gt, 0.0).astype(np.float64)

        # Smear discontinuities: normalised convolution so unknown pixels do not leak zeros in.
        sigma = max(p.edge_blur_frac * W, 1e-3)
        if sigma > 0.3:
            k = int(2 * np.ceil(3 * sigma) + 1)
            num = cv2.GaussianBlur(d, (k, k), sigma, borderType=cv2.BORDER_REFLECT)
            den = cv2.GaussianBlur(valid.astype(np.float64), (k, k), sigma, borderType=cv2.BORDER_REFLECT)
            d = np.where(valid, num / np.maximum(den, 1e-9), 0.0)

        # Per-frame global scale (AR(1) in log space) and a smooth distortion field.
        rho = float(np.clip(p.scale_correlation, 0.0, 0.999))
        self._log_scale = rho * self._log_scale + np.sqrt(1 - rho * rho) * p.scale_sigma * rng.standard_normal()
        u = (np.arange(W) + 0.5) / W
        v = (np.arange(H) + 0.5) / W  # same unit as u: cycles per image width
        field = np.zeros((H, W))
        for _ in range(max(p.distortion_modes, 0)):
            fx, fy = rng.uniform(-p.distortion_max_cycles, p.distortion_max_cycles, size=2)
            ph = rng.uniform(0, 2 * np.pi)
            field += np.cos(2 * np.pi * (fx * u[None, :] + fy * v[:, None]) + ph)
        if p.distortion_modes > 0:
            field *= p.distortion_sigma / np.sqrt(p.distortion_modes / 2.0)

        # Close-range failure: one mode per frame (collapse or blow up), as the paper reports.
        f = rng.uniform(*p.near_factor_range)
        log_f = np.log(f) * (1.0 if rng.random() < 0.5 else -1.0)
        near_w = np.clip((p.near_failure_m - gt) / (0.5 * p.near_failure_m), 0.0, 1.0) * valid
        near_frac = float(near_w.sum() / max(valid.sum(), 1))

        noise = rng.standard_normal((H, W))
        log_err = (self._log_scale + p.near_global_coupling * near_frac * log_f) + field + near_w * log_f
        out = d * np.exp(log_err) * (1.0 + p.noise_rel * noise)
        out = np.where(valid, np.clip(out, p.min_depth_m, p.max_depth_m), 0.0).astype(np.float32)

        # Confidence: low at discontinuities (where the blur moved depth) and close range.
        edge = np.abs(d - np.where(valid, gt, 0.0)) / np.maximum(gt, 1e-6)
        conf = np.where(valid, (1.0 - near_w) / (1.0 + 20.0 * edge), 0.0).astype(np.float32)
        return DepthEstimate(out, conf)


# ---------------------------------------------------------------- metrics

def depth_metrics(est: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """AbsRel, RMSE [m] and delta<1.25 / 1.25^2 / 1.25^3 over pixels valid in both."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    m = (gt > 0) & (est > 0) & np.isfinite(gt) & np.isfinite(est)
    if mask is not None:
        m &= mask
    if not m.any():
        return {"abs_rel": float("nan"), "rmse_m": float("nan"), "delta1": float("nan"),
                "delta2": float("nan"), "delta3": float("nan"), "n": 0}
    e, g = est[m], gt[m]
    ratio = np.maximum(e / g, g / e)
    return {
        "abs_rel": float(np.mean(np.abs(e - g) / g)),
        "rmse_m": float(np.sqrt(np.mean((e - g) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25 ** 2)),
        "delta3": float(np.mean(ratio < 1.25 ** 3)),
        "n": int(m.sum()),
    }


# ---------------------------------------------------------------- registry

_REGISTRY: dict[str, Callable[..., DepthEstimator]] = {}


def register_depth_model(name: str, factory: Callable[..., DepthEstimator]) -> None:
    """Register ``factory(**kw) -> DepthEstimator`` under ``name``."""
    _REGISTRY[name] = factory


def depth_model_names() -> list[str]:
    return sorted(_REGISTRY)


def get_depth_model(name: str, **kw) -> DepthEstimator:
    """Build a depth model by registry name; unknown names raise KeyError listing the known ones.

    ``oracle``: no arguments. ``simulated``: ``seed``, ``params`` or any SimulatedDepthParams
    field. ``depth-pro`` / ``depth-anything-v2``: ``path`` (local directory, required),
    ``device``.
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown depth model {name!r}; known: {', '.join(depth_model_names())}")
    return _REGISTRY[name](**kw)


def depth_model_from_config(depth) -> DepthEstimator:
    """The depth model an agent's ``depth`` config section names (agents.config.DepthConfig or
    anything with ``model``, ``options``, ``seed``, ``path``, ``device``): its options, plus the
    seed for ``simulated`` and the local path and device for the transformers models."""
    kw = dict(depth.options)
    if depth.model == "simulated":
        kw.setdefault("seed", depth.seed)
    if depth.model in ("depth-pro", "depth-anything-v2"):
        kw.setdefault("path", depth.path)
        kw.setdefault("device", depth.device)
    try:
        return get_depth_model(depth.model, **kw)
    except (ValueError, TypeError) as exc:  # say which config key it came from
        raise ValueError(f"depth (model {depth.model!r}, options {sorted(depth.options)}): {exc}") from None


def _oracle(**kw) -> OracleDepth:
    kw.pop("seed", None)
    kw.pop("device", None)
    if kw:
        raise ValueError(f"oracle depth takes no options, got {sorted(kw)}")
    return OracleDepth()


def _simulated(**kw) -> SimulatedDepth:
    kw.pop("device", None)
    return SimulatedDepth(**kw)


def _depth_pro(**kw):
    from .depth_transformers import TransformersDepth

    kw.pop("seed", None)
    return TransformersDepth(kind="depth-pro", **kw)


def _depth_anything(**kw):
    from .depth_transformers import TransformersDepth

    kw.pop("seed", None)
    return TransformersDepth(kind="depth-anything-v2", **kw)


register_depth_model("oracle", _oracle)
register_depth_model("simulated", _simulated)
register_depth_model("depth-pro", _depth_pro)
register_depth_model("depth-anything-v2", _depth_anything)
