"""One monocular-inertial Gaussian-splatting SLAM agent: prior -> tracking -> keyframing -> mapping.

    agent = SlamAgent(config, intrinsics, T_cam_imu, depth_model)
    for frame in seq.frames():
        T_world_cam = agent.process(frame, gt=seq.ground_truth(frame.index))   # gt only for oracle/simulated depth

The estimate lives in the first camera's frame (identity at frame 0). Ground truth is
forwarded *only* to a depth model with ``uses_ground_truth = True`` (DESIGN.md).

Non-keyframe poses are stored relative to their reference keyframe, so when local BA moves a
keyframe, :attr:`SlamAgent.trajectory` moves the frames tracked from it too.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from cgsim.geometry import se3_inverse
from cgsim.types import CameraIntrinsics, Frame, GroundTruth

from .config import SlamConfig
from .keyframer import KeyframeDecision, Keyframer
from .mapper import Keyframe, Mapper
from .motion_prior import make_motion_prior
from .tracker import Tracker

__all__ = ["SlamAgent", "FrameRecord", "StageTimer"]


class StageTimer:
    """Cumulative wall and CPU time per named stage (CPU = this thread's, time.thread_time).

    ``stats()`` -> {stage: {"calls", "wall_s", "cpu_s", "wall_ms_per_call", "cpu_ms_per_call"}}.
    """

    def __init__(self) -> None:
        self._acc: dict[str, list[float]] = {}

    @contextmanager
    def __call__(self, name: str):
        w0, c0 = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            a = self._acc.setdefault(name, [0, 0.0, 0.0])
            a[0] += 1
            a[1] += time.perf_counter() - w0
            a[2] += time.thread_time() - c0

    def stats(self) -> dict:
        return {k: {"calls": int(n), "wall_s": w, "cpu_s": c, "wall_ms_per_call": 1e3 * w / max(n, 1),
                    "cpu_ms_per_call": 1e3 * c / max(n, 1)} for k, (n, w, c) in self._acc.items()}


@dataclass
class FrameRecord:
    """Per-frame bookkeeping: reference keyframe position in ``keyframes`` and pose relative to it."""

    index: int
    t: float
    ref_kf: int
    T_kf_cam: np.ndarray
    T_prior: np.ndarray
    is_keyframe: bool
    decision: str


class SlamAgent:
    """The SLAM agent (module docstring). ``depth_model`` is a cgsim.models.depth.DepthEstimator."""

    def __init__(self, config: SlamConfig, intrinsics: CameraIntrinsics, T_cam_imu: np.ndarray | None,
                 depth_model, motion_prior: str | None = None):
        self.cfg = config
        self.intr = intrinsics
        self.T_cam_imu = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
        self.depth_model = depth_model
        torch.manual_seed(config.seed)
        torch.set_flush_denormal(True)
        if config.torch_threads > 0 and torch.get_num_threads() != config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        self.timer = StageTimer()
        kind = motion_prior or config.motion_prior.kind
        self.motion_prior_kind = kind
        self.prior = make_motion_prior(kind, self.T_cam_imu, config.motion_prior)
        self.tracker = Tracker(config.tracking, intrinsics, config.render_backend)
        self.keyframer = Keyframer(config.keyframe, intrinsics)
        self.mapper = Mapper(config.mapping, intrinsics, config.render_backend, seed=config.seed)
        self.records: list[FrameRecord] = []
        self.depth_calls = 0
        self.last_track = None
        self._lock = threading.RLock()
        # mapping.threaded_preempt: set while this (the tracking) thread waits for or holds the
        # map lock; the mapping thread then ends its keyframe schedule at the next step
        self._claim_event = threading.Event()
        self._claims = 0
        self._claims_lock = threading.Lock()
        # threaded mapping: keyframe schedules started, completed, dropped unstarted (preempt), steps run
        self.preempt_stats = {"schedules": 0, "completed": 0, "dropped": 0, "steps": 0}
        self._worker: threading.Thread | None = None
        self._queue: list[Keyframe] = []
        self._stop = False
        self._snapshot = None  # threaded mapping: the map tracking renders (published per step)
        self._kf_template = None  # tracking.gn_template="keyframe": the last keyframe as template
        self._kf_template_kf = None  # ... and the keyframe it was built from (its pose moves in BA)
        self.scale_corrections: list[dict] = []  # world rescales applied (scale_init, scale anchor): {frame, scale}
        # tracking.vignetting_compensation: keyframe index -> (raw rgb, exposure gain, vignette
        # params it was corrected with), so early keyframes can be re-corrected
        self._kf_raw: dict[int, tuple] = {}
        # mapping.deferred_insertion: the keyframe insertion running in its helper thread
        # (thread, [exception]) until the next frame, finish() or an accessor joins it
        self._insertion: tuple[threading.Thread, list] | None = None
        self._last_T: np.ndarray | None = None  # the pose process() last returned
        self._anchor_due = False  # a joined insertion's scale anchor, not yet taken (deferred_insertion)

    # ---------------------------------------------------------------- accessors

    @property
    def gmap(self):
        """The agent's Gaussian map (cgsim.splat.GaussianMap)."""
        self._join_insertion()
        return self.mapper.gmap

    @property
    def keyframes(self) -> list[Keyframe]:
        """Keyframes in insertion order: index, t, T_world_cam (BA-refined), rgb, depth."""
        self._join_insertion()
        return self.mapper.keyframes

    @property
    def keyframe_ids(self) -> list[int]:
        return [kf.index for kf in self.keyframes]

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(t [N] s, T_world_cam [N, 4, 4]) of every processed frame, with BA refinements applied."""
        kfs = self.keyframes
        t = np.array([r.t for r in self.records], dtype=np.float64)
        T = np.stack([kfs[r.ref_kf].T_world_cam @ r.T_kf_cam for r in self.records]) if self.records \
            else np.zeros((0, 4, 4))
        return t, T

    @property
    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        kfs = self.keyframes
        return (np.array([k.t for k in kfs], dtype=np.float64),
                np.stack([k.T_world_cam for k in kfs]) if kfs else np.zeros((0, 4, 4)))

    # ---------------------------------------------------------------- hooks for the collaboration layer

    def force_keyframe(self) -> None:
        self._join_insertion()  # the insertion's set_last_keyframe would clear the flag
        self.keyframer.force_keyframe()

    def set_density(self, s: int, k: int) -> None:
        self._join_insertion()
        self.keyframer.set_density(s, k)

    # ---------------------------------------------------------------- processing

    def _estimate_depth(self, frame: Frame, gt: GroundTruth | None):
        gt_depth = None
        if getattr(self.depth_model, "uses_ground_truth", False) and gt is not None:
            gt_depth = gt.depth
        self.depth_calls += 1
        return self.depth_model.estimate(frame.rgb, self.intr.K, gt_depth=gt_depth)

    @contextmanager
    def _map_lock(self):
        """The map lock, taken by the tracking thread. With ``mapping.threaded_preempt`` the
        mapping thread sees the claim and stops its running keyframe schedule after the step in
        progress, so a keyframe insertion waits one mapping step, not a whole schedule."""
        with self._claims_lock:  # the tracking thread and a deferred insertion both claim
            self._claims += 1
            self._claim_event.set()
        try:
            with self._lock:
                yield
        finally:
            with self._claims_lock:
                self._claims -= 1
                if self._claims == 0:
                    self._claim_event.clear()

    def _insert_keyframe(self, kf: Keyframe) -> None:
        if self.cfg.mapping.threaded:
            # the keyframe is registered (and seeded) before the next frame is tracked (right away,
            # or in the helper thread with deferred_insertion); its optimisation steps run in the
            # background, interleaved with tracking
            with self.timer("mapping"), self._map_lock():
                self.mapper.add_keyframe(kf, optimize=False)
                self._queue.append(kf)
                self._publish()
                self._set_last_kf(kf)
            self._start_worker()
            return
        with self.timer("mapping"):
            self.mapper.add_keyframe(kf, optimize=True)
        self._set_last_kf(kf)

    def _submit_insertion(self, kf: Keyframe) -> None:
        """mapping.deferred_insertion: run :meth:`_insert_keyframe` in a helper thread; the next
        :meth:`process` (or anything that reads the map) joins it first."""
        err: list = []

        def job():
            try:
                self._insert_keyframe(kf)
            except BaseException as e:  # re-raised by _join_insertion, on the caller's thread
                err.append(e)

        th = threading.Thread(target=job, name="cgsim-kf-insert", daemon=True)
        self._insertion = (th, err)
        th.start()

    def _wait_insertion(self) -> None:
        """Wait for a deferred keyframe insertion (no-op without one, or on its own thread) and
        re-raise its error. Its scale anchor is then due (``_anchor_due``)."""
        p = self._insertion
        if p is None or threading.current_thread() is p[0]:
            return
        th, err = p
        with self.timer("insertion_wait"):
            th.join()
        self._insertion = None
        if err:
            # the keyframe frame's record points at a keyframe that never arrived
            if self.records and self.records[-1].ref_kf >= len(self.mapper.keyframes):
                self.records.pop()
            raise err[0]
        self._anchor_due = self.cfg.mapping.scale_anchor

    def _join_insertion(self) -> None:
        """Wait for a deferred keyframe insertion, then apply the scale anchor it asks for to the
        last returned pose: what the synchronous path does right after the insertion, one frame
        later. Runs on the thread that joins (tracking, or a caller of an accessor)."""
        self._wait_insertion()
        if self._anchor_due:
            self._last_T = self._take_scale_anchor(self._last_T)

    def _take_scale_anchor(self, T: np.ndarray) -> np.ndarray:
        """Apply the world rescale ``mapping.scale_anchor`` asks for now; returns ``T`` rescaled."""
        self._anchor_due = False
        with self._map_lock():
            s = self.mapper.take_scale_anchor()
        return self._apply_scale_correction(s, T) if s is not None else T

    def _set_last_kf(self, kf: Keyframe) -> None:
        with self.timer("keyframe_render"):
            with self._map_lock():
                out = self.mapper.render(kf.T_world_cam)
            dr, op = out.depth.cpu().numpy(), out.opacity.cpu().numpy()
            self.mapper.note_render(kf, dr, op)
            self.keyframer.set_last_keyframe(kf.index, kf.T_world_cam, dr, op)
            if self.cfg.tracking.gn_template == "keyframe":
                self._kf_template = self._keyframe_template(kf, dr, op)
                self._kf_template_kf = kf

    def _current_kf_template(self):
        """The keyframe template at its keyframe's current pose: with ``mapping.threaded`` local BA
        refines the keyframe after the template was built (its depth is in the camera frame)."""
        kt, kf = self._kf_template, self._kf_template_kf
        if kt is None or kf is None:
            return kt
        T = kf.T_world_cam
        if not np.array_equal(T, kt.T_world_kf):
            kt = dataclasses.replace(kt, T_world_kf=np.array(T, dtype=np.float64))
        return kt

    def _keyframe_template(self, kf: Keyframe, dr: np.ndarray, op: np.ndarray):
        """The tracker's keyframe template with the depth ``tracking.gn_keyframe_depth`` names
        (``dr`` is the mapper's render at the keyframe)."""
        src = self.cfg.tracking.gn_keyframe_depth
        if src == "estimate":
            dr = np.asarray(kf.depth, dtype=np.float32)
        elif src == "planar" and not self.cfg.mapping.planar_depth and self.mapper.planar_depth_available:
            with self._map_lock():
                dr = self.mapper.render(kf.T_world_cam, planar=True).depth.cpu().numpy()
        return self.tracker.keyframe_template(kf.T_world_cam, kf.rgb, dr, op)

    def _start_worker(self) -> None:
        if self._worker is not None and self._worker.is_alive():
            return

        preempt = self.cfg.mapping.threaded_preempt
        n_kf = self.cfg.mapping.iterations_per_keyframe
        st = self.preempt_stats

        def loop():
            # steps left of the current keyframe's schedule. After a claim cut it (preempt) they run
            # as a new optimize() call: its coarse-to-fine split, newest-keyframe alternation and
            # BA pose optimiser start afresh, so a cut schedule is not the same as an uncut one
            remaining = 0
            while True:
                while preempt and self._claim_event.is_set():
                    time.sleep(0.0005)  # the tracking thread goes first (a keyframe insertion, a render)
                with self._lock:
                    if self._queue:
                        if preempt:
                            # real time: the newest keyframe's schedule; older unstarted ones are dropped
                            st["dropped"] += len(self._queue) - 1
                            self._queue.clear()
                        else:
                            self._queue.pop(0)
                        remaining = n_kf
                        st["schedules"] += 1
                    elif remaining <= 0:
                        self._worker = None
                        return
                    if self.mapper.stats.steps >= self.cfg.mapping.max_steps:
                        remaining = 0  # the step budget is spent: nothing to run (nor to count)
                        continue
                    # the keyframe's schedule in one call (coarse-to-fine, one BA pose optimiser), as
                    # in the synchronous mode, unless a claim cuts it (preempt); tracking renders
                    # the published snapshot meanwhile
                    with self.timer("mapping_thread"):
                        steps0 = self.mapper.stats.steps
                        self.mapper.optimize(remaining, step_hook=self._publish,
                                             should_stop=self._claim_event.is_set if preempt else None)
                        done = self.mapper.stats.steps - steps0
                    st["steps"] += done
                    remaining = remaining - done if done > 0 else 0  # 0 steps: an empty map
                    if remaining == 0 and done > 0:
                        st["completed"] += 1

        self._worker = threading.Thread(target=loop, name="cgsim-mapper", daemon=True)
        self._worker.start()

    def _publish(self) -> None:
        """Snapshot the map for the tracking thread (a detached copy: Adam updates in place)."""
        self._snapshot = self.mapper.gmap.detach().clone()

    def finish(self) -> None:
        """Wait for background mapping and run the optional final refinement over all keyframes."""
        self._join_insertion()
        w = self._worker
        if w is not None:
            w.join()
        n = self.cfg.mapping.final_iterations
        if n > 0 and self.keyframes:
            with self.timer("final_mapping"):
                self.mapper.optimize(n, keyframes=list(self.keyframes))

    def _inertial_prior(self, frame: Frame) -> bool:
        """Is this frame's prior an IMU prediction (weighted into tracking as a pose term)?
        Constant velocity is too poor a prior for that; so is the IMU without a gyroscope."""
        imu = getattr(frame, "imu", None)
        return (self.motion_prior_kind == "imu" and imu is not None and len(imu) > 0
                and getattr(imu, "gyro", None) is not None)

    def process(self, frame: Frame, gt: GroundTruth | None = None) -> np.ndarray:
        """Track ``frame`` and update the map; returns the T_world_cam estimate [4, 4].

        With ``mapping.deferred_insertion`` a keyframe frame returns before its insertion ends,
        and its returned pose is from before that keyframe's scale anchor (the next frame, or
        any accessor, applies it; the written trajectory carries every rescale).

        ``gt`` is only handed to a depth model that says it uses ground truth.
        """
        self._join_insertion()  # mapping.deferred_insertion: the last keyframe is in the map now
        with self.timer("prior"):
            T_prior = self.prior.predict(frame)
        g_cam = getattr(self.prior, "measured_gravity_cam", None)
        g_w = getattr(self.prior, "gravity_w", None)
        if g_w is not None and np.all(np.isfinite(g_w)) and np.linalg.norm(g_w) > 0:
            self.mapper.gravity_world = np.asarray(g_w, dtype=np.float64) / np.linalg.norm(g_w)
        first = not self.records
        depth_est = None
        if first:
            T = np.eye(4)
            T_prior = np.eye(4)
        else:
            if self.cfg.tracking.depth_every_frame:
                with self.timer("depth"):
                    depth_est = self._estimate_depth(frame, gt)
            inertial = self._inertial_prior(frame)
            if self.cfg.mapping.threaded and self._snapshot is not None:
                # no lock: the mapping thread keeps optimising while this frame is tracked
                with self.timer("tracking"):
                    res = self.tracker.track(self._snapshot, frame.rgb, T_prior,
                                             None if depth_est is None else depth_est.depth,
                                             use_prior=inertial, motion_prior=not inertial,
                                             depth_bias=self.mapper.render_depth_bias,
                                             keyframe=self._current_kf_template())
            else:
                with self.timer("tracking"), self._map_lock():
                    res = self.tracker.track(self.mapper.gmap, frame.rgb, T_prior,
                                             None if depth_est is None else depth_est.depth,
                                             use_prior=inertial, motion_prior=not inertial,
                                             depth_bias=self.mapper.render_depth_bias,
                                             keyframe=self._current_kf_template())
            T = res.T_world_cam
            self.last_track = res
        with self.timer("keyframe_decision"):
            decision: KeyframeDecision = self.keyframer.decide(
                frame.index, T, map_coverage=None if first else res.coverage)
        if decision.is_keyframe:
            if depth_est is None:
                with self.timer("depth"):
                    depth_est = self._estimate_depth(frame, gt)
            rgb = np.asarray(frame.rgb)
            gain = 1.0 if first else float(getattr(res, "exposure_gain", 1.0))
            if not self.cfg.tracking.exposure_compensation:
                gain = 1.0
            # the map keeps one exposure and holds radiance: insert the keyframe gain-corrected
            # (tracking.exposure_compensation) and devignetted (tracking.vignetting_compensation)
            vig = self.tracker.vignette
            raw = rgb
            rgb = self.tracker.photometric_correction(raw, gain)
            kf = Keyframe(frame.index, float(frame.t), T.copy(), rgb,
                          np.asarray(depth_est.depth, dtype=np.float32), depth_est.confidence)
            kf.gravity_cam = None if g_cam is None else np.asarray(g_cam, dtype=np.float64).copy()
            if vig is not None:
                # keyframes inserted before the vignetting estimate settled are re-corrected with
                # the current one (their raw image and exposure gain are kept for that)
                p_now = vig.params.copy()
                kf_raw = self._kf_raw
                with self._map_lock():
                    for old_kf in self.mapper.keyframes:  # not the accessor: it joins an insertion
                        ent = kf_raw.get(old_kf.index)
                        if ent is None:
                            continue
                        raw_o, gain_o, p_o = ent
                        if np.max(np.abs(vig.log_v(np.array([0.25, 1.0]), p_now)
                                         - vig.log_v(np.array([0.25, 1.0]), p_o))) \
                                > self.cfg.tracking.vignetting_recorrect:
                            old_kf.rgb = self.tracker.photometric_correction(raw_o, gain_o, p_now)
                            old_kf._cache.clear()
                            kf_raw[old_kf.index] = (raw_o, gain_o, p_now)
                kf_raw[kf.index] = (raw, gain, p_now)
            ref = len(self.mapper.keyframes)  # its position once inserted (nothing else is pending)
            if self.cfg.mapping.deferred_insertion:
                self._submit_insertion(kf)  # threaded insertion does not refine the pose: T stands
            else:
                self._insert_keyframe(kf)
                T = kf.T_world_cam.copy()  # local BA may have refined it
                self._anchor_due = self.cfg.mapping.scale_anchor  # as a joined deferred insertion
            self.records.append(FrameRecord(frame.index, float(frame.t), ref, np.eye(4),
                                            T_prior, True, decision.reason))
        else:
            ref = len(self.keyframes) - 1
            T_kf = self.keyframes[ref].T_world_cam
            self.records.append(FrameRecord(frame.index, float(frame.t), ref, se3_inverse(T_kf) @ T,
                                            T_prior, False, decision.reason))
        self.prior.update(T, frame.t)
        take = getattr(self.prior, "take_scale_correction", None)
        s = take() if take is not None else None
        if s is not None:
            T = self._apply_scale_correction(float(s), T)
        if self._anchor_due:  # this frame's insertion is done (synchronous, or joined by scale_init above)
            T = self._take_scale_anchor(T)
        self._last_T = T
        return T

    def _apply_scale_correction(self, s: float, T_last: np.ndarray) -> np.ndarray:
        """Scale the world about its origin (the first camera) by ``s``: Gaussian means and
        sizes, keyframe poses and depths, every frame's pose, the keyframer's covisibility
        points and the prior's state (``motion_prior.scale_init``). Returns ``T_last`` scaled."""
        self._wait_insertion()  # deferred_insertion: the keyframe in flight must be rescaled too
        import math

        with self._map_lock():
            with torch.no_grad():
                g = self.mapper.gmap
                g.means.mul_(s)
                g.log_scales.add_(math.log(s))
            for kf in self.mapper.keyframes:
                kf.T_world_cam = kf.T_world_cam.copy()
                kf.T_world_cam[:3, 3] *= s
                kf.depth = (np.asarray(kf.depth) * np.float32(s)).astype(np.float32)
                kf._cache.clear()
            for r in self.records:
                r.T_kf_cam = r.T_kf_cam.copy()
                r.T_kf_cam[:3, 3] *= s
                r.T_prior = r.T_prior.copy()
                r.T_prior[:3, 3] *= s
            if self.keyframer._last_points is not None:
                self.keyframer._last_points = self.keyframer._last_points * s
            self.mapper.scene_extent *= s
            if self.tracker.vignette is not None:
                self.tracker.vignette.rescale(s)  # its frame pairs hold poses and depths
            self.mapper.note_world_rescale(s)
            if self._snapshot is not None:
                self._snapshot = self.mapper.gmap.detach().clone()
            kt = self._kf_template
            if kt is not None:
                T_kf = kt.T_world_kf.copy()
                T_kf[:3, 3] *= s
                self._kf_template = dataclasses.replace(kt, T_world_kf=T_kf,
                                                        depth=(kt.depth * np.float32(s)).astype(np.float32))
        T = np.asarray(T_last, dtype=np.float64).copy()
        T[:3, 3] *= s
        self.prior.rescale(s, T)
        self.scale_corrections.append({"frame": len(self.records) - 1, "scale": s})
        return T
