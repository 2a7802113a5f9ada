"""The overlap graph: known answers on planes, and overlaps.csv round trips and bad files."""

import numpy as np
import pytest

from server.align_config import OverlapConfig
from server.overlap import OverlapFileError, keyframe_overlaps, read_overlaps, write_overlaps
from cgsim.types import CameraIntrinsics

INTR = CameraIntrinsics.from_fov(40, 30, 60.0)


def _poses(xs):
    T = np.tile(np.eye(4), (len(xs), 1, 1))
    T[:, 0, 3] = xs
    return T


def test_sideways_shift_in_front_of_a_wall_gives_the_analytic_overlap():
    # a wall 2 m ahead; agent B's cameras are A's moved sideways by 0 m and 0.5 m, and 40 m away
    z = 2.0
    D = lambda n: np.full((n, INTR.height, INTR.width), z, np.float32)
    poses = {"A": _poses([0.0]), "B": _poses([0.0, 0.5, 40.0])}
    g = keyframe_overlaps(poses, {"A": D(1), "B": D(3)}, {"A": INTR, "B": INTR.K},
                          {"A": np.array([1.0]), "B": np.array([2.0, 2.5, 3.0])}, OverlapConfig(stride=1))
    u = np.arange(INTR.width)
    shifted = np.mean((u - INTR.fx * 0.5 / z >= -0.5))  # the columns still inside after the shift
    assert g.agent_a == ("A", "A") and g.agent_b == ("B", "B")
    assert g.t_b.tolist() == [2.0, 2.5]  # the far camera shares nothing: not listed
    assert g.overlap[0] == pytest.approx(1.0)
    assert g.overlap[1] == pytest.approx(shifted, abs=1e-9)
    assert g.count_at(0.3) == (2 if shifted >= 0.3 else 1)


def test_agents_without_keyframes_and_min_overlap():
    D = np.full((2, INTR.height, INTR.width), 2.0, np.float32)
    poses = {"A": _poses([0.0, 0.1]), "B": _poses([]), "C": _poses([0.0, 0.1])}
    depths = {"A": D, "B": D[:0], "C": D}
    K = {n: INTR for n in poses}
    t = {"A": np.array([0.0, 1.0]), "B": np.zeros(0), "C": np.array([5.0, 6.0])}
    g = keyframe_overlaps(poses, depths, K, t, OverlapConfig(min_overlap=0.99, threshold=0.99))
    assert set(zip(g.t_a.tolist(), g.t_b.tolist())) == {(0.0, 5.0), (1.0, 6.0)}
    assert len(keyframe_overlaps({"A": poses["A"]}, depths, K, t)) == 0


def test_round_trip(tmp_path):
    D = np.full((2, INTR.height, INTR.width), 2.0, np.float32)
    g = keyframe_overlaps({"agent_0": _poses([0.0, 0.3]), "agent 1": _poses([0.1, 0.2])}, {"agent_0": D, "agent 1": D},
                          {"agent_0": INTR, "agent 1": INTR}, {"agent_0": np.array([0.1, 0.2]), "agent 1": np.array([7.5, 8.25])})
    p = tmp_path / "overlaps.csv"
    write_overlaps(p, g, comment="merged agents: agent_0, agent 1\nsecond line")
    h = read_overlaps(p)
    assert h.agent_a == g.agent_a and h.agent_b == g.agent_b
    np.testing.assert_allclose(h.t_a, g.t_a, atol=1e-6)
    np.testing.assert_allclose(h.t_b, g.t_b, atol=1e-6)
    np.testing.assert_allclose(h.overlap, g.overlap, atol=1e-4)
    assert not (tmp_path / "overlaps.csv.tmp").exists()
    write_overlaps(p, keyframe_overlaps({}, {}, {}, {}))
    assert len(read_overlaps(p)) == 0


@pytest.mark.parametrize("text, match", [
    ("", "no header"),
    ("# only a comment\n", "no header"),
    ("a,b,c\n", "expected the header"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,1.0,B,2.0\n", "expected 5 columns"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,one,B,2.0,0.5\n", "must be numbers"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,1.0,B,2.0,1.5\n", r"overlap in \[0, 1\]"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,nan,B,2.0,0.5\n", "finite"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,1.0,A,2.0,0.5\n", "two different agent names"),
    ("agent_a,t_a,agent_b,t_b,overlap\nA,1.0,B,2.0,0.5\nB,2.0000001,A,1.0,0.4\n", "already on line 2"),
])
def test_malformed_files_name_the_line(tmp_path, text, match):
    p = tmp_path / "overlaps.csv"
    p.write_text(text)
    with pytest.raises(OverlapFileError, match=match):
        read_overlaps(p)


def test_unreadable_files(tmp_path):
    with pytest.raises(OverlapFileError, match="cannot read"):
        read_overlaps(tmp_path / "missing.csv")
    p = tmp_path / "binary.csv"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(OverlapFileError, match="not a text file"):
        read_overlaps(p)


@pytest.mark.parametrize("field, value", [("stride", 0), ("rel_tol", -0.1), ("threshold", float("nan")),
                                          ("abs_tol_m", True), ("threshold", 1.5), ("min_overlap", 0.5),
                                          ("facing", 1)])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=f"overlap.{field}"):
        OverlapConfig(**{field: value})


def test_config_takes_numpy_integers():
    assert OverlapConfig(stride=np.int64(4)).stride == 4


def test_the_two_faces_of_a_thin_wall_are_not_shared():
    # A looks at a 10 cm thick wall from one side, B from the other, both 2 m away: with depth
    # agreement of 30 cm the two faces look like one surface unless the normals are checked
    z = 2.0
    D = np.full((1, INTR.height, INTR.width), z, np.float32)
    A = np.eye(4)[None]
    B = np.eye(4)[None].copy()
    B[0, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned around ...
    B[0, 2, 3] = 2 * z + 0.1                    # ... on the far side of the wall
    args = ({"A": A, "B": B}, {"A": D, "B": D}, {"A": INTR, "B": INTR}, {"A": np.zeros(1), "B": np.ones(1)})
    assert keyframe_overlaps(*args, OverlapConfig(facing=False)).overlap[0] > 0.9
    assert len(keyframe_overlaps(*args, OverlapConfig(facing=True))) == 0
    # the same wall from the same side, B 0.5 m to the right: the normal check keeps the overlap
    B2 = np.eye(4)[None].copy()
    B2[0, 0, 3] = 0.5
    g = keyframe_overlaps({"A": A, "B": B2}, *args[1:], OverlapConfig(facing=True, stride=1))
    h = keyframe_overlaps({"A": A, "B": B2}, *args[1:], OverlapConfig(facing=False, stride=1))
    assert g.overlap[0] == pytest.approx(h.overlap[0], abs=0.05) and g.overlap[0] > 0.5


def test_unchanged_agent_pairs_come_from_the_cache():
    D = np.full((2, INTR.height, INTR.width), 2.0, np.float32)
    poses = {"A": _poses([0.0, 0.2]), "B": _poses([0.1, 0.3])}
    args = (poses, {"A": D, "B": D}, {"A": INTR, "B": INTR}, {"A": np.zeros(2), "B": np.ones(2)})
    cache, tokens = {}, {"A": 1, "B": 2}
    g1 = keyframe_overlaps(*args, cache=cache, tokens=tokens)
    (key, S) = cache[("A", "B")]
    S[:] = 0.5  # what a cached block says is what comes back
    assert np.all(keyframe_overlaps(*args, cache=cache, tokens=tokens).overlap == 0.5)
    moved = {"A": _poses([0.0, 0.25]), "B": poses["B"]}  # a pose changed: recomputed
    g2 = keyframe_overlaps(moved, *args[1:], cache=cache, tokens=tokens)
    assert not np.all(g2.overlap == 0.5) and len(g2) == len(g1)
    g3 = keyframe_overlaps(*args, cache=cache, tokens={"A": 1, "B": 3})  # another submap: recomputed
    np.testing.assert_allclose(np.sort(g3.overlap), np.sort(g1.overlap))
