"""TUM RGB-D text formats: image lists, trajectories, accelerometer, association.

File formats (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

- ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` per line.
- ``groundtruth.txt`` and estimates: ``timestamp tx ty tz qx qy qz qw`` of T_world_cam.
  Quaternions are (x, y, z, w) in the file and converted to cgsim's (w, x, y, z) here.
- ``accelerometer.txt``: ``timestamp ax ay az`` in m/s^2 (no gyroscope).

Every file may hold ``#`` comment lines and blank lines. Timestamps are float seconds;
they are also parsed exactly into integer nanoseconds (via ``Decimal``) because epoch
seconds like 1305031102.175304 are not representable exactly in float64, and IMU/frame
partitioning must agree with the text to the last digit.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Iterator, Sequence as Seq

import numpy as np

from cgsim.geometry import quat_wxyz_to_xyzw, quat_xyzw_to_wxyz, rotmat_to_quat, se3_from_quat_trans
from cgsim.types import CameraIntrinsics, ImuSamples

from .errors import DatasetFormatError

#: Quaternions whose norm is within this of 1 are normalised silently; TUM's own ground
#: truth is printed with 4 decimals, which leaves norms up to ~1e-4 away from 1.
QUAT_NORM_TOL = 1e-2
#: Timestamps are kept as int64 nanoseconds: |t| must stay below 2^63 ns (about 292 years).
INT64_NS_LIMIT = 2 ** 63

#: Published intrinsics of the TUM RGB-D colour cameras (640x480), with their
#: (k1, k2, p1, p2, k3) distortion. fr1/fr2 images are NOT undistorted in the dataset;
#: fr3 images are. See docs/datasets.md.
TUM_CAMERAS: dict[str, dict] = {
    "fr1": {"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3,
            "distortion": [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]},
    "fr2": {"fx": 520.9, "fy": 521.0, "cx": 325.1, "cy": 249.7,
            "distortion": [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]},
    "fr3": {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6,
            "distortion": [0.0, 0.0, 0.0, 0.0, 0.0]},
}
TUM_WIDTH, TUM_HEIGHT = 640, 480

_TUM_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def tum_camera_for(name: str) -> tuple[str, CameraIntrinsics, list[float]] | None:
    """Look up TUM's published camera for a folder name like ``rgbd_dataset_freiburg1_desk``.

    Returns (key "fr1"/"fr2"/"fr3", intrinsics 640x480, distortion k1 k2 p1 p2 k3), or None
    when the name does not say which Kinect recorded it.
    """
    m = _TUM_NAME.search(name)
    if m is None:
        return None
    key = f"fr{m.group(1)}"
    c = TUM_CAMERAS[key]
    return key, CameraIntrinsics(TUM_WIDTH, TUM_HEIGHT, c["fx"], c["fy"], c["cx"], c["cy"]), list(c["distortion"])


# ----------------------------------------------------------------------------- parsing


def _stripped_data_lines(path: Path) -> Iterator[tuple[int, str]]:
    """Yield (1-based line number, stripped line) of every non-blank, non-``#`` line.

    Shared by the TUM (whitespace) and EuRoC (comma) readers, which split the lines."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetFormatError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, None, f"cannot read as text: {e}") from None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        yield lineno, line


def iter_data_lines(path: str | Path) -> Iterator[tuple[int, list[str]]]:
    """Yield (1-based line number, whitespace-split tokens) of every non-comment line."""
    for lineno, line in _stripped_data_lines(Path(path)):
        yield lineno, line.split()


def parse_float(path: str | Path, lineno: int | None, token: str, what: str) -> float:
    """float(token), finite, or a DatasetFormatError naming file, line and field."""
    try:
        v = float(token)
    except ValueError:
        raise DatasetFormatError(path, lineno, f"{what}: {token!r} is not a number") from None
    if not np.isfinite(v):
        raise DatasetFormatError(path, lineno, f"{what}: {token!r} is not finite")
    return v


def parse_time_ns(path: str | Path, lineno: int | None, token: str) -> int:
    """Exact integer nanoseconds of a decimal seconds string (rounded half-even below 1 ns)."""
    ns = _plain_decimal_ns(token)
    if ns is None:
        try:
            d = Decimal(token)
        except InvalidOperation:
            raise DatasetFormatError(path, lineno, f"timestamp {token!r} is not a number") from None
        if not d.is_finite():
            raise DatasetFormatError(path, lineno, f"timestamp {token!r} is not finite")
        ns = int((d * 1_000_000_000).to_integral_value())
    if not -INT64_NS_LIMIT < ns < INT64_NS_LIMIT:
        raise DatasetFormatError(path, lineno, f"timestamp {token!r} seconds is beyond the int64 nanosecond range "
                                 "(292 years); TUM files hold seconds: is it in nanoseconds?")
    return ns


def _plain_decimal_ns(token: str) -> int | None:
    """Fast exact path for plain ``[-]digits[.digits]`` with at most 9 decimals; else None."""
    body = token[1:] if token[:1] in "+-" else token
    ip, _, fp = body.partition(".")
    if not (ip or fp) or len(fp) > 9 or not body.isascii():
        return None
    if (ip and not ip.isdigit()) or (fp and not fp.isdigit()):
        return None
    ns = int(ip or "0") * 1_000_000_000 + int(fp.ljust(9, "0"))
    return -ns if token[:1] == "-" else ns


def format_time(t: float) -> str:
    """Seconds with 6 decimals, TUM's convention for timestamps and image file names."""
    return f"{t:.6f}"


def _check_increasing(path: Path, lines: list[int], t_ns: list[int]) -> None:
    for k in range(1, len(t_ns)):
        if t_ns[k] <= t_ns[k - 1]:
            kind = "duplicate" if t_ns[k] == t_ns[k - 1] else "decreasing"
            raise DatasetFormatError(path, lines[k], f"{kind} timestamp (previous data line is line {lines[k - 1]});"
                                     " timestamps must strictly increase")


# ----------------------------------------------------------------------------- image lists


@dataclass(frozen=True, slots=True)
class TumList:
    """Contents of an ``rgb.txt`` / ``depth.txt``: N entries in file order.

    t [N] float64 seconds, t_ns [N] int64 exact nanoseconds, files (relative paths as
    written), lines (the 1-based line each entry came from, for error messages).
    """

    path: Path
    t: np.ndarray
    t_ns: np.ndarray
    files: list[str]
    lines: list[int]

    def __len__(self) -> int:
        return len(self.files)


def read_tum_list(path: str | Path) -> TumList:
    """Read ``timestamp filename`` lines; timestamps must strictly increase."""
    path = Path(path)
    t, t_ns, files, lines = [], [], [], []
    for lineno, tok in iter_data_lines(path):
        if len(tok) != 2:
            raise DatasetFormatError(path, lineno, f"expected 2 columns 'timestamp filename', got {len(tok)}")
        t.append(parse_float(path, lineno, tok[0], "timestamp"))
        t_ns.append(parse_time_ns(path, lineno, tok[0]))
        files.append(tok[1])
        lines.append(lineno)
    _check_increasing(path, lines, t_ns)
    return TumList(path, np.asarray(t, dtype=np.float64), np.asarray(t_ns, dtype=np.int64), files, lines)


def write_tum_list(path: str | Path, t: Seq[float], files: Seq[str], header: str) -> None:
    """Write an ``rgb.txt``-style list; ``header`` becomes ``#`` comment lines."""
    out = [f"# {h}" for h in header.splitlines()]
    out += [f"{format_time(ti)} {f}" for ti, f in zip(t, files)]
    Path(path).write_text("\n".join(out) + "\n")


# ----------------------------------------------------------------------------- trajectories


NO_POSES = "no poses (the file is empty or only comments)"


def read_tum_trajectory(path: str | Path, duplicates: str = "error",
                        allow_empty: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file -> (t [N] seconds, T_world_cam [N, 4, 4]).

    Lines are ``timestamp tx ty tz qx qy qz qw``. Quaternions within ``QUAT_NORM_TOL`` of
    unit norm are normalised; others are an error. Timestamps must strictly increase.
    ``duplicates="first"`` instead keeps the first of lines sharing a timestamp: TUM's own
    fr2/desk ground truth has one such pair (timestamps are printed to 0.1 ms).
    ``allow_empty=False``: a file without poses is a DatasetFormatError (``NO_POSES``) too, for
    readers that need a trajectory (a replay, an estimate to score); otherwise empty arrays.
    Raises DatasetFormatError naming the file and line.
    """
    if duplicates not in ("error", "first"):
        raise ValueError(f"duplicates must be 'error' or 'first', got {duplicates!r}")
    path = Path(path)
    names = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    toks, lines = [], []
    for lineno, tok in iter_data_lines(path):
        if len(tok) != 8:
            raise DatasetFormatError(path, lineno, f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(tok)}")
        toks.append(tok)
        lines.append(lineno)
    if not toks:
        if not allow_empty:
            raise DatasetFormatError(path, None, f"{NO_POSES}; a TUM trajectory has lines "
                                     "'timestamp tx ty tz qx qy qz qw'")
        return np.zeros(0), np.zeros((0, 4, 4))
    try:
        a = np.asarray(toks, dtype=np.float64)   # fast path; the slow one finds the culprit
    except ValueError:
        a = np.asarray([[parse_float(path, ln, s, n) for s, n in zip(tok, names)] for ln, tok in zip(lines, toks)])
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DatasetFormatError(path, lines[r], f"{names[c]}: {toks[r][c]!r} is not finite")
    norm = np.linalg.norm(a[:, 4:8], axis=1)
    bad = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if bad.any():
        r = int(np.argmax(bad))
        raise DatasetFormatError(path, lines[r], f"quaternion (qx qy qz qw) has norm {norm[r]:.6g}, expected 1"
                                 f" (within {QUAT_NORM_TOL})")
    # Order is checked on the float timestamps: TUM prints at most 6 decimals, which stay
    # distinct in float64 for epoch times (resolution ~0.24 us).
    d = np.diff(a[:, 0])
    bad = (d < 0) | ((d == 0) & (duplicates == "error"))
    if bad.any():
        r = int(np.argmax(bad)) + 1
        kind = "duplicate" if d[r - 1] == 0 else "decreasing"
        hint = " (pass duplicates='first' to keep the first of equal timestamps)" if kind == "duplicate" else ""
        raise DatasetFormatError(path, lines[r], f"{kind} timestamp (previous pose is line {lines[r - 1]});"
                                 f" timestamps must strictly increase{hint}")
    a = a[np.concatenate([[True], d != 0])]
    T = se3_from_quat_trans(quat_xyzw_to_wxyz(a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1, keepdims=True)), a[:, 1:4])
    return a[:, 0].copy(), T


def write_tum_trajectory(path: str | Path, t: np.ndarray, T: np.ndarray, header: str | None = None,
                         time_format: str = "%.6f") -> None:
    """Write poses T [N, 4, 4] (T_world_cam) at times t [N] seconds in TUM format.

    Translation and quaternion get 9 decimals so a round trip is exact to ~1e-9 (the
    tests demand 1e-6); timestamps default to TUM's 6 decimals (1 us). The quaternion is
    written with qw >= 0.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (len(t), 4, 4):
        raise ValueError(f"write_tum_trajectory: T must be [{len(t)}, 4, 4] to match t, got {T.shape}")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(t))):
        raise ValueError("write_tum_trajectory: t and T must be finite")
    q = quat_wxyz_to_xyzw(rotmat_to_quat(T[:, :3, :3]))
    out = [f"# {h}" for h in (header or "").splitlines()]
    out.append("# timestamp tx ty tz qx qy qz qw")
    for ti, Ti, qi in zip(t, T, q):
        vals = " ".join(f"{v:.9f}" for v in (*Ti[:3, 3], *qi))
        out.append(f"{time_format % ti} {vals}")
    Path(path).write_text("\n".join(out) + "\n")


# ----------------------------------------------------------------------------- accelerometer


def read_tum_accelerometer_ns(path: str | Path) -> tuple[ImuSamples, np.ndarray]:
    """``accelerometer.txt`` -> (ImuSamples with gyro=None, exact t_ns [N] int64)."""
    path = Path(path)
    rows = list(iter_data_lines(path))
    for lineno, tok in rows:
        if len(tok) != 4:
            raise DatasetFormatError(path, lineno, f"expected 4 columns 'timestamp ax ay az', got {len(tok)}")
    lines = [r[0] for r in rows]
    t_ns = [parse_time_ns(path, ln, tok[0]) for ln, tok in rows]
    try:
        accel = np.asarray([tok[1:] for _, tok in rows], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        accel = np.asarray([[parse_float(path, ln, s, n) for s, n in zip(tok[1:], ("ax", "ay", "az"))]
                            for ln, tok in rows])
    bad = ~np.isfinite(accel)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DatasetFormatError(path, lines[r], f"{'xyz'[c]} acceleration {rows[r][1][c + 1]!r} is not finite")
    _check_increasing(path, lines, t_ns)
    ns = np.asarray(t_ns, dtype=np.int64)
    return ImuSamples(ns.astype(np.float64) / 1e9, accel, None), ns


def read_tum_accelerometer(path: str | Path) -> ImuSamples:
    """Read TUM's ``accelerometer.txt`` (m/s^2, Kinect accelerometer frame); gyro is None."""
    return read_tum_accelerometer_ns(path)[0]


def write_tum_accelerometer(path: str | Path, samples: ImuSamples, header: str = "accelerometer data") -> None:
    """Write ``timestamp ax ay az`` lines (timestamps to 1 ns, values at repr precision)."""
    head = "".join(f"# {h}\n" for h in header.splitlines()) + "# timestamp ax ay az\n"
    a = np.asarray(samples.accel, dtype=np.float64).tolist()
    body = "".join("%.9f %r %r %r\n" % (t, *row) for t, row in zip(np.asarray(samples.t, np.float64).tolist(), a))
    Path(path).write_text(head + body)


# ----------------------------------------------------------------------------- association


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = 0.02, offset: float = 0.0) -> list[tuple[int, int]]:
    """Match two timestamp lists one-to-one, as TUM's ``associate.py`` does.

    Candidate pairs are those with |t_a - (t_b + offset)| < max_dt; they are taken
    greedily in order of increasing difference, each index used at most once. Returns
    (i, j) index pairs sorted by i. Both inputs must be sorted.
    """
    t_a = np.asarray(t_a, dtype=np.float64)
    t_b = np.asarray(t_b, dtype=np.float64) + offset
    cands: list[tuple[float, int, int]] = []
    for i, ta in enumerate(t_a):
        lo = np.searchsorted(t_b, ta - max_dt, side="left")
        hi = np.searchsorted(t_b, ta + max_dt, side="right")
        for j in range(lo, hi):
            d = abs(ta - t_b[j])
            if d < max_dt:
                cands.append((d, i, j))
    cands.sort()
    used_a, used_b, out = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    out.sort()
    return out
