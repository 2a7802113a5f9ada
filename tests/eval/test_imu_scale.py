"""imu_scale_check against an analytic walk whose IMU readings are derived in closed form here
(not by cgsim's IMU simulator): known scales, any world frame, noise, bad input."""

import numpy as np
import pytest

from cgsim.eval.imu_scale import imu_scale_check
from cgsim.geometry import so3_exp
from cgsim.types import ImuSamples

G = np.array([0.0, 0.0, -9.81])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _walk(duration=6.0, imu_hz=200.0, fps=10.0, roll_amp=0.08, accel_bias=(0.0, 0.0, 0.0)):
    """An IMU (body) walking forward with sway, head bob, a slow yaw and a roll:
    p(t) = [1.2 t, 0.15 sin(2 pi 0.4 t), 0.03 sin(2 pi 1.8 t)], R(t) = Rz(yaw(t)) Rx(roll(t)).
    Returns (frame times, T_world_cam [N, 4, 4], ImuSamples, T_cam_imu)."""
    wy, wr = 2 * np.pi * 0.2, 2 * np.pi * 0.7
    ws, wb = 2 * np.pi * 0.4, 2 * np.pi * 1.8

    def yaw(t):
        return 0.3 * np.sin(wy * t), 0.3 * wy * np.cos(wy * t)

    def roll(t):
        return roll_amp * np.sin(wr * t), roll_amp * wr * np.cos(wr * t)

    def pos(t):
        return np.array([1.2 * t, 0.15 * np.sin(ws * t), 0.03 * np.sin(wb * t)])

    def acc_w(t):
        return np.array([0.0, -0.15 * ws * ws * np.sin(ws * t), -0.03 * wb * wb * np.sin(wb * t)])

    def rot(t):
        return _rz(yaw(t)[0]) @ _rx(roll(t)[0])

    t_imu = np.arange(0.0, duration + 1e-9, 1.0 / imu_hz)
    gyro = np.empty((len(t_imu), 3))
    accel = np.empty((len(t_imu), 3))
    for i, t in enumerate(t_imu):
        r, dr = roll(t)
        _, dy = yaw(t)
        gyro[i] = _rx(r).T @ np.array([0.0, 0.0, dy]) + np.array([dr, 0.0, 0.0])  # R^T dR/dt = hat(w)
        accel[i] = rot(t).T @ (acc_w(t) - G) + np.asarray(accel_bias)  # specific force, body frame
    T_cam_imu = np.eye(4)
    T_cam_imu[:3, :3] = so3_exp(np.array([1.5, -0.1, 0.05]))
    T_cam_imu[:3, 3] = [0.03, 0.045, -0.005]
    t_f = np.arange(0.0, duration + 1e-9, 1.0 / fps)
    T_wc = np.empty((len(t_f), 4, 4))
    for k, t in enumerate(t_f):
        T_wi = np.eye(4)
        T_wi[:3, :3], T_wi[:3, 3] = rot(t), pos(t)
        T_wc[k] = T_wi @ np.linalg.inv(T_cam_imu)
    return t_f, T_wc, ImuSamples(t_imu, accel, gyro), T_cam_imu


def _as_slam_run(T_wc, lam, seed=0):
    """What a SLAM run would write: positions lam times too long, in the first camera's world
    (gravity no longer along -z)."""
    T = np.array(T_wc)
    T[:, :3, 3] *= lam
    return np.linalg.inv(T[0]) @ T


def test_exact_trajectory_gives_unit_scale():
    t, T, imu, T_ci = _walk()
    r = imu_scale_check(t, T, imu, T_ci)
    assert r.scale == pytest.approx(1.0, abs=1e-3)
    assert r.std < 2e-3 and r.residual_m < 2e-4
    assert r.windows == 6 and r.frames == 60  # [t_a, t_a + 1 s): 10 frames each; the last one alone


@pytest.mark.parametrize("lam", [0.9, 1.04])
def test_recovers_a_known_scale_in_the_first_cameras_world(lam):
    t, T, imu, T_ci = _walk()
    r = imu_scale_check(t, _as_slam_run(T, lam), imu, T_ci)
    # the lever arm stays metric while positions scale: a 5 cm arm at (lam - 1) is < 1 mm
    assert r.scale == pytest.approx(1.0 / lam, rel=3e-3)
    assert r.lam == pytest.approx(lam, rel=3e-3)


def test_world_constant_accelerometer_bias_is_absorbed():
    # no roll: the body z axis stays vertical, so a z bias is constant in the world
    t, T, imu, T_ci = _walk(roll_amp=0.0, accel_bias=(0.0, 0.0, 0.3))
    r = imu_scale_check(t, _as_slam_run(T, 1.1), imu, T_ci)
    assert r.scale == pytest.approx(1 / 1.1, rel=3e-3)


def test_the_reported_std_matches_the_spread_under_white_noise():
    t, T, imu, T_ci = _walk(duration=5.0)
    rng = np.random.default_rng(3)
    scales, stds = [], []
    for _ in range(40):
        Tn = np.array(T)
        Tn[:, :3, 3] += rng.normal(0.0, 0.004, size=(len(T), 3))
        r = imu_scale_check(t, Tn, imu, T_ci)
        scales.append(r.scale)
        stds.append(r.std)
    scales = np.asarray(scales)
    spread, claimed = float(np.std(scales, ddof=1)), float(np.median(stds))
    assert spread > 0.005  # the noise does reach the estimate
    assert 0.6 < claimed / spread < 1.8
    assert abs(float(np.mean(scales)) - 1.0) < 3 * spread / np.sqrt(len(scales)) + 2e-3  # no bias


def test_without_motion_beyond_a_quadratic_the_scale_is_unobservable():
    # a constant-velocity straight line: every window's quadratic takes it all
    t = np.arange(0.0, 4.0 + 1e-9, 0.1)
    t_imu = np.arange(0.0, 4.0 + 1e-9, 0.005)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = 1.5 * t
    imu = ImuSamples(t_imu, np.tile(-G, (len(t_imu), 1)), np.zeros((len(t_imu), 3)))
    r = imu_scale_check(t, T, imu, np.eye(4))
    assert np.isnan(r.scale) and np.isnan(r.std) and np.isnan(r.lam)


def test_camera_stamps_map_back_to_the_imu_clock():
    from cgsim.eval.imu_scale import camera_stamps_to_imu_clock

    t = np.linspace(0.0, 10.0, 11)
    ts = {"offset_s": 0.03, "drift_ppm": 100.0}  # the harsh realism preset's camera clock
    stamps = t * (1 + 100e-6) + 0.03
    np.testing.assert_allclose(camera_stamps_to_imu_clock(stamps, ts), t, atol=1e-12)
    np.testing.assert_array_equal(camera_stamps_to_imu_clock(t, None), t)
    # the check on drifting stamps is off; mapped back, it is exact again
    tw, T, imu, T_ci = _walk()
    off = imu_scale_check(tw * (1 + 100e-6) + 0.03, T, imu, T_ci)
    ok = imu_scale_check(camera_stamps_to_imu_clock(tw * (1 + 100e-6) + 0.03, ts), T, imu, T_ci)
    assert abs(ok.scale - 1.0) < 1e-3 < abs(off.scale - 1.0), (ok.scale, off.scale)


def test_bad_input_names_the_problem():
    t, T, imu, T_ci = _walk(duration=3.0)
    with pytest.raises(ValueError, match="gyroscope"):
        imu_scale_check(t, T, ImuSamples(imu.t, imu.accel, None), T_ci)
    with pytest.raises(ValueError, match="strictly increase"):
        imu_scale_check(t[::-1], T, imu, T_ci)
    with pytest.raises(ValueError, match=r"\[N, 4, 4\]"):
        imu_scale_check(t, T[:-1], imu, T_ci)
    with pytest.raises(ValueError, match="T_cam_imu"):
        imu_scale_check(t, T, imu, np.eye(3))
    with pytest.raises(ValueError, match="window_s"):
        imu_scale_check(t, T, imu, T_ci, window_s=0.0)
    with pytest.raises(ValueError, match="no window"):
        imu_scale_check(t[:3], T[:3], imu, T_ci)
    with pytest.raises(ValueError, match="no window"):
        imu_scale_check(t + 100.0, T, imu, T_ci)  # frames outside the IMU's time span
    Tn = np.array(T)
    Tn[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        imu_scale_check(t, Tn, imu, T_ci)
