"""Scale observability bounds (cgsim.eval.scale_observability) against closed forms."""

import numpy as np
import pytest

from cgsim.eval.scale_observability import (ate_per_scale_error, depth_scale_std, gravity_aligned_axes,
                                            imu_scale_crlb, scale_error_ate)


def test_depth_scale_std_matches_closed_form_and_monte_carlo():
    assert depth_scale_std(25, 0.05, 0.0) == pytest.approx(0.01)           # sigma / sqrt(n)
    assert depth_scale_std(1, 0.05, 0.7) == pytest.approx(0.05)
    rng = np.random.default_rng(0)
    n, rho, sigma, trials = 40, 0.5, 0.05, 20000
    x = np.empty((trials, n))
    x[:, 0] = sigma * rng.standard_normal(trials)                          # stationary start
    for k in range(1, n):
        x[:, k] = rho * x[:, k - 1] + np.sqrt(1 - rho * rho) * sigma * rng.standard_normal(trials)
    mc = x.mean(axis=1).std()
    assert depth_scale_std(n, sigma, rho) == pytest.approx(mc, rel=0.03)
    # large n: the AR(1) long-run variance sigma^2 (1 + rho) / (1 - rho) / n
    assert depth_scale_std(4000, sigma, rho) == pytest.approx(sigma * np.sqrt(3.0 / 4000), rel=0.01)
    for bad in ((0, 0.05, 0.5), (10, -1.0, 0.5), (10, 0.05, 1.0)):
        with pytest.raises(ValueError):
            depth_scale_std(*bad)


def _line(t, speed=1.5, heading=0.3):
    d = np.array([np.cos(heading), np.sin(heading), 0.0])
    return np.outer(speed * t, d) + np.array([2.0, -1.0, 1.5])


def test_noise_free_imu_leaves_the_quadratic_projection_of_vision():
    """With a perfect accelerometer and gyro the IMU pins every nuisance but the start position,
    start velocity and a constant false acceleration (bias + tilt), i.e. a quadratic per axis:
    the bound is sigma_v / |x projected off [1, t, t^2]|."""
    t = np.arange(60) * 0.1
    # vertical bob on a straight walk with a speed change: signal on every axis
    p = _line(t)
    p[:, 2] += 0.02 * np.sin(2 * np.pi * 1.8 * t)
    p[:, 0] += 0.3 * np.sin(2 * np.pi * 0.25 * t)
    sv = 0.003
    b = imu_scale_crlb(t, p, accel_noise_density=0.0, gyro_noise_density=0.0, vision_sigma_m=sv)  # -> 1e-5
    axes = gravity_aligned_axes(p)
    rel = (p - p[0]) @ axes.T
    Q, _ = np.linalg.qr(t[:, None] ** np.arange(3)[None, :])
    expect = []
    for a in range(3):
        r = rel[:, a] - Q @ (Q.T @ rel[:, a])
        expect.append(sv / np.linalg.norm(r))
    assert b.along == pytest.approx(expect[0], rel=2e-3)
    assert b.vertical == pytest.approx(expect[2], rel=1e-3)
    assert b.joint == pytest.approx(1.0 / np.sqrt(sum(1.0 / e ** 2 for e in expect)), rel=1e-3)


def test_constant_velocity_line_is_unobservable_along_track_and_a_ramp_is_not():
    t = np.arange(80) * 0.1
    noise = dict(accel_noise_density=2.5e-3, gyro_noise_density=1.7e-3, accel_random_walk=4e-4)
    cruise = imu_scale_crlb(t, _line(t), **noise)
    assert cruise.along > 1.0                  # >100 %: nothing to see at constant velocity
    # start from rest, accelerate at 1 m/s^2 for 1.5 s, then cruise (hall fast-straight's shape)
    s = np.clip(t - 1.0, 0.0, 1.5)
    x = 0.5 * s ** 2 + 1.5 * np.clip(t - 2.5, 0.0, None)
    ramp = imu_scale_crlb(t, np.outer(x, [1.0, 0.0, 0.0]) + [0, 0, 1.5], **noise)
    assert ramp.along < 0.05
    # a better gyro (less tilt drift) can only help; a visual tilt measurement too
    better = imu_scale_crlb(t, np.outer(x, [1.0, 0.0, 0.0]) + [0, 0, 1.5],
                            **{**noise, "gyro_noise_density": 1.7e-4})
    tilt = imu_scale_crlb(t, np.outer(x, [1.0, 0.0, 0.0]) + [0, 0, 1.5], vision_tilt_sigma_rad=1e-3, **noise)
    assert better.along < ramp.along and tilt.along < ramp.along
    # the depth prior adds as independent information
    fused = imu_scale_crlb(t, np.outer(x, [1.0, 0.0, 0.0]) + [0, 0, 1.5], depth_prior_std=0.0125, **noise)
    assert fused.along == pytest.approx(1.0 / np.sqrt(1.0 / ramp.along ** 2 + 1.0 / 0.0125 ** 2), rel=1e-6)


def test_scale_error_ate_is_scale_times_rms_spread():
    """SE(3) alignment of a scaled copy: the best rotation is the identity (the cross-covariance
    is symmetric positive definite), so the error is the scale error times the RMS spread."""
    t = np.arange(101) * 0.1
    p = _line(t)
    p[:, 2] += 0.02 * np.sin(2 * np.pi * 1.8 * t)        # not collinear: the rotation is fitted
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3] = p
    spread = np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))
    assert scale_error_ate(T, 1.02) == pytest.approx(0.02 * spread, rel=1e-6)
    assert ate_per_scale_error(T) == pytest.approx(spread, rel=1e-6)
    assert scale_error_ate(T, 1.0) == pytest.approx(0.0, abs=1e-12)


def test_bad_input_is_named():
    t = np.arange(10) * 0.1
    p = _line(t)
    with pytest.raises(ValueError, match="positions"):
        imu_scale_crlb(t, p[:5], accel_noise_density=1e-3, gyro_noise_density=1e-3)
    with pytest.raises(ValueError, match="increase"):
        imu_scale_crlb(t[::-1], p, accel_noise_density=1e-3, gyro_noise_density=1e-3)
    with pytest.raises(ValueError, match="gyro_noise_density"):
        imu_scale_crlb(t, p, accel_noise_density=1e-3, gyro_noise_density=float("nan"))
    with pytest.raises(ValueError, match="vision_sigma_m"):
        imu_scale_crlb(t, p, accel_noise_density=1e-3, gyro_noise_density=1e-3, vision_sigma_m=0.0)
    T = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(ValueError, match="scale"):
        scale_error_ate(T, -1.0)


def _reference_information(t, x, *, horizontal, sigma_v, q_a, q_b, q_g, g=9.81, sigma_tilt=None):
    """The same bound by another route: generalised least squares on the vision measurements
    with the *continuous-time* error process the IMU leaves (state p, v, b, theta; v' = b + g
    theta + w_a, b' = w_b, theta' = w_g), its covariance propagated exactly (Van Loan), and the
    free start state projected out. The code under test instead keeps piecewise-constant bias
    and tilt per frame interval in information form; they agree to 0.5 % at 10 Hz, 1.5 % at 2 Hz."""
    from scipy.linalg import expm

    F = np.zeros((4, 4))
    F[0, 1], F[1, 2], F[1, 3] = 1.0, 1.0, g if horizontal else 0.0
    Qc = np.diag([0.0, q_a ** 2, q_b ** 2, q_g ** 2 if horizontal else 0.0])
    n = len(t)
    Phis, Qds = [], []
    for h in np.diff(t):
        M = expm(np.block([[-F, Qc], [np.zeros((4, 4)), F.T]]) * h)
        Phi = M[4:, 4:].T
        Phis.append(Phi)
        Qds.append(Phi @ M[:4, 4:])
    P = [np.zeros((4, 4))]
    for Phi, Qd in zip(Phis, Qds):
        P.append(Phi @ P[-1] @ Phi.T + Qd)
    # covariance of the measured components: position at every frame (+ tilt with a visual tilt)
    comps = [0] + ([3] if sigma_tilt is not None else [])
    C = np.zeros((n * len(comps), n * len(comps)))
    for k in range(n):
        T = np.eye(4)
        for l in range(k, n):
            cross = T @ P[k]                        # Cov(s_l, s_k)
            for a, ca in enumerate(comps):
                for b, cb in enumerate(comps):
                    C[a * n + l, b * n + k] = C[b * n + k, a * n + l] = cross[ca, cb]
            if l < n - 1:
                T = Phis[l] @ T
    R = np.diag([sigma_v ** 2] * n + ([sigma_tilt ** 2] * n if sigma_tilt is not None else []))
    W = np.linalg.inv(C + R)
    xm = np.concatenate([x, np.zeros(n)]) if sigma_tilt is not None else x
    # free start: p0, v0, b0 (theta0's effect on position is b0's times g; it is free too)
    tt = t - t[0]
    cols = [np.ones(n), tt, 0.5 * tt ** 2]
    B = np.stack([np.concatenate([c, np.zeros(n)]) if sigma_tilt is not None else c for c in cols], axis=1)
    if sigma_tilt is not None:                      # theta0 shifts every tilt measurement and bends position
        B = np.column_stack([B, np.concatenate([0.5 * g * tt ** 2, np.ones(n)])])
    WB = W @ B
    return float(xm @ W @ xm - (xm @ WB) @ np.linalg.solve(B.T @ WB, WB.T @ xm))


@pytest.mark.parametrize("noise", [
    dict(q_a=0.05, q_b=1e-5, q_g=1e-5),      # accelerometer white noise dominates
    dict(q_a=1e-4, q_b=0.02, q_g=1e-5),      # its bias random walk dominates
    dict(q_a=2.5e-3, q_b=4e-4, q_g=1.7e-3),  # the phone defaults: the gyro's tilt drift dominates
])
@pytest.mark.parametrize("tilt", [None, 2e-3])
@pytest.mark.parametrize("dt", [0.1, 0.5])
def test_bound_matches_a_continuous_time_reference(noise, tilt, dt):
    """Each noise term's model (covariance, coupling, random-walk step) against an independent
    continuous-time computation, in the regime where that term decides the bound; at 2 Hz too,
    where the position increment's couplings (h^2 / 2) weigh as much as the velocity's."""
    from cgsim.eval.scale_observability import _axis_information

    t = np.arange(int(round(4.0 / dt))) * dt
    s = np.clip(t - 0.8, 0.0, 1.5)
    along = 0.5 * s ** 2 + 1.5 * np.clip(t - 2.3, 0.0, None) + 0.02 * np.sin(2 * np.pi * 0.9 * t)
    up = 0.015 * np.sin(2 * np.pi * 1.8 * t)
    for x, horizontal in ((along, True), (up, False)):
        got = _axis_information(t, x, horizontal=horizontal, vision_sigma_m=0.003,
                                accel_noise_density=noise["q_a"], accel_random_walk=noise["q_b"],
                                gyro_noise_density=noise["q_g"], vision_tilt_sigma_rad=tilt, gravity=9.81)
        ref = _reference_information(t, x, horizontal=horizontal, sigma_v=0.003, sigma_tilt=tilt if horizontal else None,
                                     **noise)
        assert got == pytest.approx(ref, rel=0.02), (horizontal, got, ref)
