"""How well can *any* estimator know a monocular-inertial run's metric scale? Bounds, no SLAM.

A monocular agent gets its metric scale from two sources only: the depth model's metric output
and the accelerometer. This module bounds what each can give on a given ground-truth
trajectory, so a mission's scale target can be checked against the information the sensors
carry before a SLAM run is blamed (docs/metrics.md, "Scale observability").

Depth. The run's scale can be no better than the depth model's scale error averaged over the
frames it was run on. For a per-call log-scale error that is AR(1) with stationary std
``sigma`` and lag-one correlation ``rho`` (the ``simulated`` model's ``scale_sigma`` and
``scale_correlation``), :func:`depth_scale_std` is the std of that mean.

IMU. :func:`imu_scale_crlb` is the Cramér-Rao bound on the scale from a linear-Gaussian
visual-inertial model along each axis of a gravity-aligned frame (x along the track, y
lateral, z up), with the trajectory's true positions as the linearisation point:

- vision measures every frame's position times the unknown scale, white noise ``vision_sigma_m``;
- the accelerometer's white noise (``accel_noise_density``) enters each frame-to-frame
  velocity and position increment with its exact 2x2 covariance;
- its bias is a random walk (``accel_random_walk``) with an unknown start;
- on the horizontal axes a tilt error of the integration frame turns gravity into a false
  acceleration ``g * dtheta``; dtheta is a random walk driven by the gyro's white noise
  (``gyro_noise_density``) with an unknown start, i.e. the gyro's angle random walk;
- optionally vision measures the tilt too (``vision_tilt_sigma_rad``, white per frame) and a
  depth model gives a prior on the scale (``depth_prior_std``).

Every state but the scale is a nuisance; the bound is the scale's marginal variance.

Which estimators a bound covers. A visual-inertial estimator sees the camera's rotation as well
as its position. Vision's *relative* rotation (frame k against frame 0) at sigma per frame
informs the scale as much as an absolute tilt measurement at the same sigma, because the tilt's
start is free anyway (measured on hall fast-straight: 0.576 % against 0.578 %). So:

- with ``vision_tilt_sigma_rad`` set, the bound covers every unbiased estimator whose tracked
  rotation is that good and white: a tightly coupled VIO at its best. Real tracking has
  correlated errors, a gyro bias, time offsets and a map that is not rigid, so it does worse.
  "No estimator could do better" is the safe reading; "an estimator will reach it" is not;
- without it (the tilt from the gyro alone), the bound covers only estimators that take no tilt
  from vision, such as a loosely coupled scale check. A VIO that uses vision's rotation can beat
  it.

A run whose scale error is many times the first bound has room to improve; a run at it does not.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["ScaleBound", "depth_scale_std", "gravity_aligned_axes", "imu_scale_crlb", "scale_error_ate",
           "ate_per_scale_error", "run_scale_bound", "depth_error_of", "scale_bound_distance"]

GRAVITY = 9.81
MIN_FRAME_INTERVAL_S = 1e-3
"""Frames closer than this are an error (``imu_scale_crlb``): an increment over microseconds
carries weights of 1e15 and more, and no camera delivers frames that close."""
_MIN_NOISE = 1e-5
"""Noise densities below this count as this: a practically perfect sensor. Exact zeros would make
the information matrix singular, and weights beyond ~1e12 ill-conditioned."""
AXES = ("along", "lateral", "vertical")


def depth_scale_std(n_calls: int, sigma: float, rho: float = 0.0) -> float:
    """Std of the mean of ``n_calls`` consecutive samples of a stationary AR(1) process with
    std ``sigma`` and lag-one correlation ``rho`` (0 <= rho < 1): the scale a depth model's
    run-mean can give at best (``simulated``: scale_sigma 0.05, scale_correlation 0.5)."""
    n = int(n_calls)
    if n < 1:
        raise ValueError(f"depth_scale_std: n_calls must be >= 1, got {n_calls!r}")
    if not (np.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"depth_scale_std: sigma must be finite and >= 0, got {sigma!r}")
    if not (0.0 <= rho < 1.0):
        raise ValueError(f"depth_scale_std: rho must be in [0, 1), got {rho!r}")
    lags = np.arange(1, n)
    total = n + 2.0 * float(np.sum((n - lags) * rho ** lags))   # sum_{i,j} rho^|i-j|
    return float(sigma * np.sqrt(total) / n)


def gravity_aligned_axes(positions: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rows: unit along-track, lateral and up axes. Along-track is the principal direction of
    the horizontal displacement from the first position (x of the world if there is none)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"gravity_aligned_axes: positions must be a finite [N>=2, 3] array, got shape {p.shape}")
    z = np.asarray(up, dtype=np.float64)
    z = z / np.linalg.norm(z)
    d = p - p[0]
    h = d - np.outer(d @ z, z)
    if np.max(np.linalg.norm(h, axis=1)) < 1e-9:
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = ref - (ref @ z) * z
    else:
        x = np.linalg.svd(h, full_matrices=False)[2][0]
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


@dataclass(frozen=True, slots=True)
class ScaleBound:
    """Cramér-Rao bound on the relative scale error (1-sigma, e.g. 0.01 = 1 %)."""

    along: float
    lateral: float
    vertical: float
    joint: float
    """One scale shared by all three axes (information adds)."""
    frames: int
    duration_s: float
    inputs: dict

    def as_dict(self) -> dict:
        return asdict(self)


def _axis_design(t: np.ndarray, x: np.ndarray, *, horizontal: bool, vision_sigma_m: float,
                 accel_noise_density: float, accel_random_walk: float, gyro_noise_density: float,
                 vision_tilt_sigma_rad: float | None, gravity: float):
    """The whitened measurement Jacobian A (sparse, rows = whitened residuals) of one axis.

    Columns: [mu, p_0..p_n-1, v_0..v_n-1, b_0..b_n-1, (theta_0..theta_n-1 on a horizontal axis)],
    all errors about the truth. Rows, in order: vision (n); per interval j the two whitened
    accelerometer increments (dv, dp), the bias step and, horizontally, the tilt step; then the
    visual tilt (n, optional) and the tilt-start prior (horizontal)."""
    import scipy.sparse as sp

    n = len(t)
    h = np.diff(t)
    ip, iv, ib, ith = 1, 1 + n, 1 + 2 * n, 1 + 3 * n
    m = 1 + (4 if horizontal else 3) * n
    rows, cols, vals = [], [], []
    r = 0

    def put(cells, w: float) -> None:
        nonlocal r
        for c, v in cells:
            rows.append(r)
            cols.append(c)
            vals.append(v * w)
        r += 1

    wv = 1.0 / vision_sigma_m
    for k in range(n):                 # vision sees mu * x_k + dp_k
        put(((0, x[k]), (ip + k, 1.0)), wv)
    # accelerometer increments over [t_j, t_j+1]: dv and dp with the white-noise covariance
    # q [[h, h^2/2], [h^2/2, h^3/3]], whitened by its Cholesky factor (lower L: L^-1 r)
    q = max(accel_noise_density, _MIN_NOISE) ** 2
    for j in range(n - 1):
        hj = float(h[j])
        L = np.linalg.cholesky(q * np.array([[hj, hj * hj / 2.0], [hj * hj / 2.0, hj ** 3 / 3.0]]))
        Li = np.linalg.inv(L)
        g_dv = [(iv + j + 1, 1.0), (iv + j, -1.0), (ib + j, -hj)]
        g_dp = [(ip + j + 1, 1.0), (ip + j, -1.0), (iv + j, -hj), (ib + j, -0.5 * hj * hj)]
        if horizontal:
            g_dv.append((ith + j, -gravity * hj))
            g_dp.append((ith + j, -0.5 * gravity * hj * hj))
        for a in range(2):               # row a of L^-1 [dv; dp]
            cells = [(c, Li[a, 0] * v) for c, v in g_dv] + [(c, Li[a, 1] * v) for c, v in g_dp]
            put(cells, 1.0)
        put(((ib + j + 1, 1.0), (ib + j, -1.0)), 1.0 / (max(accel_random_walk, _MIN_NOISE) * np.sqrt(hj)))
        if horizontal:                   # tilt random walk: the gyro's angle random walk
            put(((ith + j + 1, 1.0), (ith + j, -1.0)), 1.0 / (max(gyro_noise_density, _MIN_NOISE) * np.sqrt(hj)))
    if horizontal:
        if vision_tilt_sigma_rad is not None:
            for j in range(n):
                put(((ith + j, 1.0),), 1.0 / vision_tilt_sigma_rad)
        # without a tilt measurement the constant parts of bias and tilt are one false
        # acceleration; a wide prior (1 rad) on the tilt's start removes that null space without
        # informing the scale (the bias start stays free)
        put(((ith, 1.0),), 1.0)
    return sp.csc_matrix((vals, (rows, cols)), shape=(r, m))


_UNOBSERVABLE = 1e-10
"""Scale information below this fraction of vision's alone (|a_mu|^2) counts as none: what is
left is rounding (a constant-velocity line gives ~1e-13)."""


def _axis_information(t: np.ndarray, x: np.ndarray, **kw) -> float:
    """Fisher information of the scale along one axis, every other state marginalised:
    |a_mu - A_r (A_r^T A_r)^-1 A_r^T a_mu|^2, the part of the scale's column no nuisance
    explains. Solved as the augmented least-squares system [[I, A_r], [A_r^T, 0]] on the
    column-equilibrated A, not through the normal equations: those square the condition number
    and cancel catastrophically (a constant-velocity minute at 30 Hz came out 35 % instead of
    unobservable). Sparse, so hour-long runs cost seconds."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    A = _axis_design(t, x, **kw)
    a0 = A[:, 0].toarray().ravel()
    Ar = A[:, 1:]
    norms = np.sqrt(np.asarray(Ar.multiply(Ar).sum(axis=0))).ravel()
    Ar = (Ar @ sp.diags(1.0 / np.where(norms > 0, norms, 1.0))).tocsc()
    r, m = Ar.shape
    K = sp.bmat([[sp.identity(r, format="csc"), Ar], [Ar.T, None]], format="csc")
    sol = splu(K).solve(np.concatenate([a0, np.zeros(m)]))
    res = sol[:r]
    info = float(res @ res)
    return info if info > _UNOBSERVABLE * float(a0 @ a0) else 0.0


def imu_scale_crlb(t: np.ndarray, positions: np.ndarray, *, accel_noise_density: float,
                   gyro_noise_density: float, accel_random_walk: float = 0.0,
                   vision_sigma_m: float = 0.003, vision_tilt_sigma_rad: float | None = None,
                   depth_prior_std: float | None = None, up=(0.0, 0.0, 1.0),
                   gravity: float = GRAVITY) -> ScaleBound:
    """Cramér-Rao bound on the scale of a monocular-inertial trajectory (module docstring).

    ``t`` [N] seconds, ``positions`` [N, 3] true positions in a world whose ``up`` is against
    gravity. Noise densities in Kalibr units (``cgsim.types.ImuNoise``). Returns the 1-sigma
    relative scale bound per axis of :func:`gravity_aligned_axes` and for one shared scale;
    ``depth_prior_std`` (relative) is added to every one of them as independent information.
    ``inf`` means the scale is not observable from that axis. Noise densities below 1e-5 count
    as 1e-5 (a practically perfect sensor; ``_MIN_NOISE``).
    """
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64)
    if t.ndim != 1 or len(t) < 3 or p.shape != (len(t), 3):
        raise ValueError(f"imu_scale_crlb: need t [N>=3] and positions [N, 3], got {t.shape} and {p.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.diff(t) > 0)):
        raise ValueError("imu_scale_crlb: t must strictly increase and everything must be finite")
    if np.min(np.diff(t)) < MIN_FRAME_INTERVAL_S:
        raise ValueError(f"imu_scale_crlb: frames {np.min(np.diff(t)) * 1e3:.3g} ms apart (below "
                         f"{MIN_FRAME_INTERVAL_S * 1e3:g} ms): merge or drop them, the model's weights would overflow")
    for name, v in (("accel_noise_density", accel_noise_density), ("gyro_noise_density", gyro_noise_density),
                    ("accel_random_walk", accel_random_walk)):
        if not (np.isfinite(v) and v >= 0.0):
            raise ValueError(f"imu_scale_crlb: {name} must be finite and >= 0, got {v!r}")
    if not (np.isfinite(vision_sigma_m) and vision_sigma_m > 0.0):
        raise ValueError(f"imu_scale_crlb: vision_sigma_m must be > 0, got {vision_sigma_m!r}")
    if vision_tilt_sigma_rad is not None and not (np.isfinite(vision_tilt_sigma_rad) and vision_tilt_sigma_rad > 0):
        raise ValueError(f"imu_scale_crlb: vision_tilt_sigma_rad must be > 0 or None, got {vision_tilt_sigma_rad!r}")
    if depth_prior_std is not None and not (np.isfinite(depth_prior_std) and depth_prior_std > 0):
        raise ValueError(f"imu_scale_crlb: depth_prior_std must be > 0 or None, got {depth_prior_std!r}")
    axes = gravity_aligned_axes(p, up)
    rel = (p - p[0]) @ axes.T        # scale about the first position, as a run's world is the first camera's
    info = []
    for a in range(3):
        info.append(_axis_information(
            t, rel[:, a], horizontal=a < 2, vision_sigma_m=vision_sigma_m,
            accel_noise_density=accel_noise_density, accel_random_walk=accel_random_walk,
            gyro_noise_density=gyro_noise_density, vision_tilt_sigma_rad=vision_tilt_sigma_rad,
            gravity=gravity))
    prior = 0.0 if depth_prior_std is None else 1.0 / depth_prior_std ** 2

    def std(i: float) -> float:
        return float(1.0 / np.sqrt(i)) if i > 0 else float("inf")

    return ScaleBound(along=std(info[0] + prior), lateral=std(info[1] + prior), vertical=std(info[2] + prior),
                      joint=std(sum(info) + prior), frames=len(t), duration_s=float(t[-1] - t[0]),
                      inputs={"accel_noise_density": accel_noise_density, "gyro_noise_density": gyro_noise_density,
                              "accel_random_walk": accel_random_walk, "vision_sigma_m": vision_sigma_m,
                              "vision_tilt_sigma_rad": vision_tilt_sigma_rad, "depth_prior_std": depth_prior_std,
                              "gravity": gravity})


def scale_error_ate(T_ref: np.ndarray, scale: float) -> float:
    """ATE-RMSE (SE(3) alignment, metres) of the reference trajectory scaled by ``scale`` about
    its first pose: what a run that is perfect but for its scale would score."""
    from cgsim.eval.trajectory import ate

    T_ref = np.asarray(T_ref, dtype=np.float64)
    if T_ref.ndim != 3 or T_ref.shape[1:] != (4, 4) or len(T_ref) < 2:
        raise ValueError(f"scale_error_ate: T_ref must be [N>=2, 4, 4], got {T_ref.shape}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale_error_ate: scale must be finite and > 0, got {scale!r}")
    T = T_ref.copy()
    T[:, :3, 3] = T_ref[0, :3, 3] + scale * (T_ref[:, :3, 3] - T_ref[0, :3, 3])
    return float(ate(T, T_ref, align="se3").rmse)


def ate_per_scale_error(T_ref: np.ndarray, rel: float = 0.01) -> float:
    """SE(3) ATE-RMSE [m] per unit relative scale error (metres per 100 %), measured at ``rel``."""
    return 0.5 * (scale_error_ate(T_ref, 1.0 + rel) + scale_error_ate(T_ref, 1.0 - rel)) / rel


VIO_ROTATION_SIGMA_RAD = float(np.radians(0.1))
"""The tracked rotation a good tightly coupled VIO reaches per frame (white): the rotation
:func:`run_scale_bound` gives its VIO bound for."""


def run_scale_bound(t: np.ndarray, T_ref: np.ndarray, *, accel_noise_density: float, gyro_noise_density: float,
                    accel_random_walk: float = 0.0, depth_sigma: float | None = None, depth_rho: float = 0.0,
                    depth_calls: int = 0, sim3_scale: float = float("nan"), imu_used: bool = True,
                    depth_exact: bool = False) -> dict:
    """The ``scale_bound`` entry of a run's metrics (docs/metrics.md, "Scale observability"): for
    ground-truth poses ``T_ref`` [N, 4, 4] at ``t``, the depth model's run-mean std (when its
    per-call log-scale ``depth_sigma`` / ``depth_rho`` are known, over ``depth_calls``), the IMU's
    bound along the track for a VIO tracking rotation to 0.1 deg per frame and with the gyro's
    tilt alone, the vertical one, both fused with depth, the ATE one per cent of scale costs, and
    how many sigmas the run's ``sim3_scale`` is off. Raises ValueError on bad input.

    ``sigmas`` is against the bound that applies to the run (``bound``): depth and the VIO bound
    fused when the run used its IMU; the depth bound alone when it did not (``imu_used`` False:
    a constant-velocity prior); none with exact depth (``depth_exact``: oracle, whose scale is
    exact, so any error is the estimator's); the VIO bound alone when the depth model's error is
    not known (a neural model). The IMU fields are always given."""
    T_ref = np.asarray(T_ref, dtype=np.float64)
    kw = dict(accel_noise_density=accel_noise_density, gyro_noise_density=gyro_noise_density,
              accel_random_walk=accel_random_walk)
    gyro = imu_scale_crlb(t, T_ref[:, :3, 3], **kw)
    vio = imu_scale_crlb(t, T_ref[:, :3, 3], vision_tilt_sigma_rad=VIO_ROTATION_SIGMA_RAD, **kw)
    calls = int(depth_calls or 0)
    depth = (depth_scale_std(calls, float(depth_sigma), float(depth_rho))
             if depth_sigma is not None and calls > 0 else None)

    def fuse(imu_std: float) -> float:
        return imu_std if depth is None else float(1.0 / np.sqrt(1.0 / depth ** 2 + 1.0 / imu_std ** 2))

    if depth_exact:
        depth = fused = fused_gyro = 0.0
        bound, applies = None, "none: exact depth (oracle) gives the scale exactly; any error is the estimator's"
    else:
        fused, fused_gyro = fuse(vio.along), fuse(gyro.along)
        if not imu_used:
            bound, applies = depth, "depth alone: the run did not use its IMU"
        elif depth is None:
            bound, applies = vio.along, "the VIO bound alone: the depth model's error is not known"
        else:
            bound, applies = fused, "depth and the VIO bound fused"
    sb = {"depth_std": depth, "depth_calls": calls, "imu_along_std": vio.along,
          "imu_along_std_gyro_tilt": gyro.along, "imu_vertical_std": gyro.vertical,
          "fused_along_std": fused, "fused_along_std_gyro_tilt": fused_gyro,
          "ate_per_1pct_scale_m": ate_per_scale_error(T_ref) * 0.01, "bound": bound, "bound_applies": applies,
          "note": "bounds (docs/metrics.md, 'Scale observability'): imu_along_std for a VIO whose "
                  "tracked rotation is good to 0.1 deg per frame, *_gyro_tilt with the tilt from the gyro "
                  "alone; vision 3 mm; depth_std only for the simulated depth model"}
    return scale_bound_distance(sb, sim3_scale)


def scale_bound_distance(sb: dict, sim3_scale: float | None) -> dict:
    """``sb`` (a :func:`run_scale_bound` entry) with the run's distance from it for this Sim(3)
    scale: ``sim3_scale_error`` = |log scale|, ``sigmas`` against ``bound`` and ``depth_sigmas``
    against ``depth_std`` (None where either is missing). The bound belongs to the ground truth
    and the sensors; the distance to whichever scoring of the trajectory is current
    (``cgsim eval OUT --dataset`` rescores it)."""
    ok = isinstance(sim3_scale, (int, float)) and np.isfinite(sim3_scale) and sim3_scale > 0
    err = abs(float(np.log(sim3_scale))) if ok else None

    def over(b) -> float | None:
        return err / b if err is not None and isinstance(b, (int, float)) and b > 0 else None

    return {**sb, "sim3_scale_error": err, "sigmas": over(sb.get("bound")), "depth_sigmas": over(sb.get("depth_std"))}


def depth_error_of(model) -> dict:
    """What :func:`run_scale_bound` needs to know of a depth model: ``depth_sigma`` /
    ``depth_rho``, the per-call log-scale error of a model that has one (the ``simulated`` model's
    ``params.scale_sigma`` / ``scale_correlation``; None otherwise), and ``depth_exact`` for the
    ``oracle``."""
    params = getattr(model, "params", None)
    sigma = getattr(params, "scale_sigma", None)
    return {"depth_sigma": None if sigma is None else float(sigma),
            "depth_rho": float(getattr(params, "scale_correlation", 0.0)) if sigma is not None else 0.0,
            "depth_exact": getattr(model, "name", None) == "oracle"}
