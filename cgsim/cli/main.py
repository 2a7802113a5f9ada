"""The ``cgsim`` command: thin entry points over the library API.

Each subcommand lives in its own module and is imported only when used, so that
``cgsim --help`` and ``cgsim scenes`` start fast (no torch, no numba).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module under cgsim.cli, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "scenes": ("scenes_cmd", "list the built-in scenes with size and description"),
    "dataset": ("dataset_cmd", "render a multi-agent dataset (TUM RGB-D folders with an EuRoC view)"),
    "slam": ("slam_cmd", "run the single-agent SLAM on a TUM-format dataset folder"),
    "server": ("server_cmd", "run the collaboration server (UDP)"),
    "agent": ("agent_cmd", "run one SLAM agent on a dataset against a server"),
    "run": ("run_cmd", "run a mission end to end (deterministic, or --distributed over UDP)"),
    "demo": ("demo_cmd", "the default two-agent apartment mission, with a report (a few minutes)"),
    "eval": ("eval_cmd", "re-score a run folder or a cgsim slam output, or score any TUM trajectory against "
                         "a dataset's ground truth"),
    "compare": ("compare_cmd", "compare run folders (missions, or cgsim slam outputs) side by side, with deltas"),
    "ablate": ("ablate_cmd", "run a mission's ablation variants and print the paper-style table"),
    "sweep": ("sweep_cmd", "run missions x seeds in parallel worker processes, one table"),
}


class CliError(Exception):
    """A user error: printed as one line, exit status 2, no traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cgsim", description="cgsim: a testbed for collaborative monocular-inertial Gaussian-splatting SLAM")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(f"cgsim.cli.{module}")
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from cgsim import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args._module.run(args) or 0)
    except CliError as exc:
        print(f"cgsim {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, FileNotFoundError) as exc:
        # Library errors name the bad file/field; show them without a traceback.
        if os.environ.get("CGSIM_TRACEBACK"):
            raise
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"cgsim {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cgsim {args.command}: interrupted; partial outputs were kept", file=sys.stderr)
        return 130
    except Exception as exc:
        # Anything else still gets one line, not a traceback: cgsim's own errors (a missing
        # model directory, a damaged server state, a run stopped at a bad frame) name what was
        # wrong in their message; a built-in one (OSError: address in use, a directory where a
        # file was expected) gets its type too. CGSIM_TRACEBACK=1 shows the traceback.
        if os.environ.get("CGSIM_TRACEBACK"):
            raise
        print(f"cgsim {args.command}: error: {describe_error(exc)}", file=sys.stderr)
        return 1


def describe_error(exc: BaseException) -> str:
    """One line for an exception: its message, prefixed by its type when that is a built-in one
    (whose message alone, e.g. "[Errno 98] Address already in use", does not say what failed)."""
    msg = str(exc) or "(no message)"
    if type(exc).__module__ == "builtins" or type(exc).__module__.startswith(("socket", "zipfile", "json")):
        return f"{type(exc).__name__}: {msg}"
    return msg


if __name__ == "__main__":
    # Go through the importable module: under ``python -m`` this file is ``__main__``, and the
    # CliError that subcommands import from ``cgsim.cli.main`` would not be the class caught here.
    from cgsim.cli.main import main as _main

    sys.exit(_main())
