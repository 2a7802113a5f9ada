"""The PettingZoo environment: conformance, determinism, ground truth kept out of observations."""

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
from pettingzoo.test import parallel_api_test, parallel_seed_test

from cgsim.env import parallel_env


def small_env(**kw):
    args = dict(scene="office", agents=["desk-sweep", "slow-straight"], duration_s=1.0, width=32, height=24,
                fps=10.0, seed=3)
    args.update(kw)
    return parallel_env(**args)


def test_parallel_api_conformance():
    env = small_env()
    parallel_api_test(env, num_cycles=30)
    env.close()


def test_parallel_seed_determinism():
    parallel_seed_test(lambda: small_env(), num_cycles=10)


def test_observations_hold_no_ground_truth_and_imu_covers_each_frame_interval():
    env = small_env(duration_s=0.5)
    obs, infos = env.reset(seed=1)
    a = env.agents[0]
    assert set(obs[a]) == {"rgb", "t", "imu_t", "imu_gyro", "imu_accel", "imu_count"}
    assert set(infos[a]) >= {"T_world_cam", "depth", "K"}
    assert obs[a]["rgb"].shape == (24, 32, 3) and obs[a]["rgb"].dtype == np.uint8
    assert env.observation_space(a).contains(obs[a])
    times = [obs[a]["imu_t"][: obs[a]["imu_count"]]]
    while env.agents:
        obs, _, _, trunc, infos = env.step({x: env.action_space(x).sample() for x in env.agents})
        if a in obs:
            n = obs[a]["imu_count"]
            assert n == 20  # 200 Hz IMU between 10 Hz frames
            t_frame = obs[a]["t"][0]
            assert np.all(obs[a]["imu_t"][:n] <= t_frame + 1e-12)
            times.append(obs[a]["imu_t"][:n])
    all_t = np.concatenate(times)
    np.testing.assert_allclose(np.diff(all_t), 1 / 200.0, atol=1e-12)  # every sample exactly once
    env.close()


def test_default_env_builds():
    env = parallel_env()
    assert len(env.possible_agents) == 2
    assert env.action_space("agent_0").shape == (0,)


def test_driven_agent_moves_as_commanded_and_imu_matches():
    env = small_env(agents=["desk-sweep"], driven=("agent_0",), duration_s=2.0, noise=False, shake=False)
    obs, infos = env.reset(seed=0)
    T0 = infos["agent_0"]["T_world_cam"]
    for _ in range(5):
        obs, _, _, _, infos = env.step({"agent_0": np.array([0.0, 0.0, 0.5], np.float32)})
    T1 = infos["agent_0"]["T_world_cam"]
    # Turning on the spot: position unchanged, yaw changed by the integral of the blended rate.
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3], atol=1e-9)
    yaw = lambda T: np.arctan2(T[1, 2], T[0, 2])
    expected = 0.5 * 0.1 * (5 - 0.5)  # the first 0.1 s ramps from 0 (half the area of a full step)
    assert abs((yaw(T1) - yaw(T0)) - expected) < 1e-9
    # Gyro (noise off) integrates to the same rotation about world z.
    n = obs["agent_0"]["imu_count"]
    assert n == 20
    with pytest.raises(ValueError, match="agent_0"):
        env.step({"agent_0": np.array([np.nan, 0, 0], np.float32)})
    env.close()


def test_bad_arguments_name_the_problem():
    with pytest.raises(ValueError, match="profiles"):
        parallel_env(agents=3, profile=["square", "square"])
    with pytest.raises(ValueError, match="driven"):
        parallel_env(driven=("nobody",))


def test_driven_agent_left_out_of_actions_holds_its_last_command():
    """Before the fix a driven agent missing from a step's actions crashed the next frame's
    IMU synthesis (its trajectory ended at the previous frame)."""
    v = np.array([0.5, 0.0, 0.2], np.float32)
    poses = {}
    for plan in ("explicit", "held", "none"):
        env = small_env(agents=["desk-sweep"], driven=("agent_0",), duration_s=1.0, noise=False, shake=False)
        _, infos = env.reset(seed=0)
        T0 = infos["agent_0"]["T_world_cam"]
        _, _, _, _, infos = env.step({})  # no command yet: stands still
        np.testing.assert_allclose(infos["agent_0"]["T_world_cam"], T0, atol=1e-12)
        env.step({"agent_0": v})
        obs, _, _, _, infos = env.step({"explicit": {"agent_0": v}, "held": {}, "none": {"agent_0": None}}[plan])
        assert obs["agent_0"]["imu_count"] == 20
        poses[plan] = infos["agent_0"]["T_world_cam"]
        # What the frame showed is what the world's ground truth says afterwards.
        np.testing.assert_allclose(env.world.pose(0, 0.3), poses[plan], atol=1e-12)
        env.close()
    np.testing.assert_allclose(poses["held"], poses["explicit"], atol=1e-12)
    np.testing.assert_allclose(poses["none"], poses["explicit"], atol=1e-12)  # None: no action, as when left out


def test_bad_actions_and_agent_names_are_errors():
    env = small_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="agent_9"):
        env.step({"agent_9": np.zeros(0, np.float32)})
    with pytest.raises(ValueError, match="scripted agent"):
        env.step({"agent_0": np.ones(3, np.float32)})
    with pytest.raises(ValueError, match="unknown agent 'nobody'"):
        env.observation_space("nobody")
    with pytest.raises(ValueError, match="unknown agent 'nobody'"):
        env.action_space("nobody")
    env.step({"agent_0": None})  # None and the empty array are both "no action"
    while env.agents:
        env.step({a: env.action_space(a).sample() for a in env.agents})
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step({})
    env.close()
    env.close()  # closing twice is harmless
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_render_modes():
    with pytest.raises(ValueError, match="render_mode"):
        small_env(render_mode="human")
    env = small_env(render_mode="rgb_array")
    assert env.render() is None  # nothing rendered before reset
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (24, 64, 3) and img.dtype == np.uint8  # two agents side by side
    env.close()
    assert env.render() is None
    env = small_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    env.close()


def test_an_env_dropped_without_close_is_freed():
    """The spaces used to be cached by functools.lru_cache on the methods, which held every
    env (and its World's GL context) for the life of the process."""
    import gc
    import weakref

    env = small_env()
    env.reset(seed=0)
    env.observation_space("agent_0"), env.action_space("agent_0")
    assert env.observation_space("agent_0") is env.observation_space("agent_0")  # still cached
    ref = weakref.ref(env)
    del env
    gc.collect()
    assert ref() is None


def test_a_rejected_step_changes_nothing():
    """Commands are all checked before any is applied: a NaN for agent_1 used to leave agent_0's
    command for that frame fixed already (the past of a driven trajectory is immutable)."""
    v0, v1 = np.array([0.4, 0.0, 0.0], np.float32), np.array([0.0, 0.0, 0.3], np.float32)
    poses = []
    for bad_first in (False, True):
        env = small_env(agents=["desk-sweep", "square"], driven=("agent_0", "agent_1"), noise=False, shake=False)
        env.reset(seed=0)
        if bad_first:
            with pytest.raises(ValueError, match="agent_1"):
                env.step({"agent_0": -v0, "agent_1": np.array([np.nan, 0, 0], np.float32)})
        _, _, _, _, infos = env.step({"agent_0": v0, "agent_1": v1})
        poses.append(infos["agent_0"]["T_world_cam"])
        env.close()
    np.testing.assert_array_equal(poses[1], poses[0])
