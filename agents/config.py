"""Configuration of one SLAM agent: nested frozen dataclasses with a docstring per field.

Defaults follow the "System parameters" table of the CGS-SLAM paper (supplementary,
Implementation Details) wherever the paper gives a value; every other field is one of our
own knobs and says so. ``SlamConfig.to_dict`` / ``SlamConfig.from_dict`` round-trip through
plain dicts (and YAML); an unknown or mistyped field raises :class:`ConfigError` naming the
dotted path of the field, e.g. ``tracking.iterations``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "TrackingConfig",
    "MappingConfig",
    "KeyframeConfig",
    "DepthConfig",
    "MotionPriorConfig",
    "SlamConfig",
    "load_config",
    "save_config",
]


class ConfigError(ValueError):
    """A configuration dict or file names an unknown field or holds a bad value."""


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    """Pose tracking against the fixed Gaussian map (paper sec. 3.2.1). Default: Gauss-Newton
    direct alignment to the last keyframe (its image and scale-aligned depth, the map rendered on
    turns); the paper's frame-to-model alignment to the rendered map is ``gn_template="render"``
    (``agents/configs/paper.yaml``), its Adam optimiser ``method="adam"``."""

    method: str = "gauss_newton"
    """``"gauss_newton"`` (ours: direct photometric alignment with analytic Jacobians on an image
    pyramid, to the template ``gn_template`` picks) or ``"adam"`` (the paper: Adam on a pose
    twist through the differentiable rasterizer, always against the rendered map). Adam is
    frame-to-model, so use it on top of ``agents/configs/paper.yaml``: the default's scale
    anchor assumes a tracker that does not shorten the steps (``mapping.scale_anchor``)."""

    lambda_depth: float = 0.001
    """Weight of the Pearson depth term 1 - rho(D_est, D_render) (paper table: 0.001)."""

    opacity_threshold: float = 0.99
    """Pixels whose rendered opacity is below this are masked out of the loss (paper: 0.99)."""

    min_mask_fraction: float = 0.25
    """If fewer than this fraction of the covered pixels (opacity > 0.5) pass the opacity
    threshold (a young, sparse map), track on all covered pixels instead (ours)."""

    iterations: int = 60
    """Adam: maximum optimisation steps per frame (ours)."""

    lr_translation: float = 0.002
    """Adam: learning rate of the translation part of the pose twist [m/step] (ours)."""

    lr_rotation: float = 0.002
    """Adam: learning rate of the rotation part of the pose twist [rad/step] (ours)."""

    early_stop_rel: float = 1e-3
    """Adam: relative improvement of the best loss below which tracking stops (ours)."""

    early_stop_patience: int = 10
    """Adam stops when the best loss improved by less than ``early_stop_rel`` (relative) over
    the last this many steps (ours)."""

    downscale: int = 1
    """Track on images downsampled by this integer factor (ours; 1 = full resolution)."""

    gn_levels: int = 3
    """Gauss-Newton: number of pyramid levels (each halves the resolution) (ours)."""

    gn_iterations: int = 5
    """Gauss-Newton: maximum iterations per pyramid level (ours)."""

    gn_renders: int = 1
    """Gauss-Newton: model renders per frame (ours). The first, at the motion prior, is the
    template of every pyramid level (render-once direct alignment: the rendered pixels are
    warped analytically with their rendered depth, no re-render per iteration); each further
    render re-linearises at the current estimate and refines on the finest level only."""
    gn_template: str = "keyframe"
    """Gauss-Newton: what the frame is aligned to (ours). ``"keyframe"`` (default since session
    14): the last keyframe's own image with a depth at the keyframe's pose
    (``gn_keyframe_depth``; frame-to-keyframe direct alignment, as in LSD-SLAM / DSO), falling
    back to the rendered map on turns (``min_keyframe_template_overlap``): the photometric
    template is an observed image, so how far the map's colours have converged cannot pull the
    pose, and no render per frame is needed (docs/slam.md "Session 8", "Session 14").
    ``"render"``: the map rendered at the motion prior (frame-to-model, the paper's tracking
    against the map; ``agents/configs/paper.yaml``). With oracle depth the render template
    shortens the steps on hall fast-straight (8.8 cm ATE against 2.2 cm)."""
    gn_keyframe_depth: str = "estimate"
    """``gn_template="keyframe"``: the template's depth (ours). ``"planar"``: the map's planar
    rendered depth at the keyframe (unbiased on slanted surfaces; numba backend, else the
    expected depth); ``"expected"``: the map's expected depth, biased short on slanted surfaces,
    which with a keyframe template shortens every tracked step by the same fraction (the
    mapper's render: planar too with ``mapping.planar_depth``);
    ``"estimate"``: the keyframe's own (scale-aligned) depth-model estimate."""
    min_keyframe_template_fraction: float = 0.2
    """``gn_template="keyframe"``: below this fraction of valid keyframe pixels the frame is
    tracked against the rendered map instead (ours)."""
    min_keyframe_template_overlap: float = 0.7
    """``gn_template="keyframe"``: when less than this fraction of the keyframe's pixels land in
    the frame at the motion prior (turns, the keyframe left behind), the frame is tracked
    against the rendered map instead (ours)."""
    gn_min_width: int = 32
    """Gauss-Newton: pyramid levels narrower than this [px] are skipped (ours; at 64x48 a 16 px
    level aligns to the wrong basin)."""
    gn_depth_edge: float = 0.05
    """Gauss-Newton: drop template pixels whose 3x3 rendered-depth neighbourhood spreads by more
    than this (relative): occlusion boundaries, where the expected depth mixes surfaces (ours;
    0 = keep)."""
    gn_edge_test: str = "spread"
    """Gauss-Newton: how ``gn_depth_edge`` finds occlusion boundaries (ours). ``"spread"``: the 3x3
    depth range (and a 10 % spread of the four children of a pyramid pixel). That also drops
    every slanted surface whose depth changes by more than 5 % per pixel: a floor seen at a
    grazing angle, most of the hall's floor, which is what constrains forward translation.
    ``"planar"``: the inverse depth of a plane is linear in the pixel coordinates, so a pixel is
    dropped where a plane fitted to 1/z over its 5x5 window leaves an rms residual above
    ``gn_depth_edge`` x its 1/z (a depth jump within 2 px; ``tracker.planar_neighbourhood``),
    and a pyramid pixel where its four children's 1/z are not co-planar
    (|w00 + w11 - w01 - w10| > ``gn_depth_edge`` x w). Limit: an occlusion edge that large
    splats blend over several pixels looks like a steep plane and stays in."""
    gn_refine_iterations: int = 4
    """Gauss-Newton: iterations of each re-render pass (``gn_renders`` > 1) (ours)."""
    gn_damping: float = 1e-4
    """Gauss-Newton: Levenberg-Marquardt damping relative to the Hessian diagonal (ours)."""

    exposure_compensation: bool = True
    """Gauss-Newton: estimate a global exposure gain of each frame against the model rendered at
    the prior (ratio of mean intensities over the template's opaque pixels, clamped to
    [``exposure_gain_min``, ``exposure_gain_max``]), track the gain-corrected image, and insert
    keyframes gain-corrected so the map's colours keep one exposure (ours; the paper has no
    photometric calibration). Auto-exposure steps otherwise read as motion: hall slow-straight
    with the harsh auto-exposure knob alone drifted to 41 cm (clean 4 cm)."""

    exposure_deadband: float = 0.05
    """A gain within this relative distance of 1 is taken as 1 (ours): the mean-ratio estimate
    is biased by a few per cent by the prior's pose error and disocclusions, which on an
    unchanged exposure would only add noise (a 2.7 cm offset on a 64x48 test frame gave 7.6 vs
    3.7 mm without the dead band)."""

    exposure_gain_min: float = 0.25
    """Smallest exposure gain accepted (ours)."""

    exposure_gain_max: float = 4.0
    """Largest exposure gain accepted (ours)."""

    vignetting_compensation: bool = True
    """Gauss-Newton: estimate the lens's radial vignetting online and remove it from every frame
    before tracking and from every keyframe before mapping, so the map holds radiance (ours, in
    the spirit of DSO's photometric calibration; docs/slam.md "Exposure compensation").
    ``log V(r) = a r^2 + b r^4`` (r = 1 at the farthest image corner from the principal point)
    is fitted by robust linear least squares to the log-intensity ratios of the same surface
    points in two *raw* frames ``vignetting_lag_frames`` apart (tracked poses, rendered depth),
    where the points sit at different radii; a per-pair offset absorbs the exposure change. The
    normal equations accumulate over the run (the lens is fixed) with a zero-mean prior of std
    ``vignetting_prior_sigma``. Independent of the map's colours, so a map built from
    vignetted keyframes cannot bias it. Hall slow-straight ``phone`` (2 seeds): 20.4 -> 4.8 cm
    (clean 5.3 -> 4.0 cm); measured tables in docs/realism.md "Accuracy"."""

    vignetting_lag_frames: int = 4
    """Frames between the two images of a vignetting pair (ours): more lag, larger radius changes
    (more information) but more occlusion and pose error."""

    vignetting_prior_sigma: float = 0.1
    """Std of the zero-mean prior on the vignetting coefficients a, b (log units) (ours): with
    too little motion to observe the vignette, the estimate stays at 0 (no correction)."""

    vignetting_recorrect: float = 0.005
    """Keyframes already in the map are re-corrected with the current vignetting estimate when it
    changed by more than this (relative, at the corner) since they were last corrected (ours);
    the first keyframes are inserted before the estimate exists."""

    gn_common_cost: bool = True
    """Gauss-Newton: the Levenberg-Marquardt step test compares the Huber cost of the old and new
    pose on the template points inside the image at both (ours). The old test counted points
    that left the image as outliers, which penalises forward motion (the floor leaves through
    the bottom edge). Measured alone it did not remove the short tracked steps on hall
    fast-straight (those came from the rendered depth, ``low_alpha_depth``); with the final
    defaults, hall square ATE 45 cm on vs 53 cm off (single runs; the hall runs are chaotic)."""

    low_alpha_depth: bool = False
    """Gauss-Newton: back-project the template with the depth rendered without transmittance
    (opacities made small, ``mapper.low_alpha_depth``) where it agrees with the normal render
    (ours). The expected depth of opaque splats on a slanted surface is biased short (3-10 % on
    the hall floor) and the tracked translation scales with the template depth. Off by default:
    end to end it did not pay (with the surface-aligned seeds, on vs off: hall slow 4.1 vs 2.8 cm,
    office 1.55 vs 1.45 cm, apartment tour (oracle) 25 vs 10 cm, hall fast 84 vs 105 cm, single
    runs) and costs one extra render per frame."""

    gn_correct_depth_bias: bool = False
    """Gauss-Newton: divide the template's rendered depth by the mapper's measured rendered-depth
    bias median(D_render / D_keyframe) (ours). The expected depth sum(w_i z_i) / O is biased short
    (2-5 % on the hall's grazing floor) and the tracked translation scales with the template
    depth. Off by default: the keyframe measurement confounds the bias with the map's scale error
    (hall fast-straight, oracle depth: tracked/true step 0.898 -> 0.915 only); ``low_alpha_depth``
    removes the bias at the source instead."""

    gn_planar_depth: bool = False
    """Gauss-Newton: back-project the template with the *planar* rendered depth (each flat
    Gaussian contributes the depth of its own plane along the pixel's ray,
    ``render(..., depth_mode="planar")``) instead of the expected centre depth, which is biased
    short on slanted surfaces (3 % at 1-6 m, 8 % at 10-18 m on a synthetic grazing floor;
    planar: exact) and scales the tracked translation with it (ours; numba backend only, the
    others keep the expected depth)."""

    gn_huber_delta: float = 0.1
    """Gauss-Newton: Huber threshold on the photometric residual (intensity in [0, 1]) (ours)."""

    gn_min_update: float = 1e-5
    """Gauss-Newton: stop a level when the update norm (m + rad) is below this (ours)."""

    depth_every_frame: bool = False
    """Run the depth model at every frame and use the depth term at non-keyframes too. The
    paper runs it only at keyframes; by default non-keyframes track photometrically (ours)."""

    max_prior_deviation_m: float = 0.5
    """If the tracked pose moves further than this from the motion prior, keep the prior (ours)."""

    gn_prior_sigma_translation_m: float = 0.03
    """Gauss-Newton: expected per-frame accuracy [m] of the IMU motion prior's translation. The
    prior enters the normal equations as a pose term ``e^T W e``, ``e = log(T_cw T_cw_prior^-1)``,
    W = diag(1/sigma_t^2, 1/sigma_r^2) scaled by the photometric noise variance (the Huber-weighted
    mean squared residual) and ``gn_prior_pixel_correlation``. It regularises the weakly
    constrained directions (translation/rotation ambiguity in low-texture and near-field views) and
    keeps a failing alignment near the prediction. 0 disables the term (ours; only applied with the
    IMU prior, see ``SlamAgent``). 0.03 since session 14 (the keyframe tracker's value, session 11:
    lower mean ATE on all four target cases than 0.1; the paper config keeps 0.1)."""

    gn_prior_sigma_rotation_rad: float = 0.005
    """Gauss-Newton: expected per-frame accuracy [rad] of the IMU (gyro) rotation prior (ours)."""

    gn_motion_prior_sigma_translation_m: float = 0.03
    """Gauss-Newton: the same pose term for a prior that is *not* inertial: constant velocity, or
    an IMU without a gyroscope (a real TUM folder). Its expected per-frame accuracy [m]: a
    walking hand's velocity changes by a few cm/s to tens of cm/s within one 0.1 s frame. The
    term keeps a keyframe-template alignment from sliding along a weakly constrained direction
    (forward, towards far walls), an error the constant-velocity prediction would then repeat
    at every later frame; without it the keyframe tracker failed by metres with constant
    velocity. 0 disables it, as in the paper's constant-velocity ablation
    (``agents/configs/paper.yaml``; ours; docs/slam.md "Session 11")."""

    gn_motion_prior_sigma_rotation_rad: float = 0.02
    """Gauss-Newton: the motion-model prior term's expected rotation accuracy [rad] per frame
    (``gn_motion_prior_sigma_translation_m``; both must be > 0 to enable it)."""

    gn_prior_pixel_correlation: float = 4.0
    """Gauss-Newton: neighbouring photometric residuals are not independent; the photometric
    information is divided by this factor relative to the prior term (ours)."""

    max_prior_deviation_rad: float = 0.35
    """If the tracked rotation differs by more than this [rad] from the motion prior's, keep the
    prior (ours; a 20 deg jump in 0.1 s is a failed alignment, not motion the gyro missed)."""


@dataclass(frozen=True, slots=True)
class MappingConfig:
    """Sliding-window map optimisation and local bundle adjustment (paper sec. 3.2.2)."""

    lambda_color: float = 0.75
    """Weight of the L1 photometric term (paper: lambda_C = 0.75)."""

    lambda_ssim: float = 0.2
    """Weight of D-SSIM = (1 - SSIM) / 2 (paper: lambda_S = 0.2)."""

    lambda_depth: float = 0.05
    """Weight of the Pearson depth term (paper: lambda_D = 0.05)."""

    lambda_depth_metric: float = 0.1
    """Weight of a *metric* depth term, the masked mean |log D_render - log D_keyframe| (ours;
    0 = off, the paper's Pearson term alone). The Pearson term is blind to the depth's scale,
    so once the Gaussians are seeded nothing in the window optimisation holds the map's
    metric scale; this term anchors it to the (aligned) keyframe depths."""

    lambda_gravity: float = 0.0
    """Weight [1/rad^2] of the gravity-tilt term in local BA (ours, beyond the paper): for each
    refined keyframe, |R_cw' g_w - u_c|^2 with u_c the gravity direction the accelerometer measured
    in that camera (``motion_prior.gravity_window_s``, ``ImuPrior.measured_gravity_cam``) and g_w
    the map's gravity direction. Roll and pitch are observable from the IMU and the photometric
    BA has no other hold on them (docs/slam.md). 100 makes a 0.01 rad tilt error (1 px at 160x120) cost
    0.01 in the mapping loss. 0 = off (the paper)."""

    lr_cam_translation: float = 0.001
    """Learning rate of keyframe translations in local BA (paper: camera t LR 0.001)."""

    lr_cam_rotation: float = 0.003
    """Learning rate of keyframe rotations in local BA (paper: camera q LR 0.003)."""

    lr_colors: float = 0.0025
    """Learning rate of Gaussian colours (paper: feature LR 0.0025)."""

    lr_opacity: float = 0.05
    """Learning rate of opacity logits (paper: 0.05)."""

    lr_scaling: float = 0.001
    """Learning rate of log-scales (paper: 0.001)."""

    lr_rotation: float = 0.001
    """Learning rate of Gaussian quaternions (paper: 0.001)."""

    lr_means: float = 0.0002
    """Learning rate of Gaussian centres [m/step] (ours; the paper's table does not list it,
    3DGS uses 1.6e-4 times the scene extent)."""

    densify_interval: int = 40
    """Densify (clone/split) every this many mapping steps (paper: 40)."""

    prune_interval: int = 50
    """Prune transparent / oversized Gaussians every this many mapping steps (paper: 50)."""

    max_steps: int = 30000
    """Total mapping step budget of one agent (paper: max steps 30,000)."""

    iterations_per_keyframe: int = 10
    """Mapping steps run after each new keyframe (ours)."""

    window_size: int = 8
    """Keyframes kept in the sliding window for map optimisation and local BA (ours)."""

    bundle_adjust: bool = True
    """Jointly refine the window's keyframe poses (the oldest one stays fixed) (paper)."""

    init_stride: int = 2
    """Back-project one pixel in ``init_stride x init_stride`` when seeding Gaussians (ours)."""

    init_opacity: float = 0.9
    """Opacity of newly seeded Gaussians (ours)."""

    init_scale_factor: float = 0.75
    """Gaussian std = factor * stride * depth / f: one sample spacing, so neighbours overlap and
    a single layer renders opaque (> 0.99) (ours)."""

    init_flat_ratio: float = 0.2
    """Seeded Gaussians are surface-aligned discs (ours, beyond the paper): the normal from the
    keyframe's depth map, std along it ``init_flat_ratio`` times the in-plane std. The rendered
    expected depth of isotropic blobs on a grazing surface (the hall's floor) was 7-10 % short,
    which shortened every tracked step. 0 or >= 1: isotropic (3DGS/paper)."""

    init_max_stretch: float = 3.0
    """In-plane std along the ray's footprint is stretched by 1/|cos(incidence)|, at most this (ours)."""

    add_opacity_threshold: float = 0.99
    """New Gaussians only where the rendered opacity is below this (ours, as the tracking mask)."""

    add_depth_rel_error: float = 0.15
    """...or where the rendered depth is this much (relative) in front of/behind the estimate (ours)."""

    densify_grad_threshold: float = 0.002
    """Mean view-space positional gradient (NDC units, as 3DGS) above which a Gaussian is cloned
    or split. 3DGS uses 0.0002 on megapixel images; on our 64-320 px images each Gaussian covers
    a larger share of the loss and 0.0002 densifies nearly every Gaussian, so ours is 10x (ours)."""

    prune_min_opacity: float = 0.005
    """Gaussians below this opacity are pruned (3DGS default)."""

    max_gaussians: int = 200000
    """Never grow the map beyond this many Gaussians (ours; a memory guard)."""

    threaded: bool = False
    """Run mapping in a background thread (non-deterministic); default synchronous (ours)."""

    threaded_preempt: bool = False
    """With ``threaded``: real-time mapping (ours). A keyframe insertion (or any other use of
    the map lock by the tracking thread) ends the running keyframe schedule after its current
    step instead of waiting for its ``iterations_per_keyframe`` steps (the rest run afterwards
    as a fresh schedule if no newer keyframe came), and the mapping thread always works on the
    newest keyframe (older queued schedules are dropped). Mapping then gets as many steps per
    keyframe as the time between keyframes allows, as in real-time 3DGS SLAM systems; the
    tracking thread waits about one mapping step for the lock. metrics.json
    ``mapping_schedules`` counts schedules started, completed and dropped, and the steps."""

    deferred_insertion: bool = False
    """With ``threaded``: a keyframe's insertion (seeding, the render at its pose, the tracking
    template) runs after the frame's pose is returned, in a helper thread, and the next frame
    waits for it before it is tracked (ours). The frame that became a keyframe no longer pays
    for its insertion: on a live stream that time overlaps with the wait for the next frame.
    The states the next frame sees are those without it, up to the threads' timing, but the
    scale anchor's rescale (``scale_anchor``) comes when the insertion is joined, so the pose
    returned for a keyframe frame is from before it (the written trajectory has it). The time
    spent waiting for insertions (by the next frame, or by an accessor such as ``keyframes``)
    is the ``insertion_wait`` stage of ``timing``."""

    final_iterations: int = 0
    """Extra mapping steps over all keyframes at the end of a run (ours; 0 = none)."""

    coarse_factor: int = 2
    """Mapping steps run either at full resolution or downscaled by this factor (ours; a
    downscaled step costs ~1/3 of a full one). 1 = always full resolution."""
    coarse_fraction: float = 0.7
    """Fraction of each keyframe's mapping steps run at the coarse resolution, first
    (coarse-to-fine) (ours)."""
    coarse_min_width: int = 64
    """No coarse steps when the coarse image would be narrower than this [px] (ours)."""
    planar_depth: bool = True
    """Render the map's *planar* depth (``render(..., depth_mode="planar")``, see
    ``tracking.gn_planar_depth``) wherever the mapper and the keyframe selection read rendered
    depth without a gradient: the depth-scale alignment of a new keyframe, the seeding test
    "is the keyframe's depth in front of the map", the rendered-depth bias and the keyframe
    covisibility. The expected depth is biased short on slanted surfaces, so the alignment
    scaled new keyframes down towards it (ours; numba backend only; on by default since session
    14, with the keyframe tracker it belongs to). ``lambda_depth_metric`` fits the *expected*
    depth to keyframe depths that this option aligns to the planar depth (the two differ by
    3-8 % on slanted surfaces); the pair is what sessions 8-14 measured as the keyframe preset."""

    align_depth_scale: bool = True
    """Scale each new keyframe's depth estimate by the median ratio rendered/estimated depth over
    its opaque pixels before seeding Gaussians (ours, beyond the paper: removes the metric MDE's
    per-frame scale error, which otherwise drifts the map scale)."""
    low_alpha_depth: bool = False
    """Depth scale alignment, the 'map misses a surface' test and the render-bias measurement use
    the transmittance-free rendered depth (``mapper.low_alpha_depth``; ours, see the tracking field
    of the same name). Two extra renders per keyframe. Off by default (see there)."""
    align_min_fraction: float = 0.2
    """Depth scale alignment needs at least this fraction of the image opaque in the map (ours)."""
    align_max_correction: float = 0.3
    """Depth scale alignment is clamped to 1 +- this (ours)."""
    align_reject: bool = False
    """A keyframe whose alignment factor is beyond ``align_max_correction`` keeps its metric
    depth estimate unscaled instead of being clamped (ours): a disagreement that large (3 sigma of
    the simulated model's 5 % scale error) means the map or the tracked pose is wrong there.
    Off: with a 0.15 limit it made hall slow-straight 17.9 cm (4.1 cm off) and fast 146 cm."""
    align_gain: float = 1.0
    """Fraction (in log scale) of the alignment factor applied (ours; 1 = full alignment to the map,
    < 1 pulls the map scale back towards the depth model's metric average). Full alignment chains
    the tracker's short-step bias into the map (on hall fast-straight every keyframe after the
    13th wanted 0.75-0.95, the map shrank and the trajectory came out 8-13 % short); half keeps
    most of the per-frame MDE scale noise out while the map stays anchored to the model's metric
    average. Hall datasets with the walls in range (docs/datasets.md), simulated depth, 1.0 vs
    0.5: fast 38.5 / 28.8 vs 21.7 / 10.2 cm (two depth seeds), square 34.6 / 29.2 vs 26.7 / 11.5,
    slow 5.4 / 6.7 vs 5.9 / 3.7, office 1.4 / 1.5 vs 1.7 / 1.1, apartment tour 29.1 vs 16.7 (seed 1).
    Before the far walls were stored, 0.7 had measured worse (hall fast 143 vs 84 cm). Those
    numbers are the render tracker's (``agents/configs/paper.yaml`` keeps 0.5). With the keyframe
    tracker and ``scale_anchor`` (the default since session 14) new keyframes take the map's
    scale in full and the anchor holds the map to the model's median: 1.0."""
    scale_anchor: bool = True
    """Depth-model scale anchor (ours, beyond the paper): every keyframe's depth alignment
    (``align_depth_scale``, which it needs) measures the map's scale against the depth model's,
    log(median(D_render / D_estimate) / render bias), kept when within ``align_max_correction``;
    their running mean
    or median (``scale_anchor_statistic``) over *all* keyframes so far is the map's scale error
    against the model's metric average, and after each keyframe the agent rescales map,
    keyframes and trajectory about the origin by exp(-``scale_anchor_gain`` x that error)
    (``SlamAgent._apply_scale_correction``). Without it
    the map keeps its first keyframes' scale error (chained by ``align_gain``). Needs a tracker
    that does not itself shorten or stretch the steps (``tracking.gn_template="keyframe"``;
    docs/slam.md "Session 8"). On by default since session 14; it then reaches the depth
    model's information bound on the hall (docs/slam.md "Session 14")."""
    scale_anchor_min_keyframes: int = 5
    """Scale anchor: keyframe alignments needed before the first correction (ours)."""
    scale_anchor_statistic: str = "median"
    """Scale anchor: ``"mean"`` or ``"median"`` of the keyframes' log-scale ratios (ours; the
    median discounts single keyframes whose estimate is far off, e.g. +14 % at one keyframe of
    hall fast-straight, depth seed 2)."""
    scale_anchor_gain: float = 1.0
    """Scale anchor: fraction of the measured log-scale error removed at each keyframe (ours)."""
    depth_min_m: float = 0.05
    """Depth estimates below this are treated as invalid when seeding (ours)."""

    depth_max_m: float = 40.0
    """Depth estimates above this are treated as invalid when seeding (ours). 40 m keeps the
    hall's far walls (its diagonal is 43 m); 20 m had cut them and left a floor-only map."""


@dataclass(frozen=True, slots=True)
class KeyframeConfig:
    """Keyframe selection, checked in the paper's order (sec. 3.2.2, Keyframe Selection)."""

    min_interval: int = 2
    """s: frames closer than this to the last keyframe are never keyframes (paper: 2)."""

    max_interval: int = 5
    """k: a frame this far from the last keyframe always is one (paper: 5)."""

    covisibility_threshold: float = 0.9
    """A keyframe is added when the co-visible fraction of the last keyframe's points under
    the current pose does not exceed this (paper: 0.9)."""

    opacity_threshold: float = 0.99
    """Silhouette threshold on the last keyframe's rendered opacity for covisibility points (paper)."""

    covisibility_stride: int = 4
    """Test one rendered pixel in ``stride x stride`` for covisibility (ours)."""

    covisibility_depth_tolerance: float = 0.1
    """A point counts as co-visible only if not occluded by more than this relative depth (ours)."""

    min_map_coverage: float = 0.0
    """Coverage-drop keyframes (ours): a tracked frame whose view the map covered less than this
    (fraction of pixels in the tracking mask at the prior pose, gauss_newton) becomes a keyframe
    even within ``s`` frames of the last one. 0 = off (the paper's rules only)."""


@dataclass(frozen=True, slots=True)
class DepthConfig:
    """The metric monocular depth model (paper sec. 3.1.2)."""

    model: str = "simulated"
    """Registry name: ``oracle``, ``simulated``, ``depth-pro`` or ``depth-anything-v2``."""

    path: str | None = None
    """Local directory of a transformers model (``depth-pro``/``depth-anything-v2``); never downloaded."""

    device: str = "cpu"
    """Torch device of a neural model."""

    seed: int = 0
    """Seed of the ``simulated`` model's error draws."""

    options: dict = field(default_factory=dict)
    """Extra keyword arguments of the model (e.g. ``scale_sigma`` of ``simulated``)."""


@dataclass(frozen=True, slots=True)
class MotionPriorConfig:
    """The pose prior of each new frame (paper sec. 3.1.1 and supplementary IMU section)."""

    kind: str = "imu"
    """``imu`` (the paper) or ``constant_velocity`` (the paper's ablation)."""

    gravity_init: str = "accel_mean"
    """How the gravity direction in the first camera frame is found: ``accel_mean`` (mean
    accelerometer over ``gravity_init_window_s``, quasi-static start), ``tracked`` (aligned
    from the first tracked poses, constant velocity until then) or ``known`` (``gravity_cam0``)."""

    gravity_init_window_s: float = 0.5
    """Seconds of accelerometer data averaged for ``accel_mean`` (ours)."""

    gravity_magnitude: float = 9.81
    """|g| in m/s^2."""

    gravity_cam0: tuple[float, float, float] | None = None
    """Gravity in the first camera's frame when ``gravity_init == "known"``."""

    gravity_refine_frames: int = 15
    """Re-estimate gravity (and velocity) by visual-inertial alignment over the first this many
    tracked frames (``accel_mean`` and ``tracked``; 0 = never); a longer window averages out
    tracking noise (ours)."""

    bias_gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial gyroscope bias [rad/s] in the IMU frame."""

    bias_accel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial accelerometer bias [m/s^2] in the IMU frame."""

    estimate_gyro_bias: bool = True
    """Refine the gyro bias from the discrepancy between integrated and tracked rotations (ours)."""

    bias_gain: float = 0.05
    """Gain of the gyro bias update per frame (a tiny complementary filter) (ours)."""

    velocity_smoothing: float = 0.5
    """Blend of the finite-difference velocity of the tracked poses and the IMU-propagated
    velocity: 1 = finite difference only, 0 = pure inertial propagation (ours)."""
    scale_init: bool = False
    """Visual-inertial scale initialisation (ours, beyond the paper): after gravity is refined,
    the next ``scale_window_frames`` tracked intervals are aligned to their IMU integrals with the
    map's metric scale as one more unknown (with velocities and gravity, linear least squares as
    in VINS-Mono's initialisation); when the scale is observed well enough (``scale_max_std``) and
    differs from 1 by more than twice its std, the agent rescales its map, keyframes and
    trajectory once. The first keyframe's depth sets the map's scale, and a metric depth model's
    per-frame scale error (5 % in ``simulated``) otherwise stays in the whole run."""

    scale_window_frames: int = 30
    """Tracked intervals in the scale-initialisation window (ours; 3 s at 10 Hz)."""

    scale_max_std: float = 0.02
    """Largest posterior std of the scale estimate that is applied (ours): a window without
    enough acceleration leaves the scale unobserved and the map untouched."""

    scale_max_correction: float = 0.3
    """Largest relative scale correction applied (ours); beyond it the estimate is an outlier."""

    scale_fixed_gravity: bool = False
    """Scale initialisation with gravity held at the prior's estimate instead of re-estimated (ours)."""

    scale_position_sigma_m: float = 0.01
    """Std of a tracked position in the scale alignment (ours)."""

    scale_velocity_sigma_mps: float = 0.01
    """Std of one interval's inertial velocity increment in the scale alignment (ours)."""

    gravity_window_s: float = 2.0
    """Window [s] of the accelerometer's gravity measurement at each frame (ours): the specific
    force, rotated by the gyroscope into the frame's IMU frame and integrated over the window,
    equals R_iw (dv_w - g_w T); with the velocity change dv_w from the prior's velocities it gives
    gravity in the IMU frame, walking accelerations included (``measured_gravity_cam``): exact
    with exact poses, 0.22 deg median on the hall runs (the tracked velocities' error). Shorter
    windows (from 0.5 s, the start of a run) are used until this much IMU data is there."""

    gravity_from_window: bool = False
    """Re-measure the map's gravity once the first ``gravity_window_s`` of tracked IMU data exist
    (ours): the specific force of that window, chained by the gyroscope into the first frame's
    IMU frame (whose orientation is exact: it defines the map), minus the velocity change gives
    gravity in the map frame without assuming a still start (a hand-held start sways: the
    accelerometer mean of its first 0.5 s is ~0.8 deg off on the hall datasets). Replaces the
    ``gravity_init`` estimate and keeps ``gravity_refine_frames``' alignment from changing it
    (the alignment still sets the velocity). Needs a first gravity (``accel_mean`` or ``known``)
    and a gyroscope from the first interval on; otherwise it stays off for the run."""

    tilt_correction_gain: float = 0.0
    """Fraction of the measured tilt error (roll/pitch of the predicted orientation against the
    accelerometer's gravity, ``gravity_window_s``) removed from each IMU prediction (ours, a
    complementary filter as in AHRS; 0 = off, gyro integration only)."""

    velocity_smoothing_aligned: float = 0.2
    """``velocity_smoothing`` once gravity has been refined by the visual-inertial alignment
    (ours): with a good gravity the inertial propagation is the better velocity; the finite
    difference of noisy tracked poses (cm-level in the hall) otherwise feeds 10x-amplified noise
    into the next prediction, and on hall slow-straight the prior ran away (ATE 44 m at 0.5)."""


@dataclass(frozen=True, slots=True)
class SlamConfig:
    """Everything one agent needs; saved beside every result as config.yaml."""

    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Tracking parameters."""

    mapping: MappingConfig = field(default_factory=MappingConfig)
    """Mapping parameters."""

    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    """Keyframe selection parameters."""

    depth: DepthConfig = field(default_factory=DepthConfig)
    """Depth model."""

    motion_prior: MotionPriorConfig = field(default_factory=MotionPriorConfig)
    """Motion prior."""

    render_backend: str = "auto"
    """Rasterizer backend passed to ``cgsim.splat.rasterize.render``."""

    seed: int = 0
    """Seed of everything random inside the agent."""
    torch_threads: int = 1
    """``torch.set_num_threads`` applied when an agent is created (ours; 0 leaves torch's
    setting). torch's intra-op threads cost 2-8x CPU on the small tensors of a 160x120
    agent (measured on the shared 2-core VM), so one thread is the default."""

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SlamConfig":
        return from_dict(cls, d)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "SlamConfig":
        """Read from a YAML file (missing fields keep defaults); errors name the file and field."""
        return load_config(path)

    def to_yaml(self, path: str | Path) -> None:
        """Write the resolved config as YAML."""
        save_config(self, path)

    def replace(self, **changes: Any) -> "SlamConfig":
        """Copy with changes; nested sections may be given as dicts of overrides."""
        kw = {}
        for k, v in changes.items():
            cur = getattr(self, k)
            if dataclasses.is_dataclass(cur) and isinstance(v, dict):
                v = from_dict(type(cur), {**to_dict(cur), **v}, prefix=k + ".")
            kw[k] = v
        return dataclasses.replace(self, **kw)


# ---------------------------------------------------------------- (de)serialisation

def to_dict(cfg: Any) -> dict:
    """Plain-python dict of a (nested) config dataclass; tuples become lists (YAML-friendly)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v = to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, dict):
            v = dict(v)
        out[f.name] = v
    return out


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: expected {tp}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for section {tp.__name__}, got {value!r}")
        return from_dict(tp, value, prefix=where + ".")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list of {len(args)} values, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


_CHOICES = {
    ("TrackingConfig", "method"): ("gauss_newton", "adam"),
    ("TrackingConfig", "gn_edge_test"): ("spread", "planar"),
    ("TrackingConfig", "gn_template"): ("render", "keyframe"),
    ("TrackingConfig", "gn_keyframe_depth"): ("planar", "expected", "estimate"),
    ("MappingConfig", "scale_anchor_statistic"): ("mean", "median"),
    ("MotionPriorConfig", "kind"): ("imu", "constant_velocity", "constant-velocity"),
    ("MotionPriorConfig", "gravity_init"): ("accel_mean", "tracked", "known"),
    ("SlamConfig", "render_backend"): ("auto", "numba", "torch", "gsplat"),  # cgsim.splat.rasterize.BACKENDS
}


def from_dict(cls: type, d: dict, prefix: str = "") -> Any:
    """Build config ``cls`` from a dict; missing fields keep their defaults.

    Raises ConfigError naming the dotted field path for unknown fields, wrong types and
    values outside a field's allowed choices.
    """
    if not isinstance(d, dict):
        raise ConfigError(f"{prefix or cls.__name__}: expected a mapping, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown config field {prefix}{unknown[0]!s} (known in {cls.__name__}: "
                          f"{', '.join(sorted(names))})")
    kw = {}
    for k, v in d.items():
        where = prefix + k
        val = _coerce(v, hints[k], where)
        choices = _CHOICES.get((cls.__name__, k))
        if choices is not None and val not in choices:
            raise ConfigError(f"{where}: expected one of {choices}, got {val!r}")
        kw[k] = val
    obj = cls(**kw)
    _validate(obj, prefix)
    return obj


#: Fields that are fractions, probabilities or blend weights: [0, 1].
_UNIT_INTERVAL = {
    "TrackingConfig": ("opacity_threshold", "min_mask_fraction", "min_keyframe_template_fraction",
                       "min_keyframe_template_overlap"),
    "MappingConfig": ("init_opacity", "add_opacity_threshold", "prune_min_opacity",
                      "coarse_fraction", "align_min_fraction", "align_gain"),
    "KeyframeConfig": ("covisibility_threshold", "opacity_threshold", "min_map_coverage"),
    "MotionPriorConfig": ("bias_gain", "velocity_smoothing", "velocity_smoothing_aligned", "tilt_correction_gain"),
}
#: Counts that must be at least 1 (0 would divide by zero, loop for ever or do nothing silently).
_AT_LEAST_ONE = {
    "TrackingConfig": ("downscale", "iterations", "early_stop_patience", "gn_levels", "gn_iterations", "gn_renders",
                       "gn_min_width", "vignetting_lag_frames"),
    "MappingConfig": ("window_size", "coarse_factor", "init_stride", "max_gaussians", "coarse_min_width",
                      "scale_anchor_min_keyframes"),  # densify/prune_interval, max_steps: 0 = off
    "KeyframeConfig": ("covisibility_stride",),
}


def _check_numbers(obj: Any, prefix: str) -> None:
    """Every number in a config section is finite and >= 0 (IMU biases excepted: they are
    sequences); fractions are in [0, 1]; counts are >= 1. A negative learning rate or step count
    ran without a word before and wrecked the run."""
    cls = type(obj).__name__
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{prefix}{f.name}: must be a finite number >= 0, got {v!r}")
        if f.name in _UNIT_INTERVAL.get(cls, ()) and v > 1:
            raise ConfigError(f"{prefix}{f.name}: must be in [0, 1], got {v!r}")
        if f.name in _AT_LEAST_ONE.get(cls, ()) and v < 1:
            raise ConfigError(f"{prefix}{f.name}: must be >= 1, got {v!r}")


#: The SLAM config's sections: from_dict also builds other configs (the server's AlignConfig,
#: where a similarity threshold may be negative), which _check_numbers leaves to their own checks.
_SLAM_SECTIONS = ("TrackingConfig", "MappingConfig", "KeyframeConfig", "DepthConfig", "MotionPriorConfig",
                  "SlamConfig")


def _validate(obj: Any, prefix: str) -> None:
    # every number: finite, >= 0, fractions in [0, 1], counts >= 1 (_check_numbers); below, what
    # one section needs beyond that
    if type(obj).__name__ in _SLAM_SECTIONS:
        _check_numbers(obj, prefix)
    if isinstance(obj, KeyframeConfig):
        if obj.min_interval < 1 or obj.max_interval < obj.min_interval:
            raise ConfigError(f"{prefix}max_interval/min_interval: need 1 <= min_interval <= max_interval, "
                              f"got s={obj.min_interval}, k={obj.max_interval}")
    if isinstance(obj, MappingConfig):
        if not obj.depth_max_m > obj.depth_min_m:
            raise ConfigError(f"{prefix}depth_max_m: must be above depth_min_m ({obj.depth_min_m}), "
                              f"got {obj.depth_max_m!r}")
        if obj.threaded_preempt and not obj.threaded:
            raise ConfigError(f"{prefix}threaded_preempt: needs {prefix}threaded: true (it preempts the "
                              "mapping thread)")
        if obj.deferred_insertion and not obj.threaded:
            raise ConfigError(f"{prefix}deferred_insertion: needs {prefix}threaded: true (the insertion "
                              "runs beside tracking, against the published map snapshot)")
        if not (math.isfinite(obj.scale_anchor_gain) and 0.0 < obj.scale_anchor_gain <= 1.0):
            raise ConfigError(f"{prefix}scale_anchor_gain: must be in (0, 1], got {obj.scale_anchor_gain!r}")
    if isinstance(obj, MotionPriorConfig):
        if not obj.gravity_magnitude > 0:
            raise ConfigError(f"{prefix}gravity_magnitude: must be > 0 (m/s^2), got {obj.gravity_magnitude!r}")
        if not (math.isfinite(obj.gravity_window_s) and obj.gravity_window_s >= 0.5):
            raise ConfigError(f"{prefix}gravity_window_s: must be a finite number >= 0.5 (seconds), "
                              f"got {obj.gravity_window_s!r}")


def load_config(path: str | Path) -> SlamConfig:
    """Read a SlamConfig from YAML (missing fields keep their defaults)."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text file ({e})") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a config file") from None
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found (presets: agents/configs/*.yaml)") from None
    try:
        return SlamConfig.from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e


def save_config(cfg: SlamConfig, path: str | Path) -> None:
    """Write the resolved config as YAML."""
    import yaml

    Path(path).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
