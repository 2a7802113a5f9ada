"""Deterministic missions: one process, simulation time, lockstep, bit-reproducible for a seed.

    result = run_mission(load_mission("tiny"), "runs/tiny")

The loop (docs/missions.md, "Deterministic mode"): frame k of every agent is taken at
t_k = k / fps. For each k, every agent (in mission order) gets its dynamic-keyframing advice,
runs ``SlamAgent.process`` and, if the frame became a keyframe, queues its encoding and pose
for the server. Then the SimulatedNetwork, all CollabClients and the CollabServer are stepped
on a ManualClock from t_k to t_{k+1} in ``collab.net_dt_s`` steps; relayed encodings feed
each agent's DynamicKeyframing. Computation takes no simulation time (lockstep); the one
exception is ``models.depth_on_server``, whose round trips are network time: an agent waits
for its reply while the network (and the clock) moves on, and agents are served one after
another, so the clock runs ahead of the frame times by the waits (run.json ``clock_lag_s``;
per-second rates are then over the frames' time, not the clock's). After the
last frame every agent uploads its submap (reliable ARQ over the lossy links) and the network
is stepped until all uploads are acknowledged or ``collab.upload_deadline_s`` of simulation
time has passed; the server's merge stage (GlobalMapStage, run inline, not on a thread) aligns
and merges on arrival. Then the run folder is written and scored (cgsim.mission.rescore).

Frames come from the PettingZoo environment (:class:`cgsim.env.CgsimParallelEnv`), stepped in
lockstep: one env per distinct camera (a mission may give agents their own cameras), each
listing every agent with the same seed so that trajectories are identical across them.

``agents`` and ``server`` are imported inside functions only (cgsim never imports them at
module level; cgsim.mission is the composition root).
"""

from __future__ import annotations

import hashlib
import logging
import resource
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cgsim import jsonio
from cgsim.mission.spec import MissionSpec, save_mission

log = logging.getLogger(__name__)

__all__ = ["run_mission", "RunResult", "AgentLoop", "make_encoder", "TinyImageEncoder", "world_configs",
           "mission_key", "write_agent_outputs", "peak_rss_mib"]


def peak_rss_mib(children: bool = False) -> float:
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    r = resource.getrusage(who).ru_maxrss
    return float(r) / (1024.0 if sys.platform != "darwin" else 1024.0 * 1024.0)


def mission_key(spec: MissionSpec) -> bytes:
    """The mission's HMAC key: derived from name and seed (simulation only; a real deployment
    uses a random key file, as distributed mode does)."""
    return hashlib.sha256(f"cgsim-mission:{spec.name}:{spec.seed}".encode()).digest()


# ------------------------------------------------------------------------------ encoders
class TinyImageEncoder:
    """Fallback place descriptor: the zero-mean, unit-norm 16x12 grey thumbnail ("tiny
    images", Torralba et al. 2008). A real, if weak, global descriptor; used only when the
    mission's encoder cannot be loaded, and then named in metrics.json."""

    name = "tiny-image"
    dim = 192

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        g = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
        v = cv2.resize(g, (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1)
        v -= v.mean()
        n = float(np.linalg.norm(v))
        if n == 0.0:
            v[0], n = 1.0, 1.0  # a flat image: any fixed unit vector
        return v / n


def make_encoder(spec: MissionSpec) -> tuple[object, dict]:
    """The mission's keyframe encoder, or the tiny-image fallback when it cannot be loaded.

    Returns (encoder, info) where info records what was asked for, what is used, whether
    dynamic keyframing runs, and why not.
    """
    from cgsim.models.encoder import get_encoder

    want = spec.models.encoder
    info = {"requested": want, "used": want, "dynamic_keyframing": bool(spec.collab.dynamic_keyframing),
            "fallback_reason": None}
    try:
        return get_encoder(want, **spec.models.encoder_options), info
    except (ValueError, FileNotFoundError, OSError, KeyError) as exc:
        info.update(used=TinyImageEncoder.name, dynamic_keyframing=False,
                    fallback_reason=f"encoder {want!r} unavailable ({exc}); submap encodings from the "
                                    f"tiny-image descriptor, dynamic keyframing skipped")
        log.warning("%s", info["fallback_reason"])
        return TinyImageEncoder(), info


# ------------------------------------------------------------------------------ world
def world_configs(spec: MissionSpec) -> list[tuple[object, list[int]]]:
    """WorldConfigs for the mission, one per distinct camera, each with the agents it renders.

    Every WorldConfig lists all agents with the same seed, so trajectories (planned from the
    seed and the agent list, not from the camera) are identical across them.
    """
    from cgsim.sim.world import AgentSpec, WorldConfig
    from cgsim.types import ImuNoise

    agents = tuple(AgentSpec(a.name, a.profile, a.trajectory_file,
                             None if a.start is None else (a.start.x, a.start.y),
                             None if a.start is None else a.start.yaw_deg, imu_noise=a.imu_noise)
                   for a in spec.agents)
    any_noise = any(a.imu_noise for a in spec.agents)
    groups: dict[tuple, list[int]] = {}
    for i in range(len(spec.agents)):
        c = spec.agent_camera(i)
        groups.setdefault((c.width, c.height, c.fovy_deg), []).append(i)
    out = []
    extra = {}
    if spec.realism is not None:
        from dataclasses import fields as dc_fields

        if "preset" not in {f.name for f in dc_fields(WorldConfig)}:
            raise ValueError("realism: this cgsim.sim.world.WorldConfig has no realism preset field")
        extra["preset"] = spec.realism
    for (w, h, fov), idx in groups.items():
        cfg = WorldConfig(scene=spec.scene, agents=agents, duration_s=spec.duration_s, width=w, height=h,
                          fovy_deg=fov, fps=spec.fps, imu_rate_hz=spec.imu_rate_hz,
                          imu_noise=ImuNoise() if any_noise else None, shake=spec.shake,
                          shake_scale=spec.shake_scale, seed=spec.seed, **extra)
        out.append((cfg, idx))
    return out


class MissionWorld:
    """Frames and ground truth of every agent, read from one PettingZoo env per camera group.

    ``frame(i, k)`` must be asked in lockstep order (all agents of frame k before k + 1), as
    the mission loop does: the envs are stepped once per k.
    """

    def __init__(self, spec: MissionSpec) -> None:
        from cgsim.env import CgsimParallelEnv

        self.spec = spec
        self.envs = []
        self.owner: dict[int, int] = {}
        for cfg, idx in world_configs(spec):
            env = CgsimParallelEnv(cfg)
            obs, infos = env.reset(seed=spec.seed)
            for i in idx:
                self.owner[i] = len(self.envs)
            self.envs.append({"env": env, "obs": obs, "infos": infos})
        self.names = [a.name for a in spec.agents]
        first = self.envs[0]["env"].world
        self.n_frames = first.n_frames
        self.frame_times = first.frame_times
        self.T_cam_imu = first.T_cam_imu
        self._k = 0

    @property
    def worlds(self):
        """The simulated worlds under the envs (ground truth, scene mesh): scoring only."""
        return [e["env"].world for e in self.envs]

    def intrinsics(self, i: int):
        return self.envs[self.owner[i]]["env"].world.intrinsics

    def T_cam_imu_of(self, i: int):
        return self.envs[self.owner[i]]["env"].world.T_cam_imu

    def time_sync(self, i: int) -> dict | None:
        """Agent i's camera clock error (realism TimeSync as a dict), None when it has none."""
        r = getattr(self.envs[self.owner[i]]["env"].world, "realism", None)
        return None if r is None else r.camera_effects.to_dict().get("time_sync")

    def _advance_to(self, k: int) -> None:
        if k < self._k:
            raise ValueError(f"MissionWorld frames are read in lockstep; frame {k} was already passed")
        while self._k < k:
            for e in self.envs:
                env = e["env"]
                obs, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
                e["obs"], e["infos"] = obs, infos
            self._k += 1

    def frame(self, i: int, k: int):
        """(Frame, GroundTruth) of agent i at frame k, through the env's observation."""
        from cgsim.env import frame_from_observation

        self._advance_to(k)
        e = self.envs[self.owner[i]]
        name = self.names[i]
        return frame_from_observation(e["obs"][name], e["infos"][name])

    def mesh(self):
        return self.worlds[0].scene.mesh()

    def close(self) -> None:
        for e in self.envs:
            e["env"].close()


# ------------------------------------------------------------------------------ agent loop
@dataclass
class AgentStats:
    frames: int = 0
    slam_seconds: float = 0.0
    encode_seconds: float = 0.0
    encodings_sent: int = 0
    remote_encodings: int = 0
    dynamic_matches: int = 0
    forced_keyframes: int = 0
    submap_bytes: int = 0
    uploaded: bool = False
    upload_sim_seconds: float = float("nan")
    upload_retries: int = 0


class AgentLoop:
    """One agent: SlamAgent + DynamicKeyframing + CollabClient (used by both mission modes).

    ``client`` may be None (no collaboration). ``encoder`` gives the keyframe encodings;
    ``dynamic`` switches dynamic keyframing on (otherwise encodings are only sent).
    """

    def __init__(self, name: str, agent_id: int, slam_config, intrinsics, T_cam_imu, depth_model, encoder,
                 client=None, *, dynamic: bool = True, match_threshold: float = 0.2, encode_every: int = 1,
                 dense_interval: tuple[int, int] = (1, 2)) -> None:
        from agents.agent import SlamAgent
        from agents.collab_client import DynamicKeyframing

        self.name, self.agent_id = name, int(agent_id)
        self.cfg = slam_config
        self.intrinsics = intrinsics
        self.agent = SlamAgent(slam_config, intrinsics, T_cam_imu, depth_model)
        self.T_cam_imu = None if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
        self.imu_chunks: list = []  # the IMU samples the agent received, for the scale check (rescore)
        self.time_sync: dict | None = None  # the camera clock's error against the IMU's, if any (realism)
        self.depth_model = depth_model
        self.encoder = encoder
        self.client = client
        self.dk = None
        if dynamic:
            self.dk = DynamicKeyframing(encoder, match_threshold, encode_every=encode_every,
                                        base=(slam_config.keyframe.min_interval, slam_config.keyframe.max_interval),
                                        dense=tuple(dense_interval))
        self.kf_enc: dict[int, np.ndarray] = {}
        self.gt_poses: list[np.ndarray] = []
        self.gt_times: list[float] = []
        self.gt_kf_depth: dict[int, np.ndarray] = {}
        self.stats = AgentStats()

    def start(self) -> None:
        if self.client is not None:
            self.client.start(self.name, self.intrinsics, has_imu=True, software_version="cgsim-mission")

    def process(self, frame, gt=None) -> np.ndarray:
        """One frame: advice -> SLAM -> keyframe encoding + pose to the server. ``gt`` is
        handed only to a depth model that uses ground truth, and kept for scoring."""
        from agents.collab_client import apply_advice

        if hasattr(self.depth_model, "frame_index"):  # depth on the server: the request's keyframe id
            self.depth_model.frame_index = int(frame.index)

        t0 = time.perf_counter()
        imu = getattr(frame, "imu", None)
        if imu is not None and len(imu):
            self.imu_chunks.append(imu)
        if self.dk is not None:
            apply_advice(self.agent, self.dk.on_frame(frame.rgb))
        t1 = time.perf_counter()
        use_gt = gt if getattr(self.depth_model, "uses_ground_truth", False) else None
        T = self.agent.process(frame, use_gt)
        t2 = time.perf_counter()
        if self.agent.records[-1].is_keyframe:
            v = self.dk.encoding_for_keyframe(frame.rgb) if self.dk is not None else self.encoder.encode(frame.rgb)
            self.kf_enc[frame.index] = v
            if self.client is not None:
                self.client.send_encoding(frame.index, float(frame.t), v)
                self.client.send_pose(0, frame.index, float(frame.t), T)
                self.stats.encodings_sent += 1
            if gt is not None:
                self.gt_kf_depth[frame.index] = np.asarray(gt.depth, dtype=np.float32)
        t3 = time.perf_counter()
        if gt is not None:
            self.gt_poses.append(np.asarray(gt.T_world_cam, dtype=np.float64))
            self.gt_times.append(float(frame.t))
        self.stats.frames += 1
        self.stats.slam_seconds += t2 - t1
        self.stats.encode_seconds += (t1 - t0) + (t3 - t2)
        return T

    def poll(self) -> None:
        if self.client is None:
            return
        for e in self.client.step():
            self.stats.remote_encodings += 1
            if self.dk is not None:
                self.dk.on_remote_encoding(e)

    def finish(self) -> None:
        t0 = time.perf_counter()
        self.agent.finish()
        self.stats.slam_seconds += time.perf_counter() - t0
        if self.dk is not None:
            self.stats.dynamic_matches, self.stats.forced_keyframes = self.dk.matches, self.dk.forced

    def submap_message(self):
        from agents.collab_client import build_submap_message

        kfs = self.agent.keyframes
        enc = np.stack([self.kf_enc[k.index] if k.index in self.kf_enc else self.encoder.encode(k.rgb) for k in kfs])
        return build_submap_message(self.agent_id, 0, self.intrinsics, self.agent.gmap, [k.rgb for k in kfs],
                                    np.stack([k.T_world_cam for k in kfs]), np.array([k.t for k in kfs]), enc)

    def upload(self):
        msg = self.submap_message()
        self.stats.submap_bytes = len(msg.encode())
        self.client.upload_submap(msg)
        return msg

    def upload_done(self) -> bool:
        done = self.client is not None and self.client.upload_done(0)
        self.stats.uploaded = done
        return done


def _write_agent_imu(loop: AgentLoop, d: Path) -> bool:
    """agents/<name>/imu0/data.csv (EuRoC): the IMU samples the agent received, so a re-score
    can run the IMU scale check (cgsim.eval.imu_scale). Only with a gyroscope; True if written."""
    from cgsim.datasets import write_euroc_imu
    from cgsim.types import ImuSamples

    chunks = [c for c in loop.imu_chunks if c.gyro is not None]
    if not chunks or len(chunks) != len(loop.imu_chunks) or loop.T_cam_imu is None:
        return False
    imu = ImuSamples(np.concatenate([c.t for c in chunks]), np.concatenate([c.accel for c in chunks]),
                     np.concatenate([c.gyro for c in chunks]))
    keep = np.concatenate([[True], np.diff(imu.t) > 0])  # a sample delivered twice (a frame boundary) once
    (d / "imu0").mkdir(parents=True, exist_ok=True)
    write_euroc_imu(d / "imu0" / "data.csv", ImuSamples(imu.t[keep], imu.accel[keep], imu.gyro[keep]))
    return True


def write_agent_outputs(loop: AgentLoop, run_dir: Path) -> dict:
    """agents/<name>/{trajectory.txt, keyframes.txt, map.ply, keyframes.npz, imu0/data.csv};
    gt/<name>.txt and gt/<name>_keyframes.npz (ground truth for re-scoring without
    re-simulation). Returns the camera facts for run.json (with T_cam_imu when the IMU was kept)."""
    from cgsim.datasets import write_tum_trajectory

    a = loop.agent
    d = run_dir / "agents" / loop.name
    d.mkdir(parents=True, exist_ok=True)
    t, T = a.trajectory
    write_tum_trajectory(d / "trajectory.txt", t, T, header=f"{loop.name}: SLAM estimate, T_world_cam, world = first camera")
    tk, Tk = a.keyframe_trajectory
    write_tum_trajectory(d / "keyframes.txt", tk, Tk, header=f"{loop.name}: keyframes (BA-refined), T_world_cam")
    a.gmap.to_ply(d / "map.ply")
    kfs = a.keyframes
    K = loop.intrinsics
    # the live keyframe encodings (before the wire's int8 quantisation), so an offline re-merge
    # (cgsim.eval.remerge) ranks candidates as the live server did, even after the encoder changed
    enc = [loop.kf_enc.get(k.index) for k in kfs]
    extra = {}
    if kfs and all(e is not None for e in enc):
        extra["encodings"] = np.stack([np.asarray(e, dtype=np.float32).reshape(-1) for e in enc])
    np.savez_compressed(d / "keyframes.npz", index=np.array([k.index for k in kfs], dtype=np.int64),
                        t=np.array([k.t for k in kfs], dtype=np.float64),
                        rgb=np.stack([k.rgb for k in kfs]) if kfs else np.zeros((0, K.height, K.width, 3), np.uint8),
                        depth_est=np.stack([k.depth for k in kfs]).astype(np.float32) if kfs
                        else np.zeros((0, K.height, K.width), np.float32), **extra)
    g = run_dir / "gt"
    g.mkdir(parents=True, exist_ok=True)
    if loop.gt_poses:
        write_tum_trajectory(g / f"{loop.name}.txt", np.array(loop.gt_times), np.stack(loop.gt_poses),
                             header=f"{loop.name}: ground truth T_world_cam (simulator world)")
    idx = [k.index for k in kfs if k.index in loop.gt_kf_depth]
    np.savez_compressed(g / f"{loop.name}_keyframes.npz", index=np.array(idx, dtype=np.int64),
                        depth=np.stack([loop.gt_kf_depth[i] for i in idx]) if idx
                        else np.zeros((0, K.height, K.width), np.float32))
    cam = {"width": K.width, "height": K.height, "K": np.asarray(K.K).tolist()}
    if _write_agent_imu(loop, d):
        cam["T_cam_imu"] = loop.T_cam_imu.tolist()
        if loop.time_sync:
            cam["time_sync"] = dict(loop.time_sync)  # frame stamps are on the camera's clock
    return cam


# ------------------------------------------------------------------------------ the run
@dataclass
class RunResult:
    """What a mission run produced: the run folder, its metrics, the report path."""

    run_dir: Path
    metrics: dict
    report: Path | None = None
    recording: Path | None = None
    interrupted: bool = False
    facts: dict = field(default_factory=dict)


class _Interrupt:
    """SIGINT -> a flag checked between frames (the run then writes what it has)."""

    def __init__(self) -> None:
        self.flag = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._on)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _on(self, signum, frame) -> None:
        if self.flag:  # second Ctrl-C: give up at once
            raise KeyboardInterrupt
        self.flag = True
        print("\ninterrupted: finishing the current frame, then writing partial results "
              "(Ctrl-C again to abort)", file=sys.stderr, flush=True)

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


class _MergeStage:
    """GlobalMapStage(run_dir) with wall-clock accounting of the alignment + merge."""

    def __init__(self, run_dir: Path, align_config) -> None:
        from server.merge import GlobalMap
        from server.runtime import GlobalMapStage

        self.stage = GlobalMapStage(run_dir, GlobalMap(align_config))
        self.seconds = 0.0
        self.count = 0

    def __call__(self, submap) -> None:
        t0 = time.perf_counter()
        try:
            self.stage(submap)
        finally:
            self.seconds += time.perf_counter() - t0
            self.count += 1


def run_mission(spec: MissionSpec, out_dir: str | Path | None = None, *, progress: bool = True,
                report: bool = True, record: bool | None = None) -> RunResult:
    """Run ``spec`` deterministically (module docstring) into ``out_dir`` and score it.

    Returns a :class:`RunResult`; metrics.json, report.md and recording.rrd are in the folder.
    Ctrl-C stops after the current frame, writes the per-agent outputs and partial metrics
    (``"interrupted": true``) and skips the upload and merge.
    """
    from agents.collab_client import CollabClient, make_agent_endpoint
    from cgsim.comms import SERVER_ID, ManualClock, SimulatedNetwork
    from cgsim.models.depth import depth_model_from_config
    from server.runtime import CollabServer, ServerConfig, make_endpoint

    t_wall = time.perf_counter()
    run_dir = spec.run_dir(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_mission(spec, run_dir / "mission.yaml")
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    world = MissionWorld(spec)
    timings["world_setup_s"] = time.perf_counter() - t0
    cfg = spec.slam_config()
    encoder, enc_info = make_encoder(spec)
    depth_model = depth_model_from_config(cfg.depth)

    clock = ManualClock()
    net = SimulatedNetwork(clock, seed=spec.seed, default=spec.network.link_config("*", "up"))
    key = mission_key(spec)
    merge = _MergeStage(run_dir, spec.align_config()) if spec.collab.merge else None
    # Inline merge: alignment must not run on a thread whose timing would leak into the result.
    scfg = ServerConfig(merge_in_background=False, liveness_timeout_s=max(10.0, spec.duration_s))
    state = run_dir / "server_state"
    if state.exists():
        import shutil

        shutil.rmtree(state)  # a rerun into the same folder starts a fresh server
    depth_service = None
    frame_gt_depth: dict[int, dict[int, np.ndarray]] = {}  # agent id -> {frame index: true depth}, recent frames
    if spec.models.depth_on_server:
        from server.depth_service import DepthService

        def true_depth(agent_id: int, keyframe_id: int):
            # the simulator hook of the server's simulated model: the agent's recent frames (a
            # request the agent gave up on may still arrive a few frames later)
            return frame_gt_depth.get(agent_id, {}).get(keyframe_id)

        # the server's own instance; requests are served in the order the agents make them,
        # which is the order the local model would see them in
        depth_service = DepthService(depth_model_from_config(cfg.depth), true_depth)
    srv = CollabServer(scfg, make_endpoint(net.endpoint(SERVER_ID), key, clock, state_dir=state, config=scfg),
                       merge_stage=merge, state_dir=state, depth_service=depth_service)
    loops: list[AgentLoop] = []
    for i, a in enumerate(spec.agents):
        aid = i  # node ids 0..31 (docs/protocol.md): agent_0 is node 0
        net.set_link(aid, SERVER_ID, spec.network.link_config(a.name, "up"))
        net.set_link(SERVER_ID, aid, spec.network.link_config(a.name, "down"))
        client = CollabClient(aid, make_agent_endpoint(aid, net.endpoint(aid), key, clock))
        agent_depth = depth_model
        if spec.models.depth_on_server:
            from agents.server_depth import ServerDepth

            # waiting for the reply moves the simulated network (and its clock) on, one step at a time
            agent_depth = ServerDepth(client, lambda: step_network(clock.now + spec.collab.net_dt_s),
                                      fallback=depth_model, timeout_s=spec.collab.depth_timeout_s)
        loops.append(AgentLoop(a.name, aid, cfg, world.intrinsics(i), world.T_cam_imu_of(i), agent_depth, encoder,
                               client, dynamic=enc_info["dynamic_keyframing"],
                               match_threshold=spec.collab.match_threshold,
                               encode_every=spec.collab.encode_every, dense_interval=spec.collab.dense_interval))
        loops[-1].time_sync = world.time_sync(i)
        loops[-1].start()

    bw_t: list[float] = []
    bw: dict[str, list[tuple[int, int, int, int]]] = {lp.name: [] for lp in loops}  # up/down sent, delivered
    next_sample = [0.0]

    def sample_bandwidth() -> None:
        links = net.links()
        bw_t.append(clock.now)
        for lp in loops:
            up = links.get((lp.agent_id, SERVER_ID))
            down = links.get((SERVER_ID, lp.agent_id))
            bw[lp.name].append((0 if up is None else up.stats.bytes_sent, 0 if down is None else down.stats.bytes_sent,
                                0 if up is None else up.stats.bytes_delivered,
                                0 if down is None else down.stats.bytes_delivered))

    net_seconds = [0.0]

    def step_network(until: float, stop=None) -> bool:
        t = time.perf_counter()
        dt = spec.collab.net_dt_s
        try:
            while clock.now < until - 1e-9:
                clock.advance(min(dt, until - clock.now))
                for lp in loops:
                    lp.poll()
                srv.step()
                if clock.now >= next_sample[0]:
                    sample_bandwidth()
                    next_sample[0] = clock.now + 0.1
                if stop is not None and stop():
                    return True
            return False
        finally:
            net_seconds[0] += time.perf_counter() - t

    n = world.n_frames
    bars = []
    if progress:
        from tqdm import tqdm

        bars = [tqdm(total=n, desc=lp.name, unit="frame", position=i, leave=True, dynamic_ncols=True)
                for i, lp in enumerate(loops)]
    interrupted = False
    render_s = 0.0
    frames_done = 0
    with _Interrupt() as intr:
        for k in range(n):
            if intr.flag:
                interrupted = True
                break
            for i, lp in enumerate(loops):
                t = time.perf_counter()
                frame, gt = world.frame(i, k)
                render_s += time.perf_counter() - t
                if gt.extra.get("dropped"):
                    # Realism dropped this frame: the agent never sees it. Its IMU samples
                    # arrive with the next delivered frame (cgsim.sim.realism).
                    if bars:
                        bars[i].update(1)
                    continue
                if depth_service is not None:
                    recent = frame_gt_depth.setdefault(lp.agent_id, {})
                    recent[frame.index] = np.asarray(gt.depth, dtype=np.float32)
                    for old_k in [j for j in recent if j < frame.index - 20]:
                        del recent[old_k]
                lp.process(frame, gt)
                if bars:
                    bars[i].update(1)
                    bars[i].set_postfix(kf=len(lp.agent.keyframes), remote=lp.stats.remote_encodings, refresh=False)
            frames_done = k + 1
            step_network(float(world.frame_times[k]) + 1.0 / spec.fps)
        for b in bars:
            b.close()
        t_frames_end = clock.now
        # Exploration uplink (issue #5 target <= 10 KB/s): everything an agent sent before its
        # submap upload: encodings, pose updates, heartbeats, acks, retransmissions, headers.
        explore_links = net.links()
        explore_up = {lp.name: (explore_links[(lp.agent_id, SERVER_ID)].stats.bytes_sent
                                if (lp.agent_id, SERVER_ID) in explore_links else 0,
                                dict(lp.client.endpoint.stats.bytes_sent_by_type) if lp.client is not None else {})
                      for lp in loops}
        for lp in loops:
            lp.finish()
        timings["render_s"] = render_s
        upload_s = 0.0
        if not interrupted:
            t = time.perf_counter()
            for lp in loops:
                lp.upload()
            t_up = clock.now
            deadline = clock.now + spec.collab.upload_deadline_s
            pending = {lp.name for lp in loops}

            def all_uploaded() -> bool:
                for lp in loops:
                    if lp.name in pending and lp.upload_done():
                        pending.discard(lp.name)
                        lp.stats.upload_sim_seconds = clock.now - t_up
                    if intr.flag:
                        return True
                # and everything queued behind a slow Init ack (encodings) has been delivered
                return not pending and all(lp.client is None or lp.client.idle for lp in loops)

            while clock.now < deadline and not all_uploaded():
                step_network(min(deadline, clock.now + 1.0), all_uploaded)
            interrupted = interrupted or intr.flag
            for lp in loops:
                lp.stats.upload_retries = lp.client.upload_retries
                lp.client.bye("mission complete" if lp.stats.uploaded else "upload incomplete")
            step_network(clock.now + 0.5)
            sample_bandwidth()
            upload_s = time.perf_counter() - t
        timings["network_s"] = net_seconds[0]
        timings["upload_wall_s"] = upload_s
    srv.close()
    world.close()

    agents_info = {}
    for lp in loops:
        agents_info[lp.name] = write_agent_outputs(lp, run_dir)
    # bandwidth.csv: cumulative bytes per link at simulation times; *_bytes = delivered to the
    # receiver (what the link carried), *_sent = offered by the sender (retransmissions, and
    # packets later lost or tail-dropped, included)
    with open(run_dir / "bandwidth.csv", "w") as f:
        f.write("t_s," + ",".join(f"{lp.name}_up_bytes,{lp.name}_down_bytes,{lp.name}_up_sent,{lp.name}_down_sent"
                                  for lp in loops) + "\n")
        for j, t in enumerate(bw_t):
            f.write(f"{t:.4f}," + ",".join("{2},{3},{0},{1}".format(*bw[lp.name][j]) for lp in loops) + "\n")

    sim_duration = max(t_frames_end, 1e-9)
    clock_lag = 0.0
    if spec.models.depth_on_server and frames_done:
        # the depth waits ran the clock ahead of the frames: rates over the frames' own time
        frames_time = float(world.frame_times[frames_done - 1]) + 1.0 / spec.fps
        clock_lag = t_frames_end - frames_time
        sim_duration = max(frames_time, 1e-9)
    facts = {
        "mission": spec.name, "mode": "deterministic", "seed": spec.seed, "scene": spec.scene,
        "interrupted": interrupted, "frames_per_agent": frames_done, "sim_duration_s": float(t_frames_end),
        "sim_end_s": float(clock.now), "realism": spec.realism,
        **({"clock_lag_s": float(clock_lag)} if spec.models.depth_on_server else {}),
        "models": {"depth": cfg.depth.model, "depth_uses_ground_truth": bool(getattr(depth_model, "uses_ground_truth", False)),
                   "encoder": enc_info["used"], "encoder_requested": enc_info["requested"],
                   "encoder_fallback_reason": enc_info["fallback_reason"],
                   "dynamic_keyframing": enc_info["dynamic_keyframing"],
                   "view_alignment": spec.models.view_alignment, "motion_prior": cfg.motion_prior.kind,
                   "tracking": cfg.tracking.method, "rasterizer": cfg.render_backend,
                   "depth_on_server": bool(spec.models.depth_on_server)},
        "agents": {}, "server": _server_facts(srv),
    }
    for lp in loops:
        s = lp.stats
        last = bw[lp.name][-1] if bw[lp.name] else (0, 0, 0, 0)
        facts["agents"][lp.name] = {
            "agent_id": lp.agent_id, "camera": agents_info[lp.name],
            "fps": s.frames / s.slam_seconds if s.slam_seconds > 0 else float("nan"),
            "slam_seconds": s.slam_seconds, "encode_seconds": s.encode_seconds,
            "bytes_up": int(last[0]), "bytes_down": int(last[1]),
            "bytes_up_per_s": last[0] / sim_duration, "bytes_down_per_s": last[1] / sim_duration,
            "encodings_sent": s.encodings_sent, "remote_encodings": s.remote_encodings,
            "dynamic_matches": s.dynamic_matches, "forced_keyframes": s.forced_keyframes,
            "submap_bytes": s.submap_bytes, "uploaded": s.uploaded, "upload_sim_seconds": s.upload_sim_seconds,
            "upload_retries": s.upload_retries, "depth_calls": lp.agent.depth_calls,
            **(lp.depth_model.stats() if hasattr(lp.depth_model, "stats") else {}),
            "bytes_up_exploration": int(explore_up[lp.name][0]),
            "bytes_up_exploration_per_s": explore_up[lp.name][0] / sim_duration,
            "bytes_up_exploration_by_type": explore_up[lp.name][1],
            "pose_updates_sent": lp.client.poses_sent if lp.client is not None else 0,
            "pose_updates_received": int(srv.pose_updates_by_agent.get(lp.agent_id, 0)),
            "link_up": _link_dict(net.link_config(lp.agent_id, SERVER_ID)),
            "link_down": _link_dict(net.link_config(SERVER_ID, lp.agent_id)),
        }
    timings["merge_s"] = merge.seconds if merge is not None else 0.0
    total_frames = frames_done * len(loops)
    slam_total = sum(lp.stats.slam_seconds for lp in loops)
    facts["timing"] = {**timings, "slam_s": slam_total,
                       "frames_per_s": {"render": total_frames / render_s if render_s > 0 else float("nan"),
                                        "slam": total_frames / slam_total if slam_total > 0 else float("nan"),
                                        "network": total_frames / net_seconds[0] if net_seconds[0] > 0 else float("nan")}}
    facts["peak_rss_mib"] = peak_rss_mib()
    facts["bandwidth_csv"] = "bandwidth.csv"
    facts["wall_seconds_before_scoring"] = time.perf_counter() - t_wall
    (run_dir / "run.json").write_text(jsonio.dumps(facts, indent=1))
    return finish_run(run_dir, t_wall, report=report, record=spec.record if record is None else record,
                      interrupted=interrupted)


def finish_run(run_dir: Path, t_wall: float, *, report: bool = True, record: bool = True,
               interrupted: bool = False) -> RunResult:
    """Score the run folder, write metrics.json, report.md + figures and recording.rrd."""
    from cgsim.mission.rescore import score_run

    t = time.perf_counter()
    metrics = score_run(run_dir)
    score_s = time.perf_counter() - t
    rep = rec = None
    extra = {}
    if report:
        t = time.perf_counter()
        from cgsim.mission.report import write_report

        try:
            rep = write_report(run_dir, metrics)
        except Exception as exc:  # a figure must not lose the run's numbers
            log.exception("report failed")
            metrics["report_error"] = f"{type(exc).__name__}: {exc}"
        extra["report_s"] = time.perf_counter() - t
    if record:
        t = time.perf_counter()
        from cgsim.mission.recording import write_recording

        try:
            rec = write_recording(run_dir, run_dir / "recording.rrd", metrics)
        except Exception as exc:
            log.exception("recording failed")
            metrics["recording_error"] = f"{type(exc).__name__}: {exc}"
        extra["recording_s"] = time.perf_counter() - t
    metrics.setdefault("timing", {}).update({"scoring_s": score_s, **extra})
    metrics["wall_seconds"] = time.perf_counter() - t_wall
    metrics["peak_rss_mib"] = max(float(metrics.get("peak_rss_mib") or 0.0), peak_rss_mib())
    metrics["interrupted"] = bool(interrupted or metrics.get("interrupted", False))
    (run_dir / "metrics.json").write_text(jsonio.dumps(metrics, indent=1))
    if report and rep is not None:
        # the report quotes wall_seconds: rewrite it with the final numbers (cheap: figures are kept)
        from cgsim.mission.report import write_report

        write_report(run_dir, metrics, figures=False)
    return RunResult(run_dir, metrics, rep, rec, metrics["interrupted"])


def _server_facts(srv) -> dict:
    c = srv.counters()
    return {"encodings_cached": c["encodings_cached"], "encodings_sent": c["encodings_sent"],
            "encodings_delivered": c["encodings_delivered"], "fanout_bytes": c["fanout_bytes"],
            "submaps_received": c["submaps_received"], "submaps_merged": c["submaps_merged"],
            "merge_errors": c["merge_errors"], "pose_updates": c["pose_updates"], "agents": c["agents"],
            "depth_requests": c.get("depth_requests", 0), "depth_replies": c.get("depth_replies", 0)}


def _link_dict(lc) -> dict:
    from dataclasses import asdict

    return {k: v for k, v in asdict(lc).items() if k in ("loss", "burst_p", "burst_r", "burst_loss", "latency_s",
                                                          "jitter_s", "bandwidth_bps", "up")}

