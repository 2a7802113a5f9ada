"""``cgsim agent``: one SLAM agent on a dataset folder, collaborating with a ``cgsim server`` over UDP.

The key file format is that of ``cgsim server`` (cgsim.cli.server_cmd.load_key_file).
Exit status: 0 when the server has the submap; 1 when it does not (the upload timed out, the
server never answered, or it refused this agent: one error line says which); 2 for a usage error.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, metavar="HOST:PORT", help="the server's UDP address")
    p.add_argument("--key-file", required=True, help="mission key: hex text or raw bytes, >= 16 bytes")
    p.add_argument("--dataset", required=True, help="a TUM-format folder (cgsim's agent_<i>/)")
    p.add_argument("--agent-id", type=int, default=1,
                   help="node id 0..31 (default 1), one per agent of a mission: the server refuses a second "
                        "live agent with the same id")
    p.add_argument("--out", default=None,
                   help="output folder: trajectory.txt and keyframes.txt (TUM, as cgsim slam writes them), "
                        "metrics.json (ATE when the dataset has ground truth), map.ply, collab.json, "
                        "client_state.json; `cgsim eval OUT` re-scores it")
    p.add_argument("--config", help="YAML file overriding SLAM parameters (see docs/slam.md)")
    p.add_argument("--depth-model", default=None, help="default: the config's depth.model (simulated)")
    p.add_argument("--encoder", default="vlad", help="keyframe encoder (cgsim.models.encoder)")
    p.add_argument("--match-threshold", type=float, default=0.2,
                   help="cosine similarity that densifies keyframes (the default encoder's operating point)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--upload-timeout", type=float, default=120.0, help="seconds to wait for the submap upload")
    p.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                   help="warn when nothing authenticated came back S seconds after the Init (no server at "
                        "--connect, or one with another key file); the agent goes on trying (default 5)")
    p.add_argument("--depth-on-server", action="store_true",
                   help="keyframe depth from the server's model (it needs --depth-model); the agent's own model "
                        "answers when no reply comes within --depth-timeout")
    p.add_argument("--depth-timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the server's depth (default 5)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def _parse_connect(s: str) -> tuple[str, int]:
    from cgsim.cli.main import CliError

    host, sep, port = s.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CliError(f"--connect: expected HOST:PORT, got {s!r}")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    from cgsim.cli.main import CliError
    from cgsim.cli.server_cmd import load_key_file

    host, port = _parse_connect(args.connect)
    if not Path(args.dataset).is_dir():
        raise CliError(f"--dataset: not a folder: {args.dataset}")
    if not 0 <= args.agent_id <= 31:
        raise CliError(f"--agent-id: expected 0..31, got {args.agent_id}")
    if not args.connect_timeout > 0:
        raise CliError(f"--connect-timeout: expected seconds > 0, got {args.connect_timeout}")
    key = load_key_file(args.key_file)

    from agents.collab_client import CollabClient, ServerRefusedError, make_agent_endpoint, run_collab_agent
    from agents.config import SlamConfig
    from cgsim.comms import REFUSAL_ID_IN_USE, REFUSAL_ID_STALE, REFUSAL_SUBMAP_CONFLICT, SERVER_ID, UdpEndpoint

    progress = not args.quiet

    def on_no_reply(waited_s: float) -> None:
        if progress:
            print(flush=True)  # end the progress line first
        print(f"cgsim agent: warning: no authenticated reply from {host}:{port} {waited_s:.1f} s after the Init: "
              f"no cgsim server listening there, or one with a different --key-file (it counts these packets "
              f"as rejected_auth); still trying", file=sys.stderr, flush=True)

    out = Path(args.out) if args.out else None
    state = None if out is None else out / "client_state.json"
    udp = UdpEndpoint(peers={SERVER_ID: (host, port)})
    t0 = time.monotonic()
    try:
        ep = make_agent_endpoint(args.agent_id, udp, key, time.monotonic, state_path=state, random_message_ids=True)
        client = CollabClient(args.agent_id, ep, state_path=state, connect_timeout_s=args.connect_timeout,
                              on_no_reply=on_no_reply)
        config = SlamConfig.from_yaml(args.config) if args.config else SlamConfig()
        summary = run_collab_agent(args.dataset, client, out, config=config, depth_model=args.depth_model,
                                   encoder=args.encoder, match_threshold=args.match_threshold,
                                   max_frames=args.max_frames, upload_timeout_s=args.upload_timeout,
                                   progress=progress, depth_on_server=args.depth_on_server,
                                   depth_timeout_s=args.depth_timeout)
    except ServerRefusedError as exc:
        if progress:
            print()
        hint = {REFUSAL_ID_IN_USE: "; pass --agent-id N, an id no other agent of the mission uses (0..31)",
                REFUSAL_ID_STALE: "; pass --agent-id N, an id not used yet in this mission (to restart that "
                                  "agent instead, pass its --out: client_state.json continues its counters)",
                REFUSAL_SUBMAP_CONFLICT: f" (another agent with --agent-id {args.agent_id} uploaded it, or the "
                                         f"server's --state-dir holds an earlier mission)"}.get(exc.kind, "")
        print(f"cgsim agent: error: {exc.detail}{hint}", file=sys.stderr)
        return 1
    finally:
        udp.close()
    if progress:
        print()
    print(json.dumps(summary, indent=2))
    if out is not None and (out / "metrics.json").is_file():
        m = json.loads((out / "metrics.json").read_text())
        ate = m.get("ate_rmse_m")
        print(f"ATE (SE(3)) {'n/a' if ate is None else f'{100 * ate:.2f} cm'}; outputs in {out} "
              f"(`cgsim eval {out}` re-scores them)")
    if not client.server_heard:
        print(f"cgsim agent: error: the server at {host}:{port} never answered ({time.monotonic() - t0:.0f} s "
              f"without an authenticated reply); nothing was uploaded", file=sys.stderr)
        return 1
    return 0 if summary["uploaded"] else 1
