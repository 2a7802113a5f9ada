"""The batched covisibility kernel against the one-pair reference definition."""

import numpy as np
import pytest

from cgsim.geometry import so3_exp
from cgsim.models.covisibility import covisibility_matrix, symmetric_covisibility_matrix
from cgsim.models.place_recognition import covisibility, covisibility_symmetric
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(40, 30, 60.0)


def _views(rng, n, intr, with_holes=True):
    """n cameras around a room-sized box looking roughly at its centre, with the depth of a
    random smooth surface (a tilted plane plus bumps) and some unknown pixels."""
    T = np.tile(np.eye(4), (n, 1, 1))
    D = np.zeros((n, intr.height, intr.width), np.float32)
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    for i in range(n):
        T[i, :3, :3] = so3_exp(rng.normal(0.0, 0.5, 3))
        T[i, :3, 3] = rng.uniform(-1.0, 1.0, 3)
        z = rng.uniform(1.5, 3.0) + 0.02 * (u - intr.cx) * rng.normal() + 0.3 * np.sin(u / 5.0 + rng.uniform(0, 6))
        if with_holes:
            z[rng.random(z.shape) < 0.1] = 0.0
        D[i] = z
    return T, D


@pytest.mark.parametrize("stride", [1, 3])
def test_matches_the_reference_pair_by_pair(stride):
    rng = np.random.default_rng(0)
    Ta, Da = _views(rng, 5, INTR)
    Tb, Db = _views(rng, 6, INTR)
    Tb[0] = Ta[0]  # an identical view: fully covisible with itself where depth agrees
    Db[0] = Da[0]
    C = covisibility_matrix(Ta, Da, INTR.K, Tb, Db, stride=stride, rel_tol=0.1, abs_tol=0.2)
    ref = np.array([[covisibility(Ta[i], Da[i], Tb[j], Db[j], INTR.K, stride=stride, rel_tol=0.1, abs_tol=0.2)
                     for j in range(len(Tb))] for i in range(len(Ta))])
    np.testing.assert_allclose(C, ref, atol=1e-12)
    assert C[0, 0] > 0.8        # the identical view (a's holes are not counted; b's holes never confirm)
    assert 0 < np.count_nonzero(ref) < ref.size  # the random views do include overlapping and disjoint pairs


def test_heterogeneous_cameras_and_the_symmetric_modes():
    rng = np.random.default_rng(1)
    other = CameraIntrinsics.from_fov(52, 36, 75.0)
    Ta, Da = _views(rng, 4, INTR)
    Tb, Db = _views(rng, 3, other)
    for mode in ("mean", "min", "max"):
        S = symmetric_covisibility_matrix(Ta, Da, INTR.K, Tb, Db, other.K, mode=mode, stride=2)
        for i in range(4):
            for j in range(3):
                ab = covisibility(Ta[i], Da[i], Tb[j], Db[j], INTR.K, K_b=other.K, stride=2)
                ba = covisibility(Tb[j], Db[j], Ta[i], Da[i], other.K, K_b=INTR.K, stride=2)
                want = {"mean": 0.5 * (ab + ba), "min": min(ab, ba), "max": max(ab, ba)}[mode]
                assert S[i, j] == pytest.approx(want, abs=1e-12)


def test_same_camera_symmetric_equals_the_reference():
    rng = np.random.default_rng(2)
    T, D = _views(rng, 4, INTR)
    S = symmetric_covisibility_matrix(T, D, INTR, T, D, stride=2)
    assert S[1, 2] == pytest.approx(covisibility_symmetric(T[1], D[1], T[2], D[2], INTR.K, stride=2), abs=1e-12)
    np.testing.assert_allclose(S, S.T, atol=1e-12)


def test_views_behind_each_other_and_empty_depth_give_zero():
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned around: sees nothing of a
    D = np.full((2, INTR.height, INTR.width), 2.0, np.float32)
    assert covisibility_matrix(T[:1], D[:1], INTR.K, T[1:], D[1:])[0, 0] == 0.0
    D[0] = 0.0
    assert covisibility_matrix(T[:1], D[:1], INTR.K, T, D).tolist() == [[0.0, 0.0]]
    assert covisibility_matrix(T[:0], D[:0], INTR.K, T, D).shape == (0, 2)


def test_bad_input_names_the_argument():
    T = np.tile(np.eye(4), (2, 1, 1))
    D = np.ones((2, 8, 8), np.float32)
    with pytest.raises(ValueError, match="depth_a"):
        covisibility_matrix(T, D[:1], INTR.K, T, D)
    with pytest.raises(ValueError, match="T_world_cam_b"):
        covisibility_matrix(T, D, INTR.K, T[:, :3], D)
    with pytest.raises(ValueError, match="K_a"):
        covisibility_matrix(T, D, np.eye(2), T, D)
    bad = T.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        covisibility_matrix(bad, D, INTR.K, T, D)
    with pytest.raises(ValueError, match="mode"):
        symmetric_covisibility_matrix(T, D, INTR.K, T, D, mode="median")
