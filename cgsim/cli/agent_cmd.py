"""``cgsim agent``: one SLAM agent on a dataset folder, collaborating with a ``cgsim server`` over UDP.

The key file format is that of ``cgsim server`` (cgsim.cli.server_cmd.load_key_file).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, metavar="HOST:PORT", help="the server's UDP address")
    p.add_argument("--key-file", required=True, help="mission key: hex text or raw bytes, >= 16 bytes")
    p.add_argument("--dataset", required=True, help="a TUM-format folder (cgsim's agent_<i>/)")
    p.add_argument("--agent-id", type=int, default=1, help="node id 0..31 (default 1)")
    p.add_argument("--out", default=None, help="output folder (map.ply, collab.json, client_state.json)")
    p.add_argument("--config", help="YAML file overriding SLAM parameters (see docs/slam.md)")
    p.add_argument("--depth-model", default=None, help="default: the config's depth.model (simulated)")
    p.add_argument("--encoder", default="vlad", help="keyframe encoder (cgsim.models.encoder)")
    p.add_argument("--match-threshold", type=float, default=0.2,
                   help="cosine similarity that densifies keyframes (the default encoder's operating point)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--upload-timeout", type=float, default=120.0, help="seconds to wait for the submap upload")


def _parse_connect(s: str) -> tuple[str, int]:
    from cgsim.cli.main import CliError

    host, sep, port = s.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CliError(f"--connect: expected HOST:PORT, got {s!r}")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    from cgsim.cli.main import CliError
    from cgsim.cli.server_cmd import load_key_file

    host, port = _parse_connect(args.connect)
    if not Path(args.dataset).is_dir():
        raise CliError(f"--dataset: not a folder: {args.dataset}")
    if not 0 <= args.agent_id <= 31:
        raise CliError(f"--agent-id: expected 0..31, got {args.agent_id}")
    key = load_key_file(args.key_file)

    from agents.collab_client import CollabClient, make_agent_endpoint, run_collab_agent
    from agents.config import SlamConfig
    from cgsim.comms import SERVER_ID, UdpEndpoint

    out = Path(args.out) if args.out else None
    state = None if out is None else out / "client_state.json"
    udp = UdpEndpoint(peers={SERVER_ID: (host, port)})
    try:
        ep = make_agent_endpoint(args.agent_id, udp, key, time.monotonic, state_path=state, random_message_ids=True)
        client = CollabClient(args.agent_id, ep, state_path=state)
        config = SlamConfig.from_yaml(args.config) if args.config else SlamConfig()
        summary = run_collab_agent(args.dataset, client, out, config=config, depth_model=args.depth_model,
                                   encoder=args.encoder, match_threshold=args.match_threshold,
                                   max_frames=args.max_frames, upload_timeout_s=args.upload_timeout,
                                   progress=True)
    finally:
        udp.close()
    print()
    print(json.dumps(summary, indent=2))
    return 0 if summary["uploaded"] else 1
