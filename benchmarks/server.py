"""Server throughput: N simulated agents each sending encodings at a fixed rate over SimulatedNetwork.

    .venv/bin/python benchmarks/server.py                       # 2, 8, 32 agents, table
    .venv/bin/python benchmarks/server.py --agents 32 --json benchmarks/results/server.json

Agents are node ids 0..31 (the header's 5-bit sender field; the server is destination 32,
docs/protocol.md), so 32 agents fit in one mission. 32 agents at 2 encodings/s make the server
relay 32 * 2 * 31 = 1984 encodings/s.

Per configuration: messages/s the server handled (received + relayed), the server's CPU seconds
per simulated second (only CollabServer.step is timed; the simulated agents run in the same
process but outside the timer), broadcast fan-out bytes, and uplink / downlink bytes per second
per agent (datagrams incl. headers, acks and heartbeats, from the simulated links). "keeps up"
means every encoding reached every other agent within the run plus a 2 s drain, and the server
needs less than one CPU second per simulated second. Median and spread over --repeats runs.
Not run by pytest.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.collab_client import CollabClient, make_agent_endpoint  # noqa: E402
from cgsim.comms import SERVER_ID, LinkConfig, ManualClock, SimulatedNetwork  # noqa: E402
from cgsim.types import CameraIntrinsics  # noqa: E402
from server.runtime import CollabServer, ServerConfig, make_endpoint  # noqa: E402

KEY = b"benchmark-mission-key-000000"


def run_once(n_agents: int, rate_hz: float, dim: int, seconds: float, dt: float, seed: int,
             loss: float, latency_s: float) -> dict:
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=seed, default=LinkConfig(loss=loss, latency_s=latency_s,
                                                                jitter_s=latency_s / 4))
    cfg = ServerConfig(merge_in_background=False)
    srv = CollabServer(cfg, make_endpoint(net.endpoint(SERVER_ID), KEY, clock, config=cfg))
    K = CameraIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    rng = np.random.default_rng(seed)
    clients = {}
    for aid in range(n_agents):
        c = CollabClient(aid, make_agent_endpoint(aid, net.endpoint(aid), KEY, clock))
        c.start(f"agent_{aid}", K)
        clients[aid] = c
    period = 1.0 / rate_hz
    # stagger the agents so that their encodings do not all fall on the same step
    next_send = {aid: 0.2 + period * aid / n_agents for aid in clients}
    kf = {aid: 0 for aid in clients}
    received = {aid: 0 for aid in clients}
    cpu = 0.0
    t_send_end = seconds
    t_end = seconds + 2.0
    while clock.now < t_end:
        clock.advance(dt)
        now = clock.now
        for aid, c in clients.items():
            if now < t_send_end and now >= next_send[aid]:
                v = rng.standard_normal(dim).astype(np.float32)
                c.send_encoding(kf[aid], now, v)
                kf[aid] += 1
                next_send[aid] += period
            received[aid] += len(c.step())
        t0 = time.process_time()
        srv.step()
        cpu += time.process_time() - t0
    sent_total = sum(kf.values())
    expected = {aid: sent_total - kf[aid] for aid in clients}
    delivered = sum(min(received[a], expected[a]) for a in clients)
    want = sum(expected.values())
    up = [net.link(a, SERVER_ID).stats.bytes_sent for a in clients]
    down = [net.link(SERVER_ID, a).stats.bytes_sent for a in clients]
    ep = srv.endpoint.stats
    return {
        "agents": n_agents,
        "encodings_sent": sent_total,
        "messages_per_s": (ep.messages_delivered + ep.messages_sent) / t_end,
        "messages_received_per_s": ep.messages_delivered / t_end,
        "messages_sent_per_s": ep.messages_sent / t_end,
        "cpu_s_per_sim_s": cpu / t_end,
        "fanout_bytes": srv.stats.fanout_bytes,
        "fanout_bytes_per_s": srv.stats.fanout_bytes / t_end,
        "uplink_Bps_per_agent": float(np.mean(up)) / t_end,
        "downlink_Bps_per_agent": float(np.mean(down)) / t_end,
        "delivered_fraction": delivered / want if want else 1.0,
        "server_rejected": ep.rejected,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, nargs="+", default=[2, 8, 32],
                   help="agent counts (at most 32: the 5-bit sender id)")
    p.add_argument("--rate", type=float, default=2.0, help="encodings per second per agent")
    p.add_argument("--dim", type=int, default=512, help="descriptor size (512 float16 = 1040 B, 1024 = 2064 B)")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of sending")
    p.add_argument("--dt", type=float, default=0.005, help="simulation step, s")
    p.add_argument("--loss", type=float, default=0.01)
    p.add_argument("--latency", type=float, default=0.02, help="one-way latency, s")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write results here")
    a = p.parse_args(argv)
    rows = []
    for n in a.agents:
        runs = [run_once(n, a.rate, a.dim, a.seconds, a.dt, a.seed + r, a.loss, a.latency) for r in range(a.repeats)]
        keys = [k for k in runs[0] if k != "agents"]
        row = {"agents": n}
        for k in keys:
            vals = [r[k] for r in runs]
            row[k] = statistics.median(vals)
            row[k + "_spread"] = (max(vals) - min(vals)) if len(vals) > 1 else 0.0
        row["keeps_up"] = bool(all(r["delivered_fraction"] >= 0.999 for r in runs)
                               and max(r["cpu_s_per_sim_s"] for r in runs) < 1.0)
        rows.append(row)
    hdr = f"{'agents':>6} {'msg/s':>9} {'cpu s/sim s':>12} {'fanout B/s':>11} {'up B/s/agent':>13} " \
          f"{'down B/s/agent':>15} {'delivered':>9} {'keeps up':>8}"
    print(f"encodings {a.rate}/s/agent, D={a.dim} float16, loss {a.loss}, latency {a.latency * 1e3:.0f} ms, "
          f"{a.seconds} s simulated (+2 s drain), median of {a.repeats} (spread = max - min)")
    print(hdr)
    for r in rows:
        print(f"{r['agents']:>6} {r['messages_per_s']:>9.0f} {r['cpu_s_per_sim_s']:>7.3f}±{r['cpu_s_per_sim_s_spread']:<4.3f}"
              f" {r['fanout_bytes_per_s']:>11.0f} {r['uplink_Bps_per_agent']:>13.0f} {r['downlink_Bps_per_agent']:>15.0f}"
              f" {r['delivered_fraction']:>9.4f} {str(r['keeps_up']):>8}")
    if a.json:
        import numpy

        meta = {"seed": a.seed, "args": vars(a), "python": sys.version.split()[0], "numpy": numpy.__version__,
                "machine": platform.machine(), "processor": platform.processor(), "cpus": os.cpu_count(),
                "platform": platform.platform()}
        Path(a.json).write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
