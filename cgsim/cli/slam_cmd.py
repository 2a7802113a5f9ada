"""``cgsim slam``: the single-agent SLAM on a TUM-format dataset folder."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="a TUM-format folder (cgsim's agent_<i>/ or a real TUM sequence)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", help="YAML file overriding SLAM parameters (see docs/slam.md)")
    p.add_argument("--depth-model", default=None,
                   help="metric depth model: simulated, oracle, depth-pro, depth-anything-v2 (default: the "
                        "config's depth.model, simulated)")
    p.add_argument("--motion-prior", default=None, choices=["imu", "constant-velocity"],
                   help="default: the config's motion_prior.kind, imu")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--stream-rate", type=float, default=None, metavar="R",
                   help="feed frames no faster than their timestamps, R times real time (1 = a live "
                        "camera; default: as fast as the agent goes); metrics.json says if it kept up")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cgsim import jsonio
    from cgsim.cli.main import CliError

    if args.stream_rate is not None and not args.stream_rate > 0:
        raise CliError(f"--stream-rate: must be a positive number (1 = real time), got {args.stream_rate}")
    if args.max_frames is not None and args.max_frames < 1:
        raise CliError(f"--max-frames: must be >= 1, got {args.max_frames}")
    if not Path(args.dataset).is_dir():
        raise CliError(f"--dataset: not a folder: {args.dataset}")
    from agents.config import SlamConfig
    from agents.runner import run_slam

    config = SlamConfig.from_yaml(args.config) if args.config else SlamConfig()
    metrics = run_slam(args.dataset, args.out, config, depth_model=args.depth_model,
                       motion_prior=args.motion_prior, progress=not args.quiet, max_frames=args.max_frames,
                       stream_rate=args.stream_rate)
    keys = ["frames", "keyframes", "ate_rmse_m", "ate_rmse_sim3_m", "psnr_db", "ssim", "fps", "peak_rss_mib"]
    print(jsonio.dumps({k: metrics.get(k) for k in keys}, indent=2))
    print(f"outputs in {args.out}")
    return 0
