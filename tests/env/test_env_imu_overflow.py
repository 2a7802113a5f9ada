"""A frame that follows dropped ones carries their IMU too: more samples than the fixed-size
observation holds. The env hands the whole run over in info["imu_all"], and
frame_from_observation gives the agent every sample (none silently cut)."""

import numpy as np

from cgsim.env import frame_from_observation
from cgsim.types import ImuSamples


def _obs(n_all: int, cap: int):
    t = 0.005 * np.arange(n_all)
    imu = ImuSamples(t, np.ones((n_all, 3)), np.zeros((n_all, 3)))
    n = min(n_all, cap)
    obs = {"rgb": np.zeros((4, 4, 3), np.uint8), "t": np.array([t[-1]]), "imu_t": np.r_[t[:n], np.zeros(cap - n)],
           "imu_gyro": np.zeros((cap, 3)), "imu_accel": np.r_[np.ones((n, 3)), np.zeros((cap - n, 3))], "imu_count": n}
    info = {"frame": 3, "T_world_cam": np.eye(4), "depth": np.zeros((4, 4)), "K": np.eye(3)}
    if n_all > cap:
        info["imu_all"] = imu
    return obs, info


def test_an_overflowing_frame_delivers_every_imu_sample():
    frame, _ = frame_from_observation(*_obs(60, 22))
    assert len(frame.imu) == 60 and frame.imu.t[-1] == 0.005 * 59


def test_a_normal_frame_reads_the_observation():
    frame, _ = frame_from_observation(*_obs(20, 22))
    assert len(frame.imu) == 20 and np.all(frame.imu.accel == 1.0)


def test_frame_drops_lose_no_imu_through_the_env():
    """With realism frame drops (5 % drop, 2 % duplicate) a frame after a drop carries 40+ samples:
    through the env, every 200 Hz sample still reaches the agent once."""
    from cgsim.env import CgsimParallelEnv
    from cgsim.sim.world import WorldConfig

    env = CgsimParallelEnv(WorldConfig.simple("office", n_agents=1, profile="desk-sweep", duration_s=4.0,
                                              width=32, height=24, preset="camera.frame_drops"))
    obs, infos = env.reset(seed=3)
    a = env.agents[0]
    ts, overflowed = [], 0
    while True:
        frame, _ = frame_from_observation(obs[a], infos[a])
        ts.append(frame.imu.t)
        overflowed += "imu_all" in infos[a]
        if not env.agents:
            break
        obs, _, _, _, infos = env.step({x: env.action_space(x).sample() for x in env.agents})
        if a not in obs:
            break
    env.close()
    t = np.concatenate(ts)
    assert overflowed >= 1  # the seed drops at least one frame, so the observation overflowed
    assert np.all(np.diff(t) > 0) and np.max(np.diff(t)) < 0.0051, np.max(np.diff(t))
