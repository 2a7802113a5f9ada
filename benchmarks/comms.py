"""Benchmark of cgsim.comms: codec throughput and reliable-transfer goodput vs loss.

    python benchmarks/comms.py [--size-mb 5] [--seeds 3] [--loss 0 0.1 0.3 0.5] [--json OUT]
    python benchmarks/comms.py --cc [--cc-size-mb 1] [--seeds 3] [--json OUT]

Part 1 times encode, decode and the full receive path (CRC + HMAC check + reassembly +
decode) per message type, wall clock on this machine. Part 2 runs a reliable transfer of a
random blob over a SimulatedNetwork (both directions lossy) and reports goodput in
*simulated* time (what the protocol achieves on that link) and the wall-clock cost of
simulating it. Prints a table; --json writes every number with seed, versions and machine.

--cc (congestion control, docs/protocol.md "Congestion control") runs only part 3: a submap
upload over a 50 KB/s link with a 128 kB drop-tail queue (20 ms one way, 5 ms jitter, the same
loss both ways) while the agent sends a one-datagram keyframe encoding every 0.25 s, with
ReliableConfig.congestion_control "bbr" and "off". Columns: upload time and goodput (simulated
time), p50/p95 latency of the encodings sent during the upload (send to delivery), bytes
retransmitted, queue drops, and the controller's final rate estimate.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cgsim  # noqa: E402
from cgsim.comms import (  # noqa: E402
    SERVER_ID,
    DepthReply,
    KeyframeEncoding,
    LinkConfig,
    ManualClock,
    PacketCodec,
    PacketHeader,
    PoseUpdate,
    Reassembler,
    ReliableConfig,
    ReliableEndpoint,
    SimulatedNetwork,
    Submap,
    decode_message,
    encode_message,
    split_payload,
)
from cgsim.comms.messages import max_message_size  # noqa: E402
from cgsim.comms.scenario import upload_with_encodings  # noqa: E402
from cgsim.types import CameraIntrinsics  # noqa: E402

KEY = b"benchmark-mission-key-0123456789"
K = CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)


def _time(fn, min_time=0.3):
    """Median seconds per call over repeated batches (at least ``min_time`` in total)."""
    fn()
    n, t = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        t = time.perf_counter() - t0
        if t > 0.05:
            break
        n *= 4
    runs = []
    t_end = time.perf_counter() + min_time
    while time.perf_counter() < t_end or len(runs) < 5:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n)
    return statistics.median(runs), statistics.pstdev(runs)


def codec_benchmarks(rng):
    samples = {
        "KeyframeEncoding f16 D=1024": KeyframeEncoding(1, 7, 1.0, rng.normal(size=1024), "float16"),
        "KeyframeEncoding int8 D=2048": KeyframeEncoding(1, 7, 1.0, rng.normal(size=2048), "int8"),
        "PoseUpdate": PoseUpdate(0, 7, 1.0, (1, 2, 3, 1, 0, 0, 0)),
        "DepthReply 480x640 f16": DepthReply(7, rng.uniform(0.1, 10, size=(480, 640))),
        "Submap 10 MB": Submap(1, 0, rng.bytes(10_000_000), tuple(b"\xff\xd8\xff" + rng.bytes(30_000)
                                                                  for _ in range(10)),
                               np.tile(np.eye(4, dtype=np.float32), (10, 1, 1)), np.arange(10.0), K,
                               np.ones((10, 1024), np.float16)),
    }
    codec = PacketCodec(KEY)
    rows = []
    for name, msg in samples.items():
        tid, payload = encode_message(msg)
        frags = split_payload(payload)
        dgrams = [codec.seal(PacketHeader(1, SERVER_ID, tid, 1, i, 9, i, len(frags)), f) for i, f in enumerate(frags)]

        def receive():
            r = Reassembler(type_limit=max_message_size)
            out = None
            for d in dgrams:
                pkt = codec.open(d)
                out = r.add(pkt.header, pkt.payload, 0.0) or out
            return decode_message(tid, out)

        enc, enc_sd = _time(msg.encode)
        dec, dec_sd = _time(lambda: decode_message(tid, payload))
        rx, rx_sd = _time(receive)
        mb = len(payload) / 1e6
        rows.append({"message": name, "payload_bytes": len(payload), "datagrams": len(dgrams),
                     "encode_us": enc * 1e6, "encode_us_sd": enc_sd * 1e6, "encode_msgs_s": 1 / enc,
                     "encode_MB_s": mb / enc, "decode_us": dec * 1e6, "decode_us_sd": dec_sd * 1e6,
                     "decode_msgs_s": 1 / dec, "decode_MB_s": mb / dec, "receive_us": rx * 1e6,
                     "receive_us_sd": rx_sd * 1e6, "receive_MB_s": mb / rx})
    return rows


def transfer_once(size, loss, seed, link_kw, rcfg):
    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=seed, default=LinkConfig(loss=loss, **link_kw))
    agent = ReliableEndpoint(1, net.endpoint(1), KEY, clock, config=rcfg)
    server = ReliableEndpoint(SERVER_ID, net.endpoint(SERVER_ID), KEY, clock, config=rcfg)
    blob = np.random.default_rng(seed).bytes(size)
    msg = Submap(1, 0, blob, (), np.zeros((0, 4, 4), np.float32), np.zeros(0), K, np.zeros((0, 0), np.float16))
    mid = agent.send(msg, SERVER_ID)
    t0 = time.perf_counter()
    got = []
    while agent.pending_transfers and clock.now < 3600:
        clock.advance(0.002)
        agent.poll()
        got += server.poll()
    wall = time.perf_counter() - t0
    st = agent.transfer_status(mid, SERVER_ID)
    ok = st.state == "done" and len(got) == 1 and got[0].message.gaussians == blob
    return {"ok": ok, "sim_s": st.finished - st.started, "wall_s": wall,
            "goodput_mbps": 8 * size / 1e6 / (st.finished - st.started),
            "datagrams_per_fragment": agent.stats.datagrams_sent / st.fragment_count,
            "link_loss_measured": net.link(1, SERVER_ID).stats.packets_dropped / max(1, net.link(1, SERVER_ID).stats.packets_sent)}


def transfer_benchmarks(size, losses, seeds, link_kw, rcfg):
    rows = []
    for loss in losses:
        runs = [transfer_once(size, loss, s, link_kw, rcfg) for s in range(seeds)]
        row = {"loss": loss, "size_bytes": size, "all_ok": all(r["ok"] for r in runs), "runs": runs}
        for k in ("sim_s", "wall_s", "goodput_mbps", "datagrams_per_fragment", "link_loss_measured"):
            vals = [r[k] for r in runs]
            row[k] = statistics.median(vals)
            row[k + "_spread"] = [min(vals), max(vals)]
        rows.append(row)
    return rows


CC_LINKS = {
    "lossless 50KB/s": dict(loss=0.0),
    "30% loss 50KB/s": dict(loss=0.3),
    "50% loss 50KB/s": dict(loss=0.5),
}


def cc_once(size, link: LinkConfig, seed, cc, enc_every=0.25, dt=0.002, max_s=900.0):
    """One upload of ``size`` random bytes with encodings sent alongside; numbers in sim time."""
    t0 = time.perf_counter()
    run = upload_with_encodings(link, cc, KEY, K, size, seed, seed + 1000, enc_every, dt, max_s)
    st = run.status
    up = (st.finished if st.finished is not None else run.clock.now) - st.started
    lat = np.array(sorted(run.latency.values())) if run.latency else np.array([np.nan])
    ctl = run.agent.congestion(SERVER_ID)
    link_up = run.net.link(1, SERVER_ID).stats
    return {"ok": bool(run.ok and st.state == "done" and len(run.latency) == run.encodings), "upload_s": up,
            "goodput_kBps": size / up / 1e3, "encodings": run.encodings,
            "enc_p50_ms": float(np.percentile(lat, 50)) * 1e3, "enc_p95_ms": float(np.percentile(lat, 95)) * 1e3,
            "retransmitted_kB": run.agent.stats.bytes_retransmitted / 1e3,
            "queue_drops": link_up.dropped.get("queue_full", 0),
            "rate_estimate_kBps": ctl.btl_bw / 1e3 if ctl else None, "min_rtt_ms": ctl.min_rtt * 1e3 if ctl else None,
            "wall_s": time.perf_counter() - t0}


def cc_benchmarks(size, seeds, bandwidth_Bps=50e3, queue_bytes=128_000):
    rows = []
    for name, kw in CC_LINKS.items():
        link = LinkConfig(latency_s=0.02, jitter_s=0.005, bandwidth_bps=8 * bandwidth_Bps, queue_bytes=queue_bytes,
                          **kw)
        for cc in ("bbr", "off"):
            runs = [cc_once(size, link, s, cc) for s in range(seeds)]
            row = {"link": name, "loss": kw["loss"], "cc": cc, "size_bytes": size, "all_ok": all(r["ok"] for r in runs),
                   "runs": runs}
            for key in ("upload_s", "goodput_kBps", "enc_p50_ms", "enc_p95_ms", "retransmitted_kB", "queue_drops",
                        "rate_estimate_kBps", "wall_s"):
                vals = [r[key] for r in runs if r[key] is not None]
                row[key] = statistics.median(vals) if vals else None
            rows.append(row)
    return rows


def print_cc(rows, size, seeds):
    print(f"submap upload of {size / 1e6:g} MB over 50 KB/s, 128 kB drop-tail queue, 20 ms one way + 5 ms jitter, "
          f"loss both ways; one-datagram encoding every 0.25 s; median of {seeds} seeds (simulated time)")
    print(f"{'link':17s} {'cc':>4s} {'ok':>3s} {'upload s':>9s} {'goodput kB/s':>13s} {'enc p50 ms':>11s} "
          f"{'enc p95 ms':>11s} {'retx kB':>8s} {'q drops':>8s} {'est kB/s':>9s}")
    for r in rows:
        est = f"{r['rate_estimate_kBps']:9.1f}" if r["rate_estimate_kBps"] is not None else f"{'-':>9s}"
        print(f"{r['link']:17s} {r['cc']:>4s} {'y' if r['all_ok'] else 'N':>3s} {r['upload_s']:9.1f} "
              f"{r['goodput_kBps']:13.1f} {r['enc_p50_ms']:11.0f} {r['enc_p95_ms']:11.0f} "
              f"{r['retransmitted_kB']:8.0f} {r['queue_drops']:8.0f} {est}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=float, default=5.0, help="blob size of the transfer benchmark")
    ap.add_argument("--seeds", type=int, default=3, help="runs per loss rate (median and spread)")
    ap.add_argument("--loss", type=float, nargs="+", default=[0.0, 0.1, 0.3, 0.5])
    ap.add_argument("--bandwidth-mbps", type=float, default=50.0)
    ap.add_argument("--latency-ms", type=float, default=20.0)
    ap.add_argument("--window", type=int, default=ReliableConfig().window)
    ap.add_argument("--skip-codec", action="store_true")
    ap.add_argument("--congestion-control", choices=("bbr", "off"), default=ReliableConfig().congestion_control,
                    help="ReliableConfig.congestion_control of the transfer benchmark (part 2)")
    ap.add_argument("--cc", action="store_true", help="only the congestion-control comparison (part 3)")
    ap.add_argument("--cc-size-mb", type=float, default=1.0, help="upload size of the --cc comparison")
    ap.add_argument("--json", type=Path, help="write results here")
    args = ap.parse_args(argv)

    link_kw = dict(bandwidth_bps=args.bandwidth_mbps * 1e6, latency_s=args.latency_ms / 1e3, jitter_s=0.005,
                   queue_packets=1000)
    rcfg = ReliableConfig(window=args.window, congestion_control=args.congestion_control)
    meta = {"versions": {"cgsim": cgsim.__version__, "numpy": np.__version__, "python": platform.python_version()},
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpus": __import__("os").cpu_count()}}
    if args.cc:
        size = int(args.cc_size_mb * 1e6)
        rows = cc_benchmarks(size, args.seeds)
        print_cc(rows, size, args.seeds)
        if args.json:
            out = {"benchmark": "comms-congestion",
                   "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "seeds": list(range(args.seeds)), **meta, "cc": rows}
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(out, indent=2))
            print(f"wrote {args.json}")
        return
    codec_rows = [] if args.skip_codec else codec_benchmarks(np.random.default_rng(0))
    if codec_rows:
        print(f"{'message':30s} {'bytes':>9s} {'dgrams':>6s} {'enc us':>9s} {'dec us':>9s} {'rx us':>9s} "
              f"{'dec MB/s':>9s} {'rx MB/s':>8s} {'dec msg/s':>10s}")
        for r in codec_rows:
            print(f"{r['message']:30s} {r['payload_bytes']:9d} {r['datagrams']:6d} {r['encode_us']:9.1f} "
                  f"{r['decode_us']:9.1f} {r['receive_us']:9.1f} {r['decode_MB_s']:9.1f} {r['receive_MB_s']:8.1f} "
                  f"{r['decode_msgs_s']:10.0f}")
        print("(rx = CRC + HMAC verify + reassembly + decode of every datagram)\n")
    size = int(args.size_mb * 1e6)
    rows = transfer_benchmarks(size, args.loss, args.seeds, link_kw, rcfg)
    print(f"reliable transfer of {args.size_mb} MB, link {args.bandwidth_mbps} Mbit/s, {args.latency_ms} ms one way, "
          f"i.i.d. loss both directions, window {args.window}, congestion control {args.congestion_control}, "
          f"{args.seeds} seeds (median [min, max])")
    print(f"{'loss':>5s} {'ok':>3s} {'sim s':>18s} {'goodput Mbit/s':>22s} {'dgrams/frag':>12s} {'wall s':>7s}")
    for r in rows:
        lo, hi = r["goodput_mbps_spread"]
        print(f"{r['loss']:5.2f} {'y' if r['all_ok'] else 'N':>3s} {r['sim_s']:8.2f} "
              f"[{r['sim_s_spread'][0]:.1f},{r['sim_s_spread'][1]:.1f}] {r['goodput_mbps']:8.2f} [{lo:.2f}, {hi:.2f}] "
              f"{r['datagrams_per_fragment']:12.2f} {r['wall_s']:7.2f}")
    if args.json:
        out = {"benchmark": "comms", "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "seeds": list(range(args.seeds)), "link": link_kw, "reliable_config": repr(rcfg),
               "versions": {"cgsim": cgsim.__version__, "numpy": np.__version__, "python": platform.python_version()},
               "machine": {"platform": platform.platform(), "processor": platform.processor(),
                           "cpus": __import__("os").cpu_count()},
               "codec": codec_rows, "transfer": rows}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
