"""refine.depth_scale_sensitivity on exact synthetic correspondences: a far wall seen from two
cameras metres apart leaves the translation undetermined by metres; a near wall seen from
nearby cameras does not. Points, pixels and poses are exact, so the direct estimate is the
truth and only the depth perturbation moves it."""

from types import SimpleNamespace

import numpy as np
import pytest

from cgsim.geometry import se3_inverse
from cgsim.types import CameraIntrinsics
from server.candidates import CandidatePair
from server.refine import depth_scale_sensitivity, direct_alignment
from synthetic_views import cam_on_x, project

INTR = CameraIntrinsics.from_fov(160, 120, 60.0)


def _pair(wall_z: float, baseline: float, yaw_deg: float):
    """Submap 1 = world frame; submap 2 = world shifted by (1, 0, 0.5) m; one verified pair."""
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-6, 6 + baseline, 300), rng.uniform(-2, 2, 300), np.full(300, wall_z)]
    T_w_ci, T_w_cj = cam_on_x(0.0, 0.0), cam_on_x(baseline, -yaw_deg)
    T_S1_S2 = np.eye(4)
    T_S1_S2[:3, 3] = [1.0, 0.0, 0.5]
    uv_a, oka, _ = project(T_w_ci, X, INTR)
    uv_b, okb, _ = project(T_w_cj, X, INTR)
    k = oka & okb
    assert k.sum() >= 30
    T_S2_w = se3_inverse(T_S1_S2)
    s1 = SimpleNamespace(T_submap_cam=T_w_ci[None], intrinsics=INTR)
    s2 = SimpleNamespace(T_submap_cam=(T_S2_w @ T_w_cj)[None], intrinsics=INTR)
    X_b = X[k] @ T_S2_w[:3, :3].T + T_S2_w[:3, 3]
    c = CandidatePair(0, 0, 0.5, int(k.sum()), int(k.sum()), int(k.sum()), T_a_b=T_S1_S2,
                      uv_a=uv_a[k], uv_b=uv_b[k], X_a=X[k], X_b=X_b)
    return s1, s2, [c], T_S1_S2


def test_exact_correspondences_give_the_true_transform():
    s1, s2, cands, T_true = _pair(wall_z=3.0, baseline=0.3, yaw_deg=5.0)
    dr = direct_alignment(s1, s2, cands)
    assert np.abs(dr.T_S1_S2 - T_true).max() < 1e-6


@pytest.mark.parametrize("wall_z, baseline, yaw, lo, hi", [
    (3.0, 0.3, 5.0, 0.0, 0.05),     # near wall, nearby cameras: centimetres at most
    (20.0, 7.0, 17.0, 0.5, 50.0),   # far wall from 7 m apart (the hall failure): metres
])
def test_sensitivity_separates_near_short_baseline_from_far_wide_baseline(wall_z, baseline, yaw, lo, hi):
    s1, s2, cands, T_true = _pair(wall_z, baseline, yaw)
    at = s2.T_submap_cam[0][:3, 3]
    sens = depth_scale_sensitivity(s1, s2, cands, T_true, rel=0.05, at=at)
    assert lo <= sens <= hi, sens
    # no disagreement, no motion
    assert depth_scale_sensitivity(s1, s2, cands, T_true, rel=0.0, at=at) < 1e-6


def test_sensitivity_without_observations_is_infinite():
    s1, s2, cands, T_true = _pair(3.0, 0.3, 5.0)
    assert depth_scale_sensitivity(s1, s2, [], T_true) == float("inf")
