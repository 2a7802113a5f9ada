"""``cgsim run MISSION --out DIR [--distributed]``: a whole mission, scored, with a report.

MISSION is a YAML file or the name of a shipped mission (``missions/<name>.yaml``; list them
with ``cgsim run --list``). Deterministic by default (one process, simulation time, the same
numbers for the same seed); ``--distributed`` runs the server and every agent as separate
processes over UDP on 127.0.0.1 on the wall clock (docs/missions.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("mission", nargs="?", help="mission file or shipped mission name")
    p.add_argument("--out", default=None, help="run folder (default: the mission's output, else runs/<name>)")
    p.add_argument("--distributed", action="store_true", help="server and agents as processes over UDP")
    p.add_argument("--seed", type=int, default=None, help="override the mission's seed")
    p.add_argument("--duration", type=float, default=None, help="override duration_s")
    p.add_argument("--no-report", action="store_true", help="skip report.md and the figures")
    p.add_argument("--no-record", action="store_true", help="skip recording.rrd")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--list", action="store_true", help="list the shipped missions and exit")


def overrides(args) -> dict:
    kw = {}
    if getattr(args, "seed", None) is not None:
        kw["seed"] = int(args.seed)
    if getattr(args, "duration", None) is not None:
        kw["duration_s"] = float(args.duration)
    return kw


def _say_if_replacing(run_dir: Path) -> None:
    """A run folder that already holds a run is replaced (re-running a mission into its own folder
    is the usual case); say so, naming what was there, so it is never a surprise."""
    import json
    import sys

    facts = run_dir / "run.json"
    if facts.is_file():
        try:
            old = json.loads(facts.read_text())
            what = f"mission {old.get('mission')!r}, seed {old.get('seed')}" if isinstance(old, dict) else "a run"
        except ValueError:
            what = "a run"
        print(f"cgsim run: note: replacing {what} in {run_dir}", file=sys.stderr)


def print_result(result) -> None:
    import math

    m = result.metrics
    g = m.get("global_ate_rmse_m")
    print(f"mission {m.get('mission')} ({m.get('mode')}): {len(m.get('agents', {}))} agents, "
          f"global ATE {'n/a' if g is None or not math.isfinite(g) else f'{100 * g:.2f} cm'}, "
          f"merged {len(m.get('merged') or [])}/{len(m.get('agents', {}))}, wall {m.get('wall_seconds', 0):.1f} s"
          + (" [INTERRUPTED: partial results]" if m.get("interrupted") else ""))
    for n, a in m.get("agents", {}).items():
        ate = a.get("ate_rmse_m")
        print(f"  {n}: ATE {'n/a' if ate is None or not math.isfinite(ate) else f'{100 * ate:.2f} cm'}, "
              f"PSNR {a.get('psnr_db', float('nan')):.2f} dB, {a.get('keyframes')} KFs, "
              f"up {a.get('bytes_up', 0) / 1000:.1f} KB, down {a.get('bytes_down', 0) / 1000:.1f} KB")
    o = m.get("overlaps") or {}
    at = o.get("at_threshold")
    if at and at.get("true_positives"):
        print(f"  cross-agent overlaps (overlaps.csv): {at['true_positives']} of {o['covisible']} covisible keyframe "
              f"pairs found, precision {at['precision']:.3f}")
    print(f"run folder: {result.run_dir}")
    print(f"metrics:    {result.run_dir / 'metrics.json'}")
    if result.report is not None:
        print(f"report:     {result.report}")
    if result.recording is not None:
        print(f"recording:  {result.recording}  (rerun {result.recording})")


def run(args: argparse.Namespace) -> int:
    from cgsim.cli.main import CliError
    from cgsim.mission import list_missions, load_mission

    if args.list or not args.mission:
        if not args.list:
            raise CliError("MISSION: give a mission file or name (cgsim run --list shows the shipped ones)")
        for n in list_missions():
            print(n)
        return 0
    spec = load_mission(args.mission, **overrides(args))
    _say_if_replacing(spec.run_dir(args.out, distributed=args.distributed))
    record = False if args.no_record else None
    if args.distributed:
        from cgsim.mission.distributed import run_distributed

        result = run_distributed(spec, args.out, progress=not args.quiet, report=not args.no_report,
                                 record=record)
    else:
        from cgsim.mission.deterministic import run_mission

        result = run_mission(spec, args.out, progress=not args.quiet, report=not args.no_report, record=record)
    print_result(result)
    return 130 if result.interrupted else 0
