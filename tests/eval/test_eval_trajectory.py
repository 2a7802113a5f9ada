"""ATE / RPE / association: known answers (shared/NOTES.md), evo cross-checks, synthetic cases."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest

from cgsim.eval.trajectory import (
    AssociationError,
    align_trajectory,
    associate,
    ate,
    evaluate_ate,
    rpe,
    rpe_pairs,
)
from cgsim.geometry import se3_exp, se3_from_quat_trans, so3_exp, quat_xyzw_to_wxyz

REPO = Path(__file__).resolve().parents[2]
_CANDIDATES = [
    Path(os.environ["CGSIM_TRAJ_DATA"]) if os.environ.get("CGSIM_TRAJ_DATA") else None,
    REPO / "data" / "trajectories",
    REPO.parent / "shared" / "data" / "trajectories",
    Path("/work/shared/data/trajectories"),
]
DATA = next((p for p in _CANDIDATES if p is not None and (p / "freiburg1_xyz-groundtruth.txt").is_file()), None)
needs_data = pytest.mark.skipif(DATA is None, reason="TUM fr1/xyz files not found (set CGSIM_TRAJ_DATA)")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Minimal TUM reader for the tests: 'stamp tx ty tz qx qy qz qw' -> (t [N], T [N, 4, 4])."""
    a = np.loadtxt(path, comments="#", dtype=np.float64)
    return a[:, 0], se3_from_quat_trans(quat_xyzw_to_wxyz(a[:, 4:8]), a[:, 1:4])


@pytest.fixture(scope="module")
def fr1():
    t_ref, T_ref = read_tum(DATA / "freiburg1_xyz-groundtruth.txt")
    t_est, T_est = read_tum(DATA / "freiburg1_xyz-rgbdslam.txt")
    return t_est, T_est, t_ref, T_ref


def smooth_trajectory(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A wavy 3-D camera path [n, 4, 4] with rotation, stamps at 30 Hz."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 2 * np.pi, n)
    pos = np.stack([2 * np.cos(s), 1.5 * np.sin(s), 0.3 * np.sin(3 * s) + 1.0], axis=1)
    pos += 0.01 * rng.standard_normal(pos.shape)
    rotvec = np.stack([0.2 * np.sin(2 * s), 0.1 * np.cos(s), s], axis=1)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = so3_exp(rotvec)
    T[:, :3, 3] = pos
    T[:, 3, 3] = 1
    return np.arange(n) / 30.0, T


# ---------------------------------------------------------------- known answers (NOTES.md)


@needs_data
@pytest.mark.parametrize("align, expected_cm", [("se3", 1.347), ("sim3", 1.339), ("origin", 1.937)])
def test_fr1_xyz_known_answers(fr1, align, expected_cm):
    t_est, T_est, t_ref, T_ref = fr1
    i_est, i_ref = associate(t_est, t_ref, max_dt=0.02)
    assert len(i_est) == 786  # of 788 estimate poses
    res = ate(T_est[i_est], T_ref[i_ref], align=align)
    # NOTES.md gives three decimals; 0.0005 cm is the rounding of the quoted value.
    assert abs(res.rmse_cm - expected_cm) < 0.001
    assert res.num_poses == 786


@needs_data
def test_evaluate_ate_one_call_matches_two_steps(fr1):
    t_est, T_est, t_ref, T_ref = fr1
    a = evaluate_ate(t_est, T_est, t_ref, T_ref, max_dt=0.02, align="sim3")
    i_est, i_ref = associate(t_est, t_ref, 0.02)
    b = ate(T_est[i_est], T_ref[i_ref], "sim3")
    assert a.rmse == b.rmse and 0.99 < a.scale < 1.02


@needs_data
def test_tum_greedy_association_agrees_here(fr1):
    t_est, _, t_ref, _ = fr1
    e1, r1 = associate(t_est, t_ref, 0.02, method="evo")
    e2, r2 = associate(t_est, t_ref, 0.02, method="tum")
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(r1, r2)


# ------------------------------------------------------------------------ evo cross-check


def _evo_traj(t, T):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(timestamps=np.array(t, dtype=np.float64), poses_se3=[p.copy() for p in T])


EVO_STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")


def _check_against_evo(t_est, T_est, t_ref, T_ref, max_dt):
    pytest.importorskip("evo")
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync
    from evo.core.units import Unit

    ref_s, est_s = sync.associate_trajectories(_evo_traj(t_ref, T_ref), _evo_traj(t_est, T_est), max_diff=max_dt)
    i_est, i_ref = associate(t_est, t_ref, max_dt=max_dt)
    np.testing.assert_array_equal(t_est[i_est], est_s.timestamps)
    np.testing.assert_array_equal(t_ref[i_ref], ref_s.timestamps)
    Te, Tr = T_est[i_est], T_ref[i_ref]

    for align, kw in [
        ("se3", dict(align=True)),
        ("sim3", dict(align=True, correct_scale=True)),
        ("origin", dict(align_origin=True)),
        ("none", {}),
    ]:
        res_evo = main_ape.ape(
            copy.deepcopy(ref_s), copy.deepcopy(est_s), metrics.PoseRelation.translation_part, **kw
        )
        ours = ate(Te, Tr, align=align)
        for k in EVO_STATS:
            assert getattr(ours, k) == pytest.approx(res_evo.stats[k], rel=1e-9, abs=1e-12), (align, k)
        np.testing.assert_allclose(ours.errors, res_evo.np_arrays["error_array"], rtol=1e-9, atol=1e-12)

    for delta, unit, our_unit, all_pairs in [
        (1, Unit.frames, "frames", False),
        (10, Unit.frames, "frames", False),
        (5, Unit.frames, "frames", True),
        (0.1, Unit.meters, "m", False),
        (0.1, Unit.meters, "m", True),
    ]:
        ours = rpe(Te, Tr, delta=delta, delta_unit=our_unit, all_pairs=all_pairs)
        for rel, errs in [
            (metrics.PoseRelation.translation_part, ours.trans_errors),
            (metrics.PoseRelation.rotation_angle_rad, ours.rot_errors),
        ]:
            r = main_rpe.rpe(
                copy.deepcopy(ref_s), copy.deepcopy(est_s), rel, delta=delta, delta_unit=unit, all_pairs=all_pairs
            )
            np.testing.assert_allclose(errs, r.np_arrays["error_array"], rtol=1e-7, atol=1e-10)
            assert np.sqrt(np.mean(errs**2)) == pytest.approx(r.stats["rmse"], rel=1e-7)


@needs_data
def test_matches_evo_on_fr1_xyz(fr1):
    _check_against_evo(*fr1, max_dt=0.02)


def test_matches_evo_on_synthetic_sim3_case():
    pytest.importorskip("evo")
    rng = np.random.default_rng(3)
    t_ref, T_ref = smooth_trajectory(400, seed=1)
    # Estimate: a different world frame and scale, noisy, with its own clock (jittered stamps,
    # fewer poses, some outside max_dt) so association is exercised too.
    S = se3_exp(np.array([0.5, -1.0, 0.2, 0.1, -0.3, 1.2]))
    keep = np.sort(rng.choice(400, 250, replace=False))
    T_est = np.linalg.inv(S) @ T_ref[keep]
    T_est[:, :3, 3] = 0.5 * T_est[:, :3, 3] + 0.01 * rng.standard_normal((250, 3))
    t_est = t_ref[keep] + rng.uniform(-0.012, 0.012, 250)
    _check_against_evo(t_est, T_est, t_ref, T_ref, max_dt=0.01)


# --------------------------------------------------------------------- synthetic answers


def _transform(S_srt, T):
    s, R, t = S_srt
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_sim3_recovers_known_similarity_and_noise_level():
    rng = np.random.default_rng(7)
    _, T_ref = smooth_trajectory(2000, seed=2)
    s_true = 0.37
    R_true = so3_exp(np.array([0.3, -0.5, 2.0]))
    t_true = np.array([4.0, -2.0, 0.5])
    # T_est = S^-1 applied to the reference, then noise of sigma in reference units.
    sigma = 0.005
    S_inv = (1 / s_true, R_true.T, -(R_true.T @ t_true) / s_true)
    T_est = _transform(S_inv, T_ref)
    T_est[:, :3, 3] += (sigma / s_true) * rng.standard_normal((2000, 3))
    res = ate(T_est, T_ref, align="sim3")
    assert res.scale == pytest.approx(s_true, rel=2e-3)
    np.testing.assert_allclose(res.T_align[:3, :3] / res.scale, R_true, atol=2e-3)
    np.testing.assert_allclose(res.T_align[:3, 3], t_true, atol=3e-3)
    # 3-D isotropic noise of sigma per axis: RMS error sqrt(3) sigma.
    assert res.rmse == pytest.approx(np.sqrt(3) * sigma, rel=0.05)
    # SE(3) cannot absorb the scale: much worse.
    assert ate(T_est, T_ref, align="se3").rmse > 10 * res.rmse


def test_se3_alignment_of_rigid_copy_is_exact():
    _, T_ref = smooth_trajectory(100)
    G = se3_exp(np.array([1.0, 2.0, 3.0, 0.4, 0.5, -0.6]))
    T_est = G @ T_ref
    for mode in ("se3", "sim3", "origin"):
        res = ate(T_est, T_ref, align=mode)
        assert res.rmse < 1e-9, mode
    assert ate(T_est, T_ref, align="sim3").scale == pytest.approx(1.0, abs=1e-9)
    # "none" leaves the offset: errors equal the raw distances.
    raw = np.linalg.norm(T_est[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    np.testing.assert_allclose(ate(T_est, T_ref, align="none").errors, raw)


def test_origin_alignment_pins_first_pose_and_keeps_scale_error():
    _, T_ref = smooth_trajectory(100)
    T_est = T_ref.copy()
    T_est[:, :3, 3] *= 0.5  # half-size monocular estimate, same first orientation
    res = ate(T_est, T_ref, align="origin")
    assert res.errors[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(res.T_est_aligned[0], T_ref[0], atol=1e-12)
    assert res.scale == 1.0 and res.rmse > 0.1
    assert ate(T_est, T_ref, align="sim3").rmse < 1e-9


def test_inputs_are_not_mutated():
    _, T_ref = smooth_trajectory(50)
    T_est = se3_exp(np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.5])) @ T_ref
    a, b = T_est.copy(), T_ref.copy()
    for mode in ("se3", "sim3", "origin", "none"):
        T_al, S, s = align_trajectory(T_est, T_ref, mode)
        ate(T_est, T_ref, mode)
        rpe(T_est, T_ref)
    np.testing.assert_array_equal(T_est, a)
    np.testing.assert_array_equal(T_ref, b)
    assert T_al is not T_est


def test_aligned_poses_stay_rigid_under_sim3():
    _, T_ref = smooth_trajectory(60)
    T_est = T_ref.copy()
    T_est[:, :3, 3] *= 3.0
    T_al, S, s = align_trajectory(T_est, T_ref, "sim3")
    R = T_al[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert s == pytest.approx(1 / 3)


def test_n_align_uses_only_the_first_poses():
    _, T_ref = smooth_trajectory(200)
    T_est = T_ref.copy()
    T_est[100:, :3, 3] += np.array([0.5, 0.0, 0.0])  # a jump halfway
    res = ate(T_est, T_ref, align="se3", n_align=100)
    assert np.all(res.errors[:100] < 1e-9)
    np.testing.assert_allclose(res.errors[100:], 0.5, atol=1e-9)


# --------------------------------------------------------------------------------- RPE


def test_rpe_known_answer_translation_and_rotation():
    n, step, theta = 50, 0.1, np.radians(1.0)
    T_ref = np.tile(np.eye(4), (n, 1, 1))
    T_ref[:, 0, 3] = step * np.arange(n)
    T_est = np.tile(np.eye(4), (n, 1, 1))
    T_est[:, 0, 3] = 1.1 * step * np.arange(n)  # 10 % too long steps
    T_est[:, :3, :3] = so3_exp(np.outer(np.arange(n) * theta, [0, 0, 1]))  # 1 deg/frame yaw drift
    # Relative motion error per frame: rotation exactly theta; translation |R_i^T * 0.11 x - 0.1 x|.
    r = rpe(T_est, T_ref, delta=1)
    assert r.num_pairs == n - 1
    np.testing.assert_allclose(r.rot_errors, theta, atol=1e-12)
    assert r.rot_rmse_deg == pytest.approx(1.0, abs=1e-9)
    # Pair (i, i+1): E = inv(Q_rel) P_rel, t(E) = R_i^T (0.11 x) - 0.1 x.
    expected = np.array(
        [np.linalg.norm(so3_exp(np.array([0, 0, -i * theta])) @ [0.11, 0, 0] - [0.1, 0, 0]) for i in range(n - 1)]
    )
    np.testing.assert_allclose(r.trans_errors, expected, atol=1e-12)
    # delta = 5 frames: rotation error 5 theta, non-overlapping pairs (0,5), (5,10), ...
    r5 = rpe(T_est, T_ref, delta=5)
    np.testing.assert_allclose(r5.rot_errors, 5 * theta, atol=1e-12)
    assert r5.pairs[:, 0].tolist() == list(range(0, n - 5, 5))


def test_rpe_is_invariant_to_world_frame_change():
    _, T_ref = smooth_trajectory(120)
    rng = np.random.default_rng(0)
    T_est = T_ref @ se3_exp(0.01 * rng.standard_normal((120, 6)))
    G = se3_exp(np.array([3.0, -1.0, 0.5, 0.7, -0.2, 0.4]))
    a, b = rpe(T_est, T_ref, delta=3), rpe(G @ T_est, T_ref, delta=3)
    np.testing.assert_allclose(a.trans_errors, b.trans_errors, atol=1e-10)
    np.testing.assert_allclose(a.rot_errors, b.rot_errors, atol=1e-10)


def test_rpe_delta_in_seconds():
    t, T = smooth_trajectory(91)  # 30 Hz, 3 s
    pairs = rpe_pairs(T, delta=1.0, delta_unit="s", t=t)
    np.testing.assert_array_equal(pairs, [[0, 30], [30, 60], [60, 90]])
    r = rpe(T, T, delta=0.5, delta_unit="s", t=t)
    # T against itself: zero up to rounding (the SE(3) inverse-product is not bit-exact on every BLAS)
    assert r.trans_rmse < 1e-12 and r.rot_rmse < 1e-6 and r.num_pairs == 6
    with pytest.raises(ValueError, match="timestamps"):
        rpe(T, T, delta=0.5, delta_unit="s")


# ------------------------------------------------------------------------- association


def test_associate_nearest_within_range():
    t_ref = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    t_est = np.array([0.009, 1.5, 2.011, 3.99, 10.0])
    i_est, i_ref = associate(t_est, t_ref, max_dt=0.02)
    assert i_est.tolist() == [0, 2, 3] and i_ref.tolist() == [0, 2, 4]


def test_associate_matches_inside_max_dt_only():
    t_ref = np.arange(0.0, 5.0, 1.0)
    t_est = np.array([0.01, 1.5, 2.015, 3.03, 4.0])
    i_est, i_ref = associate(t_est, t_ref, max_dt=0.02)
    assert i_est.tolist() == [0, 2, 4]
    assert i_ref.tolist() == [0, 2, 4]
    # A tie (exactly half way) goes to the earlier stamp, as in evo.
    e, r = associate(np.array([0.5]), np.array([0.0, 1.0]), max_dt=0.5)
    assert r.tolist() == [0]
    # The offset is added to the estimate's stamps.
    e, r = associate(t_est - 0.3, t_ref, max_dt=0.02, offset=0.3)
    assert e.tolist() == [0, 2, 4]
    with pytest.raises(AssociationError, match="no matching timestamps"):
        associate(t_est + 100.0, t_ref, max_dt=0.02)


def test_associate_starts_from_the_shorter_trajectory():
    t_ref = np.arange(0.0, 1.0, 0.01)  # 100 stamps
    t_est = np.array([0.101, 0.5049, 0.9])
    i_est, i_ref = associate(t_est, t_ref, max_dt=0.005)
    assert i_est.tolist() == [0, 1, 2]
    assert i_ref.tolist() == [10, 50, 90]
    # Long estimate, short reference: each reference stamp picks its nearest estimate stamp.
    i_est, i_ref = associate(t_ref, t_est, max_dt=0.005)
    assert i_ref.tolist() == [0, 1, 2]
    assert i_est.tolist() == [10, 50, 90]


def test_tum_method_is_one_to_one():
    t_ref = np.array([0.0, 1.0])
    t_est = np.array([0.001, 0.002, 0.999])
    e, r = associate(t_est, t_ref, max_dt=0.02, method="tum")
    assert e.tolist() == [0, 2] and r.tolist() == [0, 1]


def test_unsorted_stamps_fall_back_to_brute_force():
    t_ref = np.array([3.0, 0.0, 2.0, 1.0])
    t_est = np.array([0.0, 1.0, 2.0, 3.0, 4.0])  # longer: the reference looks up the estimate
    i_est, i_ref = associate(t_est, t_ref, max_dt=0.01)
    assert sorted(zip(i_ref.tolist(), i_est.tolist())) == [(0, 3), (1, 0), (2, 2), (3, 1)]


# --------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors():
    _, T = smooth_trajectory(10)
    with pytest.raises(ValueError, match=r"\[N, 4, 4\]"):
        ate(T[:, :3, :], T)
    with pytest.raises(ValueError, match="associate"):
        ate(T[:5], T)
    with pytest.raises(ValueError, match="align must be one of"):
        ate(T, T, align="sim2")
    with pytest.raises(ValueError, match="at least 3|n_align"):
        ate(T[:2], T[:2], align="se3")
    bad = T.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ate(bad, T)
    with pytest.raises(ValueError, match="positive integer"):
        rpe(T, T, delta=1.5)
    with pytest.raises(ValueError, match="no pose pairs"):
        rpe(T, T, delta=20)
    with pytest.raises(ValueError, match="method"):
        associate(np.arange(3.0), np.arange(3.0), method="fuzzy")


# ---------------------------------------------------------------- error breakdown

def _line(n=100, speed=0.15):
    """Reference: a walk along x at `speed` m per pose (1.5 m/s at 10 Hz) with a 0.3 m sideways
    S-bend (a straight line leaves the alignment's roll undetermined), camera height 1.5 m."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = speed * np.arange(n)
    T[:, 1, 3] = 0.3 * np.sin(2 * np.pi * np.arange(n) / (n - 1))
    T[:, 2, 3] = 1.5
    return T


def test_ate_breakdown_finds_a_vertical_bow_and_a_short_scale():
    from cgsim.eval.trajectory import ate_breakdown

    ref = _line()
    n = len(ref)
    est = ref.copy()
    est[:, :3, 3] *= 0.98                                         # every step 2 % short
    bow = 0.05 * np.cos(2 * np.pi * np.arange(n) / (n - 1))       # symmetric: no alignment absorbs it
    est[:, 2, 3] += bow
    b = ate_breakdown(est, ref, align="sim3")
    assert b.vertical == pytest.approx(np.sqrt(np.mean((bow - bow.mean()) ** 2)), rel=0.05)
    assert b.along < 2e-3 and b.lateral < 2e-3
    assert b.local_scale.size == 9                               # 9 full windows of 10 steps in 100 poses
    np.testing.assert_allclose(b.local_scale, 0.98, atol=2e-3)
    # the three parts are the ATE in quadrature
    assert np.sqrt(b.along ** 2 + b.lateral ** 2 + b.vertical ** 2) == pytest.approx(ate(est, ref, "sim3").rmse, rel=1e-9)
    d = b.to_dict()
    assert d["local_scale_median"] == pytest.approx(0.98, abs=2e-3) and d["window_steps"] == 10


def test_ate_breakdown_separates_along_and_lateral():
    from cgsim.eval.trajectory import ate_breakdown

    ref = _line()
    n = len(ref)
    wave = 0.04 * np.sin(4 * np.pi * np.arange(n) / (n - 1))
    side = ref.copy()
    side[:, 1, 3] += wave                                       # sideways wobble
    b = ate_breakdown(side, ref, align="se3")
    assert b.lateral > 0.02 and b.along < 0.2 * b.lateral and b.vertical < 1e-9
    ahead = ref.copy()
    ahead[:, 0, 3] += wave                                      # surging along the path
    b = ate_breakdown(ahead, ref, align="se3")
    assert b.along > 0.02 and b.lateral < 0.2 * b.along and b.vertical < 1e-9
    # a different up axis (y-up world): the same surge is still along-track, nothing vertical
    flip = np.diag([1.0, 0.0, 0.0, 1.0]) + np.array([[0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 0]])
    b2 = ate_breakdown(flip @ ahead, flip @ ref, align="se3", up=(0, 1, 0))
    assert b2.along == pytest.approx(b.along, rel=1e-6) and b2.vertical < 1e-9


def test_ate_breakdown_rejects_bad_arguments():
    from cgsim.eval.trajectory import ate_breakdown

    ref = _line(30)
    with pytest.raises(ValueError, match="up"):
        ate_breakdown(ref, ref, up=(0, 0, 0))
    with pytest.raises(ValueError, match="up"):
        ate_breakdown(ref, ref, up=(0, 1))
    with pytest.raises(ValueError, match="window"):
        ate_breakdown(ref, ref, window=0)
    static = np.tile(np.eye(4), (30, 1, 1))                     # no motion: no scale windows, no along part
    static[:, 0, 3] = np.random.default_rng(0).normal(0, 1e-5, 30)
    b = ate_breakdown(static + 0.0, static, align="origin")
    assert b.local_scale.size == 0 and np.isnan(b.to_dict()["local_scale_median"])


def _turned(ref, axis, angles_deg):
    """ref with each pose's orientation turned in the world by angle_i about ``axis`` (positions kept)."""
    out = ref.copy()
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    for i, ang in enumerate(angles_deg):
        out[i, :3, :3] = so3_exp(a * np.deg2rad(ang)) @ ref[i, :3, :3]
    return out


def test_rotation_breakdown_splits_tilt_from_heading():
    """Positions equal the reference, so the SE(3) fit is the identity and the injected
    orientation errors are measured as they are: a turn about a horizontal axis is all tilt,
    one about up all heading, and both together add up on the sphere."""
    from cgsim.eval.trajectory import rotation_breakdown

    ref = _line()
    # cameras looking along +x (OpenCV: z forward, y down), so the error is not trivially axis-aligned
    look = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    ref[:, :3, :3] = look
    n = len(ref)
    ramp = np.linspace(0.0, 2.0, n)                              # a drift growing to 2 deg
    pitch = rotation_breakdown(_turned(ref, (0, 1, 0), ramp), ref)
    assert pitch.tilt_rmse == pytest.approx(np.sqrt(np.mean(ramp ** 2)), rel=1e-6)
    assert pitch.tilt_max == pytest.approx(2.0, rel=1e-6) and pitch.heading_max < 1e-6
    yaw = rotation_breakdown(_turned(ref, (0, 0, 1), -ramp), ref)
    assert yaw.heading_rmse == pytest.approx(np.sqrt(np.mean(ramp ** 2)), rel=1e-6)
    assert yaw.tilt_max < 1e-6
    both = rotation_breakdown(_turned(_turned(ref, (1, 0, 0), ramp), (0, 0, 1), ramp), ref)
    assert both.tilt_max == pytest.approx(2.0, rel=1e-3) and both.heading_max == pytest.approx(2.0, rel=1e-3)
    # a y-up world: the same pitch is still tilt
    flip = np.diag([1.0, 0.0, 0.0, 1.0]) + np.array([[0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 0]])
    p2 = rotation_breakdown(flip @ _turned(ref, (0, 1, 0), ramp), flip @ ref, up=(0, 1, 0))
    assert p2.tilt_rmse == pytest.approx(pitch.tilt_rmse, rel=1e-6) and p2.heading_max < 1e-6
    d = pitch.to_dict()
    assert d["align"] == "se3" and d["tilt_max_deg"] == pytest.approx(2.0, rel=1e-6)
    with pytest.raises(ValueError, match="up"):
        rotation_breakdown(ref, ref, up=(0, 0, 0))


def test_run_metrics_carry_the_rotation_breakdown():
    from agents.runner import evaluate_trajectory

    ref = _line()
    est = _turned(ref, (0, 1, 0), np.linspace(0.0, 1.0, len(ref)))
    m = evaluate_trajectory(est, ref)
    assert m["rotation_breakdown_origin"]["align"] == "origin"
    assert m["rotation_breakdown_origin"]["tilt_max_deg"] == pytest.approx(1.0, rel=1e-6)
    assert evaluate_trajectory(est[:2], ref[:2])["rotation_breakdown_origin"] is None


def test_apply_alignment_keeps_rotations_for_a_vanishing_scale():
    """A Sim(3) fit onto a reference that hardly moves gives s ~ 1e-110: cbrt(det) underflowed
    to 0 and the rotations came out NaN; the scale is read from a column's norm instead."""
    from cgsim.eval.trajectory import apply_alignment

    S = np.eye(4)
    S[:3, :3] = 1e-110 * np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    out = apply_alignment(T, S)
    np.testing.assert_allclose(out[0, :3, :3], S[:3, :3] / 1e-110, atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], 0.0, atol=1e-100)
    with pytest.raises(ValueError, match="no positive finite scale"):
        apply_alignment(T, np.zeros((4, 4)))


def test_too_few_poses_to_align_says_so():
    """It said "n_align must be in [3, 1]" though no n_align was given."""
    from cgsim.eval import ate

    _, T = smooth_trajectory(2, seed=0)
    for mode in ("se3", "sim3"):
        with pytest.raises(ValueError, match=f"{mode} alignment needs at least 3 associated poses, got 2"):
            ate(T, T, align=mode)
    assert ate(T, T, align="origin").rmse < 1e-12  # one pose is enough to anchor at the origin
