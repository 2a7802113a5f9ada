"""The server process: a UdpEndpoint + CollabServer on the wall clock, until SIGTERM.

    python -m server.service --port 9000 --key-file mission.key --state-dir state/
    cgsim server --port 9000 --key-file mission.key --state-dir state/      (once registered)

Prints ``cgsim server listening on HOST:PORT`` (flushed) when ready, so a caller that asked
for port 0 learns the port. SIGTERM or SIGINT: stop stepping, flush everything to the state
directory (fsynced), exit 0. Whatever arrives on the socket is handled by the server's
guards; the loop itself never exits on input.
"""

from __future__ import annotations

import argparse
import logging
import select
import signal
import sys
import time
from pathlib import Path

log = logging.getLogger("server.service")

__all__ = ["main", "serve", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from cgsim.cli.server_cmd import add_arguments

    p = argparse.ArgumentParser(prog="cgsim server", description="the CGS-SLAM collaboration server (UDP)")
    add_arguments(p)
    return p


def _waiter(channel):
    """wait(timeout): block until the socket is readable or the timeout passes."""
    sock = getattr(getattr(channel, "inner", channel), "_sock", None)
    if sock is None:
        return time.sleep

    def wait(timeout: float) -> None:
        try:
            select.select([sock], [], [], timeout)
        except (OSError, ValueError, InterruptedError):
            time.sleep(timeout)

    return wait


def load_align_config(path: str | Path):
    """server.align_config.AlignConfig from a JSON or YAML file of overrides (missing fields keep
    their defaults; nested sections are mappings). Raises ValueError naming the file and field."""
    import json

    from .align_config import AlignConfig

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"align config {p}: cannot read it ({exc.strerror or exc})") from None
    try:
        d = json.loads(text)
    except ValueError:
        import yaml

        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"align config {p}: neither JSON nor YAML ({exc})") from None
    d = d or {}
    if not isinstance(d, dict):
        raise ValueError(f"align config {p}: top level: expected a mapping, got {d!r}")
    # the same coercion and checks as a mission's align section (MissionSpec.align_config)
    from agents.config import ConfigError, from_dict

    try:
        return from_dict(AlignConfig, d)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ValueError(f"align config {p}: {exc}") from None


def _import_pycolmap_first() -> None:
    """Import pycolmap (the merge's geometry) before our signal handlers are installed.

    Its import installs glog's failure signal handler, SIGTERM included. Imported lazily by the
    first merge that aligns two submaps, it replaced the server's handler: a server that had
    merged two agents died on SIGTERM with a glog stack trace (exit -15) instead of flushing its
    state and exiting 0. Installed after it, ours win."""
    try:
        import pycolmap  # noqa: F401
    except ImportError:  # optional: the geometric aligner reports its absence itself
        pass


def _depth_service(args: argparse.Namespace):
    """server.depth_service.DepthService from --depth-model (and its options), or None."""
    name = getattr(args, "depth_model", None)
    if not name:
        return None
    from cgsim.models.depth import depth_model_names, get_depth_model

    from .depth_service import DatasetDepth, DepthService

    if name not in depth_model_names():
        raise ValueError(f"--depth-model {name!r}: unknown; known: {', '.join(depth_model_names())}")
    kw = {"seed": args.depth_seed} if name == "simulated" else {}
    if getattr(args, "depth_options", None):
        import json

        try:
            opts = json.loads(args.depth_options)
        except ValueError as exc:
            raise ValueError(f"--depth-options: not JSON ({exc})") from None
        if not isinstance(opts, dict):
            raise ValueError(f"--depth-options: expected a JSON mapping, got {opts!r}")
        kw.update(opts)
    if getattr(args, "depth_path", None):
        kw["path"] = args.depth_path
    try:
        model = get_depth_model(name, **kw)
    except (TypeError, ValueError, OSError, RuntimeError) as exc:  # bad options, missing weights
        raise ValueError(f"--depth-model {name}: {exc}") from None
    gt = None
    if getattr(model, "uses_ground_truth", False):
        if not getattr(args, "depth_ground_truth", None):
            raise ValueError(f"--depth-model {name} starts from the true depth: give --depth-ground-truth ROOT "
                             "(ROOT/<agent name>/ the agents' dataset folders)")
        gt = DatasetDepth(args.depth_ground_truth, lambda aid: None)  # names set once the server exists
    return DepthService(model, gt)


def serve(args: argparse.Namespace) -> int:
    """Run the server described by parsed arguments (see cgsim.cli.server_cmd.add_arguments)."""
    from cgsim.cli.server_cmd import load_key_file
    from cgsim.comms import UdpEndpoint

    from .runtime import CollabServer, GlobalMapStage, ServerConfig, make_endpoint

    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    key = load_key_file(args.key_file)
    state = Path(args.state_dir)
    config = ServerConfig(liveness_timeout_s=args.liveness_timeout)
    stage = None
    align = None
    if getattr(args, "align_config", None):
        align = load_align_config(args.align_config)
    if args.merge == "globalmap":
        gm = None
        if align is not None:
            from .merge import GlobalMap

            gm = GlobalMap(align)
        stage = GlobalMapStage(args.out or state / "merged", gm)  # the layout of a mission run folder
    try:
        udp = UdpEndpoint(bind=(args.host, args.port))
    except (OSError, OverflowError) as exc:  # address in use, unknown host, no such interface
        raise ValueError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}"
                         if isinstance(exc, OSError) else f"cannot listen on {args.host}:{args.port}: {exc}") from None
    clock = time.monotonic
    channel = udp
    if getattr(args, "impair", None):
        from cgsim.comms import SERVER_ID
        from cgsim.comms.impair import ImpairedChannel, load_impairments

        seed, links = load_impairments(args.impair)
        channel = ImpairedChannel(udp, SERVER_ID, links, seed=seed, clock=clock)
        log.info("impairing the downlinks of agents %s (seed %d)", sorted(links), seed)
    endpoint = make_endpoint(channel, key, clock, state_dir=state, config=config)
    depth = _depth_service(args)
    srv = CollabServer(config, endpoint, merge_stage=stage, state_dir=state, depth_service=depth)
    if depth is not None and depth.ground_truth is not None:
        depth.ground_truth.names = lambda aid: (srv.registry.get(aid).name if srv.registry.get(aid) else None)
    host, port = udp.address
    stop = {"flag": False}

    def on_signal(signum, _frame):
        stop["flag"] = True

    _import_pycolmap_first()
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"cgsim server listening on {host}:{port}", flush=True)
    log.info("state in %s, merge stage: %s", state, args.merge)
    try:
        wait = _waiter(endpoint.channel)
        held = getattr(channel, "next_release", None)
        while not stop["flag"]:
            n = srv.step()
            if n == 0:
                # Short waits while transfers are in flight (retransmission timers), longer when idle.
                timeout = 0.002 if endpoint.pending_transfers else 0.02
                due = held() if held is not None else None
                if due is not None:
                    timeout = min(timeout, max(0.0, due - clock()))  # an impaired datagram is due
                wait(timeout)
    finally:
        srv.close()
        udp.close()
        for s, h in old.items():
            signal.signal(s, h)
    log.info("stopped; state flushed to %s; counters %s", state, srv.counters()["guard"])
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m server.service ARGS`` (the same arguments as ``cgsim server``)."""
    from cgsim.cli.server_cmd import KeyFileError

    args = build_parser().parse_args(argv)
    try:
        return serve(args)
    except (KeyFileError, OSError, ValueError) as exc:
        print(f"cgsim server: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
