"""Motion priors on synthetic, noise-free IMU from an analytic trajectory."""

import numpy as np
import pytest

from agents.config import MotionPriorConfig
from agents.motion_prior import ConstantVelocityPrior, ImuPrior
from cgsim.geometry import se3_exp, se3_from_rt, se3_inverse, so3_exp, so3_log
from cgsim.types import Frame, ImuSamples

G_WORLD = np.array([0.0, 0.0, -9.81])


def _traj(t):
    """IMU pose in a z-up world: smooth translation and rotation (analytic derivatives)."""
    p = np.array([0.3 * np.sin(1.3 * t), 0.2 * np.cos(0.9 * t) - 0.2, 0.05 * np.sin(2.1 * t)])
    v = np.array([0.39 * np.cos(1.3 * t), -0.18 * np.sin(0.9 * t), 0.105 * np.cos(2.1 * t)])
    a = np.array([-0.507 * np.sin(1.3 * t), -0.162 * np.cos(0.9 * t), -0.2205 * np.sin(2.1 * t)])
    phi = np.array([0.2 * np.sin(0.7 * t), 0.1 * t, 0.15 * np.sin(1.1 * t)])
    return p, v, a, phi


def _R(t):
    return so3_exp(_traj(t)[3])


def _omega_body(t, h=1e-5):
    return so3_log(_R(t).T @ _R(t + h)) / h * 0.5 + so3_log(_R(t - h).T @ _R(t)) / h * 0.5


def _imu(t0, t1, rate=400.0):
    ts = np.arange(np.ceil(t0 * rate), np.floor(t1 * rate) + 1) / rate
    ts = ts[(ts > t0) & (ts <= t1)]
    acc = np.stack([_R(t).T @ (_traj(t)[2] - G_WORLD) for t in ts])
    gyr = np.stack([_omega_body(t) for t in ts])
    return ImuSamples(ts, acc, gyr)


# camera looks along the IMU's x axis (an arbitrary fixed extrinsic)
T_CAM_IMU = se3_from_rt(so3_exp(np.array([0.3, -1.2, 0.4])), np.array([0.02, -0.01, 0.03]))
T_W0 = se3_from_rt(_R(0.0), _traj(0.0)[0]) @ se3_inverse(T_CAM_IMU)  # world <- cam at t=0


def _cam_pose_in_map(t):
    """T_map_cam with map = first camera frame."""
    T_w_imu = se3_from_rt(_R(t), _traj(t)[0])
    return se3_inverse(T_W0) @ T_w_imu @ se3_inverse(T_CAM_IMU)


def test_imu_prior_one_step_sub_millimetre():
    t0, t1 = 1.0, 1.0 + 1 / 30
    g_map = se3_inverse(T_W0)[:3, :3] @ G_WORLD
    v_map = se3_inverse(T_W0)[:3, :3] @ _traj(t0)[1]
    prior = ImuPrior(T_CAM_IMU, MotionPriorConfig(gravity_init="known", gravity_cam0=tuple(g_map),
                                                  estimate_gyro_bias=False))
    prior.reset(_cam_pose_in_map(t0), t0, v_world=v_map)
    T_pred = prior.predict(Frame(1, t1, np.zeros((2, 2, 3), np.uint8), _imu(t0 - 0.01, t1)))
    T_true = _cam_pose_in_map(t1)
    err_t = np.linalg.norm(T_pred[:3, 3] - T_true[:3, 3])
    err_r = np.linalg.norm(so3_log(T_pred[:3, :3].T @ T_true[:3, :3]))
    assert err_t < 1e-3
    assert np.rad2deg(err_r) < 0.01


@pytest.mark.parametrize("gravity_init", ["accel_mean", "tracked"])
def test_imu_prior_sequence_beats_constant_velocity(gravity_init):
    fps = 20.0
    times = np.arange(0, 40) / fps
    imu_prior = ImuPrior(T_CAM_IMU, MotionPriorConfig(gravity_init=gravity_init))
    cv = ConstantVelocityPrior()
    e_imu, e_cv = [], []
    prev_t = -0.5
    for i, t in enumerate(times):
        f = Frame(i, t, np.zeros((2, 2, 3), np.uint8), _imu(prev_t, t))
        prev_t = t
        T_true = _cam_pose_in_map(t)
        for pr, errs in ((imu_prior, e_imu), (cv, e_cv)):
            T = pr.predict(f)
            if i >= 10:
                errs.append(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
            pr.update(T_true, t)
    # the start is not static, so accel_mean gravity is off by a few degrees; still far better
    assert np.mean(e_imu) < 0.5 * np.mean(e_cv)
    assert np.max(e_imu) < 2e-3


def test_imu_prior_without_gyro_and_first_frame_identity():
    prior = ImuPrior(T_CAM_IMU)
    f0 = Frame(0, 0.0, np.zeros((2, 2, 3), np.uint8), ImuSamples(np.zeros(0), np.zeros((0, 3)), None))
    np.testing.assert_allclose(prior.predict(f0), np.eye(4))
    prior.update(np.eye(4), 0.0)
    prev = 0.0
    for i, t in enumerate([0.05, 0.1, 0.15], start=1):
        s = _imu(prev, t)
        prev = t
        f = Frame(i, t, np.zeros((2, 2, 3), np.uint8), ImuSamples(s.t, s.accel, None))
        T = prior.predict(f)
        assert np.all(np.isfinite(T))
        prior.update(_cam_pose_in_map(t), t)


def test_constant_velocity_extrapolates_exactly():
    cv = ConstantVelocityPrior()
    step = se3_exp(np.array([0.01, 0.0, 0.02, 0.0, 0.01, 0.0]))
    T = np.eye(4)
    for i in range(3):
        cv.update(T, i * 0.1)
        T = T @ step
    np.testing.assert_allclose(cv.predict(Frame(3, 0.3, np.zeros((1, 1, 3), np.uint8), ImuSamples.empty())), T,
                               atol=1e-12)


def test_constant_velocity_rescale_scales_its_prediction_with_the_world():
    """A world rescale by s (mapping.scale_anchor) leaves the constant-velocity prior predicting
    the scaled pose: the same rotation, s times the translation (the prior once had no rescale
    and a run with the anchor and this prior stopped at the first correction)."""
    cv = ConstantVelocityPrior()
    step = se3_exp(np.array([0.01, 0.0, 0.02, 0.0, 0.01, 0.0]))
    T = se3_exp(np.array([0.3, -0.1, 0.5, 0.1, 0.2, 0.0]))
    for i in range(2):
        cv.update(T, i * 0.1)
        T = T @ step
    f = Frame(2, 0.2, np.zeros((1, 1, 3), np.uint8), ImuSamples.empty())
    before = cv.predict(f)
    last = cv._hist[-1][1].copy()
    last[:3, 3] *= 1.25
    cv.rescale(1.25, last)
    after = cv.predict(f)
    np.testing.assert_allclose(after[:3, :3], before[:3, :3], atol=1e-12)
    np.testing.assert_allclose(after[:3, 3], 1.25 * before[:3, 3], atol=1e-12)


@pytest.mark.parametrize("map_scale", [0.9, 1.0])
def test_scale_init_recovers_the_map_scale_from_exact_poses(map_scale):
    """Poses fed in a map that is ``map_scale`` times the metric world: the visual-inertial
    alignment returns 1 / map_scale, and applies it only when it is not 1 within its std."""
    fps = 20.0
    cfg = MotionPriorConfig(scale_init=True, scale_window_frames=40, scale_velocity_sigma_mps=0.001,
                            scale_position_sigma_m=0.0005, scale_max_std=0.06)
    prior = ImuPrior(T_CAM_IMU, cfg)
    prev_t = -0.5
    for i, t in enumerate(np.arange(0, 45) / fps):
        prior.predict(Frame(i, t, np.zeros((2, 2, 3), np.uint8), _imu(prev_t, t)))
        prev_t = t
        T = _cam_pose_in_map(t).copy()
        T[:3, 3] *= map_scale
        prior.update(T, t)
        if prior.scale_estimate is not None:
            break
    est = prior.scale_estimate
    assert est is not None and est["intervals"] == 40
    assert est["scale"] == pytest.approx(1.0 / map_scale, rel=5e-3), est
    assert est["std"] < 0.06
    s = prior.take_scale_correction()
    assert (s is not None) == (map_scale != 1.0) == est["applied"]
    assert prior.take_scale_correction() is None            # once
    if s is not None:   # after the rescale the prior predicts in the corrected (metric) map
        T_now = _cam_pose_in_map(t).copy()
        T_now[:3, 3] *= map_scale * s
        prior.rescale(s, T_now)
        t1 = t + 1 / fps
        T_pred = prior.predict(Frame(99, t1, np.zeros((2, 2, 3), np.uint8), _imu(t, t1)))
        assert np.linalg.norm(T_pred[:3, 3] - _cam_pose_in_map(t1)[:3, 3]) < 5e-3


def test_scale_init_is_off_by_default():
    assert not MotionPriorConfig().scale_init


@pytest.mark.parametrize("bad", [dict(scale_position_sigma_m=0.0), dict(scale_velocity_sigma_mps=float("nan")),
                                 dict(scale_window_frames=3)])
def test_scale_init_rejects_bad_settings_at_construction(bad):
    with pytest.raises(ValueError, match="motion_prior.scale_"):
        ImuPrior(T_CAM_IMU, MotionPriorConfig(scale_init=True, **bad))


def _run_exact(cfg, n_frames, fps=20.0, tilt_last_deg=0.0):
    """Feed exact poses to an ImuPrior for ``n_frames`` frames; the last update can be tilted
    about a horizontal axis by ``tilt_last_deg``. Returns (prior, t_last)."""
    prior = ImuPrior(T_CAM_IMU, cfg)
    prev_t = -0.5
    t = 0.0
    for i, t in enumerate(np.arange(0, n_frames) / fps):
        prior.predict(Frame(i, t, np.zeros((2, 2, 3), np.uint8), _imu(prev_t, t)))
        prev_t = t
        T = _cam_pose_in_map(t)
        if i == n_frames - 1 and tilt_last_deg:
            T = T.copy()
            g_map = se3_inverse(T_W0)[:3, :3] @ G_WORLD
            axis = np.cross(g_map, [1.0, 0.0, 0.0])  # horizontal: a pure tilt, no yaw
            T[:3, :3] = so3_exp(axis / np.linalg.norm(axis) * np.deg2rad(tilt_last_deg)) @ T[:3, :3]
        prior.update(T, t)
    return prior, t


def _true_gravity_in_cam(t):
    g_map = se3_inverse(T_W0)[:3, :3] @ G_WORLD
    g_c = se3_inverse(_cam_pose_in_map(t))[:3, :3] @ g_map
    return g_c / np.linalg.norm(g_c)


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def test_measured_gravity_matches_the_true_gravity_in_each_camera():
    """The walk accelerates (up to 0.5 m/s^2, degrees of apparent tilt if ignored); the window
    formula removes it with the velocity change, so with exact poses (and gravity, hence exact
    velocities) the direction is exact. None before 0.5 s of tracked IMU."""
    fps = 20.0
    g_map = se3_inverse(T_W0)[:3, :3] @ G_WORLD
    prior = ImuPrior(T_CAM_IMU, MotionPriorConfig(gravity_window_s=1.0, gravity_init="known",
                                                  gravity_cam0=tuple(g_map)))
    prev_t = -0.5
    errs, naive = [], []
    for i, t in enumerate(np.arange(0, 50) / fps):
        f = Frame(i, t, np.zeros((2, 2, 3), np.uint8), _imu(prev_t, t))
        prev_t = t
        prior.predict(f)
        if t < 0.5:
            assert prior.measured_gravity_cam is None
        elif prior.measured_gravity_cam is not None:
            errs.append(_angle_deg(prior.measured_gravity_cam, _true_gravity_in_cam(t)))
            # the accelerometer alone (no velocity change): walking acceleration reads as tilt
            f_c = T_CAM_IMU[:3, :3] @ f.imu.accel[-1]
            naive.append(_angle_deg(-f_c, _true_gravity_in_cam(t)))
        prior.update(_cam_pose_in_map(t), t)
    assert len(errs) >= 35
    assert max(errs) < 0.01, errs
    assert np.mean(naive) > 1.0


def test_gravity_from_window_corrects_a_swaying_start():
    """accel_mean assumes a still start; this one moves, so its gravity is ~2 deg off. The window
    re-measurement chained into the first frame is exact to the velocities' accuracy, and those
    carry the first gravity's error (0.08 deg here with a 3-s window)."""
    g_true = se3_inverse(T_W0)[:3, :3] @ G_WORLD
    before, _ = _run_exact(MotionPriorConfig(gravity_refine_frames=0), 61)
    after, _ = _run_exact(MotionPriorConfig(gravity_refine_frames=0, gravity_from_window=True,
                                            gravity_window_s=3.0), 61)
    assert _angle_deg(before.gravity_w, g_true) > 1.0
    assert after.gravity_window_estimate["applied"]
    assert _angle_deg(after.gravity_w, g_true) < min(0.3, 0.2 * _angle_deg(before.gravity_w, g_true))
    assert np.linalg.norm(after.gravity_w) == pytest.approx(9.81)
    off, _ = _run_exact(MotionPriorConfig(), 21)
    assert off.gravity_window_estimate is None
    # the 15-frame alignment runs after the window (0.75 s < 1 s) and must not replace it
    kept, _ = _run_exact(MotionPriorConfig(gravity_from_window=True, gravity_window_s=0.5), 21)
    assert kept.gravity_window_estimate["applied"]
    g_win = kept.gravity_window_estimate
    assert _angle_deg(kept.gravity_w, g_true) < _angle_deg(before.gravity_w, g_true), g_win


@pytest.mark.parametrize("gain", [0.0, 1.0])
def test_tilt_correction_removes_a_tilted_last_pose(gain):
    """The last tracked pose is tilted by 1 deg; with gain 1 the next prediction is levelled
    to the accelerometer's gravity, with gain 0 it keeps the tilt (gyro integration only)."""
    cfg = MotionPriorConfig(gravity_init="known", gravity_cam0=tuple(se3_inverse(T_W0)[:3, :3] @ G_WORLD),
                            gravity_window_s=1.0, tilt_correction_gain=gain, estimate_gyro_bias=False)
    prior, t = _run_exact(cfg, 30, tilt_last_deg=1.0)
    t1 = t + 0.05
    T_pred = prior.predict(Frame(30, t1, np.zeros((2, 2, 3), np.uint8), _imu(t, t1)))
    g_map = se3_inverse(T_W0)[:3, :3] @ G_WORLD
    tilt_pred = _angle_deg(T_pred[:3, :3].T @ g_map, _true_gravity_in_cam(t1))
    if gain == 0.0:
        assert tilt_pred == pytest.approx(1.0, abs=0.1)
        assert prior.tilt_correction_rad == 0.0
    else:
        assert tilt_pred < 0.1
        assert np.degrees(prior.tilt_correction_rad) == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize("bad", [dict(gravity_window_s=0.2), dict(gravity_window_s=float("inf")),
                                 dict(tilt_correction_gain=-0.1), dict(tilt_correction_gain=1.5)])
def test_gravity_settings_are_validated_by_name(bad):
    from agents.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=next(iter(bad))):
        from_dict(MotionPriorConfig, bad)
