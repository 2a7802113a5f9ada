"""The recording's overlap segments: strongest pairs first, only above the cut, matched by stamp."""

import numpy as np

from cgsim.mission.recording import _overlap_segments
from server.overlap import OverlapGraph, stamp_key, write_overlaps


def test_segments_join_the_two_cameras_of_each_overlapping_pair(tmp_path):
    g = OverlapGraph(("a", "a", "b"), np.array([0.1, 0.2, 5.0]), ("b", "b", "c"), np.array([1.0, 2.0, 0.3]),
                     np.array([0.9, 0.5, 0.2]))
    write_overlaps(tmp_path / "overlaps.csv", g)
    pos = {"a": {stamp_key(0.1): np.zeros(3), stamp_key(0.2): np.ones(3)},
           "b": {stamp_key(1.0): np.array([1.0, 0, 0]), stamp_key(5.0): np.array([5.0, 0, 0])},
           "c": {}}
    summary = {"overlaps": {"file": "overlaps.csv", "threshold": 0.3}}
    strips, colors = _overlap_segments(tmp_path, summary, pos)
    # the 0.9 pair only: the 0.5 pair's b keyframe (t 2.0) is not in the merged trajectory, 0.2 is below the cut
    assert len(strips) == 1 and np.allclose(strips[0], [[0, 0, 0], [1, 0, 0]])
    assert colors[0][0] == 255 and colors[0][1] < 60  # near full overlap: red
    assert _overlap_segments(tmp_path, {"overlaps": {"error": "x"}}, pos) is None
    (tmp_path / "overlaps.csv").write_text("garbage\n")
    assert _overlap_segments(tmp_path, summary, pos) is None
