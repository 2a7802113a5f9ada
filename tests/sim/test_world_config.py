"""World construction from a WorldConfig: bad agent specs are clear errors naming the agent."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from cgsim.sim.world import AgentSpec, World, WorldConfig


def test_a_start_off_the_map_is_an_error_not_a_silent_move():
    """start_xy is a hint (profiles start at the nearest free spot); a point 100 m outside the
    office used to start the agent somewhere inside it without a word."""
    cfg = WorldConfig(scene="office", agents=(AgentSpec("a", "square", start_xy=(100.0, 100.0)),), duration_s=0.3)
    with pytest.raises(ValueError, match=r"agent a: start_xy \(100.0, 100.0\) is outside scene 'office'"):
        World(cfg)
    with World(cfg.with_(agents=(AgentSpec("a", "square", start_xy=(2.0, 3.0)),))) as w:  # on the map: fine
        assert w.n_frames == 4


@pytest.mark.parametrize("field, value, match", [
    ("width", 160.5, r"WorldConfig.width: expected a whole number, got 160.5"),
    ("height", True, r"WorldConfig.height: expected a whole number"),
    ("seed", -1, r"WorldConfig.seed: expected a non-negative integer"),
    ("seed", 1.5, r"WorldConfig.seed: expected a whole number"),
])
def test_bad_numbers_name_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        WorldConfig(**{field: value})


def test_numpy_integers_are_whole_numbers():
    import numpy as np

    assert WorldConfig(width=np.int64(64), height=np.int32(48), seed=np.uint32(3)).seed == 3
