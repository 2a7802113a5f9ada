"""``Sequence``: one agent's recorded stream (our folders or real TUM RGB-D), read lazily.

What an agent may see comes out of ``frames()`` (images and IMU); ground truth (poses,
depth, K) only out of ``ground_truth(i)`` / ``gt_poses``, so the two never mix.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from cgsim.geometry import interpolate_poses
from cgsim.types import CameraIntrinsics, Frame, GroundTruth, ImuNoise, ImuSamples

from .calib import DEFAULT_DEPTH_SCALE, Calibration, read_calib
from .errors import DatasetFormatError
from .euroc import read_euroc_imu_ns
from .tum import TumList, associate, read_tum_accelerometer_ns, read_tum_list, read_tum_trajectory, tum_camera_for

#: A ground-truth sample this close to a frame time counts as taken at that frame.
_EXACT_DT = 1e-6


class Sequence:
    """A recorded sequence: N frames with timestamps, IMU, calibration and ground truth.

    Built by :func:`load_sequence`. Images are read from disk only when a frame is asked
    for. Attributes:

    - ``root``: the folder; ``intrinsics``: CameraIntrinsics; ``calib``: the calibration as
      a plain dict (calib.yaml keys, or the assumed values for a real TUM folder).
    - ``T_cam_imu`` [4, 4]: IMU frame to camera frame. ``T_cam_imu_known`` is False when
      the folder did not say (real TUM): it is then the identity, and wrong.
    - ``imu_noise``: ImuNoise; ``imu_noise_known`` False when defaults were assumed.
    - ``imu``: every IMU sample in the folder (``gyro`` None for accelerometer-only data).
    - ``timestamps`` [N] s; ``gt_poses`` [N, 4, 4] T_world_cam, ``gt_valid`` [N] bool. Frames
      without ground truth hold the identity in ``gt_poses`` (never NaN), so always mask
      with ``gt_valid``.
    - ``notes``: human-readable list of every assumption made while loading.
    """

    def __init__(self, root: Path, calibration: Calibration, calib: dict, rgb: TumList,
                 depth_paths: list[Path | None], depth_lines: list[int | None], imu: ImuSamples,
                 imu_ns: np.ndarray, gt_poses: np.ndarray, gt_valid: np.ndarray,
                 T_cam_imu_known: bool, imu_noise_known: bool, notes: list[str]):
        self.root = root
        self.intrinsics: CameraIntrinsics = calibration.intrinsics
        self.T_cam_imu: np.ndarray = calibration.T_cam_imu
        self.imu_noise: ImuNoise = calibration.imu_noise
        self.depth_scale: float = calibration.depth_scale
        self.calib = calib
        self.T_cam_imu_known = T_cam_imu_known
        self.imu_noise_known = imu_noise_known
        self.notes = notes
        self.imu = imu
        self.timestamps: np.ndarray = rgb.t
        self.gt_poses = gt_poses
        self.gt_valid = gt_valid
        self.rgb_paths = [root / f for f in rgb.files]
        self.depth_paths = depth_paths
        self._rgb = rgb
        self._depth_lines = depth_lines
        # Sample k of frame i is imu[_bounds[i]:_bounds[i+1]]: t_prev < t_imu <= t_frame,
        # compared in exact integer nanoseconds so a sample stamped at a frame time lands
        # in that frame whatever float rounding did to either timestamp.
        b = np.searchsorted(imu_ns, rgb.t_ns, side="right")
        self._bounds = np.concatenate([[0], b]).astype(np.int64)

    @property
    def camera_time_sync(self) -> dict | None:
        """The camera clock's error against the IMU's ({"offset_s", "drift_ppm"}) when a realism
        preset stamped the frames on its own clock (calib.yaml ``realism.camera.time_sync``), else
        None. See cgsim.eval.camera_stamps_to_imu_clock."""
        return ((self.calib.get("realism") or {}).get("camera") or {}).get("time_sync")

    def __len__(self) -> int:
        return len(self.rgb_paths)

    def __repr__(self) -> str:
        return (f"Sequence({str(self.root)!r}, frames={len(self)}, imu={len(self.imu)}, "
                f"gyro={self.imu.gyro is not None}, gt={int(self.gt_valid.sum())}/{len(self)})")

    # ------------------------------------------------------------------ agent-visible

    def rgb(self, i: int) -> np.ndarray:
        """Colour image of frame i, [H, W, 3] uint8 RGB, read from its PNG now."""
        path = self.rgb_paths[i]
        where = f"listed in {self._rgb.path.name} line {self._rgb.lines[i]}"
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetFormatError(path, None, f"cannot read or decode image ({where})")
        h, w = self.intrinsics.height, self.intrinsics.width
        if img.shape[:2] != (h, w):
            raise DatasetFormatError(path, None, f"image is {img.shape[1]}x{img.shape[0]}, calibration says {w}x{h}"
                                     f" ({where})")
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    def imu_between(self, i: int) -> ImuSamples:
        """IMU samples delivered with frame i: t_prev_frame < t <= t_frame (frame 0: all up to it)."""
        a, b = int(self._bounds[i]), int(self._bounds[i + 1])
        s = self.imu
        return ImuSamples(s.t[a:b].copy(), s.accel[a:b].copy(), None if s.gyro is None else s.gyro[a:b].copy())

    def frame(self, i: int) -> Frame:
        """Frame i as an agent sees it (image and IMU, no ground truth)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a sequence of {len(self)} frames")
        i %= len(self)
        return Frame(i, float(self.timestamps[i]), self.rgb(i), self.imu_between(i))

    def frames(self) -> Iterator[Frame]:
        """Every frame in time order. IMU samples after the last frame are not delivered."""
        for i in range(len(self)):
            yield self.frame(i)

    # ------------------------------------------------------------------ ground truth

    def depth(self, i: int) -> np.ndarray | None:
        """Metric z-depth of frame i, [H, W] float32 metres (0 = unknown); None if none recorded."""
        path = self.depth_paths[i]
        if path is None:
            return None
        where = f"listed in depth.txt line {self._depth_lines[i]}"
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetFormatError(path, None, f"cannot read or decode depth PNG ({where})")
        h, w = self.intrinsics.height, self.intrinsics.width
        if img.dtype != np.uint16 or img.ndim != 2:
            raise DatasetFormatError(path, None, f"depth PNG must be single-channel uint16, got {img.dtype}"
                                     f" with shape {img.shape} ({where})")
        if img.shape != (h, w):
            raise DatasetFormatError(path, None, f"depth PNG is {img.shape[1]}x{img.shape[0]}, calibration says"
                                     f" {w}x{h} ({where})")
        return (img.astype(np.float32) / np.float32(self.depth_scale)).astype(np.float32)

    def ground_truth(self, i: int) -> GroundTruth:
        """Ground truth of frame i: T_world_cam [4, 4], depth [H, W] float32 m (or None), K [3, 3].

        ``extra["pose_valid"]`` is False when no ground-truth pose covers this frame; the
        pose is then the identity placeholder (see ``gt_valid``).
        """
        return GroundTruth(self.gt_poses[i].copy(), self.depth(i), self.intrinsics.K,
                           {"pose_valid": bool(self.gt_valid[i]), "t": float(self.timestamps[i])})


def load_sequence(path: str | Path, intrinsics: CameraIntrinsics | None = None, max_dt: float = 0.02) -> Sequence:
    """Open an agent folder written by DatasetWriter, or a real TUM RGB-D sequence.

    Intrinsics come from ``intrinsics`` if given, else calib.yaml, else TUM's published
    table chosen by a ``freiburg1/2/3`` (or ``fr1/2/3``) folder name. Depth images are
    associated to rgb frames as TUM's associate.py does (nearest, one-to-one, |dt| <
    max_dt). A frame gets a ground-truth pose when a groundtruth.txt sample is within 1 us
    of it, or when it lies between two samples both within ``max_dt``
    (interpolated: linear translation, slerp rotation). IMU: imu0/data.csv (EuRoC,
    gyro + accel) if present, else accelerometer.txt (gyro None), else none.
    Raises DatasetFormatError naming the file (and line) for any malformed input.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetFormatError(root, None, "not a folder")
    rgb_txt = root / "rgb.txt"
    if not rgb_txt.is_file():
        empty = not any(root.iterdir())
        agents = sorted(p.name for p in root.glob("*/rgb.txt") for p in [p.parent])
        hint = (f"; this looks like a `cgsim dataset --out` folder: pass one agent's folder, e.g. "
                f"{root / agents[0]}" if agents else "")
        raise DatasetFormatError(rgb_txt, None, ("folder is empty; " if empty else "") +
                                 "rgb.txt not found (expected TUM RGB-D layout: rgb.txt, rgb/, depth.txt, ...)" + hint)
    notes: list[str] = []

    calibration, calib, T_known, noise_known = _load_calibration(root, intrinsics, notes)

    rgb = read_tum_list(rgb_txt)
    if len(rgb) == 0:
        raise DatasetFormatError(rgb_txt, None, "lists no frames")
    _check_files_exist(root, rgb)

    depth_paths: list[Path | None] = [None] * len(rgb)
    depth_lines: list[int | None] = [None] * len(rgb)
    if (root / "depth.txt").is_file():
        dl = read_tum_list(root / "depth.txt")
        _check_files_exist(root, dl)
        for i, j in associate(rgb.t, dl.t, max_dt):
            depth_paths[i] = root / dl.files[j]
            depth_lines[i] = dl.lines[j]
        if len(dl) and not any(p is not None for p in depth_paths):
            notes.append(f"depth.txt: no depth image within {max_dt} s of any rgb frame")
    else:
        notes.append("no depth.txt: ground truth has no depth")

    if (root / "imu0" / "data.csv").is_file():
        imu, imu_ns = read_euroc_imu_ns(root / "imu0" / "data.csv")
    elif (root / "accelerometer.txt").is_file():
        imu, imu_ns = read_tum_accelerometer_ns(root / "accelerometer.txt")
        notes.append("IMU from accelerometer.txt: no gyroscope (gyro is None)")
    else:
        imu, imu_ns = ImuSamples.empty(with_gyro=False), np.zeros(0, dtype=np.int64)
        notes.append("no IMU data (neither imu0/data.csv nor accelerometer.txt)")

    gt_poses = np.repeat(np.eye(4)[None], len(rgb), axis=0)
    gt_valid = np.zeros(len(rgb), dtype=bool)
    if (root / "groundtruth.txt").is_file():
        # Real TUM fr2/desk repeats a timestamp (printed to 0.1 ms); the first one is kept.
        gt_t, gt_T = read_tum_trajectory(root / "groundtruth.txt", duplicates="first")
        gt_valid = _gt_coverage(gt_t, rgb.t, max_dt)
        if gt_valid.any():
            gt_poses[gt_valid] = interpolate_poses(gt_t, gt_T, rgb.t[gt_valid])
        if not gt_valid.all():
            notes.append(f"{int((~gt_valid).sum())} of {len(rgb)} frames have no ground-truth pose")
    else:
        notes.append("no groundtruth.txt: no ground-truth poses")

    return Sequence(root, calibration, calib, rgb, depth_paths, depth_lines, imu, imu_ns, gt_poses, gt_valid,
                    T_known, noise_known, notes)


def _load_calibration(root: Path, intrinsics: CameraIntrinsics | None,
                      notes: list[str]) -> tuple[Calibration, dict, bool, bool]:
    calib_path = root / "calib.yaml"
    if calib_path.is_file():
        cal = read_calib(calib_path)
        if intrinsics is not None:
            notes.append("intrinsics given by the caller override calib.yaml")
            cal = Calibration(intrinsics, cal.T_cam_imu, cal.imu_noise, cal.extra)
        return cal, cal.to_dict(), True, True
    extra: dict = {"depth_scale": DEFAULT_DEPTH_SCALE}
    if intrinsics is None:
        found = tum_camera_for(root.resolve().name)
        if found is None:
            raise DatasetFormatError(calib_path, None, "not found, and the folder name does not name a TUM camera"
                                     " (freiburg1/2/3): write a calib.yaml with K, width, height, T_cam_imu and imu_noise "
                                     "(docs/datasets.md), or from Python pass intrinsics= to load_sequence")
        key, intrinsics, dist = found
        extra.update({"tum_camera": key, "distortion": dist})
        notes.append(f"intrinsics: TUM's published {key} values (images are not undistorted: distortion {dist})")
    notes.append("T_cam_imu unknown: identity assumed")
    notes.append("IMU noise unknown: cgsim defaults assumed")
    cal = Calibration(intrinsics, np.eye(4), ImuNoise(), extra)
    return cal, cal.to_dict(), False, False


def _check_files_exist(root: Path, lst: TumList) -> None:
    # A cheap stat per entry at load time, so a missing image fails now with its line
    # rather than an hour into a run.
    for f, line in zip(lst.files, lst.lines):
        if not (root / f).is_file():
            raise DatasetFormatError(lst.path, line, f"file {f!r} does not exist")


def _gt_coverage(gt_t: np.ndarray, t: np.ndarray, max_dt: float) -> np.ndarray:
    """Which query times [M] have ground truth: an exact sample, or both brackets within max_dt."""
    if len(gt_t) == 0:
        return np.zeros(len(t), dtype=bool)
    right = np.searchsorted(gt_t, t, side="left")          # first sample >= t
    left = right - 1                                        # last sample < t
    has_r = right < len(gt_t)
    has_l = left >= 0
    dr = np.where(has_r, gt_t[np.minimum(right, len(gt_t) - 1)] - t, np.inf)
    dl = np.where(has_l, t - gt_t[np.maximum(left, 0)], np.inf)
    exact = (dr <= _EXACT_DT) | (dl <= _EXACT_DT)
    return exact | ((dr <= max_dt) & (dl <= max_dt))
