"""Ground-truth covisibility and the matching utilities (no renderer, no codebook)."""

import numpy as np
import pytest

from cgsim.models.place_recognition import (
    best_matches,
    covisibility,
    covisibility_symmetric,
    precision_at_recall,
    precision_recall,
    query_precision_recall,
    similarity_matrix,
)
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(64, 48, 60.0)
K = INTR.K


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _plane_depth(z=2.0):
    return np.full((INTR.height, INTR.width), z, dtype=np.float32)


def test_identical_pose_is_fully_covisible():
    T = _pose(t=(1.0, 2.0, 1.4))
    d = _plane_depth()
    assert covisibility(T, d, T, d, K) == pytest.approx(1.0)


def test_opposite_directions_are_not_covisible():
    Ta = _pose()
    Tb = _pose(R=np.diag([-1.0, 1.0, -1.0]))  # yawed by 180 degrees about the camera y axis
    d = _plane_depth()
    assert covisibility(Ta, d, Tb, d, K) == 0.0
    assert covisibility_symmetric(Ta, d, Tb, d, K) == 0.0


@pytest.mark.parametrize("shift_m", [0.1, 0.4, 1.0])
def test_fronto_parallel_plane_shift_matches_analytic_overlap(shift_m):
    # Camera b is moved right by shift_m in front of a plane at z: a's pixel u lands at
    # u - fx * shift / z in b; it is covisible when that lies in [-0.5, W - 0.5).
    z = 2.0
    Ta, Tb = _pose(), _pose(t=(shift_m, 0.0, 0.0))
    d = _plane_depth(z)
    u = np.arange(INTR.width)
    ub = u - INTR.fx * shift_m / z
    expected = np.mean((ub >= -0.5) & (ub < INTR.width - 0.5))
    assert covisibility(Ta, d, Tb, d, K) == pytest.approx(expected, abs=1e-9)
    # with a plane, the two directions agree
    assert covisibility(Tb, d, Ta, d, K) == pytest.approx(expected, abs=1e-9)


def test_occluder_in_b_blocks_covisibility():
    Ta = Tb = _pose()
    da = _plane_depth(3.0)
    db = _plane_depth(3.0)
    db[:, : INTR.width // 2] = 1.0  # b sees a closer object over its left half
    assert covisibility(Ta, da, Tb, db, K) == pytest.approx(0.5)


def test_unknown_depth_is_excluded_and_never_confirms():
    T = _pose()
    da = _plane_depth()
    da[:, :16] = 0.0                  # unknown in a: not in the denominator
    assert covisibility(T, da, T, _plane_depth(), K) == pytest.approx(1.0)
    db = _plane_depth()
    db[:, :16] = 0.0                  # unknown in b: cannot confirm
    assert covisibility(T, _plane_depth(), T, db, K) == pytest.approx(1 - 16 / INTR.width)
    assert covisibility(T, np.zeros_like(da), T, db, K) == 0.0


def test_covisibility_rejects_bad_shapes():
    with pytest.raises(ValueError, match="4x4"):
        covisibility(np.eye(3), _plane_depth(), _pose(), _plane_depth(), K)
    with pytest.raises(ValueError, match="mode"):
        covisibility_symmetric(_pose(), _plane_depth(), _pose(), _plane_depth(), K, mode="avg")


def test_similarity_and_best_matches():
    rng = np.random.default_rng(0)
    db = rng.normal(size=(6, 8)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    S = similarity_matrix(db, db)
    assert S.shape == (6, 6)
    np.testing.assert_allclose(np.diag(S), 1.0, atol=1e-6)
    q = db[2] + 0.01 * rng.normal(size=8)
    m = best_matches(q, db, threshold=0.9)
    assert [x.index for x in m] == [2] and m[0].score > 0.99
    assert best_matches(q, db, threshold=0.9, exclude_recent=4) == []   # rows 2..5 excluded
    assert len(best_matches(q, db, threshold=-1.0, k=3)) == 3
    assert best_matches(q, np.zeros((0, 8)), threshold=0.0) == []
    with pytest.raises(ValueError, match="sizes differ"):
        similarity_matrix(db, db[:, :4])


def test_precision_recall_known_answer():
    s = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    y = np.array([True, True, False, True, False])
    p, r, t = precision_recall(s, y)
    np.testing.assert_allclose(r, [1 / 3, 2 / 3, 2 / 3, 1.0, 1.0])
    np.testing.assert_allclose(p, [1.0, 1.0, 2 / 3, 0.75, 0.6])
    assert precision_at_recall(s, y, 0.6) == (1.0, 0.8)
    assert precision_at_recall(s, y, 1.0) == (0.75, 0.6)


def test_query_precision_recall_known_answer():
    # 5 keyframes: agent 0 = {0, 1, 2}, agent 1 = {3, 4}. Each query's best other-agent match:
    # 0 -> 3 (0.9, covisible), 1 -> 4 (0.8, not), 2 -> 4 (0.5, covisible), 3 -> 0 (0.9, yes),
    # 4 -> 1 (0.8, no). Queries with a covisible partner: 0, 2, 3, 4 (4 has 2); 1 has none.
    S = np.full((5, 5), 0.0)
    for i, j, v in ((0, 3, 0.9), (0, 4, 0.1), (1, 4, 0.8), (1, 3, 0.2), (2, 4, 0.5), (2, 3, 0.3)):
        S[i, j] = S[j, i] = v
    S[0, 1] = S[1, 0] = 0.99          # same agent: never a match
    C = np.zeros((5, 5))
    for i, j in ((0, 3), (2, 4)):
        C[i, j] = C[j, i] = 0.5
    C[0, 1] = C[1, 0] = 1.0
    q = query_precision_recall(S, C, np.array([0, 0, 0, 1, 1]), positive=0.3, recall=0.5)
    # ranked by score: q0 0.9 ok, q3 0.9 ok, q1 0.8 no, q4 0.8 no, q2 0.5 ok -> recall 2/4 at P 1.0
    assert q["queries_with_a_covisible_keyframe"] == 4
    assert q["precision_at_recall_0.5"] == 1.0 and q["threshold_at_recall_0.5"] == 0.9
    assert q["recall_at_precision_1.0"] == 0.5
    assert q["recall_at_precision_0.95"] == 0.5
    assert q["top1_precision"] == pytest.approx(3 / 4)
    # ties are accepted together: two queries at 0.8, one right, one wrong -> P 0.5, not 1.0
    S2 = np.zeros((3, 3))
    S2[0, 2] = S2[2, 0] = S2[1, 2] = S2[2, 1] = 0.8
    C2 = np.zeros((3, 3))
    C2[0, 2] = C2[2, 0] = 0.5
    q2 = query_precision_recall(S2, C2, np.array([0, 0, 1]), positive=0.3, recall=0.5)
    assert q2["precision_at_recall_0.5"] == pytest.approx(2 / 3)      # all three accepted at 0.8
    assert q2["recall_at_precision_1.0"] == 0.0
    q3 = query_precision_recall(S2, C2, np.array([0, 0, 1]), positive=0.3, recall=1.01)
    assert q3["precision_at_recall_1.01"] == 0.0 and q3["threshold_at_recall_1.01"] is None
    with pytest.raises(ValueError, match="two groups"):
        query_precision_recall(S, C, np.zeros(5))
    with pytest.raises(ValueError, match="must both be"):
        query_precision_recall(S[:4], C, np.array([0, 0, 0, 1, 1]))
