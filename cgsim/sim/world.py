"""A multi-agent simulated world: one scene, N handheld cameras with IMUs, ground truth.

This is the physics side (dm_control's split): it owns the MuJoCo model, the renderer,
each agent's trajectory and IMU model, and answers "what does agent i see at frame k".
The PettingZoo environment (:mod:`cgsim.env`) and the dataset exporter only read it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace

import numpy as np

from cgsim.types import CameraIntrinsics, Frame, GroundTruth, ImuNoise, ImuSamples


@dataclass(frozen=True)
class AgentSpec:
    """One handheld agent.

    profile: a motion profile name (``cgsim.sim.profiles.list_profiles()``), or None when
    ``trajectory_file`` (a TUM file of T_world_cam) is replayed instead. A replayed file is
    re-anchored so that its first pose stands at the agent's start in the scene.
    start_xy / start_yaw_deg: optional start on the floor; None lets the planner choose. A
    straight profile given a yaw walks along it from start_xy (else on the longest free line).
    """

    name: str
    profile: str | None = "room-tour"
    trajectory_file: str | None = None
    start_xy: tuple[float, float] | None = None
    start_yaw_deg: float | None = None
    imu_noise: bool = True
    """False gives this agent a noise- and bias-free IMU whatever WorldConfig.imu_noise says."""


#: Limits a WorldConfig checks: more would fail deep inside MuJoCo, or run for ever.
MAX_AGENTS = 32
MAX_RENDER_SIDE = 4096
MAX_DURATION_S = 86400.0


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a simulated recording; the same config and seed give
    bit-identical images, IMU samples and ground truth."""

    scene: str = "apartment"
    agents: tuple[AgentSpec, ...] = (AgentSpec("agent_0"), AgentSpec("agent_1"))
    duration_s: float = 20.0
    width: int = 160
    height: int = 120
    fovy_deg: float = 60.0
    fps: float = 10.0
    imu_rate_hz: float = 200.0
    imu_noise: ImuNoise | None = field(default_factory=ImuNoise)
    """None switches IMU noise and bias off (the ground-truth-consistent IMU)."""
    shake: bool = True
    """Head bob and hand shake on the trajectories."""
    shake_scale: float = 1.0
    """Multiplier on the default bob/shake amplitudes."""
    time_offset_s: float = 0.0
    """Camera-IMU time offset: t_imu = t_cam + offset (Kalibr convention)."""
    seed: int = 0
    camera_effects: "CameraEffects | None" = None
    """Camera realism knobs (cgsim.sim.realism.CameraEffects); None: the preset's, or off."""
    imu_effects: "ImuEffects | None" = None
    """IMU realism knobs (cgsim.sim.realism.ImuEffects); None: the preset's, or off."""
    preset: str | None = None
    """Realism preset name ("clean", "phone", "harsh"; docs/realism.md); None: off."""

    def __post_init__(self):
        if not self.agents:
            raise ValueError("WorldConfig.agents: at least one agent is needed")
        names = [a.name for a in self.agents]
        if len(set(names)) != len(names):
            raise ValueError(f"WorldConfig.agents: agent names must be unique, got {names}")
        if len(self.agents) > MAX_AGENTS:
            raise ValueError(f"WorldConfig.agents: at most {MAX_AGENTS} agents (the wire protocol's node ids), "
                             f"got {len(self.agents)}")
        for key in ("width", "height", "seed"):
            v = getattr(self, key)
            # A float width rendered int(width) pixels while K used the float: cx off by half the fraction.
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"WorldConfig.{key}: expected a whole number, got {v!r}")
        if self.seed < 0:
            raise ValueError(f"WorldConfig.seed: expected a non-negative integer (numpy's seeding), got {self.seed}")
        for key in ("width", "height"):
            if not 4 <= getattr(self, key) <= MAX_RENDER_SIDE:
                raise ValueError(f"WorldConfig.{key}: must be 4..{MAX_RENDER_SIDE} pixels (the offscreen "
                                 f"framebuffer's limit), got {getattr(self, key)}")
        for key in ("duration_s", "fps", "imu_rate_hz", "fovy_deg"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"WorldConfig.{key}: must be a finite number > 0, got {v}")
        if not self.fovy_deg < 180:
            raise ValueError(f"WorldConfig.fovy_deg: a pinhole camera's field of view is below 180 degrees, "
                             f"got {self.fovy_deg}")
        if not (math.isfinite(self.time_offset_s) and abs(self.time_offset_s) <= 1.0):
            raise ValueError(f"WorldConfig.time_offset_s: a camera-IMU time offset is at most 1 s (Kalibr's "
                             f"are milliseconds), got {self.time_offset_s:g}")
        if self.duration_s > MAX_DURATION_S:
            raise ValueError(f"WorldConfig.duration_s: at most {MAX_DURATION_S:g} s (a day) of simulation, "
                             f"got {self.duration_s:g}")
        if self.imu_rate_hz < self.fps:
            raise ValueError(f"WorldConfig.imu_rate_hz ({self.imu_rate_hz}) must be >= fps ({self.fps})")
        if self.preset is not None:
            from cgsim.sim.realism import get_preset

            get_preset(self.preset)  # KeyError naming the unknown preset

    @classmethod
    def simple(cls, scene: str = "apartment", n_agents: int = 2, profile: str | list[str] = "room-tour",
               **kw) -> "WorldConfig":
        profiles = [profile] * n_agents if isinstance(profile, str) else list(profile)
        if len(profiles) != n_agents:
            raise ValueError(f"{len(profiles)} profiles given for {n_agents} agents")
        agents = tuple(AgentSpec(f"agent_{i}", p) for i, p in enumerate(profiles))
        return cls(scene=scene, agents=agents, **kw)

    def with_(self, **kw) -> "WorldConfig":
        return replace(self, **kw)


class World:
    """The simulated world for one :class:`WorldConfig`.

    Frame k of every agent is taken at ``t_k = k / fps`` seconds; its IMU samples are
    those with ``t_{k-1} < t <= t_k`` (the first frame gets the samples at t <= 0, i.e.
    the one at t = 0). Close it (or use ``with``) to free the GL context.
    """

    def __init__(self, config: WorldConfig, driven: tuple[str, ...] = ()):
        from cgsim.sim import profiles as prof
        from cgsim.sim.imu import ImuModel
        from cgsim.sim.renderer import SceneRenderer
        from cgsim.sim.scenes import load_scene

        self.config = config
        self.scene = load_scene(config.scene)
        self.intrinsics = CameraIntrinsics.from_fov(config.width, config.height, config.fovy_deg)
        n = len(config.agents)
        self.model = self.scene.build_model(n, self.intrinsics)
        self.navmap = self.scene.navmap()
        rng = np.random.default_rng(config.seed)
        self.trajectories = self._plan(prof, rng)
        self.driven = tuple(driven)
        for name in self.driven:
            self._make_driven(self.agent_names.index(name))
        self.imus = [
            ImuModel(rate_hz=config.imu_rate_hz,
                     noise=(config.imu_noise if spec.imu_noise else None) or ImuNoise.zero(),
                     time_offset_s=config.time_offset_s, seed=int(rng.integers(2**31)))
            for spec in config.agents
        ]
        self.T_cam_imu = self.imus[0].T_cam_imu
        self.n_frames = int(np.floor(config.duration_s * config.fps + 1e-9)) + 1
        self.frame_times = np.arange(self.n_frames) / config.fps
        # Whole-mission IMU streams of scripted agents, made on first use (one vectorised
        # synthesis instead of one per frame; bit-identical since noise is keyed by sample).
        self._imu_cache: dict[int, tuple[int, ImuSamples]] = {}
        self.renderer = SceneRenderer(self.model, self.intrinsics, depth=True)
        from cgsim.sim.realism import RealismRuntime

        self.realism = RealismRuntime.maybe(config, self.intrinsics, n)  # None: no effects

    # ------------------------------------------------------------------ planning
    def _plan(self, prof, rng: np.random.Generator):
        cfg = self.config
        base = prof.HandShake() if cfg.shake else prof.HandShake.off()
        if cfg.shake and cfg.shake_scale != 1.0:
            k = cfg.shake_scale
            base = prof.HandShake(base.bob_amplitude * k, base.shake_rot_deg * k, base.shake_trans_m * k,
                                  None, base.sway_amplitude * k, base.step_hz, base.shake_band_hz)
        duration = cfg.duration_s + 0.5  # margin so the last frame's IMU window is covered
        xmin, xmax, ymin, ymax = self.navmap.extent
        for a in cfg.agents:
            # A profile starts *near* start_xy (the nearest free spot), so a point off the map
            # (another frame, other units) used to be moved silently to somewhere in the scene.
            if a.start_xy is not None and not (xmin <= a.start_xy[0] <= xmax and ymin <= a.start_xy[1] <= ymax):
                raise ValueError(f"agent {a.name}: start_xy {tuple(a.start_xy)} is outside scene {cfg.scene!r}, "
                                 f"whose map spans x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}..{ymax:.2f} m")
        trajs: list = [None] * len(cfg.agents)
        auto = [i for i, a in enumerate(cfg.agents) if a.trajectory_file is None and a.start_xy is None]
        if auto:
            for i, tr in zip(auto, prof.plan_agents([cfg.agents[i].profile for i in auto], self.navmap,
                                                     duration, rng, shake=base)):
                trajs[i] = tr
        for i, a in enumerate(cfg.agents):
            if trajs[i] is not None:
                continue
            if a.trajectory_file is not None:
                trajs[i] = self._replay(a, rng, duration, base)
            else:
                start = tuple(a.start_xy)
                if a.start_yaw_deg is not None and a.profile in prof.STRAIGHT_PROFILES:
                    start = start + (float(np.deg2rad(a.start_yaw_deg)),)  # walk along it
                trajs[i] = prof.make_trajectory(a.profile, self.navmap, duration, rng, start=start, shake=base)
        return trajs

    def _replay(self, spec: AgentSpec, rng: np.random.Generator, duration: float, shake):
        """A TUM file replayed in this scene: its motion relative to its first pose, started
        at a free spot (``start_xy`` or the scene's own start), level with the floor."""
        from cgsim.datasets.tum import read_tum_trajectory
        from cgsim.geometry import se3_inverse
        from cgsim.sim.trajectory import Trajectory

        t, T = read_tum_trajectory(spec.trajectory_file, duplicates="first", allow_empty=False)
        t = t - t[0]
        keep = t <= duration + 0.2
        t, T = t[keep], T[keep]
        if len(t) < 4:
            raise ValueError(f"{spec.trajectory_file}: fewer than 4 poses in the first {duration:.1f} s")
        rel = se3_inverse(T[0]) @ T  # motion in the first camera's frame
        start = self.scene.agent_starts(1, rng)[0]
        xy = np.asarray(spec.start_xy, dtype=np.float64) if spec.start_xy is not None else start[:2, 3]
        fwd = start[:3, 2]
        yaw = np.deg2rad(spec.start_yaw_deg) if spec.start_yaw_deg is not None else float(np.arctan2(fwd[1], fwd[0]))
        from cgsim.sim.driven import _R_WORLD_CAM_YAW0

        c, s = np.cos(yaw), np.sin(yaw)
        anchor = np.eye(4)
        anchor[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ _R_WORLD_CAM_YAW0
        anchor[:3, 3] = [xy[0], xy[1], self.navmap.camera_height]
        poses = anchor @ rel
        traj = Trajectory.fit_poses(t, poses, knot_dt=0.05, t_start=0.0, t_end=max(duration, float(t[-1])))
        ts = np.arange(0.0, traj.t_end, 0.05)
        bad = ~self.navmap.is_free(traj.position(ts)[:, :2])
        if bad.any():
            raise ValueError(f"{spec.trajectory_file}: the replayed trajectory leaves the free space of scene "
                             f"{self.config.scene!r} at t={ts[int(np.argmax(bad))]:.2f} s; choose another start_xy")
        return traj

    def _make_driven(self, i: int) -> None:
        """Replace agent i's scripted trajectory by one that follows velocity commands,
        starting where the scripted one would have started."""
        from cgsim.sim.driven import DrivenTrajectory

        tr = self.trajectories[i]
        T0 = tr.pose(tr.t_start)
        fwd = T0[:3, 2]
        yaw = float(np.arctan2(fwd[1], fwd[0]))
        self.trajectories[i] = DrivenTrajectory(self.navmap, T0[:2, 3], yaw, 1.0 / self.config.fps,
                                                height=float(T0[2, 3]))

    def command(self, agent: int, cmd: np.ndarray, k: int) -> None:
        """Velocity command [v_forward, v_left, yaw_rate] for a driven agent during frame k -> k+1."""
        tr = self.trajectories[agent]
        if not hasattr(tr, "command"):
            raise ValueError(f"agent {self.agent_names[agent]} follows a scripted trajectory; it takes no command")
        tr.command(k, cmd)

    # ------------------------------------------------------------------ queries
    @property
    def agent_names(self) -> list[str]:
        return [a.name for a in self.config.agents]

    def pose(self, agent: int, t: float | np.ndarray) -> np.ndarray:
        """Ground-truth T_world_cam of ``agent`` at time(s) t (seconds of mission time)."""
        tr = self.trajectories[agent]
        return tr.pose(tr.t_start + np.asarray(t, dtype=np.float64))

    def imu_between(self, agent: int, t0: float, t1: float) -> ImuSamples:
        """IMU samples of ``agent`` with t0 < t <= t1 (mission time, the IMU's own clock)."""
        tr = self.trajectories[agent]
        imu = self.imus[agent]
        full = self._full_imu(agent) if not hasattr(tr, "command") else None
        if full is not None and t0 >= full.t[0] - 1.0 / imu.rate_hz and t1 <= full.t[-1]:
            sel = (full.t > t0) & (full.t <= t1)
            s = ImuSamples(full.t[sel], full.accel[sel], full.gyro[sel])
        else:
            s = imu.synthesize(tr, max(tr.t_start + t0, self._first_imu_stamp(agent)), tr.t_start + t1)
            s = ImuSamples(s.t - tr.t_start, s.accel, s.gyro)
        return s if self.realism is None else self.realism.apply_imu(agent, s)

    def _first_imu_stamp(self, agent: int) -> float:
        """Exclusive lower bound of the IMU stamps that exist: with a positive Kalibr offset
        (t_imu = t_cam + offset) the sample stamped t measures the motion at t - offset, so the
        stream starts ``offset`` after the trajectory does; the camera's first frames simply
        have no samples before it (the IMU was not recording yet), as on a real device."""
        tr, imu = self.trajectories[agent], self.imus[agent]
        return tr.t_start + imu.time_offset_s - 1e-9 if imu.time_offset_s > 0 else -np.inf

    def _full_imu(self, agent: int) -> ImuSamples | None:
        imu = self.imus[agent]
        cached = self._imu_cache.get(agent)
        if cached is not None and cached[0] == id(imu):
            return cached[1]
        tr = self.trajectories[agent]
        t_end = min(float(self.frame_times[-1]), tr.t_end - tr.t_start - abs(imu.time_offset_s))
        try:
            s = imu.synthesize(tr, max(tr.t_start - 0.5 / imu.rate_hz, self._first_imu_stamp(agent)),
                               tr.t_start + t_end)
        except ValueError:
            return None
        if len(s) == 0:
            return None
        full = ImuSamples(s.t - tr.t_start, s.accel, s.gyro)
        self._imu_cache[agent] = (id(imu), full)
        return full

    def frame(self, agent: int, k: int) -> tuple[Frame, GroundTruth]:
        """Observation and ground truth of ``agent`` at frame ``k``."""
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range 0..{self.n_frames - 1}")
        if self.realism is not None:
            return self.realism.frame(self, agent, k)
        t = float(self.frame_times[k])
        t_prev = float(self.frame_times[k - 1]) if k > 0 else -1.0 / self.config.imu_rate_hz * 0.5
        T = self.pose(agent, t)
        rgb, depth = self.renderer.render(agent, T)
        imu = self.imu_between(agent, t_prev, t)
        return (Frame(index=k, t=t, rgb=rgb, imu=imu),
                GroundTruth(T_world_cam=T, depth=depth, K=self.intrinsics.K))

    def close(self) -> None:
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

