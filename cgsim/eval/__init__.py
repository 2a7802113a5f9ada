"""Scoring any run against simulator ground truth.

- :mod:`cgsim.eval.trajectory`: ``associate``, ``ate``, ``rpe``, ``align_trajectory`` (evo-compatible), ``ate_breakdown``, ``rotation_breakdown``
- :mod:`cgsim.eval.image`: ``psnr``, ``ssim``
- :mod:`cgsim.eval.lpips`: ``compute_lpips`` from local weights only, else ``None`` + reason
- :mod:`cgsim.eval.depth`: ``depth_l1``, ``abs_rel``, ``delta_accuracy``, ``rmse``, ``depth_metrics``
- :mod:`cgsim.eval.mapping`: ``map_metrics`` (accuracy / completion / completion ratio)
- :mod:`cgsim.eval.imu_scale`: ``imu_scale_check`` (the trajectory's metric scale as the IMU sees it, no ground truth)
- :mod:`cgsim.eval.scale_observability`: ``imu_scale_crlb``, ``depth_scale_std`` (how well any estimator could know a run's metric scale, from ground truth and the sensor models)
- :mod:`cgsim.eval.plots`: report figures (PNG)
- :mod:`cgsim.eval.score`: ``score_trajectory_file`` (a TUM file against a dataset's ground truth, ``cgsim eval --trajectory``), ``score_slam_output``

Metres, seconds and radians in every result; cm / deg only in ``summary()`` strings and plots.
Names are imported lazily (PEP 562) so ``import cgsim.eval`` does not pull in torch, trimesh
or matplotlib until a metric needs them. Definitions: docs/metrics.md.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "trajectory": (
        "ALIGN_MODES", "AssociationError", "AteBreakdown", "AteResult", "RpeResult", "align_trajectory",
        "alignment_transform", "apply_alignment", "associate", "ate", "ate_breakdown", "evaluate_ate", "rpe",
        "rpe_pairs", "RotationBreakdown", "rotation_breakdown", "trajectory_diagnostics",
    ),
    "image": ("psnr", "ssim", "ssim_map", "gaussian_window_1d"),
    "depth": (
        "DepthMetrics", "abs_rel", "delta_accuracy", "depth_l1", "depth_metrics", "sq_rel",
        "valid_depth_mask",
    ),
    "mapping": ("MapMetrics", "filter_by_opacity", "map_metrics", "sample_mesh_surface"),
    "lpips": ("LpipsResult", "LpipsWeightsError", "compute_lpips", "lpips_available", "lpips_unavailable_reason"),
    "imu_scale": ("ImuScaleResult", "imu_scale_check", "camera_stamps_to_imu_clock"),
    "scale_observability": ("ScaleBound", "ate_per_scale_error", "depth_scale_std", "gravity_aligned_axes",
                            "imu_scale_crlb", "scale_error_ate"),
    "plots": ("image_grid", "plot_bandwidth", "plot_errors_over_time", "plot_trajectories_topview"),
    "score": ("read_estimate", "score_trajectory", "score_trajectory_file", "is_slam_output", "score_slam_output"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'cgsim.eval' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
