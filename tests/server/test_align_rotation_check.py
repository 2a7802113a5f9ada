"""The rotation check (refine.rotation_std, AlignConfig.max_rotation_std_deg; docs/alignment.md
step 1d) on synthetic correspondences with a known answer.

The failure it guards against (a user audit: 80x60 apartment runs merged 70-86 cm / 18-25 deg
wrong): the overlap is a narrow planar patch (a wall seen at the edges of two views whose axes
are 36 deg apart) at 80x60 px. A rotation about the patch, with the translation that keeps it
in place, moves the pixels by a fraction of a pixel, so four matches whose lifted depth is 40 %
too far (features on a depth edge, where the rendered depth takes the background) pull the
direct estimate ~17 deg / 0.7 m away from the truth while every residual stays under a pixel.
The same four bad depths in a wide overlap at 160x120 move it by < 0.3 deg."""

from types import SimpleNamespace

import dataclasses

import numpy as np
import pytest

from cgsim.geometry import se3_exp, se3_inverse
from cgsim.types import CameraIntrinsics
from server.align_config import AlignConfig
from server.candidates import CandidatePair
from server.merge import align_submaps, pose_error
from server.refine import _Obs, direct_alignment, rotation_std
from synthetic_views import cam_on_x, project

LIMIT = AlignConfig().max_rotation_std_deg


def _lift(T_frame_cam, uv, z, intr):
    Xc = np.c_[(uv[:, 0] - intr.cx) / intr.fx * z, (uv[:, 1] - intr.cy) / intr.fy * z, z]
    return Xc @ T_frame_cam[:3, :3].T + T_frame_cam[:3, 3]


T_TRUE = se3_exp(np.array([1.0, 0.0, 0.5, 0.0, 0.3, 0.0]))  # submap 2 -> submap 1 (17 deg, 1.1 m)


def _pair(kind: str, n_edge: int = 0, edge_rel: float = 0.4, seed: int = 0):
    """One verified keyframe pair; submap 1 = world, submap 2 = world moved by T_TRUE^-1.

    "narrow": 80x60, 16 points on a 0.6 x 0.8 m planar patch 2.3 m away, cameras 0.7 m apart
    with axes 36 deg apart (the patch sits at the inner edges of both views).
    "wide": 160x120, 120 points spread over a 2.4 x 1.6 x 2 m box, cameras 0.3 m apart.
    Pixels exact; ``n_edge`` matches (half lifted in each submap) get a depth ``1 + edge_rel``
    times the true one."""
    rng = np.random.default_rng(seed)
    if kind == "narrow":
        intr = CameraIntrinsics.from_fov(80, 60, 60.0)
        X = np.c_[rng.uniform(-0.3, 0.3, 16), rng.uniform(-0.4, 0.4, 16), np.full(16, 2.3)]
        Ti, Tj = cam_on_x(-0.35, -18.0), cam_on_x(0.35, 18.0)
    else:
        intr = CameraIntrinsics.from_fov(160, 120, 60.0)
        X = np.c_[rng.uniform(-1.2, 1.2, 120), rng.uniform(-0.8, 0.8, 120), rng.uniform(2.0, 4.0, 120)]
        Ti, Tj = cam_on_x(-0.15, 5.0), cam_on_x(0.15, -5.0)
    uva, oka, za = project(Ti, X, intr)
    uvb, okb, zb = project(Tj, X, intr)
    k = oka & okb
    uva, uvb, za, zb = uva[k], uvb[k], za[k], zb[k]
    fa, fb = np.ones(len(uva)), np.ones(len(uva))
    e = rng.choice(len(uva), n_edge, replace=False)
    fa[e[: n_edge // 2]] += edge_rel
    fb[e[n_edge // 2:]] += edge_rel
    T_S2_cj = se3_inverse(T_TRUE) @ Tj
    c = CandidatePair(0, 0, 0.5, len(uva), len(uva), len(uva), T_a_b=T_TRUE, uv_a=uva, uv_b=uvb,
                      X_a=_lift(Ti, uva, za * fa, intr), X_b=_lift(T_S2_cj, uvb, zb * fb, intr))
    common = dict(timestamps=np.zeros(1), T_world_cam_gt=None, T_world_submap_gt=lambda: None)
    s1 = SimpleNamespace(agent="A", T_submap_cam=Ti[None], intrinsics=intr, **common)
    s2 = SimpleNamespace(agent="B", T_submap_cam=T_S2_cj[None], intrinsics=intr, **common)
    return s1, s2, [c]


def _error_at_camera(s2, T):
    """(m, deg) of T against the truth at the matched camera of submap 2."""
    Tj = s2.T_submap_cam[0]
    return pose_error(T @ Tj, T_TRUE @ Tj)


def test_exact_correspondences_give_the_truth_and_the_geometry_decides_the_check():
    for kind, lo, hi in (("narrow", 3 * LIMIT, 50.0), ("wide", 0.0, LIMIT / 2)):
        s1, s2, cands = _pair(kind)
        d = direct_alignment(s1, s2, cands)
        et, er = _error_at_camera(s2, d.T_S1_S2)
        assert et < 1e-6 and er < 1e-6, (kind, et, er)
        # the standard error is a property of the geometry and the focal length in pixels:
        # exact data, and still the narrow patch at 80x60 does not fix the rotation
        rot, trans = rotation_std(s1, s2, cands, T_TRUE, at=s2.T_submap_cam[0][:3, 3])
        assert lo < rot < hi, (kind, rot)
        assert np.isfinite(trans) and trans > 0
        # it scales with the keypoint error
        rot2, _ = rotation_std(s1, s2, cands, T_TRUE, px=2.0)
        assert rot2 == pytest.approx(2 * rot, rel=1e-6)


def test_a_wrong_alignment_from_a_few_bad_depths_fails_the_check_and_a_good_one_passes():
    # narrow patch + 4 edge matches: the estimate is known to be ~17 deg / 0.7 m wrong ...
    s1, s2, cands = _pair("narrow", n_edge=4)
    d = direct_alignment(s1, s2, cands)
    et, er = _error_at_camera(s2, d.T_S1_S2)
    assert et > 0.4 and er > 10.0, (et, er)
    # ... and no residual test can see it: every observation is an inlier, at under a pixel
    r = np.linalg.norm(_Obs(s1, s2, cands).residuals(d.T_S1_S2), axis=1)
    assert d.n_inliers == d.n_obs and r.max() < 1.0 and d.n_inliers >= AlignConfig().direct_min_inliers
    rot, _ = rotation_std(s1, s2, cands, d.T_S1_S2)
    assert rot > 2 * LIMIT, rot
    # a known 20 deg / 0.5 m wrong alignment of that patch fails too (the check is about the
    # evidence: the patch cannot tell it from the truth)
    T_wrong = T_TRUE @ se3_exp(np.array([0.5, 0.0, 0.0, 0.0, np.deg2rad(20.0), 0.0]))
    assert rotation_std(s1, s2, cands, T_wrong)[0] > LIMIT
    # the same four bad depths in a wide overlap: right to < 0.5 deg / 3 cm, and it passes
    s1, s2, cands = _pair("wide", n_edge=4)
    d = direct_alignment(s1, s2, cands)
    et, er = _error_at_camera(s2, d.T_S1_S2)
    assert et < 0.03 and er < 0.5, (et, er)
    assert rotation_std(s1, s2, cands, d.T_S1_S2)[0] < LIMIT / 2


def test_align_submaps_refuses_the_narrow_pair_with_the_reason_and_merges_the_wide_one():
    s1, s2, cands = _pair("narrow", n_edge=4)
    r = align_submaps(s1, s2, candidates=cands)
    assert not r.merged and "do not determine the rotation" in r.reason, r.reason
    assert "80x60" in r.reason and r.rotation_std_deg > 2 * LIMIT
    d = r.to_dict()
    assert d["rotation_std_deg"] == pytest.approx(r.rotation_std_deg) and d["translation_std_m"] > 0
    info = next(s.info for s in r.stages if s.name == "direct")
    assert info["rotation_std_deg"] == pytest.approx(r.rotation_std_deg)
    assert info["places"][0]["rotation_std_deg"] == pytest.approx(r.rotation_std_deg)
    # measure only: the default behaviour before the check (merged, wrong)
    r_off = align_submaps(s1, s2, dataclasses.replace(AlignConfig(), max_rotation_std_deg=float("inf")),
                          candidates=cands)
    assert r_off.merged and _error_at_camera(s2, r_off.T_a_b)[1] > 10.0
    assert r_off.rotation_std_deg == pytest.approx(r.rotation_std_deg)

    s1, s2, cands = _pair("wide", n_edge=4)
    r = align_submaps(s1, s2, candidates=cands)
    assert r.merged, r.reason
    assert r.rotation_std_deg < LIMIT / 2 and _error_at_camera(s2, r.T_a_b)[1] < 0.5


def test_undetermined_inputs_give_infinity():
    s1, s2, cands = _pair("wide")
    assert rotation_std(s1, s2, [], T_TRUE) == (float("inf"), float("inf"))
    # all points on one ray pair: the rotation about that ray is free
    c = cands[0]
    one = dataclasses.replace(c, uv_a=np.repeat(c.uv_a[:1], 8, 0), uv_b=np.repeat(c.uv_b[:1], 8, 0),
                              X_a=np.repeat(c.X_a[:1], 8, 0), X_b=np.repeat(c.X_b[:1], 8, 0))
    assert rotation_std(s1, s2, [one], T_TRUE)[0] == float("inf")
