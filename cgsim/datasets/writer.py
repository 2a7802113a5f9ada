"""``DatasetWriter``: record one agent's stream as a TUM RGB-D + EuRoC IMU folder.

Images are flushed to disk as frames arrive (a long run never holds them in memory);
the text indices are written at ``close()``, each to a temporary name and then renamed,
so a folder either has a complete rgb.txt or none at all.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

import cgsim
from cgsim.types import CameraIntrinsics, ImuNoise, ImuSamples

from .calib import DEFAULT_DEPTH_SCALE, REQUIRED_KEYS, Calibration, write_calib
from .euroc import write_euroc_imu
from .tum import format_time, parse_time_ns, write_tum_accelerometer, write_tum_list, write_tum_trajectory

_UINT16_MAX = 65535


def encode_depth(depth: np.ndarray, scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """Metric z-depth [H, W] float metres -> uint16 PNG units (``round(d * scale)``).

    Values that do not fit — non-finite, <= 0, or beyond 65535 / scale (13.107 m at
    TUM's 5000) — become 0, TUM's "no depth", rather than being clipped to the far
    limit: a clipped value would be a confident wrong depth, 0 is an honest unknown.
    """
    d = np.asarray(depth, dtype=np.float64) * scale
    with np.errstate(invalid="ignore"):
        q = np.rint(d)
        bad = ~np.isfinite(d) | (q <= 0) | (q > _UINT16_MAX)
    q[bad] = 0
    return q.astype(np.uint16)


def depth_scale_for_range(max_depth_m: float) -> float:
    """Depth PNG units per metre for a scene whose depths reach ``max_depth_m``.

    TUM's 5000 (0.2 mm steps) stores at most 13.107 m. A larger scene (the hall, 24 x 34 x 9 m)
    would lose every far wall to "no depth", and a map of the floor alone tracks badly, so such
    a scene is written at 1000 units per metre (1 mm steps, up to 65.5 m: the millimetre
    convention of ScanNet and Kinect recordings), or coarser if even that does not reach.
    The scale is recorded in calib.yaml (``depth_scale``), which our reader honours; a TUM tool
    that assumes 5000 must be given the recorded value (ORB-SLAM's ``DepthMapFactor``).
    """
    if not np.isfinite(max_depth_m) or max_depth_m <= 0:
        raise ValueError(f"depth_scale_for_range: max_depth_m must be a positive number, got {max_depth_m!r}")
    for scale in (DEFAULT_DEPTH_SCALE, 1000.0):
        if max_depth_m <= _UINT16_MAX / scale:
            return scale
    return float(np.floor(_UINT16_MAX / max_depth_m * 10.0) / 10.0)


def scene_depth_scale(model) -> float:
    """:func:`depth_scale_for_range` of a compiled MuJoCo scene: its depths are bounded by the
    diagonal of the scene's bounding box, twice ``model.stat.extent``."""
    return depth_scale_for_range(2.0 * float(model.stat.extent))


class DatasetWriter:
    """Write frames and IMU samples of one agent into ``dir`` (layout in docs/datasets.md).

    Use as a context manager; leaving the block (normally or by an exception) calls
    ``close()``, so every frame added before a crash stays readable. Frame timestamps are
    stored with 6 decimals (1 us) — the TUM file-name convention — and IMU timestamps as
    integer nanoseconds; two frames closer than 1 us are rejected.
    """

    def __init__(self, dir: str | Path, intrinsics: CameraIntrinsics, T_cam_imu: np.ndarray,
                 imu_noise: ImuNoise, extra_calib: dict | None = None, overwrite: bool = False):
        self.root = Path(dir)
        clash = set(extra_calib or {}) & set(REQUIRED_KEYS)
        if clash:
            raise ValueError(f"extra_calib must not set {sorted(clash)}: pass them as arguments")
        extra = {"depth_scale": DEFAULT_DEPTH_SCALE, "cgsim_version": cgsim.__version__}
        extra.update(extra_calib or {})
        # Validate the calibration now: a bad T_cam_imu should fail before hours of frames.
        self._calib = Calibration.from_dict(
            Calibration(intrinsics, np.asarray(T_cam_imu, dtype=np.float64), imu_noise, extra).to_dict(),
            source="DatasetWriter calibration")
        self._scale = self._calib.depth_scale
        if (self.root / "rgb.txt").exists():
            if not overwrite:
                raise FileExistsError(f"{self.root / 'rgb.txt'} exists; pass overwrite=True to replace the recording")
            # replace means replace: no image or IMU file of the old recording stays behind
            # (a longer old run would leave PNGs that no index names)
            import shutil

            for sub in ("rgb", "depth", "imu0", "mav0"):
                if (self.root / sub).is_dir():
                    shutil.rmtree(self.root / sub)
            for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "accelerometer.txt"):
                (self.root / name).unlink(missing_ok=True)
        (self.root / "rgb").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(exist_ok=True)
        self._rgb: list[tuple[float, str]] = []
        self._depth: list[tuple[float, str]] = []
        self._gt_t: list[float] = []
        self._rgb_ns: list[int] = []  # each frame's stamp as stored (ns), for the EuRoC view
        self._gt_ns: list[int] = []
        self._gt_T: list[np.ndarray] = []
        self._last_ns: int | None = None
        self._imu: list[ImuSamples] = []
        self._imu_last_t = -np.inf
        self._imu_gyro: bool | None = None
        self.closed = False

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._rgb)

    def add_frame(self, t: float, rgb: np.ndarray, depth: np.ndarray | None = None,
                  T_world_cam: np.ndarray | None = None) -> None:
        """Add a frame at time t (s): rgb [H, W, 3] uint8 RGB, depth [H, W] float metres
        z-depth (0 = unknown) or None, T_world_cam [4, 4] ground truth or None."""
        self._check_open()
        h, w = self._calib.intrinsics.height, self._calib.intrinsics.width
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (h, w, 3):
            raise ValueError(f"add_frame: rgb must be uint8 [{h}, {w}, 3], got {rgb.dtype} {rgb.shape}")
        if depth is not None:
            depth = np.asarray(depth)
            if depth.shape != (h, w) or not np.issubdtype(depth.dtype, np.floating):
                raise ValueError(f"add_frame: depth must be float [{h}, {w}] metres, got {depth.dtype} {depth.shape}")
        if T_world_cam is not None:
            T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
            if T_world_cam.shape != (4, 4) or not np.all(np.isfinite(T_world_cam)):
                raise ValueError(f"add_frame: T_world_cam must be a finite [4, 4], got shape {T_world_cam.shape}")
        ts = format_time(float(t))
        ns = parse_time_ns("add_frame", None, ts)
        if self._last_ns is not None and ns <= self._last_ns:
            raise ValueError(f"add_frame: t={t!r} is not at least 1 us after the previous frame"
                             f" ({self._rgb[-1][0]!r}); frame times are stored to 1 us")
        rgb_name = f"rgb/{ts}.png"
        self._imwrite(rgb_name, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        if depth is not None:
            depth_name = f"depth/{ts}.png"
            self._imwrite(depth_name, encode_depth(depth, self._scale))
        # Only now, with every PNG of the frame on disk, does the frame enter the indices.
        self._last_ns = ns
        self._rgb.append((float(t), rgb_name))
        self._rgb_ns.append(ns)
        if depth is not None:
            self._depth.append((float(t), depth_name))
        if T_world_cam is not None:
            self._gt_t.append(float(t))
            self._gt_ns.append(ns)
            self._gt_T.append(T_world_cam)

    def add_imu(self, samples: ImuSamples) -> None:
        """Append IMU samples (IMU frame; t increasing and after any earlier samples)."""
        self._check_open()
        if len(samples) == 0:
            return
        t = np.asarray(samples.t, dtype=np.float64)
        if np.any(np.diff(t) <= 0) or t[0] <= self._imu_last_t:
            raise ValueError("add_imu: sample times must strictly increase, also across calls")
        has_gyro = samples.gyro is not None
        if self._imu_gyro is not None and has_gyro != self._imu_gyro:
            raise ValueError("add_imu: every batch must have gyro, or none may (mixed gyro/None batches)")
        self._imu_gyro = has_gyro
        self._imu_last_t = float(t[-1])
        self._imu.append(ImuSamples(t.copy(), np.array(samples.accel, dtype=np.float64),
                                    None if not has_gyro else np.array(samples.gyro, dtype=np.float64)))

    def discard(self) -> None:
        """Close a writer that never got a frame (the run failed first) without writing a
        recording: no header-only rgb.txt that would make the folder look recorded and
        refuse the next try. Only the empty folders this writer made are removed."""
        if self.closed:
            return
        if self._rgb:
            raise RuntimeError(f"{self.root}: discard() after {len(self._rgb)} frames; close() keeps them")
        self.closed = True
        for d in (self.root / "rgb", self.root / "depth", self.root):
            try:
                d.rmdir()  # only when empty: nothing anyone else wrote goes
            except OSError:
                pass

    def close(self) -> None:
        """Write rgb.txt, depth.txt, groundtruth.txt, accelerometer.txt, imu0/data.csv, calib.yaml."""
        if self.closed:
            return
        self.closed = True
        r = self.root
        self._atomic(r / "calib.yaml", lambda p: write_calib(p, self._calib))
        imu = None
        if self._imu:
            imu = ImuSamples(np.concatenate([s.t for s in self._imu]), np.concatenate([s.accel for s in self._imu]),
                             np.concatenate([s.gyro for s in self._imu]) if self._imu_gyro else None)
            # three '#' lines, as TUM's own files have (tools that skip exactly three stay right)
            self._atomic(r / "accelerometer.txt", lambda p: write_tum_accelerometer(
                p, imu, f"accelerometer data (cgsim), m/s^2 in the IMU frame\nwritten by cgsim {cgsim.__version__}"))
            if imu.gyro is not None:
                (r / "imu0").mkdir(exist_ok=True)
                self._atomic(r / "imu0" / "data.csv", lambda p: write_euroc_imu(p, imu))
        if self._gt_t:
            self._atomic(r / "groundtruth.txt", lambda p: write_tum_trajectory(
                p, np.asarray(self._gt_t), np.stack(self._gt_T),
                header=f"ground truth trajectory (cgsim), T_world_cam\nwritten by cgsim {cgsim.__version__}"))
        if self._depth:
            self._atomic(r / "depth.txt", lambda p: write_tum_list(
                p, [x[0] for x in self._depth], [x[1] for x in self._depth], f"depth maps (uint16, {self._scale:g} per metre, 0 = unknown)\nwritten by cgsim {cgsim.__version__}\ntimestamp filename"))
        else:  # an RGB-only recording (--no-depth): no empty depth/ or header-only depth.txt
            try:
                (r / "depth").rmdir()
            except OSError:
                pass
        # rgb.txt last of the TUM files: its presence is what marks the folder as a complete recording.
        self._atomic(r / "rgb.txt", lambda p: write_tum_list(
            p, [x[0] for x in self._rgb], [x[1] for x in self._rgb], f"color images\nwritten by cgsim {cgsim.__version__}\ntimestamp filename"))
        # the EuRoC / ASL view (mav0/: hard links, no extra disk) for VIO code that reads EuRoC; it is
        # derived from the files above, so a failure here costs the view, never the recording
        from .euroc_view import write_euroc_view

        try:
            write_euroc_view(r, self._calib, list(zip(self._rgb_ns, (name for _, name in self._rgb))),
                             (r / "imu0" / "data.csv", np.round(imu.t * 1e9).astype(np.int64))
                             if imu is not None and imu.gyro is not None else None,
                             (np.array(self._gt_ns, dtype=np.int64), np.stack(self._gt_T)) if self._gt_t else None)
        except OSError as exc:
            warnings.warn(f"{r / 'mav0'}: the EuRoC view was not written ({exc}); the TUM recording is complete")

    # ------------------------------------------------------------------ helpers

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError(f"DatasetWriter for {self.root} is closed")

    def _imwrite(self, name: str, img: np.ndarray) -> None:
        path = self.root / name
        if not cv2.imwrite(str(path), img):
            raise OSError(f"cv2.imwrite failed for {path}")

    @staticmethod
    def _atomic(path: Path, write: Callable[[Path], None]) -> None:
        tmp = path.with_name(path.name + ".tmp")
        write(tmp)
        os.replace(tmp, path)
