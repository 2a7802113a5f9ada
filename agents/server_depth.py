"""A DepthEstimator that asks the server (depth on the server, as the paper does; ours).

The keyframe image goes up as a ``DepthRequest`` through the agent's CollabClient, the server's
model answers with a ``DepthReply`` (server/depth_service.py). The SLAM agent calls depth
synchronously, so :meth:`ServerDepth.estimate` waits for the reply: ``pump()`` moves the
network on one step (the deterministic mission advances its simulated clock and every node;
a live agent polls its socket) until the reply is there or ``timeout_s`` of the client's clock
has passed. Then the local ``fallback`` model answers instead, and the miss is counted: a
lost server must not stop the agent.

The request's keyframe id is the frame index the caller sets in ``frame_index`` before each
call (the server's simulator hook looks the true depth up by it).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from cgsim.models.depth import DepthEstimate

__all__ = ["ServerDepth"]


class ServerDepth:
    name = "server"

    def __init__(self, client, pump: Callable[[], None], fallback=None, timeout_s: float = 1.0) -> None:
        if not 0 < timeout_s <= 60:
            raise ValueError(f"timeout_s must be in (0, 60] s, got {timeout_s!r}")
        self.client, self.pump, self.fallback, self.timeout_s = client, pump, fallback, float(timeout_s)
        self.frame_index = 0
        self.replies = 0
        self.timeouts = 0
        self.wait_s: list[float] = []  # client-clock seconds from request to reply

    @property
    def uses_ground_truth(self) -> bool:
        # the fallback may be the simulated model: the caller then hands it the true depth
        return bool(getattr(self.fallback, "uses_ground_truth", False))

    def estimate(self, rgb: np.ndarray, K: np.ndarray, *, gt_depth: np.ndarray | None = None) -> DepthEstimate:
        kid = int(self.frame_index)
        clock = self.client.clock
        t0 = clock()
        if self.client.refused is None:  # a server that ended the session answers nothing: no wait
            self.client.request_depth(kid, rgb)
            while True:
                rep = self.client.take_depth(kid)
                if rep is not None and np.shape(rep.depth) == np.shape(rgb)[:2]:
                    self.replies += 1
                    self.wait_s.append(clock() - t0)
                    return DepthEstimate(np.asarray(rep.depth, dtype=np.float32),
                                         None if rep.confidence is None else np.asarray(rep.confidence, np.float32))
                if rep is not None or clock() - t0 >= self.timeout_s or self.client.refused is not None:
                    break  # a reply of another size is not this image's depth
                try:
                    self.pump()
                except Exception:  # noqa: BLE001 - e.g. ServerRefusedError: the local model answers
                    break
            self.client.forget_depth(kid)
        self.timeouts += 1
        if self.fallback is None:
            raise TimeoutError(f"depth on the server: no reply for keyframe {kid} within {self.timeout_s} s")
        return self.fallback.estimate(rgb, K, gt_depth=gt_depth)

    def stats(self) -> dict:
        w = np.asarray(self.wait_s) if self.wait_s else np.zeros(0)
        return {"depth_on_server": True, "depth_replies": self.replies, "depth_timeouts": self.timeouts,
                "depth_wait_median_s": float(np.median(w)) if w.size else None,
                "depth_wait_max_s": float(w.max()) if w.size else None}
