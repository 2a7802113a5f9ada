"""``cgsim compare DIR1 DIR2 [DIR...]``: run folders side by side, with deltas against the first.

Mission run folders (metrics.json with an ``agents`` mapping) get the mission summary and the
per-agent rows; ``cgsim slam`` / ``cgsim agent --out`` folders (a flat metrics.json beside
trajectory.txt) get cgsim.mission.report.SLAM_ROWS. One table holds one kind: mixing them is an error, as is a folder
whose metrics.json is neither (a table of dashes would hide that nothing was read).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+",
                   help="two or more folders with a metrics.json: mission run folders, or cgsim slam --out folders")
    p.add_argument("--out", default=None, help="also write the table to this Markdown file")


def _kind(d, m) -> str:
    """"mission" or "slam", or a CliError naming the file that is neither."""
    from cgsim.cli.main import CliError

    p = d / "metrics.json"
    if isinstance(m, dict) and isinstance(m.get("agents"), dict) and m["agents"]:
        return "mission"
    if isinstance(m, dict) and "agents" not in m and (d / "trajectory.txt").is_file() and "ate_rmse_m" in m:
        return "slam"
    raise CliError(f"{p}: not a cgsim metrics.json (expected a mission's, with an 'agents' mapping, or a "
                   "cgsim slam output's, with ate_rmse_m beside trajectory.txt)")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from cgsim.cli.main import CliError
    from cgsim.mission.report import SLAM_ROWS, compare_table

    if len(args.run_dirs) < 2:
        raise CliError("give at least two run folders")
    runs, kinds = {}, {}
    for d in args.run_dirs:
        d = Path(d)
        if not d.exists():
            raise CliError(f"{d} does not exist")
        if not d.is_dir():
            raise CliError(f"{d} is not a folder")
        p = d / "metrics.json"
        if not p.is_file():
            raise CliError(f"{d}: no metrics.json (run `cgsim eval {d}` first?)")
        name = d.name
        while name in runs:
            name += "'"
        try:
            m = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise CliError(f"{p}: not readable JSON ({exc})") from None
        kinds[d] = _kind(d, m)
        runs[name] = m
    if len(set(kinds.values())) > 1:
        a = next(d for d, k in kinds.items() if k == "mission")
        b = next(d for d, k in kinds.items() if k == "slam")
        raise CliError(f"cannot put a mission run folder ({a}) and a cgsim slam output ({b}) in one table")
    table = compare_table(runs, keys=SLAM_ROWS if "slam" in kinds.values() else None)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 0
