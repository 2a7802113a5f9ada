"""``cgsim eval DIR``: re-score a run folder from its files (no re-simulation).

Reads the per-agent trajectories and maps, the ground truth saved in the run folder and the
server's merge output; rewrites metrics.json (``--no-write`` only prints) and, unless
``--no-report``, report.md and its figures.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run folder written by cgsim run / demo")
    p.add_argument("--no-write", action="store_true", help="print only; leave metrics.json and report.md alone")
    p.add_argument("--no-report", action="store_true", help="do not rewrite report.md and the figures")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--force", action="store_true",
                   help="write the scores even when a file they need is missing or damaged (default: refuse)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cgsim import jsonio
    from cgsim.cli.main import CliError
    from cgsim.mission.report import metrics_table, pairs_table
    from cgsim.mission.rescore import rescore_run

    d = Path(args.run_dir)
    if not (d / "run.json").is_file():
        raise CliError(f"{d}: not a run folder (no run.json)")
    m = rescore_run(d, write=not args.no_write, report=not (args.no_write or args.no_report), force=args.force)
    if args.json:
        print(jsonio.dumps(m, indent=1))
        return 0
    g = m.get("global_ate_rmse_m")
    print(f"{d}: mission {m.get('mission')} ({m.get('mode')}), global ATE "
          f"{'n/a' if g is None or g != g else f'{100 * g:.2f} cm'}")
    print(metrics_table(m))
    if m.get("pairs"):
        print()
        print(pairs_table(m))
    return 0
