"""Server pose graph (server/pose_graph.py) on synthetic drifting trajectories with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from cgsim.geometry import se3_exp, se3_from_rt, se3_inverse, so3_exp
from server.pose_graph import (Edge, anchor_keyframes, deform_gaussians, odometry_edges,
                               optimise_pose_graph)


def _path(n, centre, radius, phase):
    """Cameras on a circle, looking outwards-ish (z axis horizontal), world z up."""
    out = []
    for k in range(n):
        a = phase + 2 * np.pi * k / n
        c = np.array([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), 1.4])
        z = np.array([-np.sin(a), np.cos(a), 0.0])  # along the motion
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        out.append(se3_from_rt(np.stack([x, y, z], 1), c))
    return np.stack(out)


def _drift(T_true, yaw_per_step_deg, rng, noise_t=0.002):
    """An agent's own estimate: the true relative steps with a constant yaw bias and noise,
    chained from its first pose (submap frame = first camera)."""
    est = [np.eye(4)]
    for k in range(1, len(T_true)):
        step = se3_inverse(T_true[k - 1]) @ T_true[k]
        bias = se3_from_rt(so3_exp(np.array([0.0, np.deg2rad(yaw_per_step_deg), 0.0])), rng.normal(0, noise_t, 3))
        est.append(est[-1] @ step @ bias)
    return np.stack(est)


def _ate(T_est, T_true):
    from cgsim.eval import ate

    return ate(T_est, T_true, align="se3").rmse


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    A = _path(40, (0.0, 0.0), 2.0, 0.0)
    B = _path(40, (1.0, 0.5), 2.0, 0.3)
    Sa, Sb = _drift(A, 0.4, rng), _drift(B, -0.5, rng)
    # Meetings: pairs of keyframes close in the truth (several places along both paths).
    d = np.linalg.norm(A[:, None, :3, 3] - B[None, :, :3, 3], axis=-1)
    meet = [(i, int(np.argmin(d[i]))) for i in range(0, 40, 3) if d[i].min() < 0.5]
    return A, B, Sa, Sb, meet


def _graph(A, B, Sa, Sb, meet, wrong=()):
    edges = odometry_edges("a", Sa, np.arange(len(Sa)), 0.01, 0.05, 0.3, 1.0)
    edges += odometry_edges("b", Sb, np.arange(len(Sb)), 0.01, 0.05, 0.3, 1.0)
    for i, j in meet:
        Z = se3_inverse(A[i]) @ B[j]
        edges.append(Edge("inter", "a", i, "b", j, Z, 0.02, np.deg2rad(0.5)))
    for i, j in wrong:  # a look-alike that passed verification: 180 deg off
        Z = se3_inverse(A[i]) @ B[j] @ se3_from_rt(so3_exp(np.array([0.0, np.pi, 0.0])), np.zeros(3))
        edges.append(Edge("inter", "a", i, "b", j, Z, 0.02, np.deg2rad(0.5)))
    # Rigid merge from the first meeting only (what the single-pair alignment gives).
    i0, j0 = meet[0]
    T_a_b = Sa[i0] @ se3_inverse(A[i0]) @ B[j0] @ se3_inverse(Sb[j0])
    poses0 = {"a": Sa.copy(), "b": T_a_b[None] @ Sb}
    return poses0, edges


def test_meetings_exist(scene):
    assert len(scene[4]) >= 3


def test_pose_graph_removes_drift_between_agents(scene):
    A, B, Sa, Sb, meet = scene
    poses0, edges = _graph(A, B, Sa, Sb, meet)
    truth = np.concatenate([A, B])
    before = _ate(np.concatenate([poses0["a"], poses0["b"]]), truth)
    res = optimise_pose_graph(poses0, edges, gauge=("a", 0))
    after = _ate(np.concatenate([res.poses["a"], res.poses["b"]]), truth)
    assert before > 0.15  # the synthetic drift is real
    assert after < 0.5 * before, (before, after)
    assert res.cost_final < res.cost_init
    assert res.n_edges == {"odom": 78, "inter": len(meet), "loop": 0, "rejected": 0}
    # the gauge stays put
    np.testing.assert_allclose(res.poses["a"][0], poses0["a"][0], atol=1e-6)


def test_pose_graph_is_robust_to_one_wrong_edge(scene):
    A, B, Sa, Sb, meet = scene
    poses0, edges = _graph(A, B, Sa, Sb, meet)
    good = optimise_pose_graph(poses0, edges, gauge=("a", 0))
    poses0, edges = _graph(A, B, Sa, Sb, meet, wrong=[(5, 25)])
    res = optimise_pose_graph(poses0, edges, gauge=("a", 0))
    truth = np.concatenate([A, B])
    e_good = _ate(np.concatenate([good.poses["a"], good.poses["b"]]), truth)
    e_bad = _ate(np.concatenate([res.poses["a"], res.poses["b"]]), truth)
    assert e_bad < e_good + 0.05, (e_good, e_bad)
    assert res.n_edges["rejected"] == 1  # gated out against the initial poses
    # a wrong edge within the gate (10 deg off) is down-weighted by the Cauchy loss
    poses0, edges = _graph(A, B, Sa, Sb, meet)
    i, j = 5, 25
    Z = se3_inverse(A[i]) @ B[j] @ se3_from_rt(so3_exp(np.array([0.0, np.deg2rad(10), 0.0])), np.zeros(3))
    res = optimise_pose_graph(poses0, edges + [Edge("inter", "a", i, "b", j, Z, 0.02, np.deg2rad(0.5))],
                              gauge=("a", 0))
    e_in = _ate(np.concatenate([res.poses["a"], res.poses["b"]]), truth)
    before = _ate(np.concatenate([poses0["a"], poses0["b"]]), truth)
    # weaker: a 10 deg error is of the size of the drift itself; the graph still halves the error
    assert e_in < 0.5 * before, (before, e_good, e_in)


def test_no_inter_edges_keeps_poses():
    rng = np.random.default_rng(1)
    A = _path(10, (0, 0), 1.0, 0.0)
    Sa = _drift(A, 0.3, rng)
    res = optimise_pose_graph({"a": Sa}, odometry_edges("a", Sa, np.arange(10)), gauge=("a", 0))
    np.testing.assert_allclose(res.poses["a"], Sa, atol=1e-6)


def test_deform_gaussians_follows_anchor_keyframes():
    from cgsim.splat.gaussian_map import GaussianMap

    T_sub = _path(6, (0, 0), 1.5, 0.0)
    corr = [se3_exp(np.r_[0.05 * k, 0.0, 0.01 * k, 0.0, 0.02 * k, 0.0]) for k in range(6)]
    T_ref = np.stack([C @ T for C, T in zip(corr, T_sub)])
    pts = T_sub[:, :3, 3] + 1.5 * T_sub[:, :3, 2]  # exactly each keyframe's viewing point
    pts = np.concatenate([pts, pts + 0.05])
    g = GaussianMap.from_points(pts, np.full((len(pts), 3), 0.5), 0.01)
    a = anchor_keyframes(pts, T_sub, 1.5)
    np.testing.assert_array_equal(a, np.r_[np.arange(6), np.arange(6)])
    out = deform_gaussians(g, T_sub, T_ref, 1.5)
    want = np.stack([corr[k][:3, :3] @ p + corr[k][:3, 3] for k, p in zip(a, pts)])
    np.testing.assert_allclose(out.means.numpy(), want, atol=1e-5)
