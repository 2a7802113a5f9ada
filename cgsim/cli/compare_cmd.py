"""``cgsim compare DIR1 DIR2 [DIR...]``: run folders side by side, with deltas against the first."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+", help="two or more run folders (metrics.json)")
    p.add_argument("--out", default=None, help="also write the table to this Markdown file")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from cgsim.cli.main import CliError
    from cgsim.mission.report import compare_table

    if len(args.run_dirs) < 2:
        raise CliError("give at least two run folders")
    runs = {}
    for d in args.run_dirs:
        p = Path(d) / "metrics.json"
        if not p.is_file():
            raise CliError(f"{d}: no metrics.json (run `cgsim eval {d}` first?)")
        name = Path(d).name
        while name in runs:
            name += "'"
        try:
            m = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise CliError(f"{p}: not readable JSON ({exc})") from None
        if not isinstance(m, dict) or not isinstance(m.get("agents", {}), dict):
            raise CliError(f"{p}: not a cgsim metrics.json (expected a mapping with an 'agents' mapping)")
        runs[name] = m
    table = compare_table(runs)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 0
