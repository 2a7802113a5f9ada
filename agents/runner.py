"""Run one agent over a TUM-format dataset folder and write every result beside the resolved config.

    metrics = run_slam("data/apartment/agent_0", "runs/a0", SlamConfig(), depth_model="simulated")

Writes into ``out_dir``: trajectory.txt (TUM, every frame, the rgb.txt timestamps),
keyframes.txt (TUM), map.ply (3DGS PLY), config.yaml (resolved, with the depth model and motion
prior actually used), metrics.json, trajectory.png (top view, estimate vs ground truth) and
recording.rrd (rerun 0.41: images, camera poses, trajectory, map points).
"""

from __future__ import annotations

import math
import resource
import sys
import time
from pathlib import Path

import numpy as np

from cgsim import jsonio

from .agent import SlamAgent
from .config import SlamConfig, save_config

__all__ = ["run_slam", "evaluate_trajectory", "write_trajectories", "accuracy_metrics",
           "write_slam_outputs"]



def _relative(dataset_dir, out) -> str | None:
    """The dataset folder relative to the output folder (None on another drive)."""
    import os

    try:
        return os.path.relpath(Path(dataset_dir).absolute(), Path(out).absolute())
    except ValueError:
        return None


def _peak_rss_mib() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(r) / (1024.0 if sys.platform != "darwin" else 1024.0 * 1024.0)


def evaluate_trajectory(T_est: np.ndarray, T_ref: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """ATE RMSE [m] with SE(3), Sim(3) and first-pose ('origin') alignment (cgsim.eval)."""
    from cgsim.eval import ate, trajectory_diagnostics

    T_est = np.asarray(T_est)
    T_ref = np.asarray(T_ref)
    if valid is not None:
        T_est, T_ref = T_est[valid], T_ref[valid]
    out = {}
    if len(T_est) < 3:
        return {"ate_rmse_m": float("nan"), "ate_rmse_sim3_m": float("nan"), "ate_rmse_origin_m": float("nan"),
                "sim3_scale": float("nan"), "ate_breakdown_sim3": None, "rotation_breakdown_origin": None}
    out["ate_rmse_m"] = float(ate(T_est, T_ref, align="se3").rmse)
    r = ate(T_est, T_ref, align="sim3")
    out["ate_rmse_sim3_m"] = float(r.rmse)
    out["sim3_scale"] = float(getattr(r, "scale", float("nan")))
    out["ate_rmse_origin_m"] = float(ate(T_est, T_ref, align="origin").rmse)
    # cgsim's worlds are z-up; a TUM world's up is unknown (reported anyway)
    out.update(trajectory_diagnostics(T_est, T_ref))
    return out


def speed_metrics(agent: SlamAgent, frames: int, elapsed: float) -> dict:
    """Per-stage speed from the agent's StageTimer: tracking_fps (tracked frames per second of
    tracking wall time; tracking_fps_cpu per CPU second), mapping_ms_per_keyframe (wall and
    CPU, seeding + optimisation + covisibility render), and the whole per-stage table."""
    st = agent.timer.stats()
    tr = st.get("tracking", {"calls": 0, "wall_s": 0.0, "cpu_s": 0.0})
    mp = st.get("mapping", {"calls": 0, "wall_s": 0.0, "cpu_s": 0.0})
    kr = st.get("keyframe_render", {"calls": 0, "wall_s": 0.0, "cpu_s": 0.0})
    th = st.get("mapping_thread", {"calls": 0, "wall_s": 0.0, "cpu_s": 0.0})
    nkf = max(len(agent.keyframes), 1)
    return {
        "tracking_fps": tr["calls"] / tr["wall_s"] if tr["wall_s"] > 0 else float("nan"),
        "tracking_fps_cpu": tr["calls"] / tr["cpu_s"] if tr["cpu_s"] > 0 else float("nan"),
        "tracking_ms_per_frame": 1e3 * tr["wall_s"] / max(tr["calls"], 1),
        "mapping_ms_per_keyframe": 1e3 * (mp["wall_s"] + kr["wall_s"] + th["wall_s"]) / nkf,
        "mapping_cpu_ms_per_keyframe": 1e3 * (mp["cpu_s"] + kr["cpu_s"] + th["cpu_s"]) / nkf,
        "realtime_factor_10hz": (frames / elapsed) / 10.0 if elapsed > 0 else float("nan"),
        "timing": st,
    }


def _imu_scale(seq, t: np.ndarray, T_est: np.ndarray) -> dict | None:
    """The estimate's metric scale as the IMU sees it (cgsim.eval.imu_scale; no ground truth used):
    None without a gyroscope or a known camera-IMU transform, else the fit or the reason it failed."""
    from cgsim.eval import camera_stamps_to_imu_clock, imu_scale_check

    if len(seq.imu) < 2 or seq.imu.gyro is None or not seq.T_cam_imu_known:
        return None
    try:
        # a realism dataset's frame stamps may run on a drifting camera clock (calib.yaml says)
        t_imu = camera_stamps_to_imu_clock(t, seq.camera_time_sync, float(seq.calib.get("time_offset_s", 0.0)))
        return imu_scale_check(t_imu, T_est, seq.imu, seq.T_cam_imu).to_dict()
    except Exception as e:  # too short a run, bad IMU timestamps...: say so, never lose the run's metrics
        return {"error": f"{type(e).__name__}: {e}"}


def _scale_bound(seq, agent: SlamAgent, n: int, sim3_scale: float) -> dict | None:
    """How well the run's metric scale could be known at all (cgsim.eval.scale_observability),
    from the ground truth of its first ``n`` frames: the depth model's run-mean (``simulated``
    only: its scale_sigma / scale_correlation over this run's depth calls), the IMU's Cramér-Rao
    bound for a VIO with a 0.1 deg tracked rotation and with the tilt from the gyro alone, fused,
    the ATE one per cent of scale costs, and how many sigmas the run's Sim(3) scale is off
    (cgsim.eval.scale_observability.run_scale_bound). None without ground truth on every
    frame, or without a gyroscope or a known IMU noise; errors become a reason."""
    from cgsim.eval.scale_observability import depth_error_of, run_scale_bound

    valid = np.asarray(seq.gt_valid[:n], dtype=bool)
    if n < 3 or not valid.all() or seq.imu.gyro is None or not getattr(seq, "imu_noise_known", True):
        return None
    try:
        nz = seq.imu_noise
        return run_scale_bound(np.asarray(seq.timestamps[:n], dtype=np.float64), np.asarray(seq.gt_poses[:n]),
                               accel_noise_density=nz.accel_noise_density, gyro_noise_density=nz.gyro_noise_density,
                               accel_random_walk=nz.accel_random_walk, **depth_error_of(agent.depth_model),
                               depth_calls=int(getattr(agent, "depth_calls", 0) or 0), sim3_scale=sim3_scale,
                               imu_used=agent.cfg.motion_prior.kind == "imu")
    except Exception as e:  # never lose the run's metrics
        return {"error": f"{type(e).__name__}: {e}"}


def _render_metrics(agent: SlamAgent) -> dict:
    """PSNR / SSIM of the final map rendered at every keyframe's (refined) pose."""
    from cgsim.eval import psnr, ssim

    ps, ss = [], []
    for kf in agent.keyframes:
        out = agent.mapper.render(kf.T_world_cam)
        img = out.color.clamp(0, 1).cpu().numpy().astype(np.float64)
        ref = kf.rgb.astype(np.float64) / 255.0
        ps.append(psnr(img, ref))
        ss.append(ssim(img, ref))
    return {"psnr_db": float(np.mean(ps)) if ps else float("nan"),
            "ssim": float(np.mean(ss)) if ss else float("nan")}


def write_trajectories(out: Path, agent: SlamAgent) -> tuple[np.ndarray, np.ndarray]:
    """out/trajectory.txt (every processed frame, at its rgb.txt stamp) and out/keyframes.txt, TUM,
    T_world_cam with world = the first camera: what ``cgsim slam`` and ``cgsim agent`` write, so
    ``cgsim eval OUT`` and other tools read both the same. Returns the trajectory (t, T)."""
    from cgsim.datasets import write_tum_trajectory

    t, T_est = agent.trajectory
    write_tum_trajectory(out / "trajectory.txt", t, T_est, header="cgsim SLAM estimate, T_world_cam, world = first camera")
    tk, Tk = agent.keyframe_trajectory
    write_tum_trajectory(out / "keyframes.txt", tk, Tk, header="cgsim SLAM keyframes, T_world_cam")
    return t, T_est


def accuracy_metrics(seq, agent: SlamAgent, t: np.ndarray, T_est: np.ndarray) -> dict:
    """The scores of a run's first len(t) frames: ATE against the dataset's ground truth
    (evaluate_trajectory; NaN without one), PSNR / SSIM of the map at the keyframes, and the IMU
    scale check (no ground truth). The first keys of ``cgsim slam``'s metrics.json."""
    n = len(t)
    metrics: dict = {}
    try:
        metrics.update(evaluate_trajectory(T_est, np.asarray(seq.gt_poses[:n]),
                                           np.asarray(seq.gt_valid[:n], dtype=bool)))
    except Exception as e:  # evaluation must not lose the run's outputs
        metrics.update({"ate_rmse_m": float("nan"), "ate_rmse_sim3_m": float("nan"), "ate_error": str(e)})
    metrics.update(_render_metrics(agent))
    metrics["imu_scale"] = _imu_scale(seq, t, T_est)
    metrics["scale_bound"] = _scale_bound(seq, agent, n, float(metrics.get("sim3_scale", float("nan"))))
    return metrics


def write_slam_outputs(out_dir: str | Path, agent: SlamAgent, seq, dataset_dir: str | Path, depth_model) -> dict:
    """The outputs of an agent run outside :func:`run_slam` (``cgsim agent --out``): trajectory.txt,
    keyframes.txt and map.ply as run_slam writes them, and a metrics.json with accuracy_metrics and
    what produced them (no speed or memory figures). The dataset is named as in run_slam's, so
    ``cgsim eval OUT`` re-scores it. Returns the metrics."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t, T_est = write_trajectories(out, agent)
    agent.gmap.to_ply(out / "map.ply")
    metrics = accuracy_metrics(seq, agent, t, T_est)
    metrics.update({"frames": len(t), "keyframes": len(agent.keyframes), "gaussians": len(agent.gmap),
                    "depth_model": agent.cfg.depth.model,
                    "depth_model_uses_ground_truth": bool(getattr(depth_model, "uses_ground_truth", False)),
                    "motion_prior": agent.motion_prior_kind, "dataset": str(Path(dataset_dir).absolute()),
                    "dataset_relative": _relative(dataset_dir, out), "dataset_notes": list(seq.notes)})
    (out / "metrics.json").write_text(jsonio.dumps(metrics, indent=2))
    return metrics


class _Recorder:
    """Offline rerun recording (rerun-sdk 0.41): rr.RecordingStream(...).save(path)."""

    def __init__(self, path: Path, intr, enabled: bool = True):
        self.rec = None
        if not enabled:
            return
        try:
            import rerun as rr
        except ImportError:  # pragma: no cover
            return
        self.rr = rr
        self.rec = rr.RecordingStream("cgsim")
        self.rec.save(str(path))
        self.intr = intr
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self.path_pts: list[np.ndarray] = []
        self._pinhole = False

    def frame(self, i: int, t: float, T: np.ndarray, rgb: np.ndarray, is_kf: bool) -> None:
        """Log one frame sparsely: the camera pose every frame (a few bytes); the JPEG image,
        the trajectory so far and the keyframe marker only at keyframes."""
        if self.rec is None:
            return
        from cgsim.geometry import quat_wxyz_to_xyzw, rotmat_to_quat

        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(i))
        rec.set_time("time", duration=float(t))
        q = quat_wxyz_to_xyzw(rotmat_to_quat(T[:3, :3]))
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], quaternion=rr.Quaternion(xyzw=q)))
        self.path_pts.append(T[:3, 3].copy())
        if not is_kf:
            return
        if not self._pinhole:
            rec.log("world/camera/image", rr.Pinhole(image_from_camera=self.intr.K, width=self.intr.width,
                                                     height=self.intr.height), static=True)
            self._pinhole = True
        rec.log("world/camera/image", rr.Image(rgb).compress(jpeg_quality=85))
        rec.log("world/trajectory", rr.LineStrips3D([np.asarray(self.path_pts)], colors=[[255, 128, 0]]))
        rec.log("world/keyframes", rr.Points3D(np.asarray(self.path_pts[-1:]), radii=0.02,
                                               colors=[[0, 160, 255]]))

    def final(self, gmap, T_traj: np.ndarray, T_gt: np.ndarray | None) -> None:
        if self.rec is None:
            return
        rr, rec = self.rr, self.rec
        if len(gmap):
            pts = gmap.means.detach().cpu().numpy()
            col = np.clip(gmap.colors.detach().cpu().numpy(), 0, 1)
            keep = gmap.opacities.detach().cpu().numpy() > 0.3
            rec.log("world/map", rr.Points3D(pts[keep], colors=col[keep], radii=0.005), static=True)
        rec.log("world/trajectory_final", rr.LineStrips3D([T_traj[:, :3, 3]], colors=[[255, 128, 0]]), static=True)
        if T_gt is not None and len(T_gt):
            rec.log("world/ground_truth", rr.LineStrips3D([T_gt[:, :3, 3]], colors=[[80, 80, 80]]), static=True)
        rec.flush()


def _stream_stats(latency: list[float], t: np.ndarray, rate: float) -> dict:
    """How a paced run kept up: latency median / p90 / max [s], frames whose pose came after the
    next frame was due (all, and after the run's first wall second: start-up, numba cache loads),
    and the largest such lag."""
    lat = np.asarray(latency, dtype=np.float64)
    if lat.size == 0:
        return {"rate": float(rate), "latency_median_s": float("nan"), "latency_p90_s": float("nan"),
                "latency_max_s": float("nan"), "frames_late": 0, "frames_late_after_1s": 0, "max_lag_s": 0.0}
    period = np.diff(t) / rate                       # until the next frame is due
    lag = lat[:-1] - period
    after = (t[:-1] - t[0]) / rate >= 1.0            # one second of wall time into the run
    return {"rate": float(rate), "latency_median_s": float(np.median(lat)),
            "latency_p90_s": float(np.percentile(lat, 90)), "latency_max_s": float(lat.max()),
            "frames_late": int((lag > 0).sum()), "frames_late_after_1s": int(((lag > 0) & after).sum()),
            "max_lag_s": float(max(lag.max(), 0.0)) if len(lag) else 0.0}


def run_slam(dataset_dir: str | Path, out_dir: str | Path, config: SlamConfig | None = None,
             depth_model: str | None = None, motion_prior: str | None = None, progress: bool = True,
             max_frames: int | None = None, record: bool = True, stream_rate: float | None = None) -> dict:
    """Run :class:`SlamAgent` over ``dataset_dir`` and write the outputs (module docstring) to ``out_dir``.

    depth_model / motion_prior override the config (None keeps the config's); the resolved
    config is saved. Returns the metrics dict (also metrics.json): ate_rmse_m (SE(3)),
    ate_rmse_sim3_m, ate_rmse_origin_m, psnr_db, ssim, frames, keyframes, fps, peak_rss_mib,
    plus which models produced the result.

    stream_rate: feed the frames no faster than their timestamps allow, sped up by this factor
    (1.0 = a live camera; None = as fast as the agent goes, the default). A live stream gives
    ``mapping.threaded`` the idle time between frames; metrics.json then says whether the agent
    kept up (``stream``: frames it finished after the next one was due, the largest lag).
    """
    from cgsim.datasets import load_sequence
    from cgsim.models.depth import depth_model_from_config

    if stream_rate is not None and not (math.isfinite(stream_rate) and stream_rate > 0):
        raise ValueError(f"stream_rate: must be a positive number (1.0 = real time), got {stream_rate!r}")
    cfg = config or SlamConfig()
    if depth_model is not None:
        cfg = cfg.replace(depth={"model": depth_model})
    if motion_prior is not None:
        cfg = cfg.replace(motion_prior={"kind": motion_prior.replace("-", "_")})
    out = Path(out_dir)
    seq = load_sequence(dataset_dir)  # first: a bad dataset path leaves no empty out_dir behind
    out.mkdir(parents=True, exist_ok=True)
    notes = list(seq.notes)  # what the loader assumed or found missing: said, and kept in metrics.json
    if cfg.motion_prior.kind == "imu" and len(seq.imu) == 0:
        notes.append("motion prior 'imu' without IMU samples: it predicts with constant velocity")
    if len(seq) and not np.any(seq.gt_valid) and (Path(dataset_dir) / "groundtruth.txt").is_file():
        notes.append("no frame has a ground-truth pose (check that groundtruth.txt and rgb.txt use the same "
                     "clock and unit, seconds): the ATE is not computed")
    for note in notes:
        print(f"cgsim slam: note: {note}", file=sys.stderr)
    model = depth_model_from_config(cfg.depth)
    save_config(cfg, out / "config.yaml")

    agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, model, motion_prior=cfg.motion_prior.kind)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    rec = _Recorder(out / "recording.rrd", seq.intrinsics, enabled=record)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="slam", unit="frame")
    t0, c0 = time.perf_counter(), time.process_time()
    rec_s = 0.0
    t_first = None
    latency: list[float] = []  # stream_rate: frame i's pose out minus frame i's due time
    # A bad frame later in the folder, a failed model call or Ctrl-C must not lose the frames
    # already tracked: the loop stops, the outputs below cover what was processed, and the
    # cause is raised again at the end (SlamRunStopped, or the KeyboardInterrupt itself).
    stop: BaseException | None = None
    try:
        for i in range(n):
            frame = seq.frame(i)
            if stream_rate is not None:
                t_first = frame.t if t_first is None else t_first
                due = t0 + (frame.t - t_first) / stream_rate  # when a live camera would deliver it
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            gt = seq.ground_truth(i) if model.uses_ground_truth else None
            T = agent.process(frame, gt)
            if stream_rate is not None:
                latency.append(time.perf_counter() - due)
            r0 = time.perf_counter()
            rec.frame(i, frame.t, T, frame.rgb, agent.records[-1].is_keyframe)
            rec_s += time.perf_counter() - r0
            if bar is not None:
                bar.update(1)
                if agent.records[-1].is_keyframe:
                    # the mapper's own counts: the agent's accessors would wait for a deferred insertion
                    bar.set_postfix(kf=len(agent.mapper.keyframes), gauss=len(agent.mapper.gmap), refresh=False)
    except (Exception, KeyboardInterrupt) as exc:
        stop = exc
    try:
        agent.finish()
    except (Exception, KeyboardInterrupt) as exc:  # a failed deferred insertion, or Ctrl-C while joining
        if stop is None:
            stop = exc
    elapsed = time.perf_counter() - t0
    cpu = time.process_time() - c0
    if bar is not None:
        bar.close()
    if stop is not None:
        # the frames whose poses exist; frame n is the first not in the outputs (the frame that
        # failed is in them when it failed after its pose, e.g. in the recorder)
        n = len(agent.records)
        if n == 0:
            if isinstance(stop, KeyboardInterrupt):
                raise stop
            raise SlamRunStopped(f"stopped at frame 0 of {dataset_dir}, before any frame was "
                                 f"tracked: {_describe(stop)}") from stop

    t, T_est = write_trajectories(out, agent)
    agent.gmap.to_ply(out / "map.ply")

    valid = np.asarray(seq.gt_valid[:n], dtype=bool)
    T_gt = np.asarray(seq.gt_poses[:n])
    metrics = accuracy_metrics(seq, agent, t, T_est)
    metrics.update({
        "frames": n,
        # a run stopped early (a bad frame, an error, Ctrl-C): where, and why; the outputs
        # cover the frames before it
        "stopped": None if stop is None else {"at_frame": n, "reason": _describe(stop)},
        "keyframes": len(agent.keyframes),
        "gaussians": len(agent.gmap),
        "fps": n / elapsed if elapsed > 0 else float("nan"),
        # stream_rate runs: the pacing and whether the agent kept up with it (None: unpaced)
        # latency: a frame's pose out minus its due time (a frame that came while the agent was
        # busy waits for it); late: the pose came after the next frame was due
        # (a run stopped inside a frame's processing has that frame's pose but not its latency)
        "stream": _stream_stats(latency, np.asarray(seq.timestamps[:len(latency)], dtype=np.float64), stream_rate)
        if stream_rate is not None else None,
        "seconds": elapsed,
        "cpu_seconds": cpu,
        "fps_cpu": n / cpu if cpu > 0 else float("nan"),
        **speed_metrics(agent, n, elapsed),
        "recording_s": rec_s,
        "peak_rss_mib": _peak_rss_mib(),
        "depth_model": cfg.depth.model,
        "depth_model_uses_ground_truth": bool(model.uses_ground_truth),
        "depth_calls": agent.depth_calls,
        "motion_prior": cfg.motion_prior.kind,
        # motion_prior.scale_init: the estimate (scale, std, chi2, intervals, applied) or None
        "scale_init": getattr(agent.prior, "scale_estimate", None),
        # world rescales applied (scale_init, mapping.scale_anchor): their count and product
        "scale_corrections": {"count": len(agent.scale_corrections),
                              "product": float(np.prod([c["scale"] for c in agent.scale_corrections]))
                              if agent.scale_corrections else 1.0},
        "tracking_method": cfg.tracking.method,
        "tracking_template": cfg.tracking.gn_template,
        # mapping.threaded: keyframe schedules started / completed / dropped unstarted
        # (threaded_preempt) and mapping steps run in the thread; None when synchronous
        "mapping_schedules": dict(agent.preempt_stats, preempt=bool(cfg.mapping.threaded_preempt))
        if cfg.mapping.threaded else None,
        "mapping_steps": agent.mapper.stats.steps,
        "dataset": str(Path(dataset_dir).absolute()),  # absolute: `cgsim eval OUT` from any folder
        "dataset_relative": _relative(dataset_dir, out),  # and relative to OUT: a moved project folder
        "dataset_notes": notes,
    })
    (out / "metrics.json").write_text(jsonio.dumps(metrics, indent=2))
    try:
        from cgsim.eval import plot_trajectories_topview
        from cgsim.eval import align_trajectory

        T_al = T_est
        if valid.sum() >= 3:
            T_al, _, _ = align_trajectory(T_est[valid], T_gt[valid], "se3")
        plot_trajectories_topview(out / "trajectory.png", {"estimate (SE3-aligned)": T_al},
                                  {"ground truth": T_gt[valid]}, title=f"{Path(dataset_dir).name}")
    except Exception as e:  # pragma: no cover - plotting is best effort
        metrics["plot_error"] = str(e)
    # align the estimate into the ground-truth world for the recording only
    rec.final(agent.gmap, T_est, None)
    if isinstance(stop, KeyboardInterrupt):
        raise stop
    if stop is not None:
        raise SlamRunStopped(f"stopped at frame {n} of {dataset_dir}: {_describe(stop)}; the {n} frames "
                             f"before it are scored and written to {out} (trajectory.txt, map.ply, "
                             "metrics.json)") from stop
    return metrics


class SlamRunStopped(RuntimeError):
    """A SLAM run that stopped before its last frame; its outputs cover the frames before."""


def _describe(exc: BaseException) -> str:
    return "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else (str(exc) or type(exc).__name__)
