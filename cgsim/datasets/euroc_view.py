"""The EuRoC / ASL view of an agent folder: ``mav0/`` beside the TUM files.

VIO code reads EuRoC sequences, not TUM RGB-D folders: ORB-SLAM3's ``*_euroc`` examples,
OpenVINS and VINS-Fusion configs, Kalibr, evo's ``euroc`` format. Each expects::

    mav0/cam0/data/<t_ns>.png             the images, named by their integer-nanosecond stamp
    mav0/cam0/data.csv                    #timestamp [ns],filename
    mav0/cam0/sensor.yaml                 T_BS (camera -> body), rate_hz, resolution,
                                          camera_model, intrinsics [fu fv cu cv], distortion
    mav0/imu0/data.csv                    the EuRoC IMU CSV (the agent folder's imu0/data.csv)
    mav0/imu0/sensor.yaml                 T_BS, rate_hz and the four Kalibr noise densities
    mav0/state_groundtruth_estimate0/data.csv
                                          the body's (IMU's) pose: p_RS_R xyz, q_RS wxyz

Beside them, in Kalibr's own formats (what OpenVINS, VINS-Fusion and Basalt configs are made
from): ``mav0/camchain-imucam.yaml`` (``cam0``: ``T_cam_imu``, pinhole intrinsics, zero radtan
distortion, resolution and ``timeshift_cam_imu``, the camera-IMU clock offset, which EuRoC's
sensor.yaml has no field for) and ``mav0/imu.yaml`` (the four noise densities, update_rate).

The body frame is the IMU's, as in EuRoC, so ``cam0`` ``T_BS`` is ``T_imu_cam`` (the inverse
of calib.yaml's ``T_cam_imu``) and ``imu0`` ``T_BS`` is the identity. Images and the IMU CSV
are hard links to the TUM-layout files (a copy where the file system has no links), so the
view costs no disk space. Ground truth comes at the frames' stamps with pose columns only:
EuRoC's velocity and bias columns would need the simulator's state, and every reader named
above takes the 8 pose columns (so does :func:`cgsim.datasets.read_euroc_groundtruth`).
Images stay 3-channel colour (EuRoC's are grey; OpenCV readers convert either).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import yaml

from cgsim.geometry import rotmat_to_quat, se3_inverse

from .calib import Calibration

__all__ = ["write_euroc_view", "timeshift_cam_imu", "EUROC_CAM_HEADER", "EUROC_GT_HEADER"]

EUROC_CAM_HEADER = "#timestamp [ns],filename"
EUROC_GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], "
                   "q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []")


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # no hard links here (another device, a FAT stick): a copy
        shutil.copyfile(src, dst)


def _sensor_yaml(path: Path, fields: dict, T_BS: np.ndarray) -> None:
    # EuRoC's own layout: T_BS as an OpenCV-style matrix mapping (cols, rows, data row-major)
    d = {"sensor_type": fields.pop("sensor_type"), "comment": fields.pop("comment"),
         "T_BS": {"cols": 4, "rows": 4, "data": [float(x) for x in np.asarray(T_BS, dtype=np.float64).reshape(-1)]}}
    d.update(fields)
    path.write_text("# written by cgsim (EuRoC / ASL sensor description)\n"
                    + yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=1000))


def _rate(stamps_ns: np.ndarray, given) -> float:
    if given is not None:
        return float(given)
    d = np.diff(np.asarray(stamps_ns, dtype=np.int64))
    return float(1e9 / np.median(d)) if len(d) else 0.0


def timeshift_cam_imu(calib: Calibration) -> tuple[float, float]:
    """Kalibr's ``timeshift_cam_imu`` (t_imu = t_cam + shift, s) of a recording and the camera
    clock's drift (ppm): the clean world's ``time_offset_s`` minus a realism preset's camera
    clock offset (its stamps are t (1 + drift) + offset on a true-time IMU clock), exact at
    t = 0; with drift the shift changes by -drift * 1e-6 per second of recording."""
    from cgsim.eval.imu_scale import camera_stamps_to_imu_clock  # the one clock model

    ts = ((calib.extra.get("realism") or {}).get("camera") or {}).get("time_sync") or {}
    shift = float(camera_stamps_to_imu_clock(np.zeros(1), ts, float(calib.extra.get("time_offset_s", 0.0)))[0])
    return shift, float(ts.get("drift_ppm", 0.0))


def _kalibr_files(mav0: Path, calib: Calibration, cam_rate: float, imu_rate: float | None) -> None:
    intr = calib.intrinsics
    shift, drift = timeshift_cam_imu(calib)
    cam = {"cam0": {
        "T_cam_imu": [[float(x) for x in row] for row in np.asarray(calib.T_cam_imu, dtype=np.float64)],
        "cam_overlaps": [], "camera_model": "pinhole",
        "distortion_coeffs": [0.0, 0.0, 0.0, 0.0], "distortion_model": "radtan",
        "intrinsics": [float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy)],
        "resolution": [int(intr.width), int(intr.height)], "rostopic": "/cam0/image_raw",
        "timeshift_cam_imu": shift}}
    note = (f"# the camera clock also drifts by {drift:g} ppm: the shift changes by {-drift:g} us per second\n"
            if drift else "")
    (mav0 / "camchain-imucam.yaml").write_text(
        f"# written by cgsim (Kalibr camchain; t_imu = t_cam + timeshift_cam_imu; {cam_rate:g} Hz)\n" + note
        + yaml.safe_dump(cam, sort_keys=False, default_flow_style=None, width=1000))
    if imu_rate is not None:
        n = calib.imu_noise
        imu = {"accelerometer_noise_density": float(n.accel_noise_density),
               "accelerometer_random_walk": float(n.accel_random_walk),
               "gyroscope_noise_density": float(n.gyro_noise_density),
               "gyroscope_random_walk": float(n.gyro_random_walk),
               "rostopic": "/imu0", "update_rate": float(imu_rate)}
        (mav0 / "imu.yaml").write_text("# written by cgsim (Kalibr IMU description; continuous-time densities)\n"
                                       + yaml.safe_dump(imu, sort_keys=False, width=1000))


def write_euroc_view(root: str | Path, calib: Calibration, frames: list[tuple[int, str]],
                     imu: tuple[Path, np.ndarray] | None, gt: tuple[np.ndarray, np.ndarray] | None) -> Path:
    """Write ``root/mav0`` (module docstring); returns its path. A previous view is replaced.

    frames: (stamp ns, image path relative to ``root``) of every written frame; imu: (the
    folder's EuRoC IMU file, its stamps in ns, for rate_hz when calib.yaml does not give it),
    or None (no gyroscope: no imu0); gt: (stamps ns [M], T_world_cam [M, 4, 4]) or None.
    """
    root = Path(root)
    mav0 = root / "mav0"
    if mav0.exists():
        shutil.rmtree(mav0)  # derived data: rebuilt whole, so an overwritten recording leaves no stale image
    cam = mav0 / "cam0"
    (cam / "data").mkdir(parents=True)
    lines = [EUROC_CAM_HEADER]
    for ns, rel in frames:
        name = f"{int(ns)}.png"
        _link_or_copy(root / rel, cam / "data" / name)
        lines.append(f"{int(ns)},{name}")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    intr = calib.intrinsics
    extra = calib.extra
    T_imu_cam = se3_inverse(calib.T_cam_imu)
    cam_rate = _rate([f[0] for f in frames], extra.get("fps"))
    _sensor_yaml(cam / "sensor.yaml", {
        "sensor_type": "camera", "comment": "cgsim simulated camera (RGB, pinhole, no distortion)",
        "rate_hz": cam_rate,
        "resolution": [int(intr.width), int(intr.height)], "camera_model": "pinhole",
        "intrinsics": [float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy)],
        "distortion_model": "radial-tangential", "distortion_coefficients": [0.0, 0.0, 0.0, 0.0]}, T_imu_cam)
    imu_rate = None
    if imu is not None:
        imu_csv, ns = imu
        (mav0 / "imu0").mkdir()
        _link_or_copy(Path(imu_csv), mav0 / "imu0" / "data.csv")
        n = calib.imu_noise
        imu_rate = _rate(ns, extra.get("imu_rate_hz"))
        _sensor_yaml(mav0 / "imu0" / "sensor.yaml", {
            "sensor_type": "imu", "comment": "cgsim simulated IMU (the body frame)",
            "rate_hz": imu_rate,
            "gyroscope_noise_density": float(n.gyro_noise_density),
            "gyroscope_random_walk": float(n.gyro_random_walk),
            "accelerometer_noise_density": float(n.accel_noise_density),
            "accelerometer_random_walk": float(n.accel_random_walk)}, np.eye(4))
    _kalibr_files(mav0, calib, cam_rate, imu_rate)
    if gt is not None and len(gt[0]):
        t_ns, T_wc = gt
        T_wb = np.asarray(T_wc, dtype=np.float64) @ calib.T_cam_imu  # the body (IMU) in the world
        q = rotmat_to_quat(T_wb[:, :3, :3])                           # w, x, y, z: EuRoC's order
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
        rows = [EUROC_GT_HEADER] + [
            f"{int(s)}," + ",".join(f"{v:.9f}" for v in (*T[:3, 3], *qi)) for s, T, qi in zip(t_ns, T_wb, q)]
        (mav0 / "state_groundtruth_estimate0").mkdir()
        (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(rows) + "\n")
    return mav0
