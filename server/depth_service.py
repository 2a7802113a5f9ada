"""Depth on the server, as the paper runs it (ours; docs/server.md "Depth on the server").

An agent sends a keyframe image (``DepthRequest``: JPEG or PNG), the server runs its depth
model with the agent's intrinsics from its Init and sends the metric depth back
(``DepthReply``, uint16 millimetres by default: half the bytes of float32, 1 mm steps up to
65 m; farther depth is clipped there). The agent does not need the model's weights or its compute.

The simulated depth model is ground truth plus an error model, so on a server it needs the
true depth of the image it is asked about: ``ground_truth(agent_id, keyframe_id)`` gives it (a
simulator hook: the deterministic mission passes the frame's rendered depth). Real models
(depth-pro, depth-anything-v2) need only the image.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from cgsim.comms.messages import DEPTH_UINT16_MM, DepthReply, DepthRequest

__all__ = ["DepthService", "DepthServiceError", "DatasetDepth"]

_MAX_MM = float(np.nextafter(np.float32(65.535), np.float32(0)))  # in float32, strictly under the uint16 limit
_MAX_PIXELS = 4096 * 4096
_MAX_KEPT = 20000  # answered depths kept per agent for the overlap graph (~1.5 GB at 160x120 at most)


def _declared_size(image: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's SOF marker, read before decoding (a few
    bytes can declare a huge image); None when the header does not say."""
    if image.startswith(b"\x89PNG\r\n\x1a\n") and len(image) >= 24 and image[12:16] == b"IHDR":
        return int.from_bytes(image[16:20], "big"), int.from_bytes(image[20:24], "big")
    if image.startswith(b"\xff\xd8"):
        i = 2
        while i + 9 <= len(image):
            if image[i] != 0xFF:
                return None
            marker = image[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
                i += 2
                continue
            seg = int.from_bytes(image[i + 2:i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
                return int.from_bytes(image[i + 7:i + 9], "big"), int.from_bytes(image[i + 5:i + 7], "big")
            i += 2 + seg
    return None


class DepthServiceError(ValueError):
    """A request the service cannot answer (the message says why); the server counts it."""


class DepthService:
    """model: a cgsim.models.depth.DepthEstimator. ground_truth: (agent_id, keyframe_id) ->
    depth [H, W] or None, required when the model uses ground truth."""

    def __init__(self, model, ground_truth: Callable[[int, int], np.ndarray | None] | None = None,
                 depth_format: str = DEPTH_UINT16_MM) -> None:
        if getattr(model, "uses_ground_truth", False) and ground_truth is None:
            raise ValueError(f"depth model {getattr(model, 'name', model)!r} needs the true depth of each image "
                             "(a simulator's): give DepthService a ground_truth lookup, or serve a real model")
        self.model, self.ground_truth, self.depth_format = model, ground_truth, depth_format
        self.replies = 0
        self.answered: dict[int, dict[int, np.ndarray]] = {}
        """agent id -> {keyframe id: the depth sent} (the overlap graph uses it once the submap arrives)."""

    def reply(self, agent_id: int, intrinsics, request: DepthRequest) -> DepthReply:
        import cv2

        size = _declared_size(request.image)
        if size is not None and (size[0] * size[1] > _MAX_PIXELS or size != (intrinsics.width, intrinsics.height)):
            raise DepthServiceError(f"agent {agent_id} keyframe {request.keyframe_id}: the image declares "
                                    f"{size[0]}x{size[1]}, its Init said {intrinsics.width}x{intrinsics.height}")
        buf = np.frombuffer(request.image, dtype=np.uint8)
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if bgr is None:
            raise DepthServiceError(f"agent {agent_id} keyframe {request.keyframe_id}: the "
                                    f"{request.image_format} image does not decode")
        if bgr.shape[:2] != (intrinsics.height, intrinsics.width):
            raise DepthServiceError(f"agent {agent_id} keyframe {request.keyframe_id}: image is "
                                    f"{bgr.shape[1]}x{bgr.shape[0]}, its Init said {intrinsics.width}x{intrinsics.height}")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        gt = None
        if getattr(self.model, "uses_ground_truth", False):
            gt = self.ground_truth(agent_id, request.keyframe_id)
            if gt is None:
                raise DepthServiceError(f"agent {agent_id} keyframe {request.keyframe_id}: no true depth for it "
                                        f"(the {getattr(self.model, 'name', 'simulated')} model needs one)")
        est = self.model.estimate(rgb, intrinsics.K, gt_depth=gt)
        d = np.asarray(est.depth, dtype=np.float32)
        if d.shape != rgb.shape[:2]:
            raise DepthServiceError(f"agent {agent_id} keyframe {request.keyframe_id}: the model returned depth "
                                    f"{d.shape}, not the image's {rgb.shape[:2]}")
        d = np.where(np.isfinite(d) & (d > 0), np.minimum(d, _MAX_MM), 0.0).astype(np.float32)
        conf = None if est.confidence is None else np.clip(np.nan_to_num(est.confidence), 0.0, 1.0)
        self.replies += 1
        rep = DepthReply(int(request.keyframe_id), d, conf, self.depth_format)
        mine = self.answered.setdefault(int(agent_id), {})
        if len(mine) < _MAX_KEPT or int(request.keyframe_id) in mine:
            mine[int(request.keyframe_id)] = np.asarray(rep.depth, dtype=np.float32)  # as the agent got it
        return rep

    def depths_for(self, agent_id: int, keyframe_ids) -> dict[int, np.ndarray]:
        """{index into keyframe_ids: depth} for the keyframes this service answered."""
        mine = self.answered.get(int(agent_id), {})
        return {k: mine[int(i)] for k, i in enumerate(keyframe_ids) if int(i) in mine}


class DatasetDepth:
    """The simulator hook of a server process: ``ROOT/<agent name>/`` is the agent's dataset
    folder (cgsim dataset / a distributed mission's export), and the true depth of keyframe id k
    is the depth of its frame k. ``names(agent_id)`` gives an agent's name (the server's registry)."""

    def __init__(self, root: str | Path, names: Callable[[int], str | None]) -> None:
        self.root, self.names = Path(root), names
        if not self.root.is_dir():
            raise ValueError(f"--depth-ground-truth {self.root}: not a folder")
        self._seqs: dict = {}

    def __call__(self, agent_id: int, keyframe_id: int) -> np.ndarray | None:
        from cgsim.datasets import load_sequence

        name = self.names(agent_id)
        if not name:
            return None
        if name not in self._seqs:
            folder = self.root / name
            self._seqs[name] = load_sequence(folder) if folder.is_dir() else None
        seq = self._seqs[name]
        if seq is None or not 0 <= keyframe_id < len(seq):
            return None
        return seq.depth(int(keyframe_id))
