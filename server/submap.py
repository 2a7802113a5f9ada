"""The server's view of one agent's finished local map (plain Python; no comms types).

Frames: ``T_submap_cam`` maps camera (OpenCV) coordinates into the submap's own frame S_k;
the Gaussians are in S_k too. Ground truth (``T_world_cam_gt``) is only for scoring.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cgsim.geometry import se3_inverse, umeyama_alignment
from cgsim.splat.gaussian_map import GaussianMap
from cgsim.types import CameraIntrinsics


MIN_DEPTH_M = 0.3
"""Depth below this is unknown on the server (monocular depth fails at close range)."""
MIN_OPACITY = 0.7
"""Rendered pixels with less accumulated opacity than this have unknown depth."""


def render_depth(gaussians, T_submap_cam: np.ndarray, intrinsics, min_opacity: float = MIN_OPACITY) -> np.ndarray:
    """Metric z-depth [H, W] of ``gaussians`` seen from ``T_submap_cam`` (0 where the
    accumulated opacity is below ``min_opacity``): how the server gets depth from a submap."""
    import torch

    from cgsim.splat.rasterize import render

    if len(gaussians) == 0:
        return np.zeros((intrinsics.height, intrinsics.width), dtype=np.float32)
    with torch.no_grad():
        o = render(gaussians, T_submap_cam, intrinsics.K, intrinsics.width, intrinsics.height)
    d = o.depth.detach().cpu().numpy().astype(np.float32)
    d[o.opacity.detach().cpu().numpy() < min_opacity] = 0.0
    return d


class SubmapError(ValueError):
    """A submap with inconsistent shapes or values (the message names the field)."""


@dataclass(frozen=True, slots=True)
class Submap:
    """One agent's local map as received by the server.

    agent: agent name (unique key in a GlobalMap).
    gaussians: the Gaussian map, in the submap frame S.
    keyframe_ids [K] int; timestamps [K] float64 seconds.
    T_submap_cam [K, 4, 4]: keyframe poses, camera -> submap, metres.
    images [K, H, W, 3] uint8 RGB keyframe images.
    intrinsics: the agent's camera.
    encodings [K, D] float32, L2-normalised place descriptors.
    depths [K, H, W] float32 metric z-depth (0 = unknown), optional.
    T_world_cam_gt [K, 4, 4], optional ground truth, used only for scoring.
    frame_timestamps [F], frame_poses [F, 4, 4] (T_submap_cam): optional full trajectory.
    estimated_depths: {keyframe index k: [H, W] metric depth} the server's own depth model
    gave for keyframe k's image (depth on the server), optional; the overlap graph prefers it
    to the rendered depth (an agent's drifting map renders its walls at several places).

    Agents do not upload depth (the wire format has none), so :meth:`keyframe_depths` renders
    it from the submap's own Gaussians at the keyframe poses when ``depths`` is None: metric,
    and consistent with the agent's map and poses, which is what aligning two submaps needs.
    """

    agent: str
    gaussians: GaussianMap
    keyframe_ids: np.ndarray
    timestamps: np.ndarray
    T_submap_cam: np.ndarray
    images: np.ndarray
    intrinsics: CameraIntrinsics
    encodings: np.ndarray
    depths: np.ndarray | None = None
    T_world_cam_gt: np.ndarray | None = None
    frame_timestamps: np.ndarray | None = None
    frame_poses: np.ndarray | None = None
    estimated_depths: dict | None = field(default=None, compare=False)
    _rendered: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        def fail(field: str, msg: str):
            raise SubmapError(f"Submap({self.agent!r}).{field}: {msg}")

        if not isinstance(self.agent, str) or not self.agent:
            raise SubmapError("Submap.agent must be a non-empty string")
        T = np.asarray(self.T_submap_cam, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] == 0:
            fail("T_submap_cam", f"expected [K, 4, 4] with K >= 1, got {T.shape}")
        k = T.shape[0]
        img = np.asarray(self.images)
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != k or img.shape[3] != 3:
            fail("images", f"expected uint8 [{k}, H, W, 3], got {img.dtype} {img.shape}")
        if (img.shape[2], img.shape[1]) != (self.intrinsics.width, self.intrinsics.height):
            fail("images", f"size {img.shape[2]}x{img.shape[1]} does not match intrinsics "
                           f"{self.intrinsics.width}x{self.intrinsics.height}")
        enc = np.asarray(self.encodings, dtype=np.float32)
        if enc.ndim != 2 or enc.shape[0] != k:
            fail("encodings", f"expected [{k}, D], got {enc.shape}")
        norms = np.linalg.norm(enc, axis=1)
        if not np.allclose(norms, 1.0, atol=1e-3):
            fail("encodings", f"rows must be L2-normalised, norms range {norms.min():.3f}..{norms.max():.3f}")
        ids = np.asarray(self.keyframe_ids, dtype=np.int64).reshape(-1)
        ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        if ids.shape[0] != k:
            fail("keyframe_ids", f"expected {k} ids, got {ids.shape[0]}")
        if ts.shape[0] != k:
            fail("timestamps", f"expected {k} timestamps, got {ts.shape[0]}")
        dep = None
        if self.depths is not None:
            dep = np.asarray(self.depths, dtype=np.float32)
            if dep.shape != img.shape[:3]:
                fail("depths", f"expected {img.shape[:3]}, got {dep.shape}")
        gt = None
        if self.T_world_cam_gt is not None:
            gt = np.asarray(self.T_world_cam_gt, dtype=np.float64)
            if gt.shape != T.shape:
                fail("T_world_cam_gt", f"expected {T.shape}, got {gt.shape}")
        ft = fp = None
        if (self.frame_timestamps is None) != (self.frame_poses is None):
            fail("frame_poses", "frame_timestamps and frame_poses come together")
        if self.frame_poses is not None:
            ft = np.asarray(self.frame_timestamps, dtype=np.float64).reshape(-1)
            fp = np.asarray(self.frame_poses, dtype=np.float64)
            if fp.shape != (ft.shape[0], 4, 4):
                fail("frame_poses", f"expected [{ft.shape[0]}, 4, 4], got {fp.shape}")
        if not isinstance(self.gaussians, GaussianMap):
            fail("gaussians", f"expected a GaussianMap, got {type(self.gaussians).__name__}")
        for name, v in (("T_submap_cam", T), ("encodings", enc), ("timestamps", ts)):
            if not np.all(np.isfinite(v)):
                fail(name, "contains NaN or inf")
        for name, v in (("T_submap_cam", T), ("keyframe_ids", ids), ("timestamps", ts),
                        ("images", img), ("encodings", enc), ("depths", dep),
                        ("T_world_cam_gt", gt), ("frame_timestamps", ft), ("frame_poses", fp)):
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return int(self.T_submap_cam.shape[0])

    @property
    def has_depth(self) -> bool:
        return self.depths is not None

    def keyframe_depth(self, k: int, min_depth: float = MIN_DEPTH_M, min_opacity: float = MIN_OPACITY,
                       source: str = "auto") -> np.ndarray | None:
        """Metric z-depth [H, W] of keyframe ``k`` (0 = unknown).

        source: "given" (``depths``, None without), "render" (from the Gaussians at the
        keyframe pose, pixels with accumulated opacity < ``min_opacity`` unknown), "auto"
        (given if present, else rendered), "estimated" (``estimated_depths[k]``, the server's
        own model's, None without one of the images' size). Depth below ``min_depth`` is set
        unknown either way (monocular depth fails at close range). Rendered maps are cached
        per keyframe.
        """
        if source not in ("auto", "given", "render", "estimated"):
            raise ValueError(f"keyframe_depth: source must be auto, given, render or estimated, got {source!r}")
        if source == "estimated":
            est = (self.estimated_depths or {}).get(int(k))
            if est is None or np.shape(est) != self.images.shape[1:3]:
                return None
            d = np.array(est, dtype=np.float32)
        elif source == "given" or (source == "auto" and self.depths is not None):
            if self.depths is None:
                return None
            d = self.depths[k].copy()
        else:
            cache = getattr(self, "_rendered", None)
            if cache is None:  # e.g. unpickled from an older version
                cache = {}
                object.__setattr__(self, "_rendered", cache)
            key = (int(k), float(min_opacity))
            if key not in cache:
                cache[key] = self._render_depth(int(k), min_opacity)
            d = cache[key].copy()
        d[~np.isfinite(d) | (d < min_depth)] = 0.0
        return d

    def _render_depth(self, k: int, min_opacity: float) -> np.ndarray:
        return render_depth(self.gaussians, self.T_submap_cam[k], self.intrinsics, min_opacity)

    def neighbours(self, index: int, n: int) -> np.ndarray:
        """Keyframe indices ``index-n .. index+n`` clipped to the submap, in temporal order.

        Near an end the window is shifted so that 2n+1 keyframes are still used when the
        submap has them (the paper's "3 before and 3 after" without losing views at the ends).
        """
        k = len(self)
        if not 0 <= index < k:
            raise IndexError(f"Submap({self.agent!r}): keyframe index {index} out of range 0..{k - 1}")
        order = np.argsort(self.timestamps, kind="stable")
        pos = int(np.nonzero(order == index)[0][0])
        lo = max(0, min(pos - n, k - (2 * n + 1)))
        hi = min(k, lo + 2 * n + 1)
        return order[lo:hi]

    def T_world_submap_gt(self) -> np.ndarray | None:
        """Ground-truth pose of the submap frame in the world, least squares over keyframes.

        Fits the rigid transform mapping every keyframe's camera centre and its three unit
        axis tips (position + orientation) from submap to world coordinates; None without gt.
        """
        if self.T_world_cam_gt is None:
            return None
        if len(self) == 1:
            return self.T_world_cam_gt[0] @ se3_inverse(self.T_submap_cam[0])
        return umeyama_alignment(pose_points(self.T_submap_cam), pose_points(self.T_world_cam_gt),
                                 with_scale=False)


def pose_points(T: np.ndarray, length: float = 1.0) -> np.ndarray:
    """Camera centres and axis tips ``c + length * R e_i`` of poses [N, 4, 4] -> [4N, 3]."""
    T = np.asarray(T, dtype=np.float64)
    c = T[:, :3, 3]
    tips = c[:, None, :] + length * np.swapaxes(T[:, :3, :3], 1, 2)
    return np.concatenate([c, tips.reshape(-1, 3)], axis=0)
