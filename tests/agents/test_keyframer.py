import numpy as np
import pytest

from agents.config import KeyframeConfig
from agents.keyframer import Keyframer, covisible_fraction
from cgsim.geometry import se3_exp
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(64, 48, 60.0)
WALL = np.full((48, 64), 2.0, np.float32)  # a fronto-parallel wall 2 m away, fully opaque
OPAQUE = np.ones((48, 64), np.float32)


def _kfr(**kw):
    k = Keyframer(KeyframeConfig(**kw), INTR)
    assert k.decide(0, np.eye(4)).reason == "first"
    k.set_last_keyframe(0, np.eye(4), WALL, OPAQUE)
    return k


def test_min_and_max_interval():
    k = _kfr()
    assert k.decide(1, np.eye(4)).reason == "min_interval"  # s = 2
    d = k.decide(2, np.eye(4))
    assert not d.is_keyframe and d.reason == "covisible" and d.covisibility == pytest.approx(1.0)
    assert k.decide(5, np.eye(4)).reason == "max_interval"  # k = 5


def test_covisibility_threshold():
    k = _kfr()
    small = se3_exp(np.array([0.05, 0, 0, 0, 0, 0]))   # 5 cm sideways: most points still visible
    big = se3_exp(np.array([0.6, 0, 0, 0, 0, 0]))      # 60 cm: a large part leaves the image
    d_small, d_big = k.decide(3, small), k.decide(3, big)
    assert not d_small.is_keyframe and d_small.covisibility > 0.9
    assert d_big.is_keyframe and d_big.reason == "covisibility" and d_big.covisibility < 0.9


def test_low_opacity_pixels_are_not_used():
    k = Keyframer(KeyframeConfig(), INTR)
    k.set_last_keyframe(0, np.eye(4), WALL, np.full((48, 64), 0.5, np.float32))
    d = k.decide(3, np.eye(4))
    assert d.is_keyframe and d.covisibility == 0.0  # no trusted points: nothing is co-visible


def test_hooks_for_dynamic_keyframing():
    k = _kfr()
    k.force_keyframe()
    assert k.decide(1, np.eye(4)).reason == "min_interval"  # forcing still respects s
    assert k.decide(2, np.eye(4)).reason == "forced"
    k.set_last_keyframe(2, np.eye(4), WALL, OPAQUE)
    assert not k.decide(4, np.eye(4)).is_keyframe
    k.set_density(1, 2)
    assert k.decide(3, np.eye(4)).reason == "covisible" and k.decide(4, np.eye(4)).reason == "max_interval"
    with pytest.raises(ValueError):
        k.set_density(3, 2)


def test_covisible_fraction_occlusion():
    pts = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]])
    assert covisible_fraction(pts, np.eye(4), INTR) == 1.0
    occluder = np.full((48, 64), 1.0, np.float32)
    assert covisible_fraction(pts, np.eye(4), INTR, occluder) == 0.0
    assert covisible_fraction(pts, se3_exp(np.array([0, 0, 0, 0, np.pi, 0])), INTR) == 0.0  # facing away


def test_coverage_drop_keyframe_overrides_min_interval():
    off = _kfr()                                    # default: rule off
    assert off.decide(1, np.eye(4), map_coverage=0.05).reason == "min_interval"
    k = _kfr(min_map_coverage=0.4)
    d = k.decide(1, np.eye(4), map_coverage=0.3)    # within s, but the map covers 30 % of the view
    assert d.is_keyframe and d.reason == "coverage" and d.covisibility == pytest.approx(0.3)
    assert k.decide(1, np.eye(4), map_coverage=0.5).reason == "min_interval"
    assert k.decide(1, np.eye(4), map_coverage=float("nan")).reason == "min_interval"
    assert k.decide(0, np.eye(4), map_coverage=0.0).reason == "min_interval"   # the keyframe itself
