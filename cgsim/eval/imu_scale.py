"""The metric scale of a trajectory as the IMU sees it: a check that needs no ground truth.

A monocular-inertial run's scale comes from its depth model. The accelerometer measures metric
motion, so it can say how far off that scale is, and how sure it can be. This module answers both
for any trajectory with the IMU stream it was recorded with.

Why not the visual-inertial initialisation of VINS-Mono or ORB-SLAM3 (``ImuPrior._vi_system``)?
That least-squares system has the tracked positions in its regressor. Their frame-to-frame
noise then dilutes the scale towards zero: 13-16 % low on hall fast-straight with the run's own
poses, against 0.3 % with exact ones (docs/slam.md, "Session 9"). Here the roles are swapped.
The IMU's double integral, which is accurate to ~0.1 mm over one second, is the regressor, and
the tracked positions are the response. Least squares tolerates noise in the response without
bias.

Model. Frames are cut into windows of ``window_s`` (default 1 s, not overlapping, so each
position is used once). For window w starting at frame a, for every frame k in it and every
axis::

    p_vis(t_k) = lam * Om_w D(t_a -> t_k) + c_w0 + c_w1 * tau + c_w2 * tau^2,   tau = t_k - t_a

``D`` is the double integral of the specific force from t_a with zero start velocity and no
gravity, in a frame fixed to the gyro's integration (the stream is integrated once; a window
takes differences). ``Om_w`` is that frame's world rotation: the chordal mean over the window
of the tracked rotations times the gyro's, so the tracker's rotation noise averages out. The
quadratic in each window takes the window's unknown start position and velocity, and gravity,
which is constant in the world and enters scaled by lam. It also takes a constant tilt error
of ``Om_w`` and an accelerometer bias that is constant in the world. So neither gravity's
direction nor its magnitude need be known: the world can be the first camera's, as a SLAM
run's is. One lam is shared by every window; p_vis is the IMU's position
(``T_world_cam @ T_cam_imu``).

lam is map units per metre. ``scale = 1 / lam`` is the factor that makes the trajectory metric,
the same convention as a Sim(3) alignment's scale onto ground truth. Its ``std`` is the larger
of two: the fit's residuals under a white-noise assumption, and a jackknife over the windows,
which also holds when the tracking errors are correlated within a window (not for drift
correlated across windows; docs/slam.md "Session 10" compares the std with the scale ground
truth asks for). What is observable is the motion the quadratics cannot absorb (head bob, sway, a
turn), not the cruise. So a straight walk at constant speed tells this check little, whatever
its length.

Why 1 s. Longer windows keep more of the slow motion, and the spread falls, but one rotation
per window lets the gyro's angle random walk tilt the integral, and a tilt turns gravity into
apparent acceleration. On ground-truth poses of our missions 1 s windows give the scale to
0.1-0.3 %, 2 s to 0.3-0.8 %, 3 s up to 3.4 % off and 5 s up to 8.4 % off (docs/slam.md
"Session 10"). The leak is the gyro's, not the accelerometer's: on a re-synthesised IMU without
gyro noise, or with the rotation re-anchored to every frame's ground-truth pose, 5 s windows
come within 0.3-1.5 % (what is left is the accelerometer's noise). Re-anchored to a *tracked* pose, the tracker's tilt jitter leaks
instead, and on the runs the long windows come out further off than 1 s ones (docs/slam.md
"Session 11"). So the check keeps one rotation per 1 s window.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from cgsim.geometry import so3_exp
from cgsim.types import ImuSamples

__all__ = ["ImuScaleResult", "imu_scale_check", "camera_stamps_to_imu_clock"]


def camera_stamps_to_imu_clock(t: np.ndarray, time_sync: dict | None, time_offset_s: float = 0.0) -> np.ndarray:
    """Frame stamps on the camera's clock -> the IMU's clock: the one model of the two clocks
    (the Kalibr ``timeshift_cam_imu`` of an export is this map at t = 0). ``time_sync`` =
    {"offset_s", "drift_ppm"}: a realism camera whose stamps are t (1 + drift 1e-6) + offset of
    the true time (cgsim.sim.realism.TimeSync), None when the camera keeps the true clock;
    ``time_offset_s``: the world's Kalibr offset t_imu = t_cam + offset (calib.yaml's
    ``time_offset_s``), on top of it."""
    t = np.asarray(t, dtype=np.float64)
    if time_sync:
        t = (t - float(time_sync.get("offset_s", 0.0))) / (1.0 + 1e-6 * float(time_sync.get("drift_ppm", 0.0)))
    return t + float(time_offset_s)


@dataclass(frozen=True, slots=True)
class ImuScaleResult:
    """What the IMU says about a trajectory's metric scale (module docstring).

    scale: multiply the trajectory's positions by this to make them metric (NaN when the fit
    gives no positive lam); std: its 1-sigma (the larger of the white-noise and the jackknife
    estimates, module docstring); lam: the fitted map units per metre, with lam_std (used for
    std), lam_std_white and lam_std_jackknife (NaN below 3 windows); residual_m: the fit's
    position residual, RMS per degree of freedom, in the trajectory's units (about the tracking
    jitter); windows / frames: how many windows and frames entered; window_s: the window length.
    """

    scale: float
    std: float
    lam: float
    lam_std: float
    lam_std_white: float
    lam_std_jackknife: float
    residual_m: float
    windows: int
    frames: int
    window_s: float

    def to_dict(self) -> dict:
        return asdict(self)


class _GyroFrameIntegrals:
    """The IMU stream integrated once: rotation R_b(t) of the body in a frame fixed at the first
    sample (gyro, midpoint), and the first and second integrals G1, G2 of the specific force in
    that frame, exact for a force linear between samples. A window's increments from t_a follow
    by differences, so no window integrates anything: dR(t_a -> t) = R_b(t_a)^T R_b(t), and the
    position increment with zero start velocity is G2(t) - G2(t_a) - G1(t_a) (t - t_a)."""

    def __init__(self, imu: ImuSamples):
        ts = np.asarray(imu.t, dtype=np.float64)
        w = np.asarray(imu.gyro, dtype=np.float64)
        acc = np.asarray(imu.accel, dtype=np.float64)
        if np.any(np.diff(ts) <= 0):
            raise ValueError("imu_scale_check: IMU timestamps must strictly increase")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(acc))):
            raise ValueError("imu_scale_check: IMU samples must be finite")
        n = len(ts)
        h = np.diff(ts)
        self.w_mid = 0.5 * (w[1:] + w[:-1])
        steps = so3_exp(self.w_mid * h[:, None])
        R = np.empty((n, 3, 3))
        R[0] = np.eye(3)
        for m in range(n - 1):
            R[m + 1] = R[m] @ steps[m]
        f = np.einsum("mij,mj->mi", R, acc)
        df = f[1:] - f[:-1]
        hh = h[:, None]
        G1 = np.zeros((n, 3))
        G2 = np.zeros((n, 3))
        G1[1:] = np.cumsum(f[:-1] * hh + 0.5 * df * hh, axis=0)
        G2[1:] = np.cumsum(G1[:-1] * hh + f[:-1] * hh * hh / 2 + df * hh * hh / 6, axis=0)
        self.t, self.R, self.f, self.G1, self.G2 = ts, R, f, G1, G2

    def at(self, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R_b [K, 3, 3], G1 [K, 3], G2 [K, 3]) at times inside the stream's span."""
        ts = self.t
        m = np.clip(np.searchsorted(ts, tq, side="right") - 1, 0, len(ts) - 2)
        s = (tq - ts[m])[:, None]
        h = (ts[m + 1] - ts[m])[:, None]
        f0, df = self.f[m], self.f[m + 1] - self.f[m]
        G1 = self.G1[m] + f0 * s + df * s * s / (2 * h)
        G2 = self.G2[m] + self.G1[m] * s + f0 * s * s / 2 + df * s ** 3 / (6 * h)
        R = self.R[m] @ so3_exp(self.w_mid[m] * s)
        return R, G1, G2


def imu_scale_check(t: np.ndarray, T_world_cam: np.ndarray, imu: ImuSamples, T_cam_imu: np.ndarray,
                    window_s: float = 1.0) -> ImuScaleResult:
    """Fit the trajectory's scale against the IMU (module docstring).

    t [N] s (strictly increasing, on the IMU's clock: see :func:`camera_stamps_to_imu_clock`
    for a realism camera whose stamps drift); T_world_cam [N, 4, 4] the trajectory (any
    world frame, any scale); imu: the samples it was recorded with (gyro required); T_cam_imu
    [4, 4] IMU frame to camera frame. Frames outside the IMU's time span are left out. Raises
    ValueError naming what is wrong: no gyroscope, too few frames, bad shapes or timestamps.
    """
    t = np.asarray(t, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    T_ci = np.asarray(T_cam_imu, dtype=np.float64)
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise ValueError(f"imu_scale_check: t must be [N] and T_world_cam [N, 4, 4], got {t.shape} and {T.shape}")
    if T_ci.shape != (4, 4):
        raise ValueError(f"imu_scale_check: T_cam_imu must be [4, 4], got {T_ci.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise ValueError("imu_scale_check: timestamps and poses must be finite")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("imu_scale_check: timestamps must strictly increase")
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"imu_scale_check: window_s must be a positive number of seconds, got {window_s!r}")
    if imu.gyro is None:
        raise ValueError("imu_scale_check: the IMU has no gyroscope (accelerometer-only data cannot "
                         "carry the rotations between frames)")
    if len(imu) < 2:
        raise ValueError(f"imu_scale_check: need at least 2 IMU samples, got {len(imu)}")
    keep = (t >= imu.t[0] - 1e-6) & (t <= imu.t[-1] + 1e-6)  # 1 us: float rounding of either clock
    t, T = t[keep], T[keep]
    deg = 2
    min_frames = deg + 2  # a window needs more positions than its own quadratic has unknowns
    # windows: consecutive frames, a new one when window_s has passed since the window's first frame
    starts = []
    a = 0
    while a < len(t):
        b = int(np.searchsorted(t, t[a] + window_s - 1e-9, side="right")) - 1
        b = max(b, a)
        if b - a + 1 >= min_frames:
            starts.append((a, b))
        a = b + 1
    if not starts:
        raise ValueError(f"imu_scale_check: no window of {window_s} s holds {min_frames} frames "
                         f"inside the IMU's time span ({int(keep.sum())} frames there)")
    TI = T @ T_ci
    P, R = TI[:, :3, 3], TI[:, :3, :3]
    Rb, G1, G2 = _GyroFrameIntegrals(imu).at(t)
    # Each window's quadratic touches only its own rows, so lam is a ratio of sums over windows:
    # with F and p projected off the window's quadratic (per axis), lam = sum f.y / sum f.f.
    num, den, m_rows = [], [], 0
    yy = []
    f_total = 0.0  # sum of |F|^2 before the projection: the scale of "no signal left"
    for a, b in starts:
        tau = t[a:b + 1] - t[a]
        # the world rotation of the gyro's frame: chordal mean over the window of R_world_imu R_b^T
        # (one rotation per window, so the tracker's rotation noise averages out)
        M = np.einsum("kij,klj->il", R[a:b + 1], Rb[a:b + 1])
        U, _, Vt = np.linalg.svd(M)
        Om = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        dpos = G2[a:b + 1] - G2[a] - G1[a] * tau[:, None]  # position increment from t_a, gyro frame
        F = dpos @ Om.T
        Q, _ = np.linalg.qr(tau[:, None] ** np.arange(deg + 1)[None, :])
        f = F - Q @ (Q.T @ F)
        y = P[a:b + 1] - Q @ (Q.T @ P[a:b + 1])
        f_total += float(np.sum(F * F))
        num.append(float(np.sum(f * y)))
        den.append(float(np.sum(f * f)))
        yy.append((f, y))
        m_rows += 3 * (b - a + 1)
    num_a, den_a = np.asarray(num), np.asarray(den)
    N, D = float(num_a.sum()), float(den_a.sum())
    if not D > 1e-12 * f_total:
        D = 0.0  # the quadratics took all the IMU signal (a constant-velocity line): unobservable
    lam = N / D if D > 0 else float("nan")
    rss = sum(float(np.sum((y - lam * f) ** 2)) for f, y in yy) if D > 0 else float("nan")
    dof = max(m_rows - 3 * (deg + 1) * len(starts) - 1, 1)
    sigma2 = rss / dof
    lam_std_white = float(np.sqrt(sigma2 / D)) if D > 0 else float("nan")
    # jackknife over windows: holds for errors correlated within a window (tracking drift is)
    nw = len(starts)
    if nw >= 3 and D > 0 and np.all(D - den_a > 0):
        lam_j = (N - num_a) / (D - den_a)
        lam_std_jack = float(np.sqrt((nw - 1) / nw * np.sum((lam_j - lam_j.mean()) ** 2)))
    else:
        lam_std_jack = float("nan")
    lam_std = max(lam_std_white, lam_std_jack) if np.isfinite(lam_std_jack) else lam_std_white
    ok = np.isfinite(lam) and lam > 0
    scale = 1.0 / lam if ok else float("nan")
    std = lam_std / lam ** 2 if ok else float("nan")
    return ImuScaleResult(scale=float(scale), std=float(std), lam=float(lam), lam_std=lam_std,
                          lam_std_white=lam_std_white, lam_std_jackknife=lam_std_jack,
                          residual_m=float(np.sqrt(sigma2)), windows=nw,
                          frames=int(sum(b - a + 1 for a, b in starts)), window_s=float(window_s))
