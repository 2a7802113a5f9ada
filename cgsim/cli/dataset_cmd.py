"""``cgsim dataset``: render a multi-agent dataset, one TUM RGB-D folder per agent with an EuRoC view (mav0/)."""

from __future__ import annotations

import argparse


DEFAULT_PROFILE = "room-tour"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="apartment", help="scene name (see `cgsim scenes`), apartment-<seed>, or the path of an MJCF (.xml) or mesh (.obj/.glb/.gltf/.ply/.stl/.off) file (docs/realism.md)")
    p.add_argument("--agents", type=int, default=1, help="number of agents (default 1)")
    p.add_argument("--profile", default=None,
                   help="motion profile for every agent, or a comma list, one per agent (square, fast-straight, "
                        f"slow-straight, ego-centric, desk-sweep, room-tour; default {DEFAULT_PROFILE}, which "
                        "needs a scene with 2+ rooms such as apartment)")
    p.add_argument("--seconds", type=float, default=10.0, help="duration in seconds (default 10)")
    p.add_argument("--out", required=True, help="output folder; one agent_<i>/ folder per agent")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--fovy", type=float, default=60.0, help="vertical field of view, degrees")
    p.add_argument("--fps", type=float, default=10.0, help="camera rate, Hz")
    p.add_argument("--imu-rate", type=float, default=200.0, help="IMU rate, Hz")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-noise", action="store_true", help="noise-free and bias-free IMU")
    p.add_argument("--no-shake", action="store_true", help="no head bob or hand shake")
    p.add_argument("--time-offset", type=float, default=0.0, help="camera-IMU time offset t_imu = t_cam + offset (s)")
    p.add_argument("--trajectory", action="append", default=[], metavar="[AGENT=]FILE",
                   help="replay a TUM trajectory file for every agent, or agent_<i>=FILE for one (repeatable)")
    p.add_argument("--preset", default=None,
                   help="sensor realism preset: clean, phone or harsh (docs/realism.md); default off")
    p.add_argument("--no-depth", action="store_true", help="do not write depth PNGs")
    p.add_argument("--overwrite", action="store_true",
                   help="replace recordings already in the agent folders (default: refuse)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_trajectories(values: list[str], n_agents: int) -> dict[int, str]:
    """Map agent index -> TUM file from the --trajectory options."""
    from pathlib import Path

    from cgsim.cli.main import CliError

    out: dict[int, str] = {}
    for v in values:
        if "=" in v:
            name, path = v.split("=", 1)
            if not name.startswith("agent_") or not name[6:].isdigit():
                raise CliError(f"--trajectory {v!r}: expected agent_<i>=FILE")
            idx = int(name[6:])
            if idx >= n_agents:
                raise CliError(f"--trajectory {v!r}: there are only {n_agents} agents (agent_0..agent_{n_agents - 1})")
            targets = [idx]
        else:
            path, targets = v, list(range(n_agents))
        if not Path(path).is_file():
            raise CliError(f"--trajectory: file not found: {path}")
        for i in targets:
            out[i] = path
    return out


def config_from_args(args: argparse.Namespace):
    from cgsim.cli.main import CliError
    from cgsim.sim.world import AgentSpec, WorldConfig
    from cgsim.types import ImuNoise

    if args.agents < 1:
        raise CliError(f"--agents must be >= 1, got {args.agents}")
    profiles = [p.strip() for p in (args.profile or DEFAULT_PROFILE).split(",") if p.strip()]
    if len(profiles) == 1:
        profiles *= args.agents
    if len(profiles) != args.agents:
        raise CliError(f"--profile lists {len(profiles)} profiles for {args.agents} agents")
    from cgsim.sim.profiles import list_profiles

    known = list_profiles()
    for p in profiles:
        if p not in known:
            raise CliError(f"--profile: unknown profile {p!r}; known: {', '.join(known)}")
    files = parse_trajectories(args.trajectory, args.agents)
    agents = tuple(AgentSpec(f"agent_{i}", None if i in files else profiles[i], files.get(i))
                   for i in range(args.agents))
    try:
        return WorldConfig(scene=args.scene, agents=agents, duration_s=args.seconds, width=args.width,
                           height=args.height, fovy_deg=args.fovy, fps=args.fps, imu_rate_hz=args.imu_rate,
                           imu_noise=None if args.no_noise else ImuNoise(), shake=not args.no_shake,
                           time_offset_s=args.time_offset, seed=args.seed, preset=args.preset)
    except (ValueError, KeyError) as exc:
        raise CliError(exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)) from exc


def run(args: argparse.Namespace) -> int:
    from cgsim.sim.export import export_dataset

    from cgsim.cli.main import CliError

    config = config_from_args(args)
    try:
        summary = export_dataset(config, args.out, write_depth=not args.no_depth, progress=not args.quiet,
                                 overwrite=args.overwrite)
    except FileExistsError as exc:
        raise CliError(f"{exc}; pass --overwrite to replace it, or choose another --out") from None
    except ValueError as exc:
        if args.profile is None and not args.trajectory and DEFAULT_PROFILE in str(exc):
            # the user never named a profile: say where the failing one came from
            raise CliError(f"{exc} ({DEFAULT_PROFILE} is --profile's default; scene {args.scene!r} needs "
                           f"another, e.g. --profile square or desk-sweep)") from None
        raise
    written = summary["frames_written"]
    dropped = sum(summary["frames"] - n for n in written)
    frames = f"{summary['frames']} frames" if not dropped else \
        f"{'/'.join(str(n) for n in written)} of {summary['frames']} frames ({dropped} dropped by the realism preset)"
    print(f"wrote {frames} x {summary['agents']} agents to {args.out} "
          f"({summary['seconds']:.1f} s, {summary['agent_frames_per_s']:.0f} agent-frames/s)")
    return 0
