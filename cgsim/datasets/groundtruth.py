"""A dataset's ground-truth trajectory, in the frame an estimate is given in.

    gt = load_groundtruth(dataset="data/office/agent_0")                 # TUM groundtruth.txt
    gt = load_groundtruth(dataset="data/office/agent_0/mav0")            # EuRoC, converted to camera poses
    gt = load_groundtruth(groundtruth="state_groundtruth_estimate0/data.csv", frame="imu")
    gt.t, gt.T, gt.file, gt.describe()

Two sources, two frames (docs/datasets.md): TUM ``groundtruth.txt`` holds camera poses
``T_world_cam``; EuRoC ``mav0/state_groundtruth_estimate0/data.csv`` holds the IMU body's pose
``T_world_imu``. An estimate is scored against the pose of the same rigid body, so the ground
truth is converted with ``T_cam_imu`` (``T_world_cam = T_world_imu @ inv(T_cam_imu)``) when the
two differ. ``T_cam_imu`` comes from calib.yaml (cgsim's agent folder, or ``calib=``), else
from EuRoC's ``mav0/cam0/sensor.yaml`` (``T_BS`` = ``T_imu_cam``); without either the
conversion is refused: on a hand-held rig the lever arm alone is several centimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DatasetFormatError

__all__ = ["GroundTruthTrajectory", "load_groundtruth", "FRAMES", "EUROC_GT"]

FRAMES = ("camera", "imu")
EUROC_GT = Path("state_groundtruth_estimate0") / "data.csv"


@dataclass(frozen=True)
class GroundTruthTrajectory:
    """t [N] s, T [N, 4, 4] (``T_world_<frame>``), read from ``file``; ``converted`` says how it
    was brought into ``frame`` (None: the file's own frame)."""

    t: np.ndarray
    T: np.ndarray
    file: Path
    frame: str
    converted: str | None = None

    def describe(self) -> str:
        what = "camera poses T_world_cam" if self.frame == "camera" else "IMU body poses T_world_imu"
        return f"{self.file} ({what}{', ' + self.converted if self.converted else ''}; {len(self.t)} poses)"


def _first_data_line(path: Path) -> str:
    from .tum import NO_POSES, _stripped_data_lines

    for _, line in _stripped_data_lines(path):
        return line
    raise DatasetFormatError(path, None, NO_POSES)


def _find(dataset: Path) -> tuple[Path, Path | None]:
    """(ground-truth file, the folder whose calib.yaml describes it) inside a dataset folder."""
    if not dataset.exists():
        raise DatasetFormatError(dataset, None, "does not exist")
    if not dataset.is_dir():
        raise DatasetFormatError(dataset, None, "not a folder (give a dataset folder, or a file with --groundtruth)")
    for f, home in ((dataset / "groundtruth.txt", dataset), (dataset / "mav0" / EUROC_GT, dataset),
                    (dataset / EUROC_GT, dataset.parent)):  # the mav0/ folder itself
        if f.is_file():
            return f, home
    agents = sorted(p.name for p in dataset.glob("agent_*") if (p / "groundtruth.txt").is_file())
    if agents:
        raise DatasetFormatError(dataset, None, f"holds one folder per agent; give one of them ({', '.join(agents)})")
    raise DatasetFormatError(dataset, None, "no ground truth here: expected groundtruth.txt (TUM) or "
                             "mav0/state_groundtruth_estimate0/data.csv (EuRoC)")


def _sensor_yaml_T_cam_imu(path: Path) -> np.ndarray:
    """EuRoC ``cam0/sensor.yaml``: ``T_BS`` maps camera into body (= IMU) coordinates."""
    import yaml

    from cgsim.geometry import se3_inverse

    # EuRoC's files start with OpenCV's "%YAML:1.0", which is not a YAML directive PyYAML takes
    text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("%"))
    try:
        data = np.asarray(yaml.safe_load(text)["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise DatasetFormatError(path, None, f"no readable 4x4 T_BS ({type(e).__name__}: {e})") from None
    R = data[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or not np.allclose(data[3], (0, 0, 0, 1)):
        raise DatasetFormatError(path, None, "T_BS is not a rigid transform")
    return se3_inverse(data)


def _T_cam_imu(gt_file: Path, home: Path | None, calib: str | Path | None, why: str) -> tuple[np.ndarray, str]:
    from .calib import read_calib

    if calib is not None:
        return read_calib(calib).T_cam_imu, f"T_cam_imu from {calib}"
    if home is not None and (home / "calib.yaml").is_file():
        return read_calib(home / "calib.yaml").T_cam_imu, f"T_cam_imu from {home / 'calib.yaml'}"
    sensor = gt_file.parent.parent / "cam0" / "sensor.yaml"
    if gt_file.parent.name == EUROC_GT.parent.name and sensor.is_file():
        return _sensor_yaml_T_cam_imu(sensor), f"T_cam_imu from {sensor} (T_BS inverted)"
    raise DatasetFormatError(gt_file, None, f"{why}, which needs T_cam_imu, and there is no calib.yaml"
                             f"{'' if home is None else ' in ' + str(home)} nor mav0/cam0/sensor.yaml: "
                             "give it with --calib calib.yaml")


def load_groundtruth(dataset: str | Path | None = None, groundtruth: str | Path | None = None, *,
                     calib: str | Path | None = None, frame: str = "camera") -> GroundTruthTrajectory:
    """The ground truth of a dataset folder (a cgsim / TUM agent folder, or a ``mav0/`` folder or
    the folder holding it) or of a file (TUM ``timestamp tx ty tz qx qy qz qw``, or EuRoC CSV,
    told apart by commas), as ``T_world_<frame>`` for ``frame`` in ("camera", "imu").
    DatasetFormatError names the file and what is wrong with it."""
    from cgsim.geometry import se3_inverse

    from .euroc import read_euroc_groundtruth
    from .tum import read_tum_trajectory

    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if (dataset is None) == (groundtruth is None):
        raise ValueError("give either a dataset folder or a ground-truth file")
    if dataset is not None:
        file, home = _find(Path(dataset))
    else:
        file = Path(groundtruth)
        if not file.is_file():
            raise DatasetFormatError(file, None, "does not exist" if not file.exists() else "not a file")
        # calib.yaml of a cgsim agent folder: beside groundtruth.txt, or above mav0/
        home = file.parents[2] if file.parent.name == EUROC_GT.parent.name and len(file.parents) > 2 else file.parent
    euroc = "," in _first_data_line(file)
    if euroc:
        g = read_euroc_groundtruth(file)
        t, T = g.t, g.T_ref_imu
        own = "imu"
    else:
        # TUM's fr2/desk repeats a stamp (docs/datasets.md): keep the first, as load_sequence does
        t, T = read_tum_trajectory(file, duplicates="first")
        own = "camera"
    if frame == own:
        return GroundTruthTrajectory(t, T, file, frame)
    if own == "imu":
        T_cam_imu, src = _T_cam_imu(file, home, calib, "EuRoC ground truth is the IMU body's pose; "
                                    "scoring camera poses against it converts it")
        return GroundTruthTrajectory(t, T @ se3_inverse(T_cam_imu), file, frame,
                                     f"converted from the IMU body's pose with {src}")
    T_cam_imu, src = _T_cam_imu(file, home, calib, "TUM ground truth holds camera poses; scoring IMU body "
                                "poses against it converts it")
    return GroundTruthTrajectory(t, T @ T_cam_imu, file, frame, f"converted from camera poses with {src}")
