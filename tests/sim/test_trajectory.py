"""B-spline trajectory maths and the handheld motion profiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from cgsim.geometry import se3_from_rt, so3_exp, so3_log
from cgsim.sim.navmap import NavMap
from cgsim.sim.profiles import HandShake, list_profiles, make_trajectory, plan_agents
from cgsim.sim.trajectory import Trajectory

TUM_DIR = Path(__file__).resolve().parents[2] / "data" / "trajectories"  # real TUM files shipped in the repo


# ---------------------------------------------------------------- hand-built NavMaps

def box_navmap(w: float, h: float, res: float = 0.05, margin: float = 0.2, **kw) -> NavMap:
    """An empty w x h room with walls at its border, free space inflated by ``margin``."""
    nx, ny = int(round(w / res)), int(round(h / res))
    free = np.zeros((ny, nx), bool)
    m = int(round(margin / res))
    free[m:ny - m, m:nx - m] = True
    return NavMap(free, (0.0, 0.0), res, margin, **kw)


def room6() -> NavMap:
    return box_navmap(6, 6, rooms={"room": (3.0, 3.0)}, targets={"desk": (3.0, 3.0, 0.75)})


def hall() -> NavMap:
    return box_navmap(20, 30, rooms={"hall": (10.0, 15.0)})


def two_rooms(res: float = 0.05, margin: float = 0.2) -> NavMap:
    """Two 5 x 5 m rooms (x in [0, 5] and [5.1, 10.1]) joined by a 1 m doorway at y in [2, 3]."""
    W, H = 10.1, 5.0
    nx, ny = int(round(W / res)), int(round(H / res))
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * res, (np.arange(ny) + 0.5) * res)
    wall = (X >= 5.0) & (X <= 5.1) & ~((Y >= 2.0) & (Y <= 3.0))
    border = (X < res) | (X > W - res) | (Y < res) | (Y > H - res)
    free = ndimage.distance_transform_edt(~(wall | border)) * res > margin
    return NavMap(free, (0.0, 0.0), res, margin, rooms={"a": (2.5, 2.5), "b": (7.6, 2.5)},
                  targets={"desk": (1.2, 1.2, 0.75)}, doorways=[(5.05, 2.5)])


NAVMAPS = {"square": room6, "fast-straight": hall, "slow-straight": hall, "ego-centric": room6,
           "desk-sweep": room6, "room-tour": two_rooms}


def random_spline(seed: int = 0, n: int = 20, dt: float = 0.1, t_start: float = 1.0) -> Trajectory:
    rng = np.random.default_rng(seed)
    R = so3_exp(np.cumsum(rng.normal(0, 0.3, (n, 3)), 0))
    P = np.cumsum(rng.normal(0, 0.2, (n, 3)), 0)
    return Trajectory(R, P, dt, t_start)


def horizontal_speed(traj: Trajectory, window: float = 1.0) -> np.ndarray:
    ts = np.arange(0.0, traj.t_end, 0.01)
    p = traj.position(ts)[:, :2]
    k = int(round(window / 0.01))
    return np.linalg.norm(p[k:] - p[:-k], axis=1) / window


# ---------------------------------------------------------------- spline maths

def test_derivatives_match_finite_differences():
    tr = random_spline()
    t = np.linspace(tr.t_start + 0.01, tr.t_end - 0.01, 300)
    h = 1e-5
    s, sp, sm = tr.evaluate(t), tr.evaluate(t + h), tr.evaluate(t - h)
    v_fd = (sp.T_world_body[:, :3, 3] - sm.T_world_body[:, :3, 3]) / (2 * h)
    np.testing.assert_allclose(s.v_world, v_fd, atol=1e-6)
    np.testing.assert_allclose(s.a_world, (sp.v_world - sm.v_world) / (2 * h), atol=1e-6)
    w_fd = so3_log(np.swapaxes(sm.T_world_body[:, :3, :3], -1, -2) @ sp.T_world_body[:, :3, :3]) / (2 * h)
    np.testing.assert_allclose(s.omega_body, w_fd, atol=1e-6)
    np.testing.assert_allclose(s.alpha_body, (sp.omega_body - sm.omega_body) / (2 * h), atol=1e-5)


def test_c2_continuity_across_knots():
    tr = random_spline(seed=3)
    knots = tr.t_start + tr.knot_dt * np.arange(1, tr.num_controls - 3)
    e = 1e-9
    a, b = tr.evaluate(knots - e), tr.evaluate(knots + e)
    np.testing.assert_allclose(a.a_world, b.a_world, atol=1e-6)
    np.testing.assert_allclose(a.alpha_body, b.alpha_body, atol=1e-6)


def test_constant_rate_known_answer():
    # Controls equally spaced on a line and rotating at a constant rate about a fixed axis:
    # the spline must move at exactly that velocity and rate, with zero accelerations.
    dt, n = 0.2, 10
    k = np.arange(n)
    w = np.array([0.1, -0.4, 0.8])
    R = so3_exp(k[:, None] * dt * w)
    P = np.stack([0.5 * k * dt, -0.2 * k * dt, np.zeros(n)], -1) + [1.0, 2.0, 1.4]
    tr = Trajectory(R, P, dt)
    t = np.linspace(tr.t_start, tr.t_end, 57)
    s = tr.evaluate(t)
    np.testing.assert_allclose(s.v_world, np.broadcast_to([0.5, -0.2, 0.0], s.v_world.shape), atol=1e-12)
    np.testing.assert_allclose(s.a_world, 0.0, atol=1e-10)
    np.testing.assert_allclose(s.omega_body, np.broadcast_to(w, s.omega_body.shape), atol=1e-12)
    np.testing.assert_allclose(s.alpha_body, 0.0, atol=1e-10)
    # Control k sits at time t_start + (k - 1) dt on such a curve.
    np.testing.assert_allclose(tr.pose(tr.control_times[1:-1]), se3_from_rt(R, P)[1:-1], atol=1e-12)


def test_vectorised_shapes_and_range():
    tr = random_spline()
    assert tr.pose(np.full((2, 5), 1.5)).shape == (2, 5, 4, 4)
    assert tr.velocity(1.5).shape == (3,)
    assert tr.t_end == pytest.approx(tr.t_start + 17 * 0.1)
    with pytest.raises(ValueError, match="times must lie"):
        tr.pose(tr.t_end + 0.1)
    with pytest.raises(ValueError, match="at least 4"):
        Trajectory(np.stack([np.eye(3)] * 3), np.zeros((3, 3)), 0.1)


def test_fit_recovers_known_spline():
    tr = random_spline(seed=1)
    ts = np.arange(tr.t_start, tr.t_end, 0.01)
    fit = Trajectory.fit_poses(ts, tr.pose(ts), tr.knot_dt, t_start=tr.t_start, t_end=tr.t_end, smoothing=0.0)
    np.testing.assert_allclose(fit.positions, tr.positions, atol=1e-10)
    np.testing.assert_allclose(fit.rotations, tr.rotations, atol=1e-9)


@pytest.mark.skipif(not (TUM_DIR / "freiburg1_xyz-groundtruth.txt").exists(), reason="TUM data not present")
def test_fit_tum_file_tracks_ground_truth():
    path = TUM_DIR / "freiburg1_xyz-groundtruth.txt"
    tr = Trajectory.from_tum(path, knot_dt=0.05)
    data = np.loadtxt(path, comments="#")
    t = data[:, 0] - data[0, 0]
    keep = t <= tr.t_end
    P = tr.position(t[keep])
    err = np.linalg.norm(P - data[keep, 1:4], axis=1)
    assert np.median(err) < 1e-3 and err.max() < 1e-2  # mocap noise is ~mm
    assert tr.t_end >= t[-1] - 1e-9


# ---------------------------------------------------------------- profiles

@pytest.fixture(scope="module")
def trajectories():
    return {p: make_trajectory(p, NAVMAPS[p](), 40.0, np.random.default_rng(7)) for p in list_profiles()}


def test_list_profiles():
    assert set(list_profiles()) == {"square", "fast-straight", "slow-straight", "ego-centric", "desk-sweep",
                                    "room-tour"}


@pytest.mark.parametrize("profile", ["square", "fast-straight", "slow-straight", "ego-centric", "desk-sweep",
                                     "room-tour"])
def test_profile_stays_in_free_space_at_camera_height(trajectories, profile):
    tr, navmap = trajectories[profile], NAVMAPS[profile]()
    assert tr.t_start == 0.0 and tr.t_end >= 40.0
    ts = np.arange(0.0, tr.t_end, 0.01)
    p = tr.position(ts)
    assert navmap.is_free(p[:, :2]).all()
    lo, hi = (0.05, 0.1) if profile == "desk-sweep" else (0.03, 0.03)  # desk: +-5 cm height sweep
    assert np.all(np.abs(p[:, 2] - navmap.camera_height) < max(lo, hi) + 0.02)


@pytest.mark.parametrize("profile,lo,hi", [("square", 0.85, 1.15), ("fast-straight", 1.5, 2.0),
                                           ("slow-straight", 0.4, 0.6), ("ego-centric", 0.2, 0.5),
                                           ("desk-sweep", 0.1, 0.5), ("room-tour", 0.7, 1.2)])
def test_profile_speeds(trajectories, profile, lo, hi):
    v = horizontal_speed(trajectories[profile])
    cruise = np.percentile(v, 90)
    assert lo <= cruise <= hi, cruise
    assert v.max() <= hi + 0.05


@pytest.mark.parametrize("profile", ["square", "fast-straight", "slow-straight", "room-tour"])
def test_walking_profiles_look_ahead_and_slightly_down(trajectories, profile):
    tr = trajectories[profile]
    ts = np.arange(0.0, tr.t_end - 1.0, 0.01)
    T = tr.pose(ts)
    fwd = T[:, :3, 2]
    pitch_down = np.degrees(np.arcsin(-fwd[:, 2]))
    assert abs(np.median(pitch_down) - 10.0) < 1.5
    vel = tr.velocity(ts)[:, :2]
    moving = np.linalg.norm(vel, axis=1) > 0.4
    cosang = np.sum(fwd[moving, :2] * vel[moving], 1) / (np.linalg.norm(fwd[moving, :2], axis=1)
                                                         * np.linalg.norm(vel[moving], axis=1))
    assert np.median(cosang) > np.cos(np.deg2rad(10))


def _yaw(tr: Trajectory, ts: np.ndarray) -> np.ndarray:
    f = tr.pose(ts)[:, :3, 2]
    return np.unwrap(np.arctan2(f[:, 1], f[:, 0]))


def test_square_has_sharp_90_degree_turns(trajectories):
    tr = trajectories["square"]
    ts = np.arange(3.0, tr.t_end, 0.01)  # skip the start from rest, where shake dominates
    p = tr.position(ts)[:, :2]
    # Heading of travel (not of the shaking camera), smoothed over 0.3 s.
    d = p[30:] - p[:-30]
    head = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    rate = np.gradient(head, 0.01)
    turning = np.abs(rate) > np.deg2rad(20)
    lab, n = ndimage.label(turning)
    turns = [np.degrees(head[lab == k][-1] - head[lab == k][0]) for k in range(1, n + 1)]
    turns = [a for a in turns if abs(a) > 20]
    assert len(turns) >= 4
    for a in turns:
        assert abs(abs(a) - 90.0) < 12.0, turns
        assert np.sign(a) == np.sign(turns[0])  # one way round
    # "Sharp": each turn is done within about 2 s.
    durations = [np.sum(lab == k) * 0.01 for k in range(1, n + 1)]
    assert max(durations) < 2.5


def test_ego_centric_sweeps_yaw(trajectories):
    tr = trajectories["ego-centric"]
    ts = np.arange(5.0, tr.t_end - 1.0, 0.01)
    p = tr.position(ts)[:, :2]
    d = p[50:] - p[:-50]
    travel = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    rel = np.degrees(np.angle(np.exp(1j * (_yaw(tr, ts)[25:-25] - travel))))
    rel = rel[np.linalg.norm(d, axis=1) / 0.5 > 0.25]  # walking, not turning round at a line end
    assert rel.max() > 45 and rel.min() < -45 and np.abs(rel).max() < 75


def test_desk_sweep_looks_at_desk_from_0_6_to_1_m(trajectories):
    tr, navmap = trajectories["desk-sweep"], NAVMAPS["desk-sweep"]()
    desk = np.array(navmap.targets["desk"])
    ts = np.arange(0.0, tr.t_end, 0.01)
    T = tr.pose(ts)
    r = np.linalg.norm(T[:, :2, 3] - desk[:2], axis=1)
    assert r.min() >= 0.59 and r.max() <= 1.01
    to_desk = desk - T[:, :3, 3]
    cosang = np.sum(T[:, :3, 2] * to_desk, 1) / np.linalg.norm(to_desk, axis=1)
    assert np.degrees(np.arccos(cosang.min())) < 5.0
    th = np.unwrap(np.arctan2(T[:, 1, 3] - desk[1], T[:, 0, 3] - desk[0]))
    assert np.degrees(th.max() - th.min()) > 60  # a real sweep, not a stare


def test_room_tour_goes_through_the_doorway(trajectories):
    tr, navmap = trajectories["room-tour"], NAVMAPS["room-tour"]()
    p = tr.position(np.arange(0.0, tr.t_end, 0.01))[:, :2]
    for c in navmap.rooms.values():
        assert np.linalg.norm(p - np.array(c), axis=1).min() < 0.5
    through = np.abs(p[:, 0] - 5.05) < 0.05
    assert through.any() and np.all(np.abs(p[through, 1] - 2.5) < 0.3)


def test_shake_off_gives_steady_camera_and_shake_amplitudes():
    nav = hall()
    steady = make_trajectory("slow-straight", nav, 20.0, np.random.default_rng(0), shake=HandShake.off())
    ts = np.arange(0.0, 20.0, 0.01)
    np.testing.assert_allclose(steady.position(ts)[:, 2], nav.camera_height, atol=1e-6)
    shaky = make_trajectory("slow-straight", nav, 20.0, np.random.default_rng(0),
                            shake=HandShake(bob_amplitude=0.0, shake_rot_deg=1.0, shake_trans_m=0.0, seed=3,
                                            sway_amplitude=0.0))
    dR = np.swapaxes(steady.pose(ts)[:, :3, :3], -1, -2) @ shaky.pose(ts)[:, :3, :3]
    rms = np.degrees(np.sqrt(np.mean(so3_log(dR) ** 2, axis=0)))
    np.testing.assert_allclose(rms, 1.0, rtol=0.35)
    bob = make_trajectory("slow-straight", nav, 20.0, np.random.default_rng(0),
                          shake=HandShake(bob_amplitude=0.02, shake_rot_deg=0.0, shake_trans_m=0.0, seed=3))
    z = bob.position(ts[300:1500])[:, 2] - nav.camera_height  # while cruising
    assert 0.01 < z.max() <= 0.021 and -0.021 <= z.min() < -0.01
    spec = np.abs(np.fft.rfft(z - z.mean()))
    f = np.fft.rfftfreq(len(z), 0.01)
    assert 1.4 < f[np.argmax(spec)] < 2.2  # step frequency ~1.8 Hz


def test_same_rng_same_trajectory_and_starts_differ():
    a = make_trajectory("square", room6(), 10.0, np.random.default_rng(5))
    b = make_trajectory("square", room6(), 10.0, np.random.default_rng(5))
    np.testing.assert_array_equal(a.positions, b.positions)
    c = make_trajectory("square", room6(), 10.0, np.random.default_rng(5), start=0.5)
    assert np.linalg.norm(c.position(0.0) - a.position(0.0)) > 2.0


def test_plan_agents_routes_overlap_at_different_times():
    trajs = plan_agents(["square", "square", "square"], room6(), 30.0, np.random.default_rng(2))
    assert len(trajs) == 3
    ts = np.arange(0.0, 30.0, 0.05)
    P = [t.position(ts)[:, :2] for t in trajs]
    starts = np.array([p[0] for p in P])
    assert min(np.linalg.norm(starts[i] - starts[j]) for i in range(3) for j in range(i)) > 2.0
    # Every place agent 1 walks, agent 0 walks too (shared route) ...
    d = np.linalg.norm(P[1][:, None] - P[0][None], axis=-1)
    assert np.percentile(d.min(axis=1), 95) < 0.2
    # ... but not at the same moment.
    assert np.median(np.linalg.norm(P[1] - P[0], axis=1)) > 1.0


def test_straight_profile_with_a_heading_walks_along_it_to_the_wall_and_back():
    # hall(): a 20 x 30 m box, free space from 0.2 m; start at (2, 1) heading +x (yaw 0)
    tr = make_trajectory("fast-straight", hall(), 30.0, np.random.default_rng(0), start=(2.0, 1.0, 0.0),
                         shake=HandShake.off())
    ts = np.arange(0.0, 30.0, 0.05)
    p = tr.position(ts)[:, :2]
    assert np.allclose(p[0], (2.0, 1.0), atol=0.15)
    assert np.abs(p[:, 1] - 1.0).max() < 0.05          # stays on the line y = 1
    assert 18.0 < p[:, 0].max() < 19.7                 # reaches the far wall (clearance 0.4 m + margin)
    back = np.argmax(p[:, 0])
    assert p[back:, 0].min() < 5.0                     # and walks back
    fwd = tr.pose(np.array([1.0]))[0][:3, 2]           # camera looks along the walk at first
    assert fwd[0] > 0.9
    with pytest.raises(ValueError, match=r"straight line of at least 2 m from \(18.50, 1.00\)"):
        make_trajectory("fast-straight", hall(), 5.0, np.random.default_rng(0), start=(18.5, 1.0, 0.0))
    with pytest.raises(ValueError, match="not in free space"):
        make_trajectory("fast-straight", hall(), 5.0, np.random.default_rng(0), start=(19.95, 1.0, 0.0))


def test_mixed_agents_in_two_rooms():
    trajs = plan_agents(["room-tour", "square", "room-tour"], two_rooms(), 20.0, np.random.default_rng(0))
    nav = two_rooms()
    for tr in trajs:
        assert nav.is_free(tr.position(np.arange(0.0, 20.0, 0.01))[:, :2]).all()
    assert np.linalg.norm(trajs[0].position(0.0) - trajs[2].position(0.0)) > 3.0  # different start rooms


def test_profile_errors_are_clear():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown trajectory profile"):
        make_trajectory("moonwalk", room6(), 5.0, rng)
    blocked = NavMap(np.zeros((10, 10), bool), (0.0, 0.0), 0.1, 0.2)
    with pytest.raises(ValueError, match="no free space"):
        make_trajectory("square", blocked, 5.0, rng)
    with pytest.raises(ValueError, match="desk"):
        make_trajectory("desk-sweep", hall(), 5.0, rng)
    with pytest.raises(ValueError, match="at least 2 rooms"):
        make_trajectory("room-tour", room6(), 5.0, rng)
    tiny = box_navmap(1.2, 1.2)
    with pytest.raises(ValueError, match="square"):
        make_trajectory("square", tiny, 5.0, rng)
    with pytest.raises(ValueError, match="straight line"):
        make_trajectory("fast-straight", tiny, 5.0, rng)
