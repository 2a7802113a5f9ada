"""PettingZoo ``ParallelEnv`` over a :class:`cgsim.sim.world.World`.

One agent per handheld camera. Each ``step`` advances every agent by one camera frame.

Observation of an agent (what a phone gives, nothing more)::

    "rgb"        uint8   [H, W, 3]
    "t"          float64 [1]            frame timestamp, seconds
    "imu_t"      float64 [M]            IMU sample times since the previous frame (padded)
    "imu_gyro"   float64 [M, 3]         rad/s, IMU frame (padded with 0)
    "imu_accel"  float64 [M, 3]         m/s^2, IMU frame (padded with 0)
    "imu_count"  int64                  how many of the M rows are real

Infos carry the ground truth for scoring, never read by agents: ``T_world_cam`` [4, 4],
``depth`` [H, W] metres, ``K`` [3, 3], ``t``, ``frame`` index, and ``dropped`` (True when
a realism preset dropped this frame: the camera delivered nothing, skip it).

Actions: agents on scripted trajectories take the empty action (a ``Box`` of shape (0,));
agents listed in ``driven`` take a velocity command ``[v_forward, v_left, yaw_rate]``
(m/s, m/s, rad/s) in their own heading frame, executed smoothly over the frame and
stopped at obstacles (see :class:`cgsim.sim.driven.DrivenTrajectory`). A driven agent
left out of a step's actions holds its last command (stands still before its first one).
An action for a name that is not a live agent, or a non-empty action for a scripted agent,
is a ValueError; stepping after the episode ended (``env.agents`` empty) is a RuntimeError.

Seeding: ``reset(seed=s)`` sets the seed that this and later resets use (default
``config.seed``); ``reset()`` without a seed replays the same episode rather than drawing a
new one, because the whole recording is a pure function of the config and seed.

Rendering: ``render_mode="rgb_array"`` makes ``render()`` return the agents' last images
side by side (uint8 [H, N*W, 3]); with ``render_mode=None`` it warns and returns None
(Gymnasium's rule).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from cgsim.sim.world import World, WorldConfig

MAX_SPEED = 2.0
MAX_YAW_RATE = 1.5


class CgsimParallelEnv(ParallelEnv):
    metadata = {"name": "cgsim_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, config: WorldConfig, driven: tuple[str, ...] = (), render_mode: str | None = None):
        self.config = config
        self.possible_agents = [a.name for a in config.agents]
        unknown = set(driven) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"driven: unknown agents {sorted(unknown)}; agents are {self.possible_agents}")
        self.driven = tuple(driven)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.render_mode = render_mode
        self.agents: list[str] = []
        self._world: World | None = None
        self._seed = config.seed
        self._k = 0
        self._max_imu = int(math.ceil(config.imu_rate_hz / config.fps)) + 2
        self._last_rgb: dict[str, np.ndarray] = {}
        self._last_cmd: dict[str, np.ndarray] = {}
        # Per instance, not functools.lru_cache on the method: a class-level cache keyed on
        # self kept every env (and its GL context) alive for the life of the process.
        self._obs_spaces: dict[str, spaces.Space] = {}
        self._act_spaces: dict[str, spaces.Space] = {}

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    # ---------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Space:
        if agent not in self._obs_spaces:
            self._check_agent(agent)
            self._obs_spaces[agent] = self._make_observation_space()
        return self._obs_spaces[agent]

    def _make_observation_space(self) -> spaces.Space:
        c, m = self.config, self._max_imu
        return spaces.Dict({
            "rgb": spaces.Box(0, 255, (c.height, c.width, 3), np.uint8),
            "t": spaces.Box(0.0, np.inf, (1,), np.float64),
            "imu_t": spaces.Box(-np.inf, np.inf, (m,), np.float64),
            # float64: the stream an agent gets through the env is the dataset's, bit for bit.
            "imu_gyro": spaces.Box(-np.inf, np.inf, (m, 3), np.float64),
            "imu_accel": spaces.Box(-np.inf, np.inf, (m, 3), np.float64),
            "imu_count": spaces.Discrete(m + 1),
        })

    def action_space(self, agent: str) -> spaces.Space:
        if agent not in self._act_spaces:
            self._check_agent(agent)
            if agent in self.driven:
                hi = np.array([MAX_SPEED, MAX_SPEED, MAX_YAW_RATE], dtype=np.float32)
                self._act_spaces[agent] = spaces.Box(-hi, hi, dtype=np.float32)
            else:
                self._act_spaces[agent] = spaces.Box(0.0, 0.0, (0,), np.float32)
        return self._act_spaces[agent]

    # ---------------------------------------------------------------- api
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = int(seed)
        if self._world is not None:
            self._world.close()
        self._world = World(self.config.with_(seed=self._seed), driven=self.driven)
        self.agents = list(self.possible_agents)
        self._k = 0
        self._last_cmd = {}
        self._last_rgb = {}
        return self._observe_all()

    def step(self, actions: dict):
        if self._world is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (env.agents is empty): call reset()")
        stray = sorted(set(actions) - set(self.agents))
        if stray:
            raise ValueError(f"actions for {stray}, which are not live agents; live agents are {self.agents}")
        for name, act in actions.items():
            if name not in self.driven and act is not None and np.size(act) != 0:
                raise ValueError(f"action for {name}: a scripted agent takes the empty action (shape (0,)), "
                                 f"got {np.asarray(act).shape}; only agents in driven={self.driven} take commands")
        cmds = {}  # every command checked before any is applied: a bad one changes nothing
        for name in self.driven:
            if name not in self.agents:
                continue
            if actions.get(name) is not None:
                cmd = np.asarray(actions[name], dtype=np.float64).reshape(-1)
                if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
                    raise ValueError(f"action for {name}: expected 3 finite numbers [v_forward, v_left, yaw_rate], got {cmd}")
            else:
                # Without a command (left out, or None: "no action" as for scripted agents) the
                # driven trajectory ends at frame k and frame k + 1 has no motion (nor IMU)
                # behind it; hold the last command instead.
                cmd = self._last_cmd.get(name, np.zeros(3))
            cmds[name] = cmd
        for name, cmd in cmds.items():
            self._world.command(self.possible_agents.index(name), cmd, self._k)
            self._last_cmd[name] = cmd
        self._k += 1
        obs, infos = self._observe_all()
        last = self._k >= self._world.n_frames - 1
        rewards = {a: 0.0 for a in self.agents}
        terminations = {a: False for a in self.agents}
        truncations = {a: last for a in self.agents}
        if last:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _observe_all(self):
        obs, infos = {}, {}
        for i, name in enumerate(self.possible_agents):
            if name not in self.agents:
                continue
            frame, gt = self._world.frame(i, self._k)
            m = self._max_imu
            n = min(len(frame.imu), m)
            imu_t = np.zeros(m)
            gyro = np.zeros((m, 3))
            accel = np.zeros((m, 3))
            imu_t[:n] = frame.imu.t[:n]
            accel[:n] = frame.imu.accel[:n]
            if frame.imu.gyro is not None:
                gyro[:n] = frame.imu.gyro[:n]
            obs[name] = {"rgb": frame.rgb, "t": np.array([frame.t]), "imu_t": imu_t,
                         "imu_gyro": gyro, "imu_accel": accel, "imu_count": n}
            overflow = len(frame.imu) > m  # a frame after dropped ones carries their IMU too
            infos[name] = {**({"imu_all": frame.imu} if overflow else {}),
                           "T_world_cam": gt.T_world_cam, "depth": gt.depth, "K": gt.K, "gt_extra": gt.extra,
                           "t": frame.t, "frame": frame.index,
                           # realism: a dropped frame still returns an image; consumers skip it
                           "dropped": bool(gt.extra.get("dropped", False))}
            self._last_rgb[name] = frame.rgb
        return obs, infos

    def render(self):
        if self.render_mode is None:
            warnings.warn("render() called with render_mode=None; make the env with render_mode='rgb_array'",
                          stacklevel=2)
            return None
        if not self._last_rgb:
            return None
        return np.concatenate([self._last_rgb[a] for a in self.possible_agents if a in self._last_rgb], axis=1)

    def close(self):
        if self._world is not None:
            self._world.close()
            self._world = None
        self._last_rgb = {}
        self.agents = []

    @property
    def world(self) -> World:
        """The underlying world (ground truth, scene mesh); for scoring and tools, not agents."""
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world


def parallel_env(scene: str = "apartment", agents: int | list[str] | tuple = 2, profile: str | list[str] = "room-tour",
                 *, duration_s: float = 20.0, width: int = 160, height: int = 120, fps: float = 10.0,
                 imu_rate_hz: float = 200.0, fovy_deg: float = 60.0, noise: bool = True, shake: bool = True,
                 seed: int = 0, driven: tuple[str, ...] = (), config: WorldConfig | None = None,
                 render_mode: str | None = None) -> CgsimParallelEnv:
    """Build the environment. With no arguments: two agents touring ``apartment`` at 160x120.

    ``agents`` is a count or a list of profile names (one per agent). ``config`` overrides
    everything else when given.
    """
    if config is None:
        from cgsim.types import ImuNoise

        if isinstance(agents, int):
            n, profiles = agents, profile
        else:
            n, profiles = len(agents), list(agents)
        config = WorldConfig.simple(scene, n, profiles, duration_s=duration_s, width=width, height=height,
                                    fps=fps, imu_rate_hz=imu_rate_hz, fovy_deg=fovy_deg,
                                    imu_noise=ImuNoise() if noise else None, shake=shake, seed=seed)
    return CgsimParallelEnv(config, driven=driven, render_mode=render_mode)


def frame_from_observation(obs: dict, info: dict):
    """Rebuild (Frame, GroundTruth) from one agent's env observation and info, for code
    (the mission runner, agents) that works on cgsim.types."""
    from cgsim.types import Frame, GroundTruth, ImuSamples

    n = int(obs["imu_count"])
    imu = ImuSamples(t=obs["imu_t"][:n].copy(), accel=obs["imu_accel"][:n].copy(), gyro=obs["imu_gyro"][:n].copy())
    if info.get("imu_all") is not None:  # more samples than the fixed-size observation holds
        imu = info["imu_all"]
    frame = Frame(index=int(info["frame"]), t=float(obs["t"][0]), rgb=obs["rgb"], imu=imu)
    gt = GroundTruth(T_world_cam=info["T_world_cam"], depth=info["depth"], K=info["K"],
                     extra=dict(info.get("gt_extra") or {}))
    return frame, gt
