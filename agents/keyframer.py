"""Keyframe selection in the paper's order (sec. 3.2.2, "Keyframe Selection").

1. ``index - last_kf < s`` -> not a keyframe (temporal sparsity);
2. ``index - last_kf >= k`` -> keyframe;
3. information gain: the last keyframe's rendered depth (pixels with opacity > 0.99) is
   back-projected to 3D and tested under the current pose; if the co-visible fraction does not
   exceed the threshold (0.9) the frame is a keyframe;
4. dynamic keyframing hooks for the collaboration layer: :meth:`Keyframer.set_density` changes
   (s, k) and :meth:`Keyframer.force_keyframe` promotes the next frame that passes rule 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cgsim.types import CameraIntrinsics

from .config import KeyframeConfig

__all__ = ["Keyframer", "KeyframeDecision", "covisible_fraction", "backproject_depth"]


@dataclass(frozen=True, slots=True)
class KeyframeDecision:
    """is_keyframe; reason: 'first' | 'forced' | 'min_interval' | 'max_interval' | 'covisibility' |
    'covisible'; covisibility: the co-visible fraction when it was computed (else NaN)."""

    is_keyframe: bool
    reason: str
    covisibility: float = float("nan")


def backproject_depth(depth: np.ndarray, intr: CameraIntrinsics, mask: np.ndarray | None = None,
                      stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (every ``stride``-th, where mask & depth > 0) -> camera points [M, 3] and their (v, u) [M, 2]."""
    d = np.asarray(depth)
    sub = np.zeros_like(d, dtype=bool)
    sub[::stride, ::stride] = True
    m = sub & (d > 0) & np.isfinite(d)
    if mask is not None:
        m &= mask
    vv, uu = np.nonzero(m)
    z = d[vv, uu].astype(np.float64)
    X = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], -1)
    return X, np.stack([vv, uu], -1)


def project_points(points_world: np.ndarray, T_cw: np.ndarray, intr: CameraIntrinsics):
    """Pinhole projection of world points [N, 3] by T_cam_world ``T_cw`` -> (u, v, z, in_front);
    u, v are finite everywhere (points behind the camera get a placeholder depth of 1)."""
    X = points_world @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = X[:, 2]
    ok = z > 1e-3
    zs = np.where(ok, z, 1.0)
    return intr.fx * X[:, 0] / zs + intr.cx, intr.fy * X[:, 1] / zs + intr.cy, z, ok


def covisible_fraction(points_world: np.ndarray, T_world_cam: np.ndarray, intr: CameraIntrinsics,
                       depth_current: np.ndarray | None = None, depth_tolerance: float = 0.1) -> float:
    """Fraction of world points [M, 3] that project inside the image of camera ``T_world_cam``
    in front of it (and, given the current rendered depth, are not occluded by more than
    ``depth_tolerance`` relative). 0 for no points."""
    if len(points_world) == 0:
        return 0.0
    T_cw = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    u, v, z, ok = project_points(points_world, T_cw, intr)
    ok &= (u >= -0.5) & (u <= intr.width - 0.5) & (v >= -0.5) & (v <= intr.height - 0.5)
    if depth_current is not None and ok.any():
        ui = np.clip(np.round(u[ok]).astype(int), 0, intr.width - 1)
        vi = np.clip(np.round(v[ok]).astype(int), 0, intr.height - 1)
        dc = np.asarray(depth_current)[vi, ui]
        occluded = (dc > 0) & (dc < z[ok] * (1.0 - depth_tolerance))
        idx = np.nonzero(ok)[0]
        ok[idx[occluded]] = False
    return float(ok.mean())


class Keyframer:
    """Stateful keyframe selection (module docstring). Intrinsics are those the depths use."""

    def __init__(self, config: KeyframeConfig, intrinsics: CameraIntrinsics):
        self.cfg = config
        self.intr = intrinsics
        self.min_interval = config.min_interval
        self.max_interval = config.max_interval
        self._force = False
        self.last_index: int | None = None
        self._last_points: np.ndarray | None = None  # world points of the last keyframe

    # ---------------------------------------------------------------- hooks (dynamic keyframing)

    def set_density(self, s: int, k: int) -> None:
        """Change the min (s) and max (k) keyframe intervals, e.g. in a region another agent mapped."""
        if not (1 <= int(s) <= int(k)):
            raise ValueError(f"set_density: need 1 <= s <= k, got s={s}, k={k}")
        self.min_interval, self.max_interval = int(s), int(k)

    def reset_density(self) -> None:
        """Back to the configured (s, k)."""
        self.min_interval, self.max_interval = self.cfg.min_interval, self.cfg.max_interval

    def force_keyframe(self) -> None:
        """Promote the next frame that is at least ``s`` frames after the last keyframe."""
        self._force = True

    # ---------------------------------------------------------------- decision

    def set_last_keyframe(self, index: int, T_world_cam: np.ndarray, rendered_depth: np.ndarray | None,
                          rendered_opacity: np.ndarray | None) -> None:
        """Record the new keyframe and its rendered depth/opacity (after mapping) for rule 3."""
        self.last_index = int(index)
        self._force = False
        if rendered_depth is None:
            self._last_points = None
            return
        mask = None if rendered_opacity is None else np.asarray(rendered_opacity) > self.cfg.opacity_threshold
        X, _ = backproject_depth(rendered_depth, self.intr, mask, self.cfg.covisibility_stride)
        T = np.asarray(T_world_cam, dtype=np.float64)
        self._last_points = X @ T[:3, :3].T + T[:3, 3]

    def decide(self, index: int, T_world_cam: np.ndarray, depth_current: np.ndarray | None = None,
               map_coverage: float | None = None) -> KeyframeDecision:
        """Is frame ``index`` at pose ``T_world_cam`` a keyframe? (rules in the paper's order).

        ``map_coverage``: the fraction of the view the map covered when the frame was tracked;
        below ``min_map_coverage`` the frame is a keyframe whatever ``s`` says (ours: the view
        turned into unmapped space, and the next frames would track on a sliver of map)."""
        if self.last_index is None:
            return KeyframeDecision(True, "first")
        gap = int(index) - self.last_index
        if (gap >= 1 and map_coverage is not None and np.isfinite(map_coverage)
                and map_coverage < self.cfg.min_map_coverage):
            return KeyframeDecision(True, "coverage", float(map_coverage))
        if gap < self.min_interval:
            return KeyframeDecision(False, "min_interval")
        if self._force:
            return KeyframeDecision(True, "forced")
        if gap >= self.max_interval:
            return KeyframeDecision(True, "max_interval")
        if self._last_points is None or len(self._last_points) == 0:
            return KeyframeDecision(True, "covisibility", 0.0)
        c = covisible_fraction(self._last_points, T_world_cam, self.intr, depth_current,
                               self.cfg.covisibility_depth_tolerance)
        if c <= self.cfg.covisibility_threshold:
            return KeyframeDecision(True, "covisibility", c)
        return KeyframeDecision(False, "covisible", c)
