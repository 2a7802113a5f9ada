"""Handheld camera motion profiles on a NavMap, mirroring the paper's sequences.

Every profile is built the same way: plan a 2D route in free space (with extra clearance),
walk it with a human speed profile (ramp up from rest, slow down in turns, stop and turn
on the spot for U-turns), add head bob, lateral sway and hand shake, turn that into camera
poses T_world_cam (OpenCV frame: x right, y down, z forward) sampled at 100 Hz, and fit a
C2 B-spline (:class:`~cgsim.sim.trajectory.Trajectory`) to them. The spline — not the
design samples — is the ground truth, so images and IMU derived from it agree exactly.
The finished spline is checked against the free space every 10 ms.

Profiles (cruise speeds): ``square`` 1.0 m/s, ``fast-straight`` 1.75 m/s, ``slow-straight``
0.5 m/s, ``ego-centric`` 0.35 m/s with +-60 deg yaw sweeps, ``desk-sweep`` <= 0.35 m/s on an
arc 0.6-1.0 m from the desk (farther, up to 1.6 m, where furniture blocks), ``room-tour`` 1.0 m/s through doorways. See docs/motion_and_imu.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from cgsim.geometry import se3_from_rt, so3_exp
from cgsim.sim.navmap import NavMap
from cgsim.sim.trajectory import Trajectory

_DESIGN_RATE = 100.0     # Hz of the design samples the spline is fitted to
_KNOT_DT = 0.05          # s; a multiple of the 200 Hz IMU period so knots sit on IMU samples
_PITCH_DOWN = np.deg2rad(10.0)
_UTURN = np.deg2rad(135.0)   # sharper vertices are walked as stop + turn on the spot


@dataclass(frozen=True, slots=True)
class HandShake:
    """Human motion superimposed on the planned path; any amplitude 0 turns that part off.

    bob_amplitude: vertical head/hand bob (m, peak) at the step frequency ``step_hz`` while
    walking (scaled down at low speed, zero when standing). sway_amplitude: lateral sway
    (m, peak) at half the step frequency (one sway per stride). shake_rot_deg: RMS per axis of
    band-limited rotation shake (deg). shake_trans_m: RMS per axis of translation shake (m).
    shake_band_hz: (low, high) band of the shake. seed: shake noise seed; None draws one from
    the generator passed to :func:`make_trajectory`.
    """

    bob_amplitude: float = 0.015
    shake_rot_deg: float = 0.5
    shake_trans_m: float = 0.003
    seed: int | None = None
    sway_amplitude: float = 0.01
    step_hz: float = 1.8
    shake_band_hz: tuple[float, float] = (0.3, 4.0)

    @classmethod
    def off(cls) -> "HandShake":
        """A perfectly steady (robot-like) camera."""
        return cls(0.0, 0.0, 0.0, 0, 0.0)


@dataclass(frozen=True, slots=True)
class _Profile:
    speed: float          # cruise ground speed, m/s
    a_long: float         # longitudinal acceleration limit, m/s^2
    a_lat: float          # lateral acceleration limit in turns, m/s^2
    corner_sigma: float   # Gaussian rounding of route corners, m


_PROFILES: dict[str, _Profile] = {
    "square": _Profile(1.0, 0.8, 0.8, 0.25),
    "fast-straight": _Profile(1.75, 1.0, 0.8, 0.25),
    "slow-straight": _Profile(0.5, 0.5, 0.5, 0.25),
    "ego-centric": _Profile(0.35, 0.4, 0.4, 0.25),
    "desk-sweep": _Profile(0.35, 0.5, 0.5, 0.0),
    "room-tour": _Profile(1.0, 0.8, 0.8, 0.3),
}


#: Profiles walked on a straight line (``start`` may carry a heading for them).
STRAIGHT_PROFILES = ("fast-straight", "slow-straight", "ego-centric")


def list_profiles() -> list[str]:
    """Names accepted by :func:`make_trajectory`."""
    return list(_PROFILES)


# ====================================================================== free space helpers

class _Clearance:
    """Distance (m) from each point to the nearest non-free cell (outside the grid is not free)."""

    def __init__(self, navmap: NavMap):
        free = np.asarray(navmap.free, dtype=bool)
        if free.ndim != 2 or not free.any():
            raise ValueError("NavMap has no free space (navmap.free is empty or all False)")
        self.navmap = navmap
        padded = np.pad(free, 1, constant_values=False)
        self.dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * navmap.resolution
        # Cell-centre distances understate the clearance of a point by up to half a cell.
        self.dist = np.maximum(self.dist - 0.5 * navmap.resolution, 0.0)

    def at(self, xy: np.ndarray) -> np.ndarray:
        j, i = self.navmap.to_cell(xy)
        ny, nx = self.dist.shape
        inside = (j >= 0) & (j < ny) & (i >= 0) & (i < nx)
        out = np.zeros(np.shape(j))
        out[inside] = self.dist[j[inside], i[inside]]
        return out


def _largest_rectangle(mask: np.ndarray, cap_cells: int) -> tuple[int, int, int, int]:
    """(j0, i0, h, w) of the all-True axis-aligned rectangle maximising min(h,cap)*min(w,cap)."""
    ny, nx = mask.shape
    heights = np.zeros(nx, dtype=int)
    best, best_rect = -1, (0, 0, 0, 0)
    for j in range(ny):
        heights = np.where(mask[j], heights + 1, 0)
        stack: list[int] = []
        for i in range(nx + 1):
            h = heights[i] if i < nx else 0
            while stack and heights[stack[-1]] >= h:
                top = stack.pop()
                hh = heights[top]
                left = stack[-1] + 1 if stack else 0
                w = i - left
                score = min(hh, cap_cells) * min(w, cap_cells)
                if hh > 0 and score > best:
                    best, best_rect = score, (j - hh + 1, left, hh, w)
            stack.append(i)
    return best_rect


def _longest_line(clear: _Clearance, c: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Endpoints (a, b) of (about) the longest straight segment with clearance >= c."""
    xmin, xmax, ymin, ymax = clear.navmap.extent
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    half = 0.5 * np.hypot(xmax - xmin, ymax - ymin)
    # Coarse sampling is enough: we want a long line, not provably the longest one.
    step_along = max(clear.navmap.resolution, 0.1)
    step_across = max(clear.navmap.resolution, 0.2)
    along = np.arange(-half, half + step_along, step_along)
    across = np.arange(-half, half + step_across, step_across)
    best_len, best = 0.0, None
    for ang in np.deg2rad(np.arange(0.0, 180.0, 3.0)):
        d = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([-d[1], d[0]])
        pts = centre + across[:, None, None] * n + along[None, :, None] * d
        ok = clear.at(pts) >= c
        padded = np.zeros((ok.shape[0], ok.shape[1] + 2), dtype=np.int8)
        padded[:, 1:-1] = ok
        diff = np.diff(padded.reshape(-1))
        starts, ends = np.flatnonzero(diff == 1), np.flatnonzero(diff == -1)
        if len(starts) == 0:
            continue
        k = int(np.argmax(ends - starts))
        length = (ends[k] - starts[k] - 1) * step_along
        if length > best_len:
            row, col = divmod(int(starts[k]), ok.shape[1] + 2)
            best_len = length
            best = (pts[row, col], pts[row, col + ends[k] - starts[k] - 1])
    return best


def _grid_path(clear: _Clearance, a: np.ndarray, b: np.ndarray, c_pref: float) -> np.ndarray:
    """Shortest 8-connected path over free cells from a to b, preferring clearance >= c_pref.

    Returns cell-centre waypoints [K, 2] (world). Raises ValueError when b is unreachable.
    """
    nm = clear.navmap
    ny, nx = nm.free.shape
    free = np.asarray(nm.free, dtype=bool)
    ids = -np.ones((ny, nx), dtype=np.int64)
    jj, ii = np.nonzero(free)
    ids[jj, ii] = np.arange(len(jj))
    # Cost per metre grows near walls, so the path keeps to the middle of doorways.
    penalty = 1.0 + 4.0 * np.clip(1.0 - clear.dist / max(c_pref, 1e-6), 0.0, 1.0)
    rows, cols, w = [], [], []
    for dj, di in [(0, 1), (1, 0), (1, 1), (1, -1)]:
        j2, i2 = jj + dj, ii + di
        ok = (j2 >= 0) & (j2 < ny) & (i2 >= 0) & (i2 < nx)
        ok[ok] &= free[j2[ok], i2[ok]]
        if dj and di:  # no diagonal corner cutting
            ok[ok] &= free[jj[ok] + dj, ii[ok]] & free[jj[ok], ii[ok] + di]
        src, dst = ids[jj[ok], ii[ok]], ids[j2[ok], i2[ok]]
        length = np.hypot(dj, di) * nm.resolution
        cost = length * 0.5 * (penalty[jj[ok], ii[ok]] + penalty[j2[ok], i2[ok]])
        rows += [src, dst]
        cols += [dst, src]
        w += [cost, cost]
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(jj), len(jj))).tocsr()

    def node(p):
        j, i = nm.to_cell(np.asarray(p))
        if not (0 <= j < ny and 0 <= i < nx and free[j, i]):
            # Snap to the nearest free cell (room centres may sit on furniture).
            d = (jj - j) ** 2 + (ii - i) ** 2
            return int(np.argmin(d))
        return int(ids[j, i])

    s, g = node(a), node(b)
    _, pred = dijkstra(graph, indices=s, return_predecessors=True)
    if g != s and pred[g] < 0:
        raise ValueError(f"no free path from {tuple(np.round(a, 2))} to {tuple(np.round(b, 2))} in the NavMap")
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    chain = chain[::-1]
    return nm.to_world(jj[chain], ii[chain])


def _snap(clear: _Clearance, xy: np.ndarray, c: float) -> np.ndarray:
    """The nearest cell centre with clearance >= c (or the most open cell if none is): room
    centres and requested starts may sit on furniture."""
    nm = clear.navmap
    ok = clear.dist >= c
    if not ok.any():
        ok = clear.dist >= clear.dist.max()
    jj, ii = np.nonzero(ok)
    cells = nm.to_world(jj, ii)
    return cells[int(np.argmin(np.linalg.norm(cells - np.asarray(xy, float)[:2], axis=1)))]


def _shortcut(path: np.ndarray, clear: _Clearance, c_pref: float) -> np.ndarray:
    """String-pull a grid path: drop waypoints while the straight shortcut keeps its clearance.

    A shortcut from k to m is allowed when every point of it has clearance >= the smaller of
    c_pref and the worst clearance the original path had between k and m.
    """
    if len(path) <= 2:
        return path
    cl = clear.at(path)
    out = [0]
    k = 0
    while k < len(path) - 1:
        m = len(path) - 1
        while m > k + 1:
            seg = np.linspace(path[k], path[m], max(2, int(np.linalg.norm(path[m] - path[k]) / 0.02) + 2))
            need = min(c_pref, cl[k:m + 1].min())
            if clear.at(seg).min() >= need - 1e-9:
                break
            m -= 1
        out.append(m)
        k = m
    return path[out]


# ====================================================================== walking

def _resample_polyline(poly: np.ndarray, ds: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / ds)) + 1))
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], -1)


def _split_legs(poly: np.ndarray) -> list[np.ndarray]:
    """Split a route at U-turn vertices (walked as stop + turn on the spot)."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-6])
    poly = poly[keep]
    legs, cur = [], [poly[0]]
    for k in range(1, len(poly) - 1):
        d1, d2 = poly[k] - poly[k - 1], poly[k + 1] - poly[k]
        cosang = d1 @ d2 / (np.linalg.norm(d1) * np.linalg.norm(d2))
        cur.append(poly[k])
        if np.arccos(np.clip(cosang, -1, 1)) > _UTURN:
            legs.append(np.array(cur))
            cur = [poly[k]]
    cur.append(poly[-1])
    legs.append(np.array(cur))
    return legs


def _walk_leg(poly: np.ndarray, prof: _Profile, sigma: float, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walk one leg from rest to rest. Returns (xy [K, 2], heading [K], speed [K]) at ``rate``."""
    ds = 0.01
    dense = _resample_polyline(poly, ds)
    if sigma > 0 and len(dense) > 3:
        # Rounded corners with continuous curvature; 'nearest' keeps straight ends straight.
        dense = ndimage.gaussian_filter1d(dense, sigma / ds, axis=0, mode="nearest")
        dense = _resample_polyline(dense, ds)
    step = np.diff(dense, axis=0)
    seg = np.linalg.norm(step, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    head = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    head = np.concatenate([head, head[-1:]])
    kappa = np.abs(np.gradient(ndimage.gaussian_filter1d(head, 5), s)) if len(s) > 2 else np.zeros_like(s)
    vmax = np.minimum(prof.speed, np.sqrt(prof.a_lat / np.maximum(kappa, 1e-9)))
    v = vmax.copy()
    v[0] = v[-1] = 0.0
    dss = np.diff(s)
    for k in range(1, len(v)):
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * prof.a_long * dss[k - 1]))
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * prof.a_long * dss[k]))
    vm = 0.5 * (v[1:] + v[:-1])
    t_s = np.concatenate([[0.0], np.cumsum(dss / np.maximum(vm, 1e-3))])
    T = t_s[-1]
    # Smooth the speed in time so the acceleration is continuous (no bang-bang steps),
    # then rescale so the leg still ends exactly at its end point.
    pad = int(rate)
    tt = np.arange(0.0, T + 1.0 / rate, 1.0 / rate)
    vt = np.concatenate([np.zeros(pad), np.interp(tt, t_s, v), np.zeros(pad)])
    vt = ndimage.gaussian_filter1d(vt, 0.25 * rate)
    st = np.concatenate([[0.0], np.cumsum(0.5 * (vt[1:] + vt[:-1]) / rate)])
    st *= L / st[-1]
    # Drop the leading/trailing rest (keep it short: the turn-on-the-spot follows).
    moving = np.flatnonzero((st > 1e-4) & (st < L - 1e-4))
    a, b = max(moving[0] - 1, 0), min(moving[-1] + 2, len(st))
    st, vt = st[a:b], vt[a:b]
    xy = np.stack([np.interp(st, s, dense[:, 0]), np.interp(st, s, dense[:, 1])], -1)
    return xy, np.interp(st, s, head), vt


def _turn_on_spot(yaw0: float, yaw1: float, rate: float) -> np.ndarray:
    """Yaw samples turning from yaw0 to yaw1 with a smooth (cosine) rate profile, peak ~1.6 rad/s."""
    delta = yaw1 - yaw0
    T = max(1.0, abs(delta) * np.pi / (2 * 1.6))
    u = np.arange(1, int(np.ceil(T * rate)) + 1) / (T * rate)
    return yaw0 + delta * 0.5 * (1 - np.cos(np.pi * np.minimum(u, 1.0)))


@dataclass
class _Motion:
    """Design samples at _DESIGN_RATE: planar position, heading and ground speed."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray


def _walk_route(route: np.ndarray, prof: _Profile, duration: float, sigma: float) -> _Motion:
    """Walk a polyline route (stopping and turning on the spot at U-turns) for >= duration + 1 s."""
    rate = _DESIGN_RATE
    need = int(np.ceil((duration + 1.0) * rate))
    xs, ys, vs = [], [], []
    n = 0
    last_yaw = None
    for leg in _split_legs(route):
        if np.linalg.norm(leg[-1] - leg[0]) < 1e-6 and len(leg) <= 2:
            continue
        xy, head, v = _walk_leg(leg, prof, sigma, rate)
        if last_yaw is not None:
            h0 = head[0] + 2 * np.pi * np.round((last_yaw - head[0]) / (2 * np.pi))
            turn = _turn_on_spot(last_yaw, h0, rate)
            xs.append(np.repeat(xs[-1][-1:], len(turn), axis=0))
            ys.append(turn)
            vs.append(np.zeros(len(turn)))
            head = head + (h0 - head[0])
            n += len(turn)
        xs.append(xy)
        ys.append(head)
        vs.append(v)
        n += len(xy)
        last_yaw = head[-1]
        if n >= need:
            break
    if n < need:  # route exhausted: stand still, looking where we last looked
        k = need - n
        xs.append(np.repeat(xs[-1][-1:], k, axis=0))
        ys.append(np.full(k, last_yaw))
        vs.append(np.zeros(k))
    xy, yaw, v = np.concatenate(xs)[:need], np.concatenate(ys)[:need], np.concatenate(vs)[:need]
    # Heading follows the path but a person turns head and body smoothly.
    yaw = ndimage.gaussian_filter1d(yaw, 0.15 * rate, mode="nearest")
    return _Motion(xy, yaw, v)


# ====================================================================== poses

def _camera_rotation(yaw: np.ndarray, pitch_down: np.ndarray) -> np.ndarray:
    """R_world_cam [K, 3, 3] for a camera looking along heading ``yaw`` tilted down by ``pitch_down``.

    Columns are the camera axes in world: x right, y down, z forward (OpenCV), world z up.
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch_down), np.sin(pitch_down)
    fwd = np.stack([cp * cy, cp * sy, -sp], -1)
    right = np.stack([sy, -cy, np.zeros_like(yaw)], -1)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], -1)


def _band_noise(t: np.ndarray, rms: float, band: tuple[float, float], rng: np.random.Generator,
                n_channels: int = 3, n_tones: int = 10) -> np.ndarray:
    """Band-limited noise [K, n_channels]: a sum of sinusoids with 1/f amplitudes, RMS ``rms``."""
    if rms <= 0:
        return np.zeros((len(t), n_channels))
    f = rng.uniform(band[0], band[1], (n_channels, n_tones))
    ph = rng.uniform(0, 2 * np.pi, (n_channels, n_tones))
    amp = 1.0 / f
    amp *= rms * np.sqrt(2.0) / np.linalg.norm(amp, axis=1, keepdims=True)  # RMS of the sum
    return np.einsum("ck,tck->tc", amp, np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None]))


def _poses_from_motion(m: _Motion, height: float, pitch_down: np.ndarray | float, shake: HandShake,
                       rng: np.random.Generator, extra_yaw: np.ndarray | None = None,
                       z_offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Design poses (times [K], T_world_cam [K, 4, 4]) with bob, sway and hand shake."""
    rate = _DESIGN_RATE
    t = np.arange(len(m.xy)) / rate
    seed = shake.seed if shake.seed is not None else int(rng.integers(2**31))
    srng = np.random.default_rng(seed)
    gain = np.clip(m.speed / 0.5, 0.0, 1.0)
    gain = gain * gain * (3 - 2 * gain)  # smoothstep: bob fades in as walking starts
    f_step = shake.step_hz * np.clip(0.85 + 0.15 * m.speed, 0.8, 1.2)
    phase = 2 * np.pi * np.cumsum(f_step) / rate + srng.uniform(0, 2 * np.pi)
    yaw = m.yaw + (0.0 if extra_yaw is None else extra_yaw)
    right = np.stack([np.sin(m.yaw), -np.cos(m.yaw)], -1)
    xy = m.xy + (shake.sway_amplitude * gain * np.sin(0.5 * phase))[:, None] * right
    z = height + shake.bob_amplitude * gain * np.cos(phase)
    if z_offset is not None:
        z = z + z_offset
    p = np.concatenate([xy, z[:, None]], -1)
    p = p + _band_noise(t, shake.shake_trans_m, shake.shake_band_hz, srng)
    R = _camera_rotation(yaw, np.broadcast_to(pitch_down, yaw.shape))
    R = R @ so3_exp(_band_noise(t, np.deg2rad(shake.shake_rot_deg), shake.shake_band_hz, srng))
    return t, se3_from_rt(R, p)


def _fit(t: np.ndarray, poses: np.ndarray, duration: float) -> Trajectory:
    return Trajectory.fit_poses(t, poses, _KNOT_DT, t_start=0.0, t_end=duration, smoothing=1e-9)


# ====================================================================== routes per profile

def _phase(start, default: float = 0.0) -> float | None:
    if start is None:
        return default
    if np.ndim(start) == 0:
        return float(start) % 1.0
    return None


def _route_loop(corners: np.ndarray, start, length_needed: float) -> np.ndarray:
    """Closed polygon -> open route starting at phase/nearest point, long enough to walk."""
    closed = np.vstack([corners, corners[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    per = cum[-1]
    ph = _phase(start)
    if ph is None:  # a point: start at the nearest point of the perimeter
        pts = _resample_polyline(closed, 0.05)
        k = int(np.argmin(np.linalg.norm(pts - np.asarray(start, float)[:2], axis=1)))
        ph = k * (per / (len(pts) - 1)) / per
    s0 = ph * per
    k = int(np.searchsorted(cum, s0, side="right") - 1) % len(corners)
    u = (s0 - cum[k]) / seg[k]
    p0 = closed[k] + u * (closed[k + 1] - closed[k])
    laps = int(np.ceil(length_needed / per)) + 1
    order = [(k + 1 + q) % len(corners) for q in range(laps * len(corners))]
    return np.vstack([p0, corners[order], p0])


def _square_route(clear: _Clearance, start, duration: float, prof: _Profile) -> np.ndarray:
    nm = clear.navmap
    cap = int(round(8.0 / nm.resolution))
    for c in (0.5, 0.35, 0.25, 0.15):
        j0, i0, h, w = _largest_rectangle(clear.dist >= c, cap)
        if min(h, w) * nm.resolution >= 1.5:
            break
    else:
        raise ValueError("profile 'square': no free rectangle of at least 1.5 m x 1.5 m in the NavMap")
    # Cap the sides at 8 m (a walk around a room, not a stadium), centred in the free rectangle.
    hc, wc = min(h, cap), min(w, cap)
    j0, i0 = j0 + (h - hc) // 2, i0 + (w - wc) // 2
    lo = nm.to_world(np.array(j0), np.array(i0))
    hi = nm.to_world(np.array(j0 + hc - 1), np.array(i0 + wc - 1))
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])  # CCW
    return _route_loop(corners, start, prof.speed * duration * 1.3 + 10)


def _ray_route(clear: _Clearance, start, duration: float, prof: _Profile, name: str) -> np.ndarray:
    """Straight walk from (x, y) along yaw (rad, world x towards y) to the far end of the free
    space, then back and forth on that segment."""
    p0, yaw = np.asarray(start[:2], dtype=float), float(start[2])
    d = np.array([np.cos(yaw), np.sin(yaw)])
    xmin, xmax, ymin, ymax = clear.navmap.extent
    reach = np.arange(0.0, np.hypot(xmax - xmin, ymax - ymin) + 0.1, 0.05)
    where = f"({float(p0[0]):.2f}, {float(p0[1]):.2f})"
    if clear.at(p0[None])[0] < 0.15:
        raise ValueError(f"profile {name!r}: start {where} is not in free space (clearance < 0.15 m)")
    for c in (0.4, 0.25, 0.15):
        if clear.at(p0[None])[0] < c:
            continue
        ok = clear.at(p0[None] + reach[:, None] * d[None]) >= c
        n_free = int(np.argmin(ok)) if not ok.all() else len(ok)
        length = reach[max(n_free - 1, 0)]
        if length >= 2.0:
            break
    else:
        raise ValueError(f"profile {name!r}: no free straight line of at least 2 m from {where} "
                         f"along yaw {np.degrees(yaw):.1f} deg (a wall or obstacle is in the way)")
    a, b = p0, p0 + length * d
    reps = int(np.ceil(prof.speed * duration / length)) + 2
    return np.vstack([a] + [(b, a)[q % 2] for q in range(reps)])


def _line_route(clear: _Clearance, start, duration: float, prof: _Profile, name: str) -> np.ndarray:
    if start is not None and np.ndim(start) == 1 and len(start) == 3:
        return _ray_route(clear, start, duration, prof, name)
    for c in (0.4, 0.25, 0.15):
        line = _longest_line(clear, c)
        if line is not None and np.linalg.norm(line[1] - line[0]) >= 2.0:
            break
    else:
        raise ValueError(f"profile {name!r}: no free straight line of at least 2 m in the NavMap")
    a, b = line
    ph = _phase(start)
    if ph is None:
        d = b - a
        ph = float(np.clip((np.asarray(start, float)[:2] - a) @ d / (d @ d), 0, 1))
    # Phase 0..0.5 walks a->b, 0.5..1 walks b->a (so a phase spreads agents along the line).
    x = 2 * ph if ph < 0.5 else 2 - 2 * ph
    p0 = a + min(x, 0.9) * (b - a)
    ends = [b, a] if ph < 0.5 else [a, b]
    reps = int(np.ceil(prof.speed * duration / np.linalg.norm(b - a))) + 2
    return np.vstack([p0] + [ends[q % 2] for q in range(reps)])


def _room_route(clear: _Clearance, start, duration: float, prof: _Profile) -> np.ndarray:
    nm = clear.navmap
    if len(nm.rooms) < 2:
        raise ValueError(f"profile 'room-tour' needs at least 2 rooms in navmap.rooms, got {len(nm.rooms)}")
    names = list(nm.rooms)
    centres = np.array([_snap(clear, nm.rooms[k], 0.4) for k in names], dtype=float)
    ph = _phase(start)
    first = int(ph * len(names)) % len(names) if ph is not None else \
        int(np.argmin(np.linalg.norm(centres - np.asarray(start, float)[:2], axis=1)))
    # Greedy nearest-room order, then walk it back and forth (a tour and its return).
    order, left = [first], set(range(len(names))) - {first}
    while left:
        nxt = min(left, key=lambda k: np.linalg.norm(centres[k] - centres[order[-1]]))
        order.append(nxt)
        left.remove(nxt)
    cycle = order + order[-2:0:-1]
    c_pref = 0.5
    pts = [centres[first]] if ph is not None else [_snap(clear, start, 0.3)]
    total, k = 0.0, (1 if ph is not None else 0)
    need = prof.speed * duration * 1.2 + 5
    cur = pts[0]
    while total < need:
        goal = centres[cycle[k % len(cycle)]]
        path = _shortcut(_grid_path(clear, cur, goal, c_pref), clear, c_pref)
        pts.extend(path[1:])
        total += np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        cur = path[-1]
        k += 1
        if k > 10 * len(cycle) and total < 1e-3:
            raise ValueError("profile 'room-tour': rooms are not reachable from each other")
    return np.array(pts)


def _desk_motion(clear: _Clearance, start, duration: float, prof: _Profile, rng: np.random.Generator):
    nm = clear.navmap
    if not nm.targets:
        raise ValueError("profile 'desk-sweep' needs navmap.targets['desk'] (or any target); the NavMap has none")
    target = np.asarray(nm.targets.get("desk", next(iter(nm.targets.values()))), dtype=float)
    angles = np.deg2rad(np.arange(0.0, 360.0, 1.0))
    best = None
    # Preferred: 0.7..0.9 m (+-0.1 m radial wobble keeps it in 0.6..1.0 m). Real desks stand
    # against walls and behind chairs, with inflated margins, so fall back to farther rings
    # (up to 1.6 m from the target's centre).
    for r0 in (0.8, 0.75, 0.85, 0.7, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5):
        ring = [target[:2] + r * np.stack([np.cos(angles), np.sin(angles)], -1) for r in (r0 - 0.1, r0, r0 + 0.1)]
        ok = np.all([clear.at(p) >= 0.08 for p in ring], axis=0)
        if ok.all():
            run, centre = 360, float(rng.uniform(0, 360))
        elif ok.any():
            shift = int(np.argmin(ok))  # start scanning at a blocked angle: runs do not wrap
            okr = np.roll(ok, -shift)
            padded = np.concatenate([[0], okr.astype(int), [0]])
            s_, e_ = np.flatnonzero(np.diff(padded) == 1), np.flatnonzero(np.diff(padded) == -1)
            q = int(np.argmax(e_ - s_))
            run, centre = int(e_[q] - s_[q]), float((s_[q] + (e_[q] - s_[q] - 1) / 2 + shift) % 360)
        else:
            continue
        if best is None or run > best[0] + 10:
            best = (run, centre, r0)
        if best[0] >= 120:  # a wide enough arc at the closest radius: stop looking farther
            break
    if best is None or best[0] < 30:
        raise ValueError(f"profile 'desk-sweep': no free arc of >= 30 deg at 0.6-1.6 m around the target at "
                         f"{tuple(np.round(target, 2))}")
    run, centre, r0 = best
    amp = np.deg2rad(min(60.0, 0.5 * run - 5.0))
    period = max(4.0, amp * r0 * 2 * np.pi / prof.speed)  # peak tangential speed = prof.speed
    ph = _phase(start, 0.0)
    if ph is None:
        d = np.asarray(start, float)[:2] - target[:2]
        rel = np.arctan2(d[1], d[0]) - np.deg2rad(centre)
        ph = float(np.arcsin(np.clip(np.angle(np.exp(1j * rel)) / amp, -1, 1)) / (2 * np.pi)) % 1.0
    t = np.arange(int(np.ceil((duration + 1.0) * _DESIGN_RATE))) / _DESIGN_RATE
    # Start from rest: the sweep's clock tau runs at a rate easing from 0 to 1 over 2 s.
    ease = np.clip(t / 2.0, 0, 1)
    ease = ease * ease * (3 - 2 * ease)
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (ease[1:] + ease[:-1]))]) / _DESIGN_RATE
    th = np.deg2rad(centre) + amp * np.sin(2 * np.pi * (tau / period + ph))
    r = r0 + 0.1 * np.sin(2 * np.pi * tau / (1.7 * period) + 1.0)
    xy = target[:2] + r[:, None] * np.stack([np.cos(th), np.sin(th)], -1)
    v = np.linalg.norm(np.gradient(xy, axis=0), axis=1) * _DESIGN_RATE
    to_t = target[:2] - xy
    yaw = np.unwrap(np.arctan2(to_t[:, 1], to_t[:, 0]))
    z_off = 0.05 * np.sin(2 * np.pi * tau / (2.3 * period))
    pitch = np.arctan2(nm.camera_height + z_off - target[2], np.linalg.norm(to_t, axis=1))
    return _Motion(xy, yaw, v), pitch, z_off


# ====================================================================== public API

def make_trajectory(profile: str, navmap: NavMap, duration: float, rng: np.random.Generator,
                    start: float | tuple[float, float] | None = None,
                    shake: HandShake | None = None) -> Trajectory:
    """Camera trajectory T_world_cam (OpenCV camera) for a named profile on ``navmap``.

    duration (s): the spline covers [0, t_end] with t_end >= duration (rounded up to a
    whole 0.05 s knot). rng: used for the shake seed (when ``shake.seed`` is None) and for
    free choices (desk-sweep centre angle in open space). start: None (default start),
    a phase in [0, 1) along the route (square: fraction of the perimeter; straight
    profiles: 0..0.5 along a->b then back; room-tour: which room to start in; desk-sweep:
    phase of the sweep), or an (x, y) point to start near; the straight profiles
    (fast-straight, slow-straight, ego-centric) also take (x, y, yaw_rad): start exactly there
    and walk along yaw to the end of the free space and back, instead of on the NavMap's
    longest line. shake: None means the default
    :class:`HandShake` (a person holding a phone); ``HandShake.off()`` for none.
    Raises ValueError for an unknown profile or when it cannot fit in the NavMap.
    """
    if profile not in _PROFILES:
        raise ValueError(f"unknown trajectory profile {profile!r}; known: {list_profiles()}")
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    shake = HandShake() if shake is None else shake
    prof = _PROFILES[profile]
    clear = _Clearance(navmap)
    h = navmap.camera_height
    if profile == "desk-sweep":
        motion, pitch, z_off = _desk_motion(clear, start, duration, prof, rng)
        t, poses = _poses_from_motion(motion, h, pitch, shake, rng, z_offset=z_off)
        return _checked(_fit(t, poses, duration), navmap, profile)
    if profile == "square":
        route = _square_route(clear, start, duration, prof)
    elif profile == "room-tour":
        route = _room_route(clear, start, duration, prof)
    else:
        route = _line_route(clear, start, duration, prof, profile)
    sigma = prof.corner_sigma
    last_err = None
    for _ in range(4):  # round corners less if the rounding cuts through an obstacle
        motion = _walk_route(route, prof, duration, sigma)
        extra_yaw, pitch = None, _PITCH_DOWN
        tt = np.arange(len(motion.yaw)) / _DESIGN_RATE
        if profile == "ego-centric":
            # Looking around: slow +-60 deg yaw sweeps and a gentle nod, eased in from rest.
            ease = np.clip(tt / 3.0, 0, 1)
            extra_yaw = np.deg2rad(60.0) * ease * np.sin(2 * np.pi * tt / 9.0)
            pitch = _PITCH_DOWN + np.deg2rad(8.0) * ease * np.sin(2 * np.pi * tt / 13.0)
        t, poses = _poses_from_motion(motion, h, pitch, shake, rng, extra_yaw=extra_yaw)
        try:
            return _checked(_fit(t, poses, duration), navmap, profile)
        except ValueError as e:
            last_err, sigma = e, sigma * 0.5
    raise last_err


def _checked(traj: Trajectory, navmap: NavMap, profile: str) -> Trajectory:
    ts = np.arange(0.0, traj.t_end, 0.01)
    xy = traj.position(ts)[:, :2]
    bad = ~navmap.is_free(xy)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"profile {profile!r}: trajectory leaves free space at t={ts[k]:.2f} s, "
                         f"xy={tuple(np.round(xy[k], 3))}")
    return traj


def plan_agents(profile_per_agent: list[str], navmap: NavMap, duration: float, rng: np.random.Generator,
                shake: HandShake | None = None) -> list[Trajectory]:
    """One camera trajectory per agent, with overlapping routes visited at different times.

    Agents that share a profile walk the same route (same rectangle, line, room sequence or
    desk arc) starting at evenly spread phases k / n, so every stretch of it is seen by each
    agent at a different time; different profiles on one NavMap overlap because they are all
    planned in its largest free areas. Each agent gets its own shake seed from ``rng``.
    """
    out = []
    counts: dict[str, int] = {}
    totals = {p: profile_per_agent.count(p) for p in set(profile_per_agent)}
    for prof in profile_per_agent:
        k = counts.get(prof, 0)
        counts[prof] = k + 1
        base = shake if shake is not None else HandShake()
        agent_shake = HandShake(base.bob_amplitude, base.shake_rot_deg, base.shake_trans_m,
                                int(rng.integers(2**31)), base.sway_amplitude, base.step_hz, base.shake_band_hz)
        phase = k / totals[prof]
        out.append(make_trajectory(prof, navmap, duration, rng, start=phase, shake=agent_shake))
    return out
