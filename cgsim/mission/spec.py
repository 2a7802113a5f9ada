"""Mission files: schema, validation with errors that name the bad field, and lookup by name.

A mission is one YAML file (docs/missions.md has the full schema)::

    name: apartment-two-agents
    scene: apartment
    seed: 0
    duration_s: 20
    fps: 10
    camera: {width: 160, height: 120, fovy_deg: 60}
    agents:
      - {name: agent_0, profile: room-tour}
      - {name: agent_1, profile: square, start: {x: 2.0, y: 1.5, yaw_deg: 90}, imu_noise: false}
    network:
      default: {latency_s: 0.02, bandwidth_bps: 5.0e6}
      links: {agent_1: {loss: 0.1}, "agent_0:up": {burst: {rate: 0.1, mean_len: 4}}}
    models: {depth: simulated, encoder: vlad, view_alignment: geometric}
    slam: {mapping: {iterations_per_keyframe: 20}}       # SlamConfig overrides (docs/slam.md)

:func:`load_mission` accepts a path or a shipped mission's name (``missions/<name>.yaml`` in
the repository, found relative to this package so an editable install works from any
directory). Every problem raises :class:`MissionError` whose message starts with the dotted
field path, e.g. ``agents[1].profile: unknown profile 'sqare'; known: ...``.

Nothing here imports ``agents`` or ``server`` at module level; the SLAM / alignment overrides
are checked against their config classes lazily (cgsim.mission is the composition root).
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

__all__ = ["MissionError", "CameraSpec", "StartSpec", "AgentMission", "NetworkSpec", "ModelsSpec",
           "CollabSpec", "MissionSpec", "load_mission", "parse_mission", "find_mission", "list_missions",
           "missions_dir", "mission_to_dict", "save_mission", "TINY"]

#: What an agent's name may be: it becomes file and folder names in the run folder.
_AGENT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,63}")


class MissionError(ValueError):
    """A mission file or dict is malformed; ``field`` is the dotted path of the bad entry."""

    def __init__(self, field_path: str, message: str, source: str | None = None) -> None:
        self.field = field_path
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field_path}: {message}" if field_path else f"{where}{message}")


# ---------------------------------------------------------------------------------- schema
@dataclass(frozen=True, slots=True)
class CameraSpec:
    """Pinhole camera of an agent (square pixels, principal point at the centre)."""

    width: int = 160
    """Image width, pixels (>= 16: the keyframe encoders need at least 16x16)."""
    height: int = 120
    """Image height, pixels (>= 16)."""
    fovy_deg: float = 60.0
    """Vertical field of view, degrees."""


@dataclass(frozen=True, slots=True)
class StartSpec:
    """Start on the floor of the scene (world frame, metres / degrees)."""

    x: float
    y: float
    yaw_deg: float | None = None
    """Heading; None lets the trajectory planner choose."""


@dataclass(frozen=True, slots=True)
class AgentMission:
    """One handheld agent: a motion profile or a replayed TUM trajectory file."""

    name: str
    profile: str | None = "room-tour"
    """Motion profile (cgsim.sim.profiles.list_profiles()); None when ``trajectory_file`` is set."""
    trajectory_file: str | None = None
    """TUM file of T_world_cam replayed from the start pose (resolved relative to the mission file)."""
    start: StartSpec | None = None
    camera: CameraSpec | None = None
    """None: the mission's ``camera``. Cameras that differ between agents are simulated in
    separate worlds (same seed, same trajectories)."""
    imu_noise: bool = True
    """False: a noise- and bias-free IMU (the ground-truth-consistent one)."""


@dataclass(frozen=True, slots=True)
class NetworkSpec:
    """The simulated network: a default LinkConfig and per-link overrides.

    ``default`` and every ``links`` value hold cgsim.comms.LinkConfig fields (loss, burst_p,
    burst_r, burst_loss, latency_s, jitter_s, bandwidth_bps, queue_packets, reorder, duplicate,
    corrupt, ...) plus the shorthand ``burst: {rate, mean_len}`` (a Gilbert-Elliott channel with
    that long-run loss rate and mean burst length in packets). ``links`` keys: ``NAME`` (both
    directions between agent NAME and the server), ``NAME:up`` (agent -> server) or
    ``NAME:down`` (server -> agent); ``*`` / ``*:up`` / ``*:down`` apply to every agent.
    Distributed missions run over real UDP on 127.0.0.1 and ignore this section.
    """

    default: dict = field(default_factory=dict)
    links: dict = field(default_factory=dict)

    def link_config(self, agent: str, direction: str):
        """cgsim.comms.LinkConfig of agent<->server in ``direction`` ("up" | "down")."""
        d = dict(self.default)
        for key in ("*", f"*:{direction}", agent, f"{agent}:{direction}"):
            d.update(self.links.get(key, {}))
        return _link_from_dict(d, "network")


@dataclass(frozen=True, slots=True)
class ModelsSpec:
    """Which pluggable models produce the result (all recorded in metrics.json)."""

    depth: str = "simulated"
    """cgsim.models.depth registry name: simulated | oracle | depth-pro | depth-anything-v2."""
    depth_options: dict = field(default_factory=dict)
    encoder: str = "vlad"
    """cgsim.models.encoder registry name (vlad | netvlad)."""
    encoder_options: dict = field(default_factory=dict)
    view_alignment: str = "geometric"
    """server.view_alignment registry name (geometric | vggt)."""
    view_alignment_options: dict = field(default_factory=dict)
    motion_prior: str = "imu"
    """imu (IMU pre-integration) | constant_velocity."""
    depth_on_server: bool = False
    """Run the depth model on the server, as the paper does: each keyframe image goes up as a
    DepthRequest and the depth comes back as a DepthReply over the agent's simulated link
    (agents/server_depth.py, server/depth_service.py); the wait is simulated time (distributed:
    wall-clock, the server process reading the true depth from the exported datasets)."""


@dataclass(frozen=True, slots=True)
class CollabSpec:
    """Collaboration behaviour of the mission runner (our knobs, not the paper's)."""

    dynamic_keyframing: bool = True
    """Densify keyframes where another agent's encodings match (paper sec. 3.3)."""
    match_threshold: float = 0.2
    """Cosine similarity that counts as overlap for dynamic keyframing (the default VLAD v3
    encoder's operating point, agents.collab_client.DEFAULT_MATCH_THRESHOLD)."""
    encode_every: int = 1
    """Encode one frame in this many for dynamic keyframing (the encoder is the costly part)."""
    upload_deadline_s: float = 600.0
    """Simulation seconds after the last frame within which submap uploads must complete."""
    net_dt_s: float = 0.005
    """Network step of the lockstep loop, simulation seconds."""
    merge: bool = True
    """Align and merge the submaps into a global map (False: only collect them)."""
    dense_interval: tuple[int, int] = (1, 2)
    """Keyframe (min, max) interval in frames while dynamic keyframing densifies (the SLAM's
    own is ``keyframe.min_interval`` / ``max_interval``, 2 / 5)."""
    depth_timeout_s: float = 1.0
    """With ``models.depth_on_server``: simulation seconds an agent waits for the server's depth
    before its own model answers (counted in run.json ``depth_timeouts``)."""


@dataclass(frozen=True, slots=True)
class MissionSpec:
    """A whole mission (module docstring)."""

    name: str
    scene: str
    agents: tuple[AgentMission, ...]
    description: str = ""
    seed: int = 0
    duration_s: float = 20.0
    fps: float = 10.0
    imu_rate_hz: float = 200.0
    camera: CameraSpec = field(default_factory=CameraSpec)
    shake: bool = True
    shake_scale: float = 1.0
    realism: str | None = None
    """Camera/IMU realism preset (cgsim.sim.realism.list_presets(): clean, phone, harsh); None: off."""
    network: NetworkSpec = field(default_factory=NetworkSpec)
    models: ModelsSpec = field(default_factory=ModelsSpec)
    collab: CollabSpec = field(default_factory=CollabSpec)
    slam: dict = field(default_factory=dict)
    """SlamConfig overrides (agents/config.py: the paper's parameter table where the paper gives
    a value, the keyframe tracker with the depth scale anchor since session 14; the paper's
    frame-to-model tracking is agents/configs/paper.yaml's values)."""
    align: dict = field(default_factory=dict)
    """server AlignConfig overrides (server/align_config.py)."""
    output: str | None = None
    """Default run folder (``--out`` wins); relative paths are relative to the working directory."""
    record: bool = True
    """Write recording.rrd (rerun)."""
    source: str | None = None
    """The file it was read from (not part of the schema; set by load_mission)."""

    def agent_camera(self, i: int) -> CameraSpec:
        return self.agents[i].camera or self.camera

    def with_(self, **kw) -> "MissionSpec":
        return replace(self, **kw)

    def run_dir(self, out_dir: str | Path | None = None, distributed: bool = False) -> Path:
        """The run folder: ``out_dir``, else the mission's ``output``, else runs/<name> (with
        ``-distributed`` for a distributed run)."""
        return Path(out_dir or self.output or f"runs/{self.name}{'-distributed' if distributed else ''}")

    def slam_config(self):
        """The resolved agents.config.SlamConfig (overrides + models + seed)."""
        from agents.config import SlamConfig

        cfg = SlamConfig.from_dict(copy.deepcopy(self.slam)) if self.slam else SlamConfig()
        return cfg.replace(depth={"model": self.models.depth, "options": dict(self.models.depth_options)},
                           motion_prior={"kind": self.models.motion_prior}, seed=int(self.seed))

    def align_config(self):
        """The resolved server.align_config.AlignConfig (overrides + view aligner)."""
        from agents.config import from_dict
        from server.align_config import AlignConfig

        d = copy.deepcopy(self.align)
        d["view_aligner"] = self.models.view_alignment
        d["view_aligner_options"] = dict(self.models.view_alignment_options)
        return from_dict(AlignConfig, d)


# ------------------------------------------------------------------------------- parsing
_LINK_SHORTHAND = ("burst",)


def _link_from_dict(d: dict, where: str):
    from cgsim.comms import ConfigError as CommsConfigError, LinkConfig

    d = dict(d)
    names = {f.name for f in fields(LinkConfig)}
    unknown = sorted(set(d) - names - set(_LINK_SHORTHAND))
    if unknown:
        raise MissionError(f"{where}.{unknown[0]}", f"unknown link field; known: {', '.join(sorted(names))}, burst")
    for k, v in list(d.items()):
        if isinstance(v, str) and k not in ("burst",):
            try:
                d[k] = float(v)  # YAML reads 5e6 (no dot) as a string
            except ValueError:
                raise MissionError(f"{where}.{k}", f"expected a number, got {v!r}") from None
    if "queue_packets" in d:
        d["queue_packets"] = _int(d["queue_packets"], f"{where}.queue_packets")
    if "corrupt_bits" in d:
        d["corrupt_bits"] = _int(d["corrupt_bits"], f"{where}.corrupt_bits")
    burst = d.pop("burst", None)
    try:
        if burst is not None:
            if not isinstance(burst, dict) or set(burst) - {"rate", "mean_len"} or "rate" not in burst:
                raise MissionError(f"{where}.burst", f"expected {{rate: P, mean_len: N}}, got {burst!r}")
            return LinkConfig.gilbert_elliott(float(burst["rate"]), float(burst.get("mean_len", 4.0)), **d)
        return LinkConfig(**d)
    except CommsConfigError as exc:
        f = getattr(exc, "field", None)
        msg = str(exc)
        if f and msg.startswith(f"{f}: "):
            msg = msg[len(f) + 2:]
        raise MissionError(f"{where}.{f}" if f else where, msg) from None
    except TypeError as exc:
        raise MissionError(where, str(exc)) from None


def _int(v, path: str, lo: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not v.is_integer()):
        raise MissionError(path, f"expected an integer, got {v!r}")
    v = int(v)
    if lo is not None and v < lo:
        raise MissionError(path, f"expected an integer >= {lo}, got {v}")
    return v


def _num(v, path: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            raise MissionError(path, f"expected a number, got {v!r}") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MissionError(path, f"expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise MissionError(path, f"expected a number > 0, got {v!r}")
    if nonneg and v < 0:
        raise MissionError(path, f"expected a number >= 0, got {v!r}")
    return float(v)


def _bool(v, path: str) -> bool:
    if not isinstance(v, bool):
        raise MissionError(path, f"expected true or false, got {v!r}")
    return v


def _str(v, path: str) -> str:
    if not isinstance(v, str) or not v:
        raise MissionError(path, f"expected a non-empty string, got {v!r}")
    return v


def _mapping(v, path: str) -> dict:
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise MissionError(path, f"expected a mapping, got {type(v).__name__} {v!r}")
    return v


def _check_keys(d: dict, cls, path: str, extra: tuple[str, ...] = ()) -> None:
    known = [f.name for f in fields(cls) if f.name != "source"] + list(extra)
    for k in d:
        if k not in known:
            import difflib

            close = difflib.get_close_matches(str(k), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise MissionError(f"{path}{'.' if path else ''}{k}", f"unknown field{hint}; known: {', '.join(known)}")


def _camera(d, path: str) -> CameraSpec:
    d = _mapping(d, path)
    _check_keys(d, CameraSpec, path)
    c = CameraSpec()
    w = _int(d.get("width", c.width), f"{path}.width", 16)
    h = _int(d.get("height", c.height), f"{path}.height", 16)
    fov = _num(d.get("fovy_deg", c.fovy_deg), f"{path}.fovy_deg", positive=True)
    if fov >= 170:
        raise MissionError(f"{path}.fovy_deg", f"expected < 170 degrees, got {fov}")
    return CameraSpec(w, h, fov)


def _scene_names() -> tuple[list[str], object]:
    from cgsim.sim import scenes

    return sorted(scenes._BUILTIN), scenes._PROCEDURAL


def _check_scene(name, path: str, base_dir: Path | None = None) -> str:
    name = _str(name, path)
    from cgsim.sim.user_scene import is_user_scene

    if is_user_scene(name):  # a user's MJCF or mesh file (docs/realism.md), relative to the mission file
        p = Path(name).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.is_file():
            raise MissionError(path, f"scene file {str(p)!r} not found")
        return str(p)
    builtin, procedural = _scene_names()
    if name not in builtin and not procedural.match(name):
        raise MissionError(path, f"unknown scene {name!r}; known: {', '.join(builtin)}, apartment-<seed>")
    return name


def _realism(v) -> str | None:
    if v is None:
        return None
    v = _str(v, "realism")
    try:
        from cgsim.sim.realism import list_presets
    except ImportError:
        raise MissionError("realism", "camera-realism presets are not available in this checkout") from None
    if v not in list_presets():
        raise MissionError("realism", f"unknown realism preset {v!r}; known: {', '.join(list_presets())}")
    return v


def _agent(d, i: int, base_dir: Path | None) -> AgentMission:
    from cgsim.sim.profiles import list_profiles

    path = f"agents[{i}]"
    if isinstance(d, str):  # shorthand: a profile name
        d = {"profile": d}
    d = _mapping(d, path)
    _check_keys(d, AgentMission, path)
    name = _str(d.get("name", f"agent_{i}"), f"{path}.name")
    if not _AGENT_NAME.fullmatch(name):
        # the name becomes file and folder names in the run folder (agents/<name>/, gt/<name>.txt)
        raise MissionError(f"{path}.name", f"must be a plain name of 1-64 letters, digits, '_' or '-' "
                                           f"(it names files in the run folder), got {name!r}")
    tf = d.get("trajectory_file")
    profile = d.get("profile", None if tf is not None else "room-tour")
    if tf is not None and profile is not None:
        raise MissionError(path, "give either profile or trajectory_file, not both")
    if tf is not None:
        p = Path(_str(tf, f"{path}.trajectory_file")).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.is_file():
            raise MissionError(f"{path}.trajectory_file", f"no such file: {p}")
        tf = str(p.resolve())
    else:
        profile = _str(profile, f"{path}.profile")
        known = list_profiles()
        if profile not in known:
            raise MissionError(f"{path}.profile", f"unknown profile {profile!r}; known: {', '.join(known)}")
    start = None
    if d.get("start") is not None:
        s = d["start"]
        if isinstance(s, (list, tuple)) and len(s) in (2, 3):
            s = dict(zip(("x", "y", "yaw_deg"), s))
        s = _mapping(s, f"{path}.start")
        _check_keys(s, StartSpec, f"{path}.start")
        if "x" not in s or "y" not in s:
            raise MissionError(f"{path}.start", "needs x and y (metres, world frame)")
        yaw = s.get("yaw_deg")
        start = StartSpec(_num(s["x"], f"{path}.start.x"), _num(s["y"], f"{path}.start.y"),
                          None if yaw is None else _num(yaw, f"{path}.start.yaw_deg"))
    cam = None if d.get("camera") is None else _camera(d["camera"], f"{path}.camera")
    noise = _bool(d.get("imu_noise", True), f"{path}.imu_noise")
    return AgentMission(name, profile, tf, start, cam, noise)


def _network(d, agent_names: list[str]) -> NetworkSpec:
    d = _mapping(d, "network")
    _check_keys(d, NetworkSpec, "network")
    default = _mapping(d.get("default"), "network.default")
    _link_from_dict(default, "network.default")
    links = _mapping(d.get("links"), "network.links")
    for key, v in links.items():
        name, _, direction = str(key).partition(":")
        if name != "*" and name not in agent_names:
            raise MissionError(f"network.links.{key}", f"unknown agent {name!r}; agents: {', '.join(agent_names)}")
        if direction not in ("", "up", "down"):
            raise MissionError(f"network.links.{key}", f"direction must be 'up' or 'down', got {direction!r}")
        _link_from_dict({**default, **_mapping(v, f"network.links.{key}")}, f"network.links.{key}")
    return NetworkSpec(dict(default), {str(k): dict(v or {}) for k, v in links.items()})


def _models(d) -> ModelsSpec:
    from cgsim.models.depth import depth_model_names
    from cgsim.models.encoder import encoder_names, encoder_options

    d = _mapping(d, "models")
    _check_keys(d, ModelsSpec, "models")
    m = ModelsSpec()
    depth = _str(d.get("depth", m.depth), "models.depth")
    if depth not in depth_model_names():
        raise MissionError("models.depth", f"unknown depth model {depth!r}; known: {', '.join(depth_model_names())}")
    enc = _str(d.get("encoder", m.encoder), "models.encoder")
    if enc not in encoder_names():
        raise MissionError("models.encoder", f"unknown encoder {enc!r}; known: {', '.join(encoder_names())}")
    enc_opts = dict(_mapping(d.get("encoder_options"), "models.encoder_options"))
    takes = encoder_options(enc)
    if takes is not None and set(enc_opts) - takes:
        raise MissionError("models.encoder_options", f"encoder {enc!r} takes no option(s) "
                                                     f"{sorted(set(enc_opts) - takes)}; it takes {', '.join(sorted(takes))}")
    va = _str(d.get("view_alignment", m.view_alignment), "models.view_alignment")
    try:
        from server.view_alignment import available_view_aligners

        known_va = available_view_aligners()
    except ImportError:  # pragma: no cover - the server package is part of this repository
        known_va = [va]
    if va not in known_va:
        raise MissionError("models.view_alignment", f"unknown view aligner {va!r}; known: {', '.join(known_va)}")
    va_opts = dict(_mapping(d.get("view_alignment_options"), "models.view_alignment_options"))
    try:
        from server.view_alignment import check_view_aligner_options

        check_view_aligner_options(va, va_opts)
    except ImportError:  # pragma: no cover - the server package is part of this repository
        pass
    except ValueError as exc:
        raise MissionError("models.view_alignment_options", str(exc)) from None
    mp = _str(d.get("motion_prior", m.motion_prior), "models.motion_prior").replace("-", "_")
    if mp not in ("imu", "constant_velocity"):
        raise MissionError("models.motion_prior", f"unknown motion prior {mp!r}; known: imu, constant_velocity")
    dos = _bool(d.get("depth_on_server", m.depth_on_server), "models.depth_on_server")
    return ModelsSpec(depth, dict(_mapping(d.get("depth_options"), "models.depth_options")), enc,
                      enc_opts, va, va_opts, mp, dos)


def _collab(d) -> CollabSpec:
    d = _mapping(d, "collab")
    _check_keys(d, CollabSpec, "collab")
    c = CollabSpec()
    thr = _num(d.get("match_threshold", c.match_threshold), "collab.match_threshold")
    if not -1 <= thr <= 1:
        raise MissionError("collab.match_threshold", f"expected a cosine similarity in [-1, 1], got {thr}")
    dt = _num(d.get("net_dt_s", c.net_dt_s), "collab.net_dt_s", positive=True)
    if dt > 0.1:
        raise MissionError("collab.net_dt_s", f"expected <= 0.1 s (retransmission timers), got {dt}")
    di = d.get("dense_interval", c.dense_interval)
    if not isinstance(di, (list, tuple)) or len(di) != 2:
        raise MissionError("collab.dense_interval", f"expected [min, max] keyframe interval in frames, got {di!r}")
    di = (_int(di[0], "collab.dense_interval[0]", 1), _int(di[1], "collab.dense_interval[1]", 1))
    if di[0] > di[1]:
        raise MissionError("collab.dense_interval", f"expected min <= max, got {list(di)}")
    return CollabSpec(_bool(d.get("dynamic_keyframing", c.dynamic_keyframing), "collab.dynamic_keyframing"), thr,
                      _int(d.get("encode_every", c.encode_every), "collab.encode_every", 1),
                      _num(d.get("upload_deadline_s", c.upload_deadline_s), "collab.upload_deadline_s", positive=True),
                      dt, _bool(d.get("merge", c.merge), "collab.merge"), di,
                      _num(d.get("depth_timeout_s", c.depth_timeout_s), "collab.depth_timeout_s", positive=True))


def parse_mission(d: dict, source: str | Path | None = None) -> MissionSpec:
    """Validate a mission dict (as read from YAML) into a :class:`MissionSpec`.

    Raises MissionError naming the dotted path of the first bad field.
    """
    src = None if source is None else str(source)
    base_dir = None if source is None else Path(source).resolve().parent
    try:
        return _parse(d, src, base_dir)
    except MissionError as exc:
        if exc.source is None and src is not None:
            raise MissionError(exc.field, str(exc).split(": ", 1)[1] if exc.field else str(exc), src) from None
        raise


def _parse(d, src, base_dir) -> MissionSpec:
    d = _mapping(d, "")
    if not d:
        raise MissionError("", "empty mission (expected a mapping with at least scene and agents)")
    _check_keys(d, MissionSpec, "")
    default_name = Path(src).stem if src else "mission"
    name = _str(d.get("name", default_name), "name")
    if "scene" not in d:
        raise MissionError("scene", "missing (e.g. apartment, office, hall, apartment-<seed>)")
    scene = _check_scene(d["scene"], "scene", base_dir)
    raw_agents = d.get("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        raise MissionError("agents", f"expected a non-empty list of agents, got {raw_agents!r}")
    if len(raw_agents) > 32:
        raise MissionError("agents", f"at most 32 agents (node ids 0..31), got {len(raw_agents)}")
    agents = tuple(_agent(a, i, base_dir) for i, a in enumerate(raw_agents))
    names = [a.name for a in agents]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise MissionError(f"agents[{i}].name", f"duplicate agent name {n!r}")
    duration = _num(d.get("duration_s", 20.0), "duration_s", positive=True)
    fps = _num(d.get("fps", 10.0), "fps", positive=True)
    imu = _num(d.get("imu_rate_hz", 200.0), "imu_rate_hz", positive=True)
    if imu < fps:
        raise MissionError("imu_rate_hz", f"must be >= fps ({fps}), got {imu}")
    if duration * fps < 2:
        raise MissionError("duration_s", f"{duration} s at {fps} fps gives fewer than 3 frames")
    slam = dict(_mapping(d.get("slam"), "slam"))
    align = dict(_mapping(d.get("align"), "align"))
    spec = MissionSpec(
        name=name, scene=scene, agents=agents, description=str(d.get("description", "") or ""),
        seed=_int(d.get("seed", 0), "seed", 0), duration_s=duration, fps=fps, imu_rate_hz=imu,
        camera=_camera(d.get("camera"), "camera"), shake=_bool(d.get("shake", True), "shake"),
        shake_scale=_num(d.get("shake_scale", 1.0), "shake_scale", nonneg=True),
        realism=_realism(d.get("realism")),
        network=_network(d.get("network"), names), models=_models(d.get("models")),
        collab=_collab(d.get("collab")), slam=slam, align=align,
        output=None if d.get("output") is None else _str(d["output"], "output"),
        record=_bool(d.get("record", True), "record"), source=src)
    _check_models_not_overridden(spec)
    _check_overrides(spec)
    return spec


def _check_models_not_overridden(spec: MissionSpec) -> None:
    """models.* choose the depth model, motion prior and view aligner. The same keys under slam
    or align would be replaced by them without a word, so a value there that disagrees is an
    error (an equal one is what a resolved mission.yaml holds)."""
    m = spec.models
    checks = [("slam", ("depth", "model"), m.depth, "models.depth"),
              ("slam", ("depth", "options"), dict(m.depth_options), "models.depth_options"),
              ("slam", ("motion_prior", "kind"), m.motion_prior, "models.motion_prior"),
              ("align", ("view_aligner",), m.view_alignment, "models.view_alignment"),
              ("align", ("view_aligner_options",), dict(m.view_alignment_options), "models.view_alignment_options")]
    for section, keys, chosen, where in checks:
        v = getattr(spec, section)
        for k in keys:
            v = v.get(k, _MISSING) if isinstance(v, dict) else _MISSING
        if isinstance(v, str) and isinstance(chosen, str):  # constant-velocity == constant_velocity
            v, chosen = v.replace("-", "_"), chosen.replace("-", "_")
        if v is not _MISSING and v != chosen:
            raise MissionError(f"{section}.{'.'.join(keys)}", f"{v!r} disagrees with {where} = {chosen!r}; set it as "
                                                              f"{where} (the models section chooses it)")


_MISSING = object()


def _check_overrides(spec: MissionSpec) -> None:
    """SLAM and alignment overrides against their config classes (lazy imports)."""
    from agents.config import ConfigError

    for attr, fn in (("slam", spec.slam_config), ("align", spec.align_config)):
        try:
            fn()
        except ConfigError as exc:
            msg = str(exc)
            # agents.config names the dotted field inside the message; prefix the section.
            raise MissionError(attr, msg) from None
        except (TypeError, ValueError) as exc:
            raise MissionError(attr, str(exc)) from None


# ------------------------------------------------------------------------------- lookup / io
def missions_dir() -> Path:
    """The shipped missions, package data in ``cgsim/mission/builtin`` so that a wheel install
    has them too; ``<repository>/missions`` is a symlink to that folder for people who browse."""
    return Path(__file__).resolve().parent / "builtin"


def list_missions() -> list[str]:
    d = missions_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def find_mission(name_or_path: str | Path) -> Path:
    """A mission file: an existing path, else ``missions/<name>.yaml`` (cwd, then the repository)."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return p
    stem = p.name[:-5] if p.name.endswith(".yaml") else p.name
    for d in (Path.cwd() / "missions", missions_dir()):
        q = d / f"{stem}.yaml"
        if q.is_file():
            return q
    raise MissionError("", f"no mission file {str(name_or_path)!r} and no shipped mission of that name; "
                           f"shipped: {', '.join(list_missions()) or '(none)'}")


def load_mission(name_or_path: str | Path | dict, **overrides) -> MissionSpec:
    """Read and validate a mission (path, shipped name, or an already-parsed dict).

    ``overrides``: top-level fields that replace the file's before validation (e.g. ``seed=3``,
    ``output=...``), so a bad override is named like a bad value in the file.
    """
    import yaml

    if isinstance(name_or_path, dict):
        d, path = name_or_path, None
    else:
        path = find_mission(name_or_path)
        try:
            d = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise MissionError("", f"not valid YAML: {exc}", str(path)) from None
        except UnicodeDecodeError as exc:
            raise MissionError("", f"not a text file ({exc})", str(path)) from None
    if overrides and isinstance(d, dict):
        # into the document before parsing, so an override is validated like the file's own value
        # (a --duration of 0.1 s at 5 fps is "fewer than 3 frames", not a one-frame run)
        d = {**d, **overrides}
    return parse_mission(d, path)


def _clean(v):
    if isinstance(v, tuple):
        return [_clean(x) for x in v]
    if isinstance(v, list):
        return [_clean(x) for x in v]
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


def mission_to_dict(spec: MissionSpec, resolved: bool = True) -> dict:
    """Plain dict of the mission; ``resolved`` also writes the full SLAM / alignment configs
    (every field, defaults included), which parse back to the same mission."""
    d = asdict(spec)
    d.pop("source", None)
    d["agents"] = [{k: v for k, v in a.items() if v is not None} for a in d["agents"]]
    if resolved:
        from agents.config import to_dict

        # depth.model / depth.options / motion_prior.kind / seed are taken from models and seed.
        d["slam"] = to_dict(spec.slam_config())
        al = spec.align_config().to_dict()
        al.pop("view_aligner", None)
        al.pop("view_aligner_options", None)
        d["align"] = al
    return _clean(d)


def save_mission(spec: MissionSpec, path: str | Path) -> Path:
    """Write the resolved mission as YAML (loadable with :func:`load_mission`)."""
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = f"# resolved mission {spec.name!r}" + (f" (from {spec.source})" if spec.source else "") + "\n"
    path.write_text(header + yaml.safe_dump(mission_to_dict(spec), sort_keys=False))
    return path


TINY = "tiny"
"""Name of the shipped test mission (2 agents, 64x48, a few seconds)."""
