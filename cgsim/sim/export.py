"""Render a :class:`WorldConfig` to disk: one TUM RGB-D folder per agent, with its EuRoC view (mav0/)."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

from cgsim.sim.world import World, WorldConfig


def export_dataset(config: WorldConfig, out_dir: str | Path, write_depth: bool = True,
                   progress: bool = True, overwrite: bool = False) -> dict:
    """Write ``out_dir/agent_<i>/`` folders (layout in docs/datasets.md).

    A folder that already holds a recording raises FileExistsError before anything is
    rendered, unless ``overwrite``. Returns a summary dict: agents, frames (rendered per
    agent), frames_written (per agent: a realism preset's dropped frames are not written),
    seconds (wall clock), agent_frames_per_s.
    """
    from tqdm import tqdm

    from cgsim import __version__
    from cgsim.datasets.writer import DatasetWriter, scene_depth_scale

    out_dir = Path(out_dir)
    if not overwrite:
        for spec in config.agents:
            if (out_dir / spec.name / "rgb.txt").exists():
                raise FileExistsError(f"{out_dir / spec.name} already holds a recording (rgb.txt)")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with World(config) as world:
        writers = []
        for i, spec in enumerate(config.agents):
            extra = {
                "scene": config.scene,
                "profile": spec.profile if spec.profile is not None else "replay",
                "seed": config.seed,
                "fps": config.fps,
                "imu_rate_hz": config.imu_rate_hz,
                "time_offset_s": config.time_offset_s,
                "fovy_deg": config.fovy_deg,
                "imu_noise_on": config.imu_noise is not None and spec.imu_noise,
                "cgsim_version": __version__,
                # TUM's 5000 unless the scene is deeper than 13.1 m (docs/datasets.md)
                "depth_scale": scene_depth_scale(world.model),
            }
            if spec.trajectory_file is not None:
                extra["trajectory_file"] = str(spec.trajectory_file)
            if world.realism is not None:
                extra.update(world.realism.calibration(i))
            writers.append(DatasetWriter(out_dir / spec.name, world.intrinsics, world.T_cam_imu,
                                         world.imus[i].noise, extra_calib=extra, overwrite=overwrite))
        bar = tqdm(total=world.n_frames * len(writers), desc="rendering", unit="frame", disable=not progress)
        failed = False
        try:
            for k in range(world.n_frames):
                for i, w in enumerate(writers):
                    frame, gt = world.frame(i, k)
                    w.add_imu(frame.imu)
                    if gt.extra.get("dropped"):
                        # A dropped frame never reaches the stream; its IMU samples stay.
                        bar.update(1)
                        continue
                    w.add_frame(frame.t, frame.rgb, gt.depth if write_depth else None, gt.T_world_cam)
                    bar.update(1)
        except BaseException:
            failed = True
            raise
        finally:
            bar.close()
            for w in writers:
                # frames written before a failure are kept; a folder that got none is not a recording
                w.discard() if failed and len(w) == 0 else w.close()
        n_frames = world.n_frames
        written = [len(w) for w in writers]
    seconds = time.perf_counter() - t0
    return {"agents": len(config.agents), "frames": n_frames, "frames_written": written, "seconds": seconds,
            "agent_frames_per_s": n_frames * len(config.agents) / max(seconds, 1e-9),
            "config": asdict(config)}
