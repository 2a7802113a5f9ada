"""Pose priors for each new frame: IMU integration (paper eq. 1) and constant velocity (ablation).

Both implement :class:`MotionPrior`: ``predict(frame) -> T_world_cam`` before tracking and
``update(T_world_cam_tracked, t)`` after it. "World" is the agent's map frame: the first
camera's frame (identity at frame 0), so gravity in it is unknown and must be estimated.

What :class:`ImuPrior` does beyond the paper's supplementary equations (docs/slam.md):

- **Gravity.** The accelerometer measures specific force ``f = R_wi^T (a_w - g_w) + b_a``.
  The paper integrates ``a`` directly; we remove gravity with an estimate of ``g_w`` in the
  map frame: ``accel_mean`` averages the world-rotated specific force over the first
  ``gravity_init_window_s`` (quasi-static start: mean ``f_w = -g_w``), ``tracked`` solves a
  small linear least-squares visual-inertial alignment (velocities + gravity, metric scale
  known) once a few frames are tracked, ``known`` takes it from config.
- **Velocity.** Carried from the tracked poses: the finite difference of the last two tracked
  IMU positions corrected by the integrated IMU acceleration gives the velocity at the
  *end* of the interval, ``v_j = (p_j - p_i - P_ij) / dt + V_ij`` with ``P, V`` the double
  and single integrals of world acceleration, blended with the purely inertial propagation.
  Because the velocity comes from tracking, a gravity error only enters as ``1/2 dg dt^2``.
- **Biases.** Fixed gyro/accel biases from config; the gyro bias is refined by a tiny
  complementary filter from the rotation residual between prediction and tracking.
- **No gyroscope** (TUM's accelerometer-only files): rotation falls back to constant
  angular velocity from the last two tracked poses.

Integration is midpoint (trapezoidal in acceleration, midpoint rate in rotation) over the
samples with ``t_prev < t <= t_frame``, holding the last value over the ends of the interval.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from cgsim.geometry import se3_exp, se3_inverse, se3_log, so3_exp, so3_log
from cgsim.types import Frame, ImuSamples

from .config import MotionPriorConfig

__all__ = ["MotionPrior", "ImuPrior", "ConstantVelocityPrior", "make_motion_prior"]


class MotionPrior(Protocol):
    def predict(self, frame: Frame) -> np.ndarray:
        """Prior T_world_cam [4, 4] of ``frame`` (identity before any update)."""
        ...

    def update(self, T_world_cam: np.ndarray, t: float) -> None:
        """Feed the tracked pose of the frame just processed at time ``t``."""
        ...

    def rescale(self, s: float, T_world_cam: np.ndarray) -> None:
        """The world was scaled by ``s`` about its origin (a scale correction); ``T_world_cam`` is
        the last fed pose after the scaling."""
        ...


def _relative_scaled(T_prev: np.ndarray, T_last: np.ndarray, ratio: float) -> np.ndarray:
    """Body-frame motion from T_prev to T_last, scaled on the manifold by ``ratio``."""
    rel = se3_inverse(T_prev) @ T_last
    return se3_exp(se3_log(rel) * ratio)


class ConstantVelocityPrior:
    """Constant body-frame twist between frames (the paper's no-IMU ablation)."""

    def __init__(self) -> None:
        self._hist: list[tuple[float, np.ndarray]] = []

    def predict(self, frame: Frame) -> np.ndarray:
        if not self._hist:
            return np.eye(4)
        t_last, T_last = self._hist[-1]
        if len(self._hist) < 2:
            return T_last.copy()
        t_prev, T_prev = self._hist[-2]
        ratio = (frame.t - t_last) / max(t_last - t_prev, 1e-9)
        return T_last @ _relative_scaled(T_prev, T_last, ratio)

    def update(self, T_world_cam: np.ndarray, t: float) -> None:
        self._hist = (self._hist + [(float(t), np.asarray(T_world_cam, dtype=np.float64).copy())])[-2:]

    def rescale(self, s: float, T_world_cam: np.ndarray) -> None:
        """The world was scaled by ``s`` (``mapping.scale_anchor``): so are the two stored poses,
        and the predicted step with them (the last of them is ``T_world_cam``)."""
        hist = []
        for t, T in self._hist:
            T = T.copy()
            T[:3, 3] *= s
            hist.append((t, T))
        self._hist = hist


class ImuPrior:
    """IMU-integrated pose prior with gravity, velocity and gyro-bias handling (module docstring).

    T_cam_imu [4, 4] maps IMU coordinates into the camera frame.
    """

    def __init__(self, T_cam_imu: np.ndarray, config: MotionPriorConfig | None = None):
        self.cfg = config or MotionPriorConfig()
        self.T_cam_imu = np.asarray(T_cam_imu, dtype=np.float64)
        self.T_imu_cam = se3_inverse(self.T_cam_imu)
        self.bias_g = np.asarray(self.cfg.bias_gyro, dtype=np.float64).copy()
        self.bias_a = np.asarray(self.cfg.bias_accel, dtype=np.float64).copy()
        self.gravity_w: np.ndarray | None = None
        if self.cfg.gravity_init == "known":
            if self.cfg.gravity_cam0 is None:
                raise ValueError("motion_prior.gravity_cam0 must be set when gravity_init == 'known'")
            self.gravity_w = np.asarray(self.cfg.gravity_cam0, dtype=np.float64)
        self._grav_sum = np.zeros(3)
        self._grav_n = 0
        self._grav_t0: float | None = None
        self._grav_done = self.gravity_w is not None
        self._align: list[tuple] = []  # (dt, R_world_imu_i, p_i, p_j, dP, dV) per tracked interval
        self._aligned_final = False
        self._scale_rows: list[tuple] = []  # the same tuples, for the scale initialisation
        self._scale_done = not self.cfg.scale_init
        if self.cfg.scale_init:
            sp, sv = self.cfg.scale_position_sigma_m, self.cfg.scale_velocity_sigma_mps
            if not (np.isfinite(sp) and np.isfinite(sv) and sp > 0 and sv > 0):
                raise ValueError("motion_prior.scale_position_sigma_m and scale_velocity_sigma_mps must be "
                                 f"positive, got {sp!r} and {sv!r}")
            if self.cfg.scale_window_frames < 5:
                raise ValueError("motion_prior.scale_window_frames must be >= 5 (5 intervals at least "
                                 f"constrain the scale), got {self.cfg.scale_window_frames!r}")
        self.scale_estimate: dict | None = None
        """The scale initialisation's result (scale, std, applied, intervals), once it ran."""
        self._scale_pending: float | None = None
        # state at the last tracked frame
        self.t: float | None = None
        self.T_world_imu: np.ndarray | None = None
        self.v_world: np.ndarray | None = None
        self._hist: list[tuple[float, np.ndarray]] = []  # tracked T_world_imu
        self._last_sample: tuple[np.ndarray, np.ndarray | None] | None = None
        self._pending: dict | None = None
        # gravity measurement (``measured_gravity_cam``): per tracked interval (dt, dR gyro rotation,
        # dV specific-force integral in the interval's start frame, velocity at its start)
        self._grav_win: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self._g_meas_imu: np.ndarray | None = None  # unit gravity in the IMU frame, last tracked frame
        self._g0_win: list[tuple] | None = [] if self.cfg.gravity_from_window else None
        self.gravity_window_estimate: dict | None = None
        """``gravity_from_window``'s result: the change of the map gravity [deg] and the window [s]."""
        self.measured_gravity_cam: np.ndarray | None = None
        """Unit gravity direction in the camera frame of the frame just predicted, measured by the
        accelerometer over ``gravity_window_s`` (None until 0.5 s of tracked IMU data exist)."""
        self.tilt_correction_rad: float = 0.0
        """Angle of the tilt correction applied to the last prediction (``tilt_correction_gain``)."""

    # ------------------------------------------------------------ state

    def reset(self, T_world_cam: np.ndarray, t: float, v_world: np.ndarray | None = None) -> None:
        """Set the state at time ``t`` (optionally the IMU velocity in the world frame [m/s])."""
        self.t = float(t)
        self.T_world_imu = np.asarray(T_world_cam, dtype=np.float64) @ self.T_cam_imu
        self.v_world = None if v_world is None else np.asarray(v_world, dtype=np.float64).copy()
        self._hist = [(self.t, self.T_world_imu.copy())]

    # ------------------------------------------------------------ integration

    def _knots(self, imu: ImuSamples, t0: float, t1: float):
        """Knot times and values covering [t0, t1] from samples with t0 < t <= t1 (held at ends)."""
        has_gyro = imu.gyro is not None
        ts = np.asarray(imu.t, dtype=np.float64)
        sel = (ts > t0) & (ts <= t1 + 1e-12)
        ts = ts[sel]
        acc = np.asarray(imu.accel, dtype=np.float64)[sel]
        gyr = np.asarray(imu.gyro, dtype=np.float64)[sel] if has_gyro else None
        if self._last_sample is not None:
            a0, g0 = self._last_sample
        elif len(ts):
            a0, g0 = acc[0], (gyr[0] if has_gyro else None)
        else:
            return None
        T = [t0]
        A = [a0]
        G = [g0 if (has_gyro and g0 is not None) else (gyr[0] if has_gyro and len(ts) else np.zeros(3))]
        for k in range(len(ts)):
            if ts[k] - T[-1] > 1e-12:
                T.append(ts[k])
                A.append(acc[k])
                G.append(gyr[k] if has_gyro else np.zeros(3))
            else:
                A[-1] = acc[k]
                G[-1] = gyr[k] if has_gyro else np.zeros(3)
        if t1 - T[-1] > 1e-12:
            T.append(t1)
            A.append(A[-1])
            G.append(G[-1])
        return np.asarray(T), np.asarray(A), np.asarray(G), has_gyro

    def _integrate(self, knots, R0: np.ndarray, rot_fallback: np.ndarray | None):
        """Midpoint integration from R0 (world from imu). Returns R1, P, V, R_list, dP, dV.

        P, V: double/single integrals of world acceleration (gravity included when known);
        dP, dV: the same of the bias-corrected specific force in the imu frame at t0 (for alignment).
        """
        T, A, G, has_gyro = knots
        g = self.gravity_w if self.gravity_w is not None else np.zeros(3)
        R = R0.copy()
        Rrel = np.eye(3)
        P = np.zeros(3)
        V = np.zeros(3)
        dP = np.zeros(3)
        dV = np.zeros(3)
        Rs = [R.copy()]
        total = T[-1] - T[0]
        for k in range(len(T) - 1):
            dt = T[k + 1] - T[k]
            if has_gyro:
                w = 0.5 * (G[k] + G[k + 1]) - self.bias_g
                dR = so3_exp(w * dt)
            else:
                dR = so3_exp(rot_fallback * (dt / max(total, 1e-12))) if rot_fallback is not None else np.eye(3)
            R1 = R @ dR
            Rrel1 = Rrel @ dR
            fa = A[k] - self.bias_a
            fb = A[k + 1] - self.bias_a
            a_m = 0.5 * (R @ fa + R1 @ fb) + g
            a_rel = 0.5 * (Rrel @ fa + Rrel1 @ fb)
            P += V * dt + 0.5 * a_m * dt * dt
            V += a_m * dt
            dP += dV * dt + 0.5 * a_rel * dt * dt
            dV += a_rel * dt
            R, Rrel = R1, Rrel1
            Rs.append(R.copy())
        return R, P, V, Rs, dP, dV

    # ------------------------------------------------------------ gravity

    def _accumulate_gravity(self, knots, Rs: list[np.ndarray]) -> None:
        if self._grav_done or self.cfg.gravity_init != "accel_mean" or self._window_gravity_applied:
            return
        T, A, _, _ = knots
        if self._grav_t0 is None:
            self._grav_t0 = float(T[0])
        for k in range(1, len(T)):
            if T[k] - self._grav_t0 > self.cfg.gravity_init_window_s:
                self._grav_done = True
                break
            self._grav_sum += Rs[k] @ (A[k] - self.bias_a)
            self._grav_n += 1
        if self._grav_n:
            f_w = self._grav_sum / self._grav_n
            n = np.linalg.norm(f_w)
            if n > 1e-6:
                self.gravity_w = -f_w / n * self.cfg.gravity_magnitude

    @staticmethod
    def _vi_system(rows: list[tuple], with_scale: bool) -> tuple[np.ndarray, np.ndarray]:
        """Linear visual-inertial alignment of tracked intervals ``(dt, R_i, p_i, p_j, dP, dV)``:
        unknowns v_0..v_m (IMU origin, world), g (3) and, ``with_scale``, the map's metric scale s:
            v_i dt + 1/2 g dt^2 = s (p_j - p_i) - R_i dP    (s = 1 known without ``with_scale``)
            v_j - v_i - g dt = R_i dV
        Returns (A [6m, 3(m+1)+3(+1)], b), a position and a velocity block per interval."""
        m = len(rows)
        nv = m + 1
        n_x = 3 * nv + 3 + int(with_scale)
        A = np.zeros((6 * m, n_x))
        b = np.zeros(6 * m)
        gc = slice(3 * nv, 3 * nv + 3)
        for i, (dt, Ri, pi, pj, dP, dV) in enumerate(rows):
            r = 6 * i
            A[r:r + 3, 3 * i:3 * i + 3] = np.eye(3) * dt
            A[r:r + 3, gc] = np.eye(3) * 0.5 * dt * dt
            if with_scale:
                A[r:r + 3, -1] = -(pj - pi)
                b[r:r + 3] = -(Ri @ dP)
            else:
                b[r:r + 3] = pj - pi - Ri @ dP
            A[r + 3:r + 6, 3 * i:3 * i + 3] = -np.eye(3)
            A[r + 3:r + 6, 3 * (i + 1):3 * (i + 1) + 3] = np.eye(3)
            A[r + 3:r + 6, gc] = -np.eye(3) * dt
            b[r + 3:r + 6] = Ri @ dV
        return A, b

    def _align_gravity(self) -> None:
        """Least-squares velocities + gravity from tracked poses and per-interval IMU integrals."""
        m = len(self._align)
        if m < 3:
            return
        x, *_ = np.linalg.lstsq(*self._vi_system(self._align, with_scale=False), rcond=None)
        g = x[-3:]
        if self._window_gravity_applied:
            g = self.gravity_w  # ``gravity_from_window`` measured it already (and better)
        if np.linalg.norm(g) > 1e-3:
            self.gravity_w = g / np.linalg.norm(g) * self.cfg.gravity_magnitude
            self.v_world = x[3 * m:3 * m + 3]
            self._grav_done = True

    def _estimate_scale(self) -> None:
        """Weighted linear LS (:meth:`_vi_system` with the scale) over ``_scale_rows``.
        Positions are in map units, velocities and gravity metric. Posterior std of s from
        (A^T W A)^-1, inflated by the reduced chi^2 when the residuals exceed the assumed sigmas."""
        rows = self._scale_rows
        m = len(rows)
        self._scale_done = True
        self._scale_rows = []
        if m < 5:
            return
        nv = m + 1
        A, b = self._vi_system(rows, with_scale=True)
        w = np.tile(np.r_[np.full(3, 1.0 / self.cfg.scale_position_sigma_m),
                          np.full(3, 1.0 / self.cfg.scale_velocity_sigma_mps)], m)
        A, b = A * w[:, None], b * w
        n_x = A.shape[1]
        if self.cfg.scale_fixed_gravity and self.gravity_w is not None:
            # gravity known (accel mean + the refinement): move its columns to the right-hand side
            gcols = slice(3 * nv, 3 * nv + 3)
            b = b - A[:, gcols] @ self.gravity_w
            A = np.delete(A, np.s_[3 * nv:3 * nv + 3], axis=1)
            n_x -= 3
        H = A.T @ A
        try:
            cov = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return
        x = cov @ (A.T @ b)
        r = A @ x - b
        dof = max(len(b) - n_x, 1)
        chi2 = float(r @ r) / dof
        s_hat = float(x[-1])
        std = float(np.sqrt(max(cov[-1, -1], 0.0) * max(chi2, 1.0)))
        ok = (np.isfinite(s_hat) and s_hat > 0 and std <= self.cfg.scale_max_std
              and abs(s_hat - 1.0) > 2.0 * std and abs(s_hat - 1.0) <= self.cfg.scale_max_correction)
        self.scale_estimate = {"scale": s_hat, "std": std, "chi2": chi2, "intervals": m, "applied": bool(ok)}
        if ok:
            self._scale_pending = s_hat
            self.v_world = x[3 * m:3 * m + 3].copy()  # metric already

    @property
    def _window_gravity_applied(self) -> bool:
        """``gravity_from_window`` has replaced the map's gravity."""
        return bool(self.gravity_window_estimate and self.gravity_window_estimate.get("applied"))

    def _plausible_gravity(self, n: float) -> bool:
        """A measured |g| within 10 % of ``gravity_magnitude`` (else a velocity jump or a
        tracking failure spoilt the window)."""
        return bool(np.isfinite(n)) and abs(n - self.cfg.gravity_magnitude) <= 0.1 * self.cfg.gravity_magnitude

    def _measure_gravity(self) -> np.ndarray | None:
        """Unit gravity in the IMU frame at the last tracked frame from the window's intervals.

        Chaining the gyro's interval rotations into the last frame's IMU frame, the specific-force
        integral S = sum_i C_i dV_i equals R_iw (v_end - v_start - g_w T) exactly (no assumption
        that the walk is unaccelerated), so g_i = (R_iw dv_w - S) / T. Only the velocity change
        comes from tracking: a 3 cm/s error over 2 s tilts the measurement by 0.09 deg. Rejected
        when |g_i| is more than 10 % off ``gravity_magnitude`` (a velocity jump, a tracking failure)."""
        win = self._grav_win
        T_win = sum(w[0] for w in win)
        if not win or T_win < 0.5 - 1e-9 or self.v_world is None or self.T_world_imu is None:
            return None
        C = np.eye(3)
        S = np.zeros(3)
        for dt, dR, dV, _ in reversed(win):
            C = C @ dR.T
            S += C @ dV
        dv_w = self.v_world - win[0][3]
        g_i = (self.T_world_imu[:3, :3].T @ dv_w - S) / T_win
        n = float(np.linalg.norm(g_i))
        return g_i / n if self._plausible_gravity(n) else None

    def _measure_map_gravity(self, pend: dict, dt: float, v_start: np.ndarray | None) -> None:
        """``gravity_from_window``: collect intervals from the first frame; once they span
        ``gravity_window_s``, g_i0 = (R_i0w dv_w - S_0) / T with S_0 the specific-force integral
        chained by the gyro into the first interval's start frame (the map's first IMU pose)."""
        win = self._g0_win
        if not pend["has_gyro"] or self.gravity_w is None:
            self._g0_win = None  # no gyro to chain with, or nothing to re-measure
            return
        if v_start is None:
            v_start = self.v_world - pend["V"]  # velocity at the first frame from the first interval
        win.append((dt, pend["R0"].T @ pend["R1"], pend["dV"].copy(), v_start.copy(), pend["R0"].copy()))
        T_win = sum(w[0] for w in win)
        if T_win < self.cfg.gravity_window_s - 1e-9:
            return
        self._g0_win = None
        C = np.eye(3)
        S = np.zeros(3)
        for dt_i, dR, dV, _, _ in win:
            S += C @ dV
            C = C @ dR
        R_w_i0 = win[0][4]
        g_i0 = (R_w_i0.T @ (self.v_world - win[0][3]) - S) / T_win
        n = float(np.linalg.norm(g_i0))
        if not self._plausible_gravity(n):
            self.gravity_window_estimate = {"applied": False, "magnitude": n, "window_s": T_win}
            return
        g_new = R_w_i0 @ g_i0 / n * self.cfg.gravity_magnitude
        change = float(np.degrees(np.arccos(np.clip(g_new @ self.gravity_w / (
            np.linalg.norm(g_new) * np.linalg.norm(self.gravity_w)), -1.0, 1.0))))
        self.gravity_w = g_new
        self.gravity_window_estimate = {"applied": True, "change_deg": change, "magnitude": n, "window_s": T_win}

    def take_scale_correction(self) -> float | None:
        """The map scale factor to apply now (once), or None. The caller rescales its map and
        trajectory by it and calls :meth:`rescale`."""
        s, self._scale_pending = self._scale_pending, None
        return s

    def rescale(self, s: float, T_world_cam: np.ndarray) -> None:
        """The world was scaled by ``s`` about its origin; ``T_world_cam`` is the last tracked
        camera pose after the scaling. Velocity was set metric by the estimate."""
        self._grav_win, self._g_meas_imu = [], None  # its velocities are in the old scale
        self._g0_win = None  # the same for the map-gravity window (not restarted: it must begin at frame 0)
        if self.T_world_imu is None:
            return
        self.T_world_imu = np.asarray(T_world_cam, dtype=np.float64) @ self.T_cam_imu
        hist = []
        for t, T in self._hist:
            Tc = T @ self.T_imu_cam
            Tc[:3, 3] *= s
            hist.append((t, Tc @ self.T_cam_imu))
        self._hist = hist

    # ------------------------------------------------------------ interface

    def predict(self, frame: Frame) -> np.ndarray:
        """Prior T_world_cam of ``frame`` from the IMU samples since the last tracked frame."""
        if self.T_world_imu is None:
            # first frame: remember its samples for the gravity estimate, then identity
            knots = self._knots(frame.imu, -np.inf, frame.t) if len(frame.imu) else None
            if knots is not None and self.cfg.gravity_init == "accel_mean":
                T, A, G, h = knots
                keep = T >= frame.t - self.cfg.gravity_init_window_s
                R0 = (np.eye(4) @ self.T_cam_imu)[:3, :3]
                self._grav_t0 = float(frame.t)
                for k in np.nonzero(keep & np.isfinite(T))[0]:
                    self._grav_sum += R0 @ (A[k] - self.bias_a)
                    self._grav_n += 1
                if self._grav_n:
                    f_w = self._grav_sum / self._grav_n
                    self.gravity_w = -f_w / np.linalg.norm(f_w) * self.cfg.gravity_magnitude
            if len(frame.imu):
                self._last_sample = (np.asarray(frame.imu.accel[-1], float),
                                     None if frame.imu.gyro is None else np.asarray(frame.imu.gyro[-1], float))
            self._pending = None
            return np.eye(4)
        knots = self._knots(frame.imu, self.t, frame.t)
        rot_fb = None
        if len(self._hist) >= 2 and (frame.imu.gyro is None):
            (t0, T0), (t1, T1) = self._hist[-2], self._hist[-1]
            rot_fb = so3_log(T0[:3, :3].T @ T1[:3, :3]) * ((frame.t - t1) / max(t1 - t0, 1e-9))
        if knots is None:
            # no IMU at all: constant velocity on the tracked history
            self._pending = None
            if len(self._hist) >= 2:
                (t0, T0), (t1, T1) = self._hist[-2], self._hist[-1]
                T_pred = T1 @ _relative_scaled(T0, T1, (frame.t - t1) / max(t1 - t0, 1e-9))
            else:
                T_pred = self.T_world_imu
            return T_pred @ self.T_imu_cam
        R0 = self.T_world_imu[:3, :3]
        R1, P, V, Rs, dP, dV = self._integrate(knots, R0, rot_fb)
        self._accumulate_gravity(knots, Rs)
        dt = knots[0][-1] - knots[0][0]
        if self.gravity_w is None:
            # without gravity the accelerometer is useless for translation: constant velocity
            P, V = np.zeros(3), np.zeros(3)
        v0 = self.v_world if self.v_world is not None else np.zeros(3)
        p1 = self.T_world_imu[:3, 3] + v0 * dt + P
        R1_pred = R1
        self.measured_gravity_cam = None
        self.tilt_correction_rad = 0.0
        if self._g_meas_imu is not None and knots[3]:
            g_i = (R0.T @ R1).T @ self._g_meas_imu  # carried into this frame by the gyro
            self.measured_gravity_cam = self.T_cam_imu[:3, :3] @ g_i
            if self.cfg.tilt_correction_gain > 0 and self.gravity_w is not None:
                # rotate the prediction so that its gravity direction moves towards the measured one
                m_w = R1 @ g_i
                g_w = self.gravity_w / np.linalg.norm(self.gravity_w)
                axis = np.cross(m_w, g_w)
                ang = float(np.arctan2(np.linalg.norm(axis), float(m_w @ g_w)))
                if ang > 1e-12:
                    R1_pred = so3_exp(axis / np.linalg.norm(axis) * ang * self.cfg.tilt_correction_gain) @ R1
                    self.tilt_correction_rad = ang * self.cfg.tilt_correction_gain
        T_pred = np.eye(4)
        T_pred[:3, :3] = R1_pred
        T_pred[:3, 3] = p1
        self._pending = dict(t=frame.t, dt=dt, P=P, V=V, R1=R1, dP=dP, dV=dV, R0=R0.copy(),
                             p0=self.T_world_imu[:3, 3].copy(), has_gyro=knots[3])
        T_, A_, G_, _ = knots
        self._last_sample = (A_[-1].copy(), G_[-1].copy() if knots[3] else None)
        return T_pred @ self.T_imu_cam

    def update(self, T_world_cam: np.ndarray, t: float) -> None:
        """Feed the tracked pose: carries velocity, refines the gyro bias, aligns gravity."""
        T_wi = np.asarray(T_world_cam, dtype=np.float64) @ self.T_cam_imu
        pend = self._pending
        if self.T_world_imu is None or pend is None or abs(pend["t"] - t) > 1e-9:
            if self.T_world_imu is not None and len(self._hist) and t > self.t:
                # no integrals (no IMU): plain finite difference
                self.v_world = (T_wi[:3, 3] - self.T_world_imu[:3, 3]) / max(t - self.t, 1e-9)
            self.t = float(t)
            self.T_world_imu = T_wi
            self._hist = (self._hist + [(self.t, T_wi.copy())])[-2:]
            return
        dt = max(pend["dt"], 1e-9)
        p0, p1 = pend["p0"], T_wi[:3, 3]
        v_fd = (p1 - p0 - pend["P"]) / dt + pend["V"]
        v_in = (self.v_world if self.v_world is not None else v_fd) + pend["V"]
        a_cfg = self.cfg.velocity_smoothing_aligned if self._aligned_final else self.cfg.velocity_smoothing
        a = a_cfg if self.v_world is not None else 1.0
        refine = self.cfg.gravity_refine_frames
        collecting = self.cfg.gravity_init != "known" and not self._aligned_final and (
            refine > 0 or self.cfg.gravity_init == "tracked")
        if collecting:
            self._align.append((dt, pend["R0"], p0, p1, pend["dP"], pend["dV"]))
        if not self._scale_done:
            # from the first interval: the start is where a walk accelerates (the scale's signal)
            self._scale_rows.append((dt, pend["R0"], p0, p1, pend["dP"], pend["dV"]))
        if self.gravity_w is None:
            a = 1.0  # without gravity the inertial propagation is meaningless
        v_start = self.v_world
        self.v_world = a * v_fd + (1.0 - a) * v_in
        if self.cfg.estimate_gyro_bias and pend["has_gyro"]:
            delta = so3_log(pend["R1"].T @ T_wi[:3, :3])  # imu frame, pred -> tracked
            self.bias_g = self.bias_g - self.cfg.bias_gain * delta / dt
        self.t = float(t)
        self.T_world_imu = T_wi
        self._hist = (self._hist + [(self.t, T_wi.copy())])[-2:]
        if self._g0_win is not None:
            self._measure_map_gravity(pend, dt, v_start)
        if pend["has_gyro"] and v_start is not None and self.gravity_w is not None:
            self._grav_win.append((dt, pend["R0"].T @ pend["R1"], pend["dV"].copy(), v_start.copy()))
            while len(self._grav_win) > 1 and sum(w[0] for w in self._grav_win[1:]) >= self.cfg.gravity_window_s - 1e-9:
                self._grav_win.pop(0)
            self._g_meas_imu = self._measure_gravity()
        else:
            self._grav_win, self._g_meas_imu = [], None
        if collecting:
            n = len(self._align)
            if self.cfg.gravity_init == "tracked" and self.gravity_w is None and n >= 5:
                self._align_gravity()
            if refine > 0 and n >= refine:
                self._align_gravity()
                self._aligned_final = True
                self._align = []
            elif refine <= 0 and self.gravity_w is not None:
                self._aligned_final = True
                self._align = []
        if not self._scale_done and len(self._scale_rows) >= self.cfg.scale_window_frames:
            self._estimate_scale()
        self._pending = None


def make_motion_prior(kind: str, T_cam_imu: np.ndarray, config: MotionPriorConfig | None = None) -> MotionPrior:
    """``imu`` -> ImuPrior, ``constant_velocity`` -> ConstantVelocityPrior."""
    if kind == "imu":
        return ImuPrior(T_cam_imu, config)
    if kind in ("constant_velocity", "constant-velocity", "cv"):
        return ConstantVelocityPrior()
    raise ValueError(f"unknown motion prior {kind!r} (expected 'imu' or 'constant_velocity')")
