"""``cgsim server``: the collaboration server on a UDP port (server.service does the work).

Key file (shared by ``cgsim server`` and ``cgsim agent``): the mission key, at least 16 bytes,
either as hex text (only hex digits, optional whitespace/newline, e.g. ``openssl rand -hex 32``)
or as raw bytes (e.g. ``head -c 32 /dev/urandom``). Anything else is a clear error.
"""

from __future__ import annotations

import argparse
import string
from pathlib import Path

MIN_KEY_BYTES = 16


class KeyFileError(ValueError):
    """The key file is missing, unreadable or too short (the message names the file)."""


def load_key_file(path: str | Path) -> bytes:
    """The mission key from ``path``: hex text if it is only hex digits, else the raw bytes."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({exc.strerror or exc})") from None
    text = data.strip()
    hexdigits = set(string.hexdigits.encode())
    if text and all(c in hexdigits for c in text):
        if len(text) % 2:
            raise KeyFileError(f"key file {p}: {len(text)} hex digits; expected an even number")
        key = bytes.fromhex(text.decode())
        what = "hex-encoded"
    else:
        bad = [i for i, c in enumerate(text) if c not in hexdigits]
        if len(text) >= 32 and all(32 < c < 127 for c in text) and len(bad) <= len(text) // 10:
            # hex with a typo would be taken as a raw key that no correct peer shares
            i = bad[0]
            raise KeyFileError(f"key file {p}: looks like hex, but character {i + 1} is {chr(text[i])!r}; "
                               "fix the typo (a raw key must not look like hex text)")
        key, what = data, "raw"
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"key file {p}: {len(key)} {what} bytes; the mission key needs at least "
                           f"{MIN_KEY_BYTES} (e.g. `openssl rand -hex 32 > {p.name}`)")
    return key


def udp_port(text: str) -> int:
    """argparse type: a port number 0..65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"a UDP port is 0..65535, got {v}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=udp_port, required=True, help="UDP port (0 picks a free one, printed on start)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--key-file", required=True, help="mission key: hex text or raw bytes, >= 16 bytes")
    p.add_argument("--state-dir", required=True, help="folder for persisted state (restart resumes from it)")
    p.add_argument("--merge", choices=["globalmap", "none"], default="globalmap",
                   help="what to do with complete submaps: align + merge into a global map (default), "
                        "or only store them")
    p.add_argument("--out", default=None, help="global map output folder (default STATE_DIR/merged: global_map.ply, global/agent_<i>.txt, pairs.json, summary.json)")
    p.add_argument("--liveness-timeout", type=float, default=10.0, help="seconds before a silent agent is "
                                                                        "considered gone")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.add_argument("--align-config", default=None, metavar="FILE",
                   help="JSON or YAML mapping of server.align_config.AlignConfig overrides (nested sections "
                        "as mappings), e.g. a mission's `align:` block")
    p.add_argument("--depth-model", default=None, metavar="NAME",
                   help="answer agents' depth requests with this model (depth on the server, as the paper: "
                        "simulated, oracle, depth-pro, depth-anything-v2); default: requests are refused")
    p.add_argument("--depth-path", default=None, metavar="DIR", help="local weights folder of a transformers model")
    p.add_argument("--depth-seed", type=int, default=0, help="seed of the simulated model's errors")
    p.add_argument("--depth-options", default=None, metavar="JSON",
                   help="the depth model's options as a JSON mapping (e.g. the simulated model's error parameters)")
    p.add_argument("--depth-ground-truth", default=None, metavar="ROOT",
                   help="simulated / oracle models: ROOT/<agent name>/ is the agent's dataset folder, whose "
                        "depth of the requested frame is the truth the model starts from")
    p.add_argument("--impair", default=None, metavar="FILE",
                   help="JSON network impairments applied to what the server sends, per agent node id "
                        "(cgsim.comms.impair; distributed missions write it)")


def run(args: argparse.Namespace) -> int:
    from server.service import serve

    return serve(args)
