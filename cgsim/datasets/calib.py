"""``calib.yaml``: camera intrinsics, camera-IMU extrinsics and IMU noise of one agent.

Required keys: ``K`` (3x3 list of lists, pixels), ``T_cam_imu`` (4x4 rigid, maps IMU
coordinates into the OpenCV camera frame), ``width``, ``height`` (pixels), ``imu_noise``
(mapping with gyro_noise_density, gyro_random_walk, accel_noise_density,
accel_random_walk in Kalibr units). Optional keys with checked types are listed in
``OPTIONAL_KEYS``; any other key is kept untouched in ``Calibration.extra``.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cgsim.types import CameraIntrinsics, ImuNoise

from .errors import DatasetFormatError

REQUIRED_KEYS = ("K", "T_cam_imu", "width", "height", "imu_noise")
#: Largest image side a calibration may give (a typo'd width would otherwise allocate GiBs).
MAX_IMAGE_SIDE = 16384
IMU_NOISE_KEYS = tuple(f.name for f in fields(ImuNoise))
#: Optional keys and the check applied to each: "pos" positive number, "num" any finite
#: number, "str", "int". Keys not named here are kept without checks.
OPTIONAL_KEYS = {
    "imu_rate_hz": "pos", "time_offset_s": "num", "fps": "pos", "depth_scale": "pos",
    "scene": "str", "profile": "str", "seed": "int", "cgsim_version": "str",
}
DEFAULT_DEPTH_SCALE = 5000.0

_RIGID_TOL = 1e-6


@dataclass(frozen=True, slots=True)
class Calibration:
    """A validated calib.yaml. ``extra`` holds every key other than the five required ones."""

    intrinsics: CameraIntrinsics
    T_cam_imu: np.ndarray
    imu_noise: ImuNoise
    extra: dict = field(default_factory=dict)

    @property
    def depth_scale(self) -> float:
        """Depth PNG units per metre (TUM: 5000)."""
        return float(self.extra.get("depth_scale", DEFAULT_DEPTH_SCALE))

    def to_dict(self) -> dict:
        """Plain-Python mapping as written to calib.yaml (lists, floats, ints, strings)."""
        d = {
            "K": self.intrinsics.K.tolist(),
            "width": int(self.intrinsics.width),
            "height": int(self.intrinsics.height),
            "T_cam_imu": np.asarray(self.T_cam_imu, dtype=np.float64).tolist(),
            "imu_noise": {k: float(getattr(self.imu_noise, k)) for k in IMU_NOISE_KEYS},
        }
        d.update({k: _to_plain(v) for k, v in self.extra.items()})
        return d

    @classmethod
    def from_dict(cls, d: Any, source: str | Path = "<calib>", key_lines: dict[str, int] | None = None) -> "Calibration":
        """Validate a calib mapping; errors name ``source``, the key and its line."""
        lines = key_lines or {}

        def fail(key: str | None, msg: str):
            raise DatasetFormatError(source, lines.get(key) if key else None, f"key {key!r}: {msg}" if key else msg)

        if not isinstance(d, dict):
            fail(None, f"top level must be a mapping of keys, got {type(d).__name__}")
        for k in REQUIRED_KEYS:
            if k not in d:
                fail(None, f"missing required key {k!r} (required: {', '.join(REQUIRED_KEYS)})")
        width = _int(d["width"], lambda m: fail("width", m), positive=True)
        height = _int(d["height"], lambda m: fail("height", m), positive=True)
        for key, v in (("width", width), ("height", height)):
            if v > MAX_IMAGE_SIDE:
                fail(key, f"{v} pixels is more than any camera has (at most {MAX_IMAGE_SIDE})")
        K = _matrix(d["K"], 3, 3, lambda m: fail("K", m))
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            fail("K", f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        # a field of view between ~0.01 and ~179.9 degrees across the image
        for name, f, side in (("fx", K[0, 0], width), ("fy", K[1, 1], height)):
            if not side / 1e4 < f < side * 1e4:
                fail("K", f"{name}={f:g} is not a focal length for a {side}-pixel side (field of view "
                          f"{np.degrees(2 * np.arctan(side / (2 * f))):.3g} deg)")
        if not (-width <= K[0, 2] <= 2 * width and -height <= K[1, 2] <= 2 * height):
            fail("K", f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) is far outside the {width}x{height} image")
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            fail("K", "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        T = _matrix(d["T_cam_imu"], 4, 4, lambda m: fail("T_cam_imu", m))
        _check_rigid(T, lambda m: fail("T_cam_imu", m))
        noise = d["imu_noise"]
        if not isinstance(noise, dict):
            fail("imu_noise", f"must be a mapping with {', '.join(IMU_NOISE_KEYS)}")
        missing = [k for k in IMU_NOISE_KEYS if k not in noise]
        unknown = [k for k in noise if k not in IMU_NOISE_KEYS]
        if missing or unknown:
            fail("imu_noise", f"missing {missing}, unknown {unknown}; expected exactly {list(IMU_NOISE_KEYS)}")
        nv = {}
        for k in IMU_NOISE_KEYS:
            v = noise[k]
            if not _is_number(v) or not np.isfinite(v) or v < 0:
                fail("imu_noise", f"{k} must be a non-negative number, got {v!r}")
            nv[k] = float(v)
        extra = {k: v for k, v in d.items() if k not in REQUIRED_KEYS}
        for k, kind in OPTIONAL_KEYS.items():
            if k in extra:
                _check_optional(extra[k], kind, lambda m, k=k: fail(k, m))
        return cls(CameraIntrinsics.from_K(K, width, height), T, ImuNoise(**nv), extra)


def read_calib(path: str | Path) -> Calibration:
    """Read and validate ``calib.yaml``; DatasetFormatError names the file, key and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetFormatError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, None, f"cannot read as text: {e}") from None
    try:
        data = yaml.safe_load(text)
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise DatasetFormatError(path, None if mark is None else mark.line + 1, f"invalid YAML: {e}") from None
    key_lines = {}
    if isinstance(node, yaml.MappingNode):
        # Line numbers come from the node tree; safe_load alone forgets where keys were.
        key_lines = {k.value: k.start_mark.line + 1 for k, _ in node.value if isinstance(k, yaml.ScalarNode)}
    if data is None:
        raise DatasetFormatError(path, None, "empty file")
    return Calibration.from_dict(data, path, key_lines)


def write_calib(path: str | Path, calib: Calibration) -> None:
    """Write ``calib`` as YAML; floats use repr so read_calib returns identical values."""
    d = calib.to_dict()
    # Validate what we are about to write so a bad extra never produces an unreadable file.
    Calibration.from_dict(d, path)
    text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=1000)
    Path(path).write_text(text)


# ----------------------------------------------------------------------------- helpers


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _int(v: Any, fail, positive: bool) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        fail(f"must be an integer, got {v!r}")
    if positive and v <= 0:
        fail(f"must be positive, got {v}")
    return int(v)


def _matrix(v: Any, rows: int, cols: int, fail) -> np.ndarray:
    if not (isinstance(v, list) and len(v) == rows and all(isinstance(r, list) and len(r) == cols for r in v)):
        fail(f"must be a {rows}x{cols} list of lists of numbers")
    if not all(_is_number(x) for r in v for x in r):
        fail(f"entries must be numbers, got {v!r}")
    m = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        fail("entries must be finite")
    return m


def _check_rigid(T: np.ndarray, fail) -> None:
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOL):
        fail(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=_RIGID_TOL) or np.linalg.det(R) < 0:
        fail("rotation block is not a proper rotation (R^T R != I or det < 0)")


def _check_optional(v: Any, kind: str, fail) -> None:
    if kind in ("pos", "num"):
        if not _is_number(v) or not np.isfinite(v):
            fail(f"must be a number, got {v!r}")
        if kind == "pos" and v <= 0:
            fail(f"must be positive, got {v!r}")
    elif kind == "str" and not isinstance(v, str):
        fail(f"must be a string, got {v!r}")
    elif kind == "int" and (isinstance(v, bool) or not isinstance(v, numbers.Integral)):
        fail(f"must be an integer, got {v!r}")


def _to_plain(v: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain Python, so yaml.safe_dump accepts them."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _to_plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_to_plain(x) for x in v]
    return v
