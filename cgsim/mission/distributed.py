"""Distributed missions: the server and every agent as separate processes over UDP, wall clock.

    result = run_distributed(load_mission("tiny"), "runs/tiny-dist")

1. The mission's world is rendered to one dataset folder per agent (``datasets/<name>/``,
   TUM RGB-D + EuRoC IMU, cgsim.sim.export.export_dataset), so every agent process reads
   its own camera and IMU stream from disk.
2. A random mission key is written to ``mission.key`` (0600) and the server is started as
   ``python -m server.service --port 0 --key-file mission.key --state-dir server_state
   --out RUN_DIR`` on 127.0.0.1; its first stdout line names the port.
3. One agent process per agent: ``python -m cgsim.mission.distributed agent ...`` (a thin
   process over :class:`cgsim.mission.deterministic.AgentLoop`: the same SLAM, dynamic
   keyframing and CollabClient as the deterministic mode, on a UdpEndpoint and
   ``time.monotonic``), each with a tqdm bar. Each writes ``agents/<name>/`` and
   ``agents/<name>/agent_run.json`` (stats and a bandwidth series).
4. When every agent has exited, the runner waits (bounded) for the server's merge stage to
   have handled every uploaded submap (``summary.json``), then stops the server (SIGTERM:
   it flushes its state) and scores the run folder like a deterministic one. Ground truth
   for scoring is taken from the dataset folders, never from the agents.

Ctrl-C reaches every process of the foreground group: agents stop after the current frame
and write what they have, the server flushes, and the runner scores the partial run
(``"interrupted": true``). Every child is terminated (then killed) on the way out.

Network conditions: the mission's per-link loss / bursts / latency / jitter / bandwidth are
applied on the real UDP path by a seeded shim (cgsim.comms.impair.ImpairedChannel): every
agent impairs what it sends (its "up" link, ``network/agent_<name>.json``) and the server what
it sends to each agent (the "down" links, ``network/server.json``). The mission's ``align``
overrides (and its view aligner) go to the server as ``--align-config align.json``.

Differences from deterministic mode: wall clock and real sockets, so numbers vary run to run
(the impairments are seeded per link and packet index, but which datagram is the n-th
depends on timing), and a held datagram leaves when its process next polls (a few ms late).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cgsim import jsonio
from cgsim.mission.spec import MissionSpec, load_mission, save_mission

__all__ = ["run_distributed", "export_mission_datasets", "agent_main"]


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def _child_env() -> dict:
    env = dict(os.environ)
    root = str(_repo_root())
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("MUJOCO_GL", "egl")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def export_mission_datasets(spec: MissionSpec, out: Path, progress: bool = True) -> dict:
    """``out/<name>/`` per agent. One camera group goes through export_dataset; otherwise
    the same writer runs over the mission's worlds."""
    from cgsim.mission.deterministic import MissionWorld, world_configs

    groups = world_configs(spec)
    if len(groups) == 1:
        from cgsim.sim.export import export_dataset

        return export_dataset(groups[0][0], out, write_depth=True, progress=progress)
    from cgsim.datasets.writer import DatasetWriter, scene_depth_scale
    from cgsim.types import ImuNoise

    world = MissionWorld(spec)
    try:
        writers = []
        for i, a in enumerate(spec.agents):
            w = world.worlds[world.owner[i]]
            writers.append(DatasetWriter(out / a.name, w.intrinsics, w.T_cam_imu, w.imus[i].noise or ImuNoise.zero(),
                                         extra_calib={"scene": spec.scene, "fps": spec.fps, "seed": spec.seed,
                                                      "imu_noise_on": a.imu_noise,
                                                      "depth_scale": scene_depth_scale(w.model)}))
        for k in range(world.n_frames):
            for i, wr in enumerate(writers):
                frame, gt = world.frame(i, k)
                wr.add_imu(frame.imu)
                if gt.extra.get("dropped"):
                    continue  # the camera delivered nothing; its IMU samples stay
                wr.add_frame(frame.t, frame.rgb, gt.depth, gt.T_world_cam)
        for wr in writers:
            wr.close()
    finally:
        world.close()
    return {"agents": len(spec.agents), "frames": world.n_frames}


def _write_gt_from_dataset(run_dir: Path, name: str, dataset: Path) -> None:
    """gt/<name>.txt and gt/<name>_keyframes.npz from the agent's dataset folder."""
    from cgsim.datasets import load_sequence, write_tum_trajectory

    seq = load_sequence(dataset)
    g = run_dir / "gt"
    g.mkdir(parents=True, exist_ok=True)
    t = np.asarray(seq.timestamps, dtype=np.float64)
    ok = np.asarray(seq.gt_valid, dtype=bool)
    write_tum_trajectory(g / f"{name}.txt", t[ok], np.asarray(seq.gt_poses)[ok],
                         header=f"{name}: ground truth T_world_cam")
    kz_p = run_dir / "agents" / name / "keyframes.npz"
    idx = np.load(kz_p)["index"] if kz_p.is_file() else np.zeros(0, np.int64)
    depths = [seq.depth(int(i)) for i in idx]
    if any(d is None for d in depths):
        idx, depths = np.zeros(0, np.int64), []
    K = seq.intrinsics
    np.savez_compressed(g / f"{name}_keyframes.npz", index=np.asarray(idx, dtype=np.int64),
                        depth=np.stack(depths).astype(np.float32) if depths else np.zeros((0, K.height, K.width), np.float32))


def _write_network_files(spec: MissionSpec, run_dir: Path) -> dict:
    """network/server.json (down links by agent node id) and network/agent_<name>.json (the
    agent's up link); returns name -> path (and "server")."""
    from cgsim.comms import SERVER_ID
    from cgsim.comms.impair import impairments_to_dict

    d = run_dir / "network"
    d.mkdir(parents=True, exist_ok=True)
    out = {"server": d / "server.json"}
    down = {i: spec.network.link_config(a.name, "down") for i, a in enumerate(spec.agents)}
    out["server"].write_text(json.dumps(impairments_to_dict(spec.seed, down), indent=1))
    for a in spec.agents:
        out[a.name] = d / f"agent_{a.name}.json"
        up = {SERVER_ID: spec.network.link_config(a.name, "up")}
        out[a.name].write_text(json.dumps(impairments_to_dict(spec.seed, up), indent=1))
    return out


def _depth_server_args(spec: MissionSpec, ds: Path) -> list[str]:
    """cgsim server options for ``models.depth_on_server``: the mission's depth model, seeded and
    configured as the agents' own, with the exported datasets as its simulator hook."""
    if not spec.models.depth_on_server:
        return []
    d = spec.slam_config().depth
    out = ["--depth-model", d.model, "--depth-seed", str(d.seed), "--depth-ground-truth", str(ds)]
    if d.options:
        out += ["--depth-options", json.dumps(dict(d.options))]
    if getattr(d, "path", None):
        out += ["--depth-path", str(d.path)]
    return out


def _wait_merge(run_dir: Path, n_uploaded: int, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        p = run_dir / "summary.json"
        if n_uploaded == 0:
            return True
        if p.is_file():
            try:
                s = json.loads(p.read_text())
                if len(s.get("merged", [])) + len(s.get("pending", {})) >= n_uploaded:
                    return True
            except ValueError:
                pass  # being rewritten
        time.sleep(0.2)
    return False


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 20.0) -> None:
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(sig)
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def run_distributed(spec: MissionSpec, out_dir: str | Path | None = None, *, progress: bool = True,
                    report: bool = True, record: bool | None = None, agent_timeout_s: float = 3600.0,
                    merge_timeout_s: float = 600.0) -> "RunResult":
    """Run ``spec`` as processes over UDP on 127.0.0.1 (module docstring); score the run folder."""
    from cgsim.mission.deterministic import RunResult, finish_run, peak_rss_mib

    t_wall = time.perf_counter()
    run_dir = spec.run_dir(out_dir, distributed=True).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    save_mission(spec, run_dir / "mission.yaml")
    for stale in ("summary.json", "pairs.json", "global_map.ply", "overlaps.csv"):
        (run_dir / stale).unlink(missing_ok=True)
    timings: dict = {}
    t = time.perf_counter()
    ds = run_dir / "datasets"
    export_mission_datasets(spec, ds, progress=progress)
    timings["export_s"] = time.perf_counter() - t
    key_file = run_dir / "mission.key"
    key_file.write_text(secrets.token_hex(32) + "\n")
    os.chmod(key_file, 0o600)
    state = run_dir / "server_state"
    if state.exists():
        import shutil

        shutil.rmtree(state)
    env = _child_env()
    procs: list[subprocess.Popen] = []
    net_files = _write_network_files(spec, run_dir)
    align_file = run_dir / "align.json"
    align_file.write_text(json.dumps({**spec.align, "view_aligner": spec.models.view_alignment,
                                      "view_aligner_options": dict(spec.models.view_alignment_options)},
                                     indent=1, default=str))
    server = subprocess.Popen([sys.executable, "-m", "server.service", "--port", "0", "--host", "127.0.0.1",
                               "--key-file", str(key_file), "--state-dir", str(state), "--out", str(run_dir),
                               "--liveness-timeout", "60", "--log-level", "WARNING",
                               "--impair", str(net_files["server"]), "--align-config", str(align_file),
                               *_depth_server_args(spec, ds)],
                              cwd=str(_repo_root()), env=env, stdout=subprocess.PIPE, stderr=open(run_dir / "server.log", "w"),
                              text=True)
    interrupted = False
    exit_codes: dict[str, int | None] = {}
    try:
        line = server.stdout.readline()
        if "listening on" not in line:
            server.wait(10)
            raise RuntimeError(f"server did not start (exit {server.returncode}); see {run_dir / 'server.log'}")
        addr = line.strip().rsplit(" ", 1)[-1]
        t = time.perf_counter()
        for i, a in enumerate(spec.agents):
            cmd = [sys.executable, "-m", "cgsim.mission.distributed", "agent", "--run-dir", str(run_dir),
                   "--agent", a.name, "--agent-id", str(i), "--connect", addr, "--key-file", str(key_file),
                   "--dataset", str(ds / a.name), "--position", str(i), "--impair", str(net_files[a.name])]
            if not progress:
                cmd.append("--quiet")
            procs.append(subprocess.Popen(cmd, cwd=str(_repo_root()), env=env,
                                          stdout=open(run_dir / f"agent_{a.name}.log", "w"), stderr=None))
        deadline = time.monotonic() + agent_timeout_s
        try:
            for a, p in zip(spec.agents, procs):
                exit_codes[a.name] = p.wait(max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            interrupted = True
        except KeyboardInterrupt:
            interrupted = True
            print("\ninterrupted: waiting for the agents to write their partial results", file=sys.stderr)
            for p in procs:
                try:
                    p.wait(60)
                except (subprocess.TimeoutExpired, KeyboardInterrupt):
                    pass
        timings["agents_wall_s"] = time.perf_counter() - t
        uploaded = 0
        for a in spec.agents:
            ar = run_dir / "agents" / a.name / "agent_run.json"
            if ar.is_file():
                d = json.loads(ar.read_text())
                uploaded += int(bool(d.get("uploaded")))
                interrupted = interrupted or bool(d.get("interrupted"))
        t = time.perf_counter()
        merged_all = _wait_merge(run_dir, uploaded, 5.0 if interrupted else merge_timeout_s)
        timings["merge_wait_s"] = time.perf_counter() - t
    finally:
        for p in procs:
            _stop(p, signal.SIGTERM, 10.0)
        _stop(server, signal.SIGTERM, 30.0)
    server_exit = server.returncode  # 0: it flushed its state on SIGTERM
    server_stats = {}
    reg = state / "registry.json"
    if reg.is_file():
        try:
            server_stats = json.loads(reg.read_text()).get("stats", {})
        except ValueError:
            pass
    facts = _collect_facts(spec, run_dir, ds, interrupted, server_stats, exit_codes)
    facts["timing"] = timings
    facts["merge_complete"] = bool(merged_all)
    facts["server_exit_code"] = server_exit
    facts["peak_rss_mib"] = max(peak_rss_mib(), peak_rss_mib(children=True))
    (run_dir / "run.json").write_text(jsonio.dumps(facts, indent=1))
    res = finish_run(run_dir, t_wall, report=report, record=spec.record if record is None else record,
                     interrupted=interrupted)
    return res


def _collect_facts(spec, run_dir: Path, ds: Path, interrupted: bool, server_stats: dict, exit_codes: dict) -> dict:
    agents, series = {}, {}
    frames = 0
    for a in spec.agents:
        ar = run_dir / "agents" / a.name / "agent_run.json"
        if not ar.is_file():
            continue
        d = json.loads(ar.read_text())
        series[a.name] = d.pop("bandwidth", {"t": [], "up": [], "down": []})
        d["exit_code"] = exit_codes.get(a.name)
        agents[a.name] = d
        frames = max(frames, int(d.get("frames", 0)))
        try:
            _write_gt_from_dataset(run_dir, a.name, ds / a.name)
        except Exception as exc:  # scoring falls back to NaN; the run's outputs are kept
            d["gt_error"] = str(exc)
    # bandwidth.csv on a common wall-time grid (seconds since each agent started)
    ts = sorted({round(float(x), 3) for s in series.values() for x in s["t"]})
    with open(run_dir / "bandwidth.csv", "w") as f:
        f.write("t_s," + ",".join(f"{n}_up_bytes,{n}_down_bytes" for n in series) + "\n")
        for t in ts:
            vals = []
            for s in series.values():
                if s["t"]:
                    vals += [int(np.interp(t, s["t"], s["up"])), int(np.interp(t, s["t"], s["down"]))]
                else:
                    vals += [0, 0]
            f.write(f"{t:.3f}," + ",".join(map(str, vals)) + "\n")
    spec_dur = frames / spec.fps if frames else 0.0
    return {"mission": spec.name, "mode": "distributed", "seed": spec.seed, "scene": spec.scene,
            "interrupted": interrupted, "frames_per_agent": frames, "sim_duration_s": spec_dur,
            "sim_end_s": spec_dur,
            "models": next(iter(agents.values()), {}).get("models", {}) | {
                "view_alignment": spec.models.view_alignment, "depth_on_server": bool(spec.models.depth_on_server),
                "align_overrides": "applied (server.service --align-config align.json)" if spec.align else None,
                "network": "loopback UDP with the mission's per-link impairments (cgsim.comms.impair, seeded)"},
            "agents": agents, "server": server_stats, "bandwidth_csv": "bandwidth.csv"}


# ------------------------------------------------------------------------------ agent process
def agent_main(argv: list[str] | None = None) -> int:
    """The thin agent process (``python -m cgsim.mission.distributed agent ...``)."""
    p = argparse.ArgumentParser(prog="cgsim.mission.distributed agent")
    p.add_argument("--run-dir", required=True)
    p.add_argument("--agent", required=True)
    p.add_argument("--agent-id", type=int, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--key-file", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--position", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--upload-timeout", type=float, default=300.0)
    p.add_argument("--impair", default=None, help="JSON impairments of this agent's uplink (cgsim.comms.impair)")
    args = p.parse_args(argv)

    from agents.collab_client import CollabClient, make_agent_endpoint
    from cgsim.cli.server_cmd import load_key_file
    from cgsim.comms import SERVER_ID, UdpEndpoint
    from cgsim.datasets import load_sequence
    from cgsim.mission.deterministic import AgentLoop, make_encoder, peak_rss_mib, write_agent_outputs
    from cgsim.models.depth import depth_model_from_config

    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    run_dir = Path(args.run_dir)
    spec = load_mission(run_dir / "mission.yaml")
    cfg = spec.slam_config()
    encoder, enc_info = make_encoder(spec)
    depth_model = depth_model_from_config(cfg.depth)
    seq = load_sequence(args.dataset)
    host, _, port = args.connect.rpartition(":")
    udp = UdpEndpoint(peers={SERVER_ID: (host, int(port))})
    key = load_key_file(args.key_file)
    clock = time.monotonic
    t_start = clock()
    channel, up_link = udp, None
    if args.impair:
        from cgsim.comms.impair import ImpairedChannel, load_impairments

        seed, links = load_impairments(args.impair)
        channel = ImpairedChannel(udp, args.agent_id, links, seed=seed, clock=clock)
        up_link = channel.link(SERVER_ID)
    client = CollabClient(args.agent_id, make_agent_endpoint(args.agent_id, channel, key, clock))
    agent_depth = depth_model
    if spec.models.depth_on_server:
        from agents.server_depth import ServerDepth

        def pump() -> None:  # the live socket: poll (relayed encodings included) while the reply travels
            loop.poll()
            time.sleep(0.001)

        agent_depth = ServerDepth(client, pump, fallback=depth_model, timeout_s=max(spec.collab.depth_timeout_s, 5.0))
    loop = AgentLoop(args.agent, args.agent_id, cfg, seq.intrinsics, seq.T_cam_imu, agent_depth, encoder, client,
                     dynamic=enc_info["dynamic_keyframing"], match_threshold=spec.collab.match_threshold,
                     encode_every=spec.collab.encode_every, dense_interval=spec.collab.dense_interval)
    if not seq.T_cam_imu_known:
        loop.T_cam_imu = None  # no imu0 / imu_scale for a dataset that does not say
    loop.time_sync = seq.camera_time_sync
    loop.start()
    bw = {"t": [], "up": [], "down": []}

    def sample():
        bw["t"].append(clock() - t_start)
        # offered uplink (before the impairment drops anything), as in deterministic mode
        bw["up"].append(int(up_link.stats.bytes_sent if up_link is not None else udp.stats.bytes_sent))
        bw["down"].append(int(udp.stats.bytes_delivered))

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(seq), desc=args.agent, unit="frame", position=args.position, leave=True,
                   dynamic_ncols=True)
    interrupted = False
    uploaded = False
    last_sample = -1.0
    try:
        for i in range(len(seq)):
            if stop["flag"]:
                interrupted = True
                break
            frame = seq.frame(i)
            gt = seq.ground_truth(i) if getattr(depth_model, "uses_ground_truth", False) else None
            loop.process(frame, gt)
            loop.poll()
            if clock() - last_sample >= 0.1:
                sample()
                last_sample = clock()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(kf=len(loop.agent.keyframes), remote=loop.stats.remote_encodings, refresh=False)
        sample()
        explore_up, explore_s = bw["up"][-1], max(clock() - t_start, 1e-9)
        explore_by_type = dict(client.endpoint.stats.bytes_sent_by_type)
        loop.finish()
        if not interrupted:
            loop.upload()
            t_up = clock()
            t_end = t_up + args.upload_timeout
            while not loop.upload_done() and clock() < t_end and not stop["flag"]:
                loop.poll()
                if clock() - last_sample >= 0.1:
                    sample()
                    last_sample = clock()
                time.sleep(0.002)
            uploaded = loop.upload_done()
            loop.stats.upload_sim_seconds = clock() - t_up
            client.bye("mission complete" if uploaded else "upload incomplete")
            t_bye = clock() + 2.0
            while client.endpoint.pending_transfers and clock() < t_bye:
                loop.poll()
                time.sleep(0.005)
            interrupted = interrupted or stop["flag"]
    finally:
        if bar is not None:
            bar.close()
        sample()
        udp.close()
    cam = write_agent_outputs(loop, run_dir)
    s = loop.stats
    wall = max(clock() - t_start, 1e-9)
    out = {"agent_id": args.agent_id, "camera": cam, "frames": s.frames, "interrupted": interrupted,
           "fps": s.frames / s.slam_seconds if s.slam_seconds > 0 else float("nan"), "slam_seconds": s.slam_seconds,
           "encode_seconds": s.encode_seconds, "bytes_up": bw["up"][-1], "bytes_down": bw["down"][-1],
           "bytes_up_per_s": bw["up"][-1] / wall, "bytes_down_per_s": bw["down"][-1] / wall,
           "encodings_sent": s.encodings_sent, "remote_encodings": s.remote_encodings,
           "dynamic_matches": loop.dk.matches if loop.dk else 0, "forced_keyframes": loop.dk.forced if loop.dk else 0,
           "submap_bytes": s.submap_bytes, "uploaded": uploaded, "upload_sim_seconds": s.upload_sim_seconds,
           "upload_retries": client.upload_retries, "depth_calls": loop.agent.depth_calls,
           **(agent_depth.stats() if hasattr(agent_depth, "stats") else {}),
           "bytes_up_exploration": explore_up, "bytes_up_exploration_per_s": explore_up / explore_s,
           "bytes_up_exploration_by_type": explore_by_type, "pose_updates_sent": client.poses_sent,
           "uplink_impairment": None if up_link is None else {
               "packets_sent": up_link.stats.packets_sent, "dropped": dict(up_link.stats.dropped)},
           "peak_rss_mib": peak_rss_mib(),
           "models": {"depth": cfg.depth.model,
                      "depth_uses_ground_truth": bool(getattr(depth_model, "uses_ground_truth", False)),
                      "encoder": enc_info["used"], "encoder_requested": enc_info["requested"],
                      "encoder_fallback_reason": enc_info["fallback_reason"],
                      "dynamic_keyframing": enc_info["dynamic_keyframing"],
                      "view_alignment": "geometric (server.service default)", "motion_prior": cfg.motion_prior.kind,
                      "tracking": cfg.tracking.method, "rasterizer": cfg.render_backend},
           "bandwidth": bw}
    (run_dir / "agents" / args.agent / "agent_run.json").write_text(jsonio.dumps(out, indent=1))
    return 0 if uploaded else (130 if interrupted else 1)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "agent":
        sys.exit(agent_main(sys.argv[2:]))
    print("usage: python -m cgsim.mission.distributed agent --run-dir ... (started by run_distributed)",
          file=sys.stderr)
    sys.exit(2)
