"""EuRoC MAV CSV formats: ``imu0/data.csv`` and the ground-truth state estimate.

- ``imu0/data.csv``: ``timestamp [ns], w_RS_S (rad/s) x y z, a_RS_S (m/s^2) x y z`` in
  the IMU (sensor, S) frame, timestamps integer nanoseconds.
- ``state_groundtruth_estimate0/data.csv``: ``timestamp, p_RS_R xyz [m], q_RS wxyz,
  v_RS_R xyz [m/s], b_w_RS_S xyz [rad/s], b_a_RS_S xyz [m/s^2]``. The pose is that of the
  IMU body S in the reference frame R (not the camera), and the quaternion is scalar
  first (w, x, y, z) — unlike TUM files.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cgsim.geometry import se3_from_quat_trans
from cgsim.types import ImuSamples

from .errors import DatasetFormatError
from .tum import INT64_NS_LIMIT, QUAT_NORM_TOL, _stripped_data_lines, parse_float

#: The exact header line EuRoC writes (and we write) at the top of imu0/data.csv.
EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")


#: Readings beyond these are not physical for a handheld device (a phone IMU saturates at about
#: 35 rad/s and 160 m/s^2): a unit mistake (deg/s, mg) or a corrupt line, named instead of integrated.
MAX_GYRO_RAD_S = 1.0e3
MAX_ACCEL_M_S2 = 1.0e4


def _iter_csv(path: Path):
    for lineno, line in _stripped_data_lines(path):
        yield lineno, [s.strip() for s in line.split(",")]


def _parse_ns(path: Path, lineno: int, token: str) -> int:
    # EuRoC timestamps are integer nanoseconds; a float here means the file was written
    # in seconds by mistake, which would silently scale time by 1e9.
    try:
        ns = int(token)
    except ValueError:
        raise DatasetFormatError(path, lineno, f"timestamp {token!r} is not an integer number of nanoseconds") from None
    if not -INT64_NS_LIMIT < ns < INT64_NS_LIMIT:
        raise DatasetFormatError(path, lineno, f"timestamp {token!r} ns does not fit in int64")
    return ns


def read_euroc_imu_ns(path: str | Path) -> tuple[ImuSamples, np.ndarray]:
    """``imu0/data.csv`` -> (ImuSamples in the IMU frame, exact t_ns [N] int64)."""
    path = Path(path)
    try:
        # numpy's C parser, ~5x faster than splitting in Python; on any complaint the
        # line-by-line path below re-reads the file to name the offending line.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # "input contained no data" for a header-only file
            ns_arr = np.loadtxt(path, dtype=np.int64, delimiter=",", comments="#", usecols=0, ndmin=1)
            v = np.loadtxt(path, dtype=np.float64, delimiter=",", comments="#", ndmin=2)
        if v.shape[1] != 7 or len(ns_arr) != len(v) or not np.all(np.isfinite(v)):
            raise ValueError("fall back")
        v = v[:, 1:]
    except (ValueError, OverflowError):
        ns_arr, v = _read_euroc_imu_slow(path)
    except OSError:
        raise DatasetFormatError(path, None, "file not found or unreadable") from None
    d = np.diff(ns_arr)
    if np.any(d <= 0):
        lines = [ln for ln, _ in _iter_csv(path)]
        r = int(np.argmax(d <= 0)) + 1
        kind = "duplicate" if d[r - 1] == 0 else "decreasing"
        raise DatasetFormatError(path, lines[r], f"{kind} timestamp (previous sample is line {lines[r - 1]})")
    gyro_bad = np.abs(v[:, 0:3]).max(axis=1, initial=0) > MAX_GYRO_RAD_S if len(v) else np.zeros(0, bool)
    accel_bad = np.abs(v[:, 3:6]).max(axis=1, initial=0) > MAX_ACCEL_M_S2 if len(v) else np.zeros(0, bool)
    if np.any(gyro_bad | accel_bad):
        r = int(np.argmax(gyro_bad | accel_bad))
        lines = [ln for ln, _ in _iter_csv(path)]
        what = (f"angular rate {np.abs(v[r, 0:3]).max():g} rad/s (above {MAX_GYRO_RAD_S:g})" if gyro_bad[r] else
                f"acceleration {np.abs(v[r, 3:6]).max():g} m/s^2 (above {MAX_ACCEL_M_S2:g})")
        raise DatasetFormatError(path, lines[r], f"{what} is no IMU reading: wrong units or a corrupt line?")
    return ImuSamples(ns_arr.astype(np.float64) / 1e9, v[:, 3:6].copy(), v[:, 0:3].copy()), ns_arr


def _read_euroc_imu_slow(path: Path) -> tuple[np.ndarray, np.ndarray]:
    names = ("w_x", "w_y", "w_z", "a_x", "a_y", "a_z")
    ns, vals = [], []
    for lineno, tok in _iter_csv(path):
        if len(tok) != 7:
            raise DatasetFormatError(path, lineno, f"expected 7 comma-separated columns (timestamp, 3 gyro, 3 accel),"
                                     f" got {len(tok)}")
        ns.append(_parse_ns(path, lineno, tok[0]))
        vals.append([parse_float(path, lineno, s, n) for s, n in zip(tok[1:], names)])
    return np.asarray(ns, dtype=np.int64), np.asarray(vals, dtype=np.float64).reshape(-1, 6)


def read_euroc_imu(path: str | Path) -> ImuSamples:
    """Read an EuRoC ``imu0/data.csv``: t [N] s, gyro [N, 3] rad/s, accel [N, 3] m/s^2."""
    return read_euroc_imu_ns(path)[0]


def write_euroc_imu(path: str | Path, samples: ImuSamples) -> None:
    """Write ``samples`` (gyro required) as EuRoC CSV with the exact EuRoC header.

    Timestamps are rounded to integer nanoseconds; values use Python's repr, the
    shortest text that reads back to the identical float64.
    """
    if samples.gyro is None:
        raise ValueError("write_euroc_imu: EuRoC imu0/data.csv needs gyro samples, got gyro=None")
    t_ns = np.rint(np.asarray(samples.t, dtype=np.float64) * 1e9).astype(np.int64)
    v = np.concatenate([np.asarray(samples.gyro, np.float64), np.asarray(samples.accel, np.float64)], axis=1)
    # %r of a Python float is its repr; tolist() converts in bulk, far faster than per value.
    body = "".join("%d,%r,%r,%r,%r,%r,%r\n" % (ns, *row) for ns, row in zip(t_ns.tolist(), v.tolist()))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(EUROC_IMU_HEADER + "\n" + body)


@dataclass(frozen=True, slots=True)
class EurocGroundTruth:
    """EuRoC ``state_groundtruth_estimate0``: the IMU body's state in the reference frame.

    t [N] s; T_ref_imu [N, 4, 4]; velocity [N, 3] m/s in the reference frame;
    gyro_bias [N, 3] rad/s and accel_bias [N, 3] m/s^2 in the IMU frame (None when the
    file has only pose columns). For camera poses use ``T_ref_imu @ inv(T_cam_imu)``.
    """

    t: np.ndarray
    T_ref_imu: np.ndarray
    velocity: np.ndarray | None = None
    gyro_bias: np.ndarray | None = None
    accel_bias: np.ndarray | None = None


def read_euroc_groundtruth(path: str | Path) -> EurocGroundTruth:
    """Read EuRoC ground truth CSV (8 pose columns, or all 17 state columns).

    Quaternion columns are (w, x, y, z), as EuRoC writes them.
    """
    path = Path(path)
    t_ns, rows, ncols, prev_line = [], [], None, None
    for lineno, tok in _iter_csv(path):
        if len(tok) not in (8, 17):
            raise DatasetFormatError(path, lineno, f"expected 8 (timestamp, p xyz, q wxyz) or 17 (+ v, b_w, b_a)"
                                     f" columns, got {len(tok)}")
        if ncols is not None and len(tok) != ncols:
            raise DatasetFormatError(path, lineno, f"{len(tok)} columns where earlier lines have {ncols}")
        ncols = len(tok)
        ns = _parse_ns(path, lineno, tok[0])
        if t_ns and ns <= t_ns[-1]:
            raise DatasetFormatError(path, lineno, f"timestamp not after the previous line ({prev_line})")
        v = [parse_float(path, lineno, s, f"column {k + 2}") for k, s in enumerate(tok[1:])]
        q = np.asarray(v[3:7])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise DatasetFormatError(path, lineno, f"quaternion (q_RS w x y z) has norm {norm:.6g}, expected 1")
        v[3:7] = list(q / norm)
        t_ns.append(ns)
        rows.append(v)
        prev_line = lineno
    a = np.asarray(rows, dtype=np.float64).reshape(len(rows), (ncols or 8) - 1)
    t = np.asarray(t_ns, dtype=np.int64).astype(np.float64) / 1e9
    T = se3_from_quat_trans(a[:, 3:7], a[:, 0:3]) if len(a) else np.zeros((0, 4, 4))
    if ncols == 17:
        return EurocGroundTruth(t, T, a[:, 7:10].copy(), a[:, 10:13].copy(), a[:, 13:16].copy())
    return EurocGroundTruth(t, T)
