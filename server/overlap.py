"""The cross-agent overlap graph of a merged map (ours): which keyframes of different agents
see the same surfaces, from geometry.

Place recognition from one global descriptor per keyframe cannot tell a pair that shares 25 %
of its view from one that shares 35 % (docs/place_recognition.md: strict pair precision 0.844
at recall 0.6 on the apartment). Once the server has merged two agents' submaps it does not
need to: their keyframes have poses in one frame, and each submap has metric depth at its
keyframes (rendered from its own Gaussians, :meth:`server.submap.Submap.keyframe_depth`). The
covisibility those predict, computed as the ground truth defines it but with tolerances
widened for estimated poses and depth (:class:`server.align_config.OverlapConfig`), ranks
the pairs nearly as the ground truth does. This is the map-based search collaborative SLAM
systems run after a first inter-agent loop closure (covisibility in the merged map instead of
another appearance query).

File format (``overlaps.csv``, written by :meth:`server.merge.GlobalMap.save`): comment lines
starting with ``#``, then the header ``agent_a,t_a,agent_b,t_b,overlap`` and one row per pair
of keyframes of two merged agents whose predicted overlap is at least ``min_overlap``: agent
names, keyframe timestamps (s, as in the agents' keyframes.txt) and the predicted symmetric
overlap in [0, 1], largest first.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cgsim.models.covisibility import symmetric_covisibility_matrix

from .align_config import OverlapConfig

__all__ = ["OverlapGraph", "OverlapFileError", "keyframe_overlaps", "write_overlaps", "read_overlaps",
           "stamp_key", "OVERLAP_HEADER"]

OVERLAP_HEADER = ("agent_a", "t_a", "agent_b", "t_b", "overlap")


class OverlapFileError(ValueError):
    """A malformed overlaps.csv (the message names the file and line)."""


@dataclass(frozen=True)
class OverlapGraph:
    """Pairs of keyframes of different agents with their predicted overlap, largest first."""

    agent_a: tuple[str, ...]
    t_a: np.ndarray
    agent_b: tuple[str, ...]
    t_b: np.ndarray
    overlap: np.ndarray
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.overlap)

    def count_at(self, threshold: float) -> int:
        return int(np.sum(self.overlap >= threshold))

    @classmethod
    def empty(cls, seconds: float = 0.0) -> "OverlapGraph":
        return cls((), np.zeros(0), (), np.zeros(0), np.zeros(0), seconds)


def keyframe_overlaps(poses: dict[str, np.ndarray], depths: dict[str, np.ndarray], intrinsics: dict,
                      stamps: dict[str, np.ndarray], config: OverlapConfig = OverlapConfig(), *,
                      cache: dict | None = None, tokens: dict | None = None) -> OverlapGraph:
    """Predicted overlap of every cross-agent keyframe pair.

    poses: per agent, T_ref_cam [K, 4, 4] in one common frame; depths: per agent [K, H, W] metric
    z-depth (0 = unknown); intrinsics: per agent a 3x3 K or a CameraIntrinsics; stamps: per agent
    [K] keyframe timestamps. Pairs below ``config.min_overlap`` are dropped.
    cache / tokens: a dict kept between calls and, per agent, a hashable that changes whenever
    its depth does (the submap): an agent pair whose poses, depth and config are unchanged
    since the last call is not recomputed (a save after a submap that stayed pending).
    """
    t0 = time.perf_counter()
    names = list(poses)
    rows: list[tuple[str, float, str, float, float]] = []
    for ia, a in enumerate(names):
        for b in names[ia + 1:]:
            if len(poses[a]) == 0 or len(poses[b]) == 0:
                continue
            key = None
            if cache is not None and tokens is not None:
                key = (a, b, tokens[a], tokens[b], config, np.asarray(poses[a]).tobytes(), np.asarray(poses[b]).tobytes())
            if key is not None and cache.get((a, b), (None,))[0] == key:
                S = cache[(a, b)][1]
            else:
                S = symmetric_covisibility_matrix(poses[a], depths[a], intrinsics[a], poses[b], depths[b],
                                                  intrinsics[b], rel_tol=config.rel_tol, abs_tol=config.abs_tol_m,
                                                  stride=config.stride, facing=config.facing)
                if key is not None:
                    cache[(a, b)] = (key, S)
            ii, jj = np.nonzero(S >= config.min_overlap)
            rows += [(a, float(stamps[a][i]), b, float(stamps[b][j]), float(S[i, j])) for i, j in zip(ii, jj)]
    if not rows:
        return OverlapGraph.empty(time.perf_counter() - t0)
    rows.sort(key=lambda r: (-r[4], r[0], r[1], r[2], r[3]))
    return OverlapGraph(tuple(r[0] for r in rows), np.array([r[1] for r in rows]), tuple(r[2] for r in rows),
                        np.array([r[3] for r in rows]), np.array([r[4] for r in rows]), time.perf_counter() - t0)


def stamp_key(t: float) -> str:
    """A keyframe timestamp as overlaps.csv writes it (6 decimals): the key that matches a row to
    a keyframe (comparing the written strings, so rounding cannot split a stamp from itself)."""
    return f"{float(t):.6f}"


def write_overlaps(path: str | Path, graph: OverlapGraph, comment: str = "") -> None:
    """Write ``graph`` as overlaps.csv (module docstring), atomically (a reader never sees half a file)."""
    buf = io.StringIO()
    buf.write("# cgsim cross-agent keyframe overlaps predicted from the merged map (server/overlap.py)\n")
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(OVERLAP_HEADER)
    for a, ta, b, tb, o in zip(graph.agent_a, graph.t_a, graph.agent_b, graph.t_b, graph.overlap):
        w.writerow((a, stamp_key(ta), b, stamp_key(tb), f"{o:.4f}"))
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(buf.getvalue())
    tmp.replace(p)


def read_overlaps(path: str | Path) -> OverlapGraph:
    """Read an overlaps.csv; a malformed file raises :class:`OverlapFileError` naming the line."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise OverlapFileError(f"{p}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise OverlapFileError(f"{p}: not a text file") from None
    header_seen = False
    A, TA, B, TB, O = [], [], [], [], []
    seen: dict = {}
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not row or (row[0].startswith("#") and not header_seen) or not "".join(row).strip():
            continue
        if not header_seen:
            if tuple(c.strip() for c in row) != OVERLAP_HEADER:
                raise OverlapFileError(f"{p}:{lineno}: expected the header {','.join(OVERLAP_HEADER)}, got {','.join(row)}")
            header_seen = True
            continue
        if len(row) != 5:
            raise OverlapFileError(f"{p}:{lineno}: expected 5 columns ({','.join(OVERLAP_HEADER)}), got {len(row)}")
        try:
            ta, tb, o = float(row[1]), float(row[3]), float(row[4])
        except ValueError:
            raise OverlapFileError(f"{p}:{lineno}: t_a, t_b and overlap must be numbers, got {row[1]!r}, "
                                   f"{row[3]!r}, {row[4]!r}") from None
        if not (math.isfinite(ta) and math.isfinite(tb) and 0.0 <= o <= 1.0):
            raise OverlapFileError(f"{p}:{lineno}: timestamps must be finite and overlap in [0, 1], got {row}")
        if not row[0] or not row[2] or row[0] == row[2]:
            raise OverlapFileError(f"{p}:{lineno}: a pair needs two different agent names, got {row[0]!r}, {row[2]!r}")
        key = tuple(sorted(((row[0], stamp_key(ta)), (row[2], stamp_key(tb)))))
        if key in seen:
            raise OverlapFileError(f"{p}:{lineno}: the pair {row[0]} @ {row[1]}, {row[2]} @ {row[3]} is already on "
                                   f"line {seen[key]}")
        seen[key] = lineno
        A.append(row[0])
        TA.append(ta)
        B.append(row[2])
        TB.append(tb)
        O.append(o)
    if not header_seen:
        raise OverlapFileError(f"{p}: no header line {','.join(OVERLAP_HEADER)} (empty or not an overlaps file)")
    return OverlapGraph(tuple(A), np.array(TA, dtype=np.float64), tuple(B), np.array(TB, dtype=np.float64),
                        np.array(O, dtype=np.float64))
