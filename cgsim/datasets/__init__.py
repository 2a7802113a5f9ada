"""Dataset formats: TUM RGB-D folders (+ EuRoC IMU CSV), calib.yaml, and the stream type.

See docs/datasets.md for the folder layout, units and how real TUM / EuRoC data are read.
"""

from .calib import Calibration, read_calib, write_calib
from .errors import DatasetFormatError
from .euroc import (
    EUROC_IMU_HEADER,
    EurocGroundTruth,
    read_euroc_groundtruth,
    read_euroc_imu,
    write_euroc_imu,
)
from .groundtruth import GroundTruthTrajectory, load_groundtruth
from .stream import Sequence, load_sequence
from .tum import (
    TUM_CAMERAS,
    associate,
    read_tum_accelerometer,
    read_tum_list,
    read_tum_trajectory,
    tum_camera_for,
    write_tum_accelerometer,
    write_tum_list,
    write_tum_trajectory,
)
from .writer import DatasetWriter, encode_depth

__all__ = [
    "Calibration", "read_calib", "write_calib", "DatasetFormatError", "EUROC_IMU_HEADER", "EurocGroundTruth",
    "read_euroc_groundtruth", "read_euroc_imu", "write_euroc_imu", "GroundTruthTrajectory", "load_groundtruth", "Sequence", "load_sequence", "TUM_CAMERAS",
    "associate", "read_tum_accelerometer", "read_tum_list", "read_tum_trajectory", "tum_camera_for",
    "write_tum_accelerometer", "write_tum_list", "write_tum_trajectory", "DatasetWriter", "encode_depth",
]
