"""Score a trajectory file (cgsim's own or another SLAM system's) against a dataset's ground truth.

    m = score_trajectory_file("est.txt", dataset="data/office/agent_0")   # what `cgsim eval --trajectory` prints
    m = score_slam_output("runs/slam_office")                              # a `cgsim slam --out` folder

The numbers are those of a mission agent (cgsim.mission.rescore.score_agent) and of
``cgsim slam``'s metrics.json: ATE RMSE after SE(3), Sim(3) and first-pose alignment, the Sim(3)
scale, RPE over ``rpe_delta`` frames and the error breakdowns, all from :mod:`cgsim.eval.trajectory`
(cross-checked against evo in tests/eval/test_eval_trajectory.py). Estimates are TUM files
(``timestamp tx ty tz qx qy qz qw``, seconds); poses are matched to ground truth by evo's rule
(:func:`cgsim.eval.trajectory.associate`: each stamp of the shorter trajectory takes the nearest
stamp of the other within ``max_dt``, 20 ms by default). Nothing is interpolated: on cgsim's
datasets the ground truth has the frames' own stamps, so every frame matches exactly.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_ALIGN", "read_estimate", "score_trajectory", "score_trajectory_file", "is_slam_output",
           "score_slam_output", "STORED_KEYS"]

DEFAULT_ALIGN = ("se3", "sim3", "origin")
#: the metrics.json keys of a ``cgsim slam`` folder that a rescore recomputes (shown side by side)
STORED_KEYS = ("ate_rmse_m", "ate_rmse_sim3_m", "ate_rmse_origin_m", "sim3_scale")
_FLAT = {"se3": "ate_rmse_m", "sim3": "ate_rmse_sim3_m", "origin": "ate_rmse_origin_m", "none": "ate_rmse_none_m"}


def read_estimate(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file -> (t [N] s, T [N, 4, 4]); DatasetFormatError names the file (and line)
    when it is missing, empty, comma-separated or malformed."""
    from cgsim.datasets import DatasetFormatError, read_tum_trajectory
    from cgsim.datasets.tum import _stripped_data_lines

    p = Path(path)
    if not p.exists():
        raise DatasetFormatError(p, None, "does not exist")
    if not p.is_file():
        raise DatasetFormatError(p, None, "not a file")
    first = next(iter(_stripped_data_lines(p)), None)
    if first is not None and "," in first[1]:
        # an EuRoC-style CSV would otherwise read as "1 column"
        raise DatasetFormatError(p, first[0], "comma-separated; an estimate must be a TUM file: "
                                 "'timestamp tx ty tz qx qy qz qw' separated by spaces, stamps in seconds")
    return read_tum_trajectory(p, allow_empty=False)


def _ate_fields(r) -> dict:
    return {"rmse_m": r.rmse, "mean_m": r.mean, "median_m": r.median, "std_m": r.std, "min_m": r.min,
            "max_m": r.max, "scale": r.scale, "poses": r.num_poses}


def score_trajectory(t_est: np.ndarray, T_est: np.ndarray, t_ref: np.ndarray, T_ref: np.ndarray, *,
                     align: tuple[str, ...] = DEFAULT_ALIGN, max_dt: float = 0.02, offset: float = 0.0,
                     rpe_delta: float = 1, rpe_unit: str = "frames", up=(0.0, 0.0, 1.0)) -> dict:
    """Associate (evo's nearest-stamp rule, ``max_dt`` s, ``offset`` s added to the estimate) and
    score. Returns a JSON-ready dict: ``association``, ``ate`` (per alignment mode: rmse / mean /
    median / std / min / max in m, scale, poses), the flat keys of a run's metrics.json
    (``ate_rmse_m`` = SE(3), ``ate_rmse_sim3_m``, ``sim3_scale``, ``ate_rmse_origin_m``), ``rpe``
    (on the unaligned estimate: a Sim(3) scale error counts) and the breakdowns of
    :func:`cgsim.eval.trajectory_diagnostics` (``up``: the world's up axis; cgsim's is +z).
    Raises AssociationError when fewer than 3 poses match."""
    from cgsim.eval.trajectory import ALIGN_MODES, AssociationError, associate, ate, rpe, trajectory_diagnostics

    if isinstance(align, str):  # align="sim3" means the one mode, not its letters
        align = (align,)
    bad = [a for a in align if a not in ALIGN_MODES]
    if bad or not align:
        raise ValueError(f"align: expected some of {', '.join(ALIGN_MODES)}, got {', '.join(bad) or 'none'}")
    # Checked here, not left to rpe(): its ValueErrors are caught below (a delta longer than
    # the run keeps the ATE), which turned a typo in the unit into a silent "rpe": {"error"}.
    if rpe_unit not in ("frames", "m", "s"):
        raise ValueError(f"rpe_unit: expected 'frames', 'm' or 's', got {rpe_unit!r}")
    if not (math.isfinite(rpe_delta) and rpe_delta > 0) or (rpe_unit == "frames" and rpe_delta != int(rpe_delta)):
        raise ValueError(f"rpe_delta: expected a positive {'whole number of frames' if rpe_unit == 'frames' else rpe_unit}, "
                         f"got {rpe_delta!r}")
    t_est = np.asarray(t_est, dtype=np.float64)
    t_ref = np.asarray(t_ref, dtype=np.float64)
    i_est, i_ref = associate(t_est, t_ref, max_dt=max_dt, offset=offset)
    if len(i_est) < 3:
        raise AssociationError(f"only {len(i_est)} pose(s) within max_dt={max_dt} s of a ground-truth stamp; "
                               "the alignment needs at least 3")
    Te, Tr = np.asarray(T_est)[i_est], np.asarray(T_ref)[i_ref]
    dt = np.abs(t_est[i_est] + offset - t_ref[i_ref])
    out: dict = {"association": {"method": "nearest stamp within max_dt (evo associate_trajectories)",
                                 "max_dt_s": float(max_dt), "offset_s": float(offset), "pairs": int(len(i_est)),
                                 "max_abs_dt_s": float(dt.max())}, "ate": {}}
    for a in align:
        r = ate(Te, Tr, align=a)
        out["ate"][a] = _ate_fields(r)
        out[_FLAT[a]] = r.rmse
        if a == "sim3":
            out["sim3_scale"] = r.scale
    try:
        rp = rpe(Te, Tr, delta=rpe_delta, delta_unit=rpe_unit, t=t_est[i_est])
        out["rpe"] = {"trans_rmse_m": rp.trans_rmse, "trans_mean_m": rp.trans_mean, "trans_max_m": rp.trans_max,
                      "rot_rmse_deg": rp.rot_rmse_deg, "rot_mean_deg": rp.rot_mean_deg,
                      "rot_max_deg": rp.rot_max_deg, "pairs": rp.num_pairs, "delta": float(rpe_delta),
                      "delta_unit": rpe_unit}
    except ValueError as e:  # a delta longer than the run: say so, keep the ATE
        out["rpe"] = {"error": str(e), "delta": float(rpe_delta), "delta_unit": rpe_unit}
    out.update(trajectory_diagnostics(Te, Tr, up=up))
    return out


def score_trajectory_file(estimate: str | Path, *, dataset: str | Path | None = None,
                          groundtruth: str | Path | None = None, calib: str | Path | None = None,
                          frame: str = "camera", **kwargs) -> dict:
    """:func:`score_trajectory` of a TUM file against the ground truth of ``dataset`` or the file
    ``groundtruth`` (cgsim.datasets.load_groundtruth; ``frame`` is the estimate's body, "camera"
    or "imu"). The result also names both files and the ground truth's frame. Errors name the file."""
    from cgsim.datasets import DatasetFormatError
    from cgsim.datasets.groundtruth import load_groundtruth
    from cgsim.eval.trajectory import AssociationError

    t, T = read_estimate(estimate)
    gt = load_groundtruth(dataset, groundtruth, calib=calib, frame=frame)
    try:
        scores = score_trajectory(t, T, gt.t, gt.T, **kwargs)
    except AssociationError as e:
        hint = ""
        if t.min() > 1e6 * max(abs(gt.t.max()), 1.0):  # e.g. ORB-SLAM3's EuRoC output
            hint = "; the estimate's stamps look like nanoseconds, TUM files use seconds"
        raise DatasetFormatError(estimate, None, f"no overlap with the ground truth {gt.file}: {e}{hint}") from None
    return {"estimate": str(estimate), "estimate_poses": int(len(t)), "groundtruth": str(gt.file),
            "groundtruth_frame": gt.frame, "groundtruth_poses": int(len(gt.t)),
            "groundtruth_converted": gt.converted, **scores}


def is_slam_output(folder: str | Path) -> bool:
    """A ``cgsim slam --out`` (or ``cgsim agent --out``) folder: metrics.json beside trajectory.txt,
    and no run.json (that is a mission run folder)."""
    d = Path(folder)
    return (d / "metrics.json").is_file() and (d / "trajectory.txt").is_file() and not (d / "run.json").is_file()


def score_slam_output(folder: str | Path, dataset: str | Path | None = None, **kwargs) -> dict:
    """Re-score ``folder/trajectory.txt`` against the ground truth of the dataset its metrics.json
    names (or ``dataset``). ``stored`` holds metrics.json's values of the same scores (STORED_KEYS)."""
    from cgsim.datasets import DatasetFormatError

    d = Path(folder)
    p = d / "metrics.json"
    try:
        m = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetFormatError(p, None, f"not readable JSON ({e})") from None
    if not isinstance(m, dict):
        raise DatasetFormatError(p, None, "not a cgsim slam metrics.json (expected a mapping)")
    if dataset is None:
        dataset = m.get("dataset")
        if not isinstance(dataset, str):
            raise DatasetFormatError(p, None, "names no dataset: give it with --dataset DIR")
        rel = m.get("dataset_relative")
        if not Path(dataset).is_dir() and isinstance(rel, str) and (d / rel).is_dir():
            dataset = str(d / rel)  # the output and the dataset moved together
        if not Path(dataset).is_dir():
            raise DatasetFormatError(p, None, f"names the dataset {dataset}, which is not a folder here: "
                                     "give it with --dataset DIR")
    out = score_trajectory_file(d / "trajectory.txt", dataset=dataset, **kwargs)
    out["stored"] = {k: (v if isinstance(v, (int, float)) and math.isfinite(v) else None)
                     for k, v in ((k, m.get(k)) for k in STORED_KEYS)}
    sb = m.get("scale_bound")
    if isinstance(sb, dict) and "error" not in sb:
        from cgsim.eval.scale_observability import scale_bound_distance

        # the bound stands; the run's distance from it follows the Sim(3) scale scored now
        out["scale_bound"] = scale_bound_distance(sb, out.get("sim3_scale"))
    return out
