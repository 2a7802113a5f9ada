"""Configuration of the server's global-consistency stage (one frozen dataclass per component).

Defaults follow the paper's parameter table, block "Global Consistency": translation and
rotation learning rate 0.01, 3 neighbour keyframes on each side of the matched keyframe, 300
iterations of pose refinement. Every stage can be switched off for ablations.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True, slots=True)
class CandidateConfig:
    """Keyframe-pair candidates across two submaps and their geometric verification."""

    top_k: int = 40
    """Verify at most this many encoding-similarity candidates per submap pair (best first)."""
    max_verified: int = 12
    """Stop verifying once this many pairs passed (candidates come best-similarity first; 0 = all).
    Bounds the time per submap pair."""
    per_keyframe: int = 2
    """Each keyframe proposes its this-many most similar keyframes of the other submap (both
    directions); 0 = only the global ``top_k``. Relative, because the default encoder's cosine
    similarities are low (~0.3 at recall 0.6, docs/place_recognition.md): verification decides."""
    min_similarity: float = 0.0
    """Cosine similarity of L2-normalised encodings below which a pair is not a candidate."""
    mutual: bool = False
    """Only keep pairs that are each other's best match (stricter; off because a keyframe of
    one agent legitimately overlaps several of the other's)."""
    workers: int = 2
    """Threads that extract features ahead of the verification loop (OpenCV releases the GIL);
    1 = all in the calling thread. Results are identical either way: only the order of work
    changes."""
    prefetch: int = 4
    """Candidate pairs ahead of the one being verified whose features are prepared."""
    feature: str = "sift"
    """Local features for verification: "sift" or "orb" (OpenCV)."""
    max_features: int = 2000
    """Feature budget per image."""
    min_width: int = 256
    """Keyframes narrower than this are upsampled (integer factor, bicubic) for feature
    extraction: 128x96 or 64x48 keyframes give too few SIFT features otherwise."""
    ratio: float = 0.8
    """Lowe ratio test threshold."""
    ransac_px: float = 2.0
    """Essential-matrix RANSAC threshold in pixels (converted with each camera's focal)."""
    min_inliers: int = 12
    """Minimum epipolar inliers for a verified pair."""
    min_inlier_ratio: float = 0.3
    """Minimum inliers / ratio-test matches for a verified pair."""
    depth_check: bool = True
    """Also require a 3D-3D rigid consensus of the matches, with the submaps' depths (given,
    or rendered from their Gaussians: ``depth_source``)."""
    depth_source: str = "auto"
    """"auto" (the submap's depths, else rendered from its Gaussians), "given", "render"."""
    min_depth_m: float = 0.3
    """Depth below this is unknown (monocular depth fails at close range)."""
    min_depth_inliers: int = 10
    """Minimum 3D-consistent matches for a verified pair."""
    depth_inlier_m: float = 0.05
    """3D-3D inlier distance (m, plus ``depth_inlier_rel`` x depth) for the rigid consensus."""
    depth_inlier_rel: float = 0.05
    """Depth-proportional part of the 3D-3D inlier distance (monocular depth errors grow with range)."""
    min_depth_inlier_ratio: float = 0.3
    """Minimum share of epipolar inliers that also agree in 3D."""


@dataclass(frozen=True, slots=True)
class PoseGraphConfig:
    """Server-side pose graph over all merged keyframes (server/pose_graph.py)."""

    odom_sigma_t_m: float = 0.01
    """Odometry edge translation sigma (m), plus ``odom_sigma_t_rel`` x the step length."""
    odom_sigma_t_rel: float = 0.05
    odom_sigma_r_deg: float = 0.3
    """Odometry edge rotation sigma (deg), plus ``odom_sigma_r_per_m`` x the step length (m)."""
    odom_sigma_r_per_m: float = 1.0
    match_sigma_t_m: float = 0.02
    """Inter-agent / loop edge translation sigma (m), plus ``match_sigma_t_rel`` x the distance
    between the two cameras: measured on apartment-two-agents, pairs seen from the same spot are
    good to ~1 cm / 0.2 deg, pairs 0.9 m apart were 30-40 cm / 5-6 deg off (depth errors of the
    lifted points grow with the baseline)."""
    match_sigma_t_rel: float = 0.3
    match_sigma_r_deg: float = 0.3
    """Inter-agent / loop edge rotation sigma (deg), plus ``match_sigma_r_per_m`` x the camera distance."""
    match_sigma_r_per_m: float = 5.0
    match_min_inliers: int = 20
    """Two-way reprojection inliers (< 3 px) a verified pair's own relative pose needs to become an edge."""
    max_match_edges: int = 24
    """Match edges per submap pair (verified pairs of the candidate stage first, then the spread ones)."""
    spread_max_verified: int = 0
    """Extra verified inter-agent pairs searched away from the candidate stage's ones (so that
    edges cover the whole overlap, not one place); 0 = none."""
    spread_top_k: int = 24
    spread_gap_s: float = 1.5
    """A proposal within this many seconds of a found pair on both sides is not proposed again."""
    robust_scale: float = 3.0
    """Cauchy loss scale (``f_scale``) of the pose graph, in sigmas."""
    max_iters: int = 30
    """Levenberg-Marquardt iterations at most."""
    gate_t_m: float = 2.0
    """Match edges disagreeing with the rigidly merged poses by more than this (m) or
    ``gate_r_deg`` are rejected before optimising (look-alikes)."""
    gate_r_deg: float = 30.0
    loop_min_gap_s: float = 3.0
    """Loop candidates: keyframes of one agent at least this far apart in time."""
    loop_max_verified: int = 8
    """Stop verifying loop candidates of one submap after this many passed."""
    loop_top_k: int = 24
    """Loop candidates (encoding similarity, best first) verified at most per submap."""
    anchor_depth_m: float = 1.5
    """Gaussians follow the keyframe whose point this far along its optical axis is nearest."""


@dataclass(frozen=True, slots=True)
class OverlapConfig:
    """The cross-agent overlap graph of the merged map (server/overlap.py, ours; docs/place_recognition.md
    "Overlaps from the merged map").

    Once two agents' submaps are merged, which of their keyframes see the same surfaces is a
    question of geometry, not appearance: every cross-agent keyframe pair is scored by the
    covisibility that the merged keyframe poses and each submap's depth (rendered from its own
    Gaussians) predict, with the definition of the ground truth
    (cgsim.models.place_recognition.covisibility) but tolerances widened for estimated poses
    and depth. Written as overlaps.csv beside the merged map."""

    enabled: bool = True
    rel_tol: float = 0.15
    """Depth agreement, relative part: 3 x the simulated depth model's 5 % per-frame scale error."""
    abs_tol_m: float = 0.30
    """Depth agreement, absolute part (m): a few times a merged keyframe's position error (~10 cm)."""
    stride: int = 8
    """Every stride-th pixel of each keyframe's depth is tested (8: 300 points at 160x120; stride 4
    gives the same ranking on the apartment benchmark at 4x the cost)."""
    facing: bool = True
    """Count a pixel only where its surface (normal from the keyframe's depth) faces the other
    camera: with depth agreement this loose, the two faces of a wall thinner than 30 cm would
    otherwise be one surface (on the demo, agents on either side of a partition predicted 0.7
    overlap where they share nothing)."""
    min_overlap: float = 0.05
    """Pairs predicted below this are not written."""
    threshold: float = 0.30
    """Predicted overlap at which a pair counts as overlapping (the ground truth's covisible
    definition; scored against ground truth in a mission's metrics)."""

    def __post_init__(self) -> None:
        import numbers

        for name, hi in (("rel_tol", float("inf")), ("abs_tol_m", float("inf")), ("min_overlap", 1.0),
                         ("threshold", 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and not isinstance(v, bool) and 0 <= v <= hi and v < float("inf")):
                raise ValueError(f"overlap.{name} must be a finite number in [0, {hi:g}], got {v!r}")
        if self.threshold < self.min_overlap:
            raise ValueError(f"overlap.threshold ({self.threshold}) must be >= overlap.min_overlap "
                             f"({self.min_overlap}): pairs below min_overlap are not written")
        if not (isinstance(self.stride, numbers.Integral) and not isinstance(self.stride, bool) and self.stride >= 1):
            raise ValueError(f"overlap.stride must be an integer >= 1, got {self.stride!r}")
        if not isinstance(self.enabled, bool) or not isinstance(self.facing, bool):
            raise ValueError(f"overlap.enabled and overlap.facing must be true or false, got {self.enabled!r}, "
                             f"{self.facing!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class AlignConfig:
    """Submap-to-submap alignment: view aligner, two-stage Procrustes, refinements."""

    view_aligner: str = "geometric"
    """Registered ViewAligner name: "geometric" (default, no weights) or "vggt"."""
    view_aligner_options: dict = field(default_factory=dict)
    """Keyword arguments for the aligner (e.g. {"checkpoint": "/path/model.pt"} for vggt)."""
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    """Candidate search and verification."""
    init: str = "auto"
    """Initial estimate: "view" (view aligner + two-stage Procrustes + pose refinement, the
    paper), "direct" (the verified pairs alone: 3D-3D / PnP hypotheses, best one refined on the
    pooled two-way reprojection errors, refine.direct_alignment), "auto" (direct; the view
    path only when the direct estimate fails)."""
    direct_pairs: int = 10
    """Verified pairs (best first) whose 3D-3D matches are pooled for the direct estimate."""
    direct_window_s: float = 0.5
    """Pool only the verified pairs within this many seconds of the best one on both sides
    (0 = the best ``direct_pairs`` wherever they are). A drifting agent's submap is rigid only
    locally: pooling pairs from places seconds apart gave a T right nowhere (apartment 20 s:
    9-107 cm / 3.7-6.4 deg at the matched pair with 0, 0.8-4.7 cm / 0.17-0.65 deg with 0.5, the
    same global ATE after the pose graph, which takes the other places)."""
    direct_min_inliers: int = 20
    """Pooled reprojection inliers (< 3 px) the direct estimate needs to be accepted."""
    direct_px: float = 2.0
    """Scale (px) of the Cauchy loss of the direct estimate's reprojection refinement."""
    depth_disagreement: float = 0.05
    """Relative depth error of opposite sign given to the two submaps by the sensitivity check
    (refine.depth_scale_sensitivity: one side x (1 + it), the other x (1 - it), so they disagree
    by about twice it): the simulated depth model's per-frame scale error (5 %)."""
    max_depth_sensitivity_m: float = 0.5
    """Do not merge when the direct estimate moves more than this (m, at the matched camera)
    under that disagreement: the overlap does not determine the translation (far surfaces seen
    from metres apart); the submap stays pending and is retried when others arrive. inf =
    measure and report only. Measured (docs/alignment.md): 0.4 mm - 5.1 cm on every apartment,
    demo and hall pair with near overlap (local errors 0.5-6.4 cm); 1.1-3.7 m on the hall pairs
    whose overlap was a far wall from 7-10 m apart (local errors 2.2 and 3.0 m where merged)."""
    rotation_noise_px: float = 1.0
    """Keypoint error (px) for which the rotation check takes the direct estimate's standard
    error (refine.rotation_std): the bearings' accuracy the direct stage relies on (< 1 px)."""
    max_rotation_std_deg: float = 0.67
    """Do not merge when the direct estimate's rotation has a standard error above this (deg)
    for ``rotation_noise_px`` keypoint errors: the matches do not determine the rotation (a
    narrow, near-planar overlap at low resolution; docs/alignment.md, step 1d); the submap stays
    pending. 0.67 = 3 sigma within the 2 deg per-pair target. It scales with the focal length
    in pixels (1 px = 1.1 deg at 80x60, 0.55 deg at 160x120). Measured: 0.04-0.14 deg on the
    pairs of the demo, apartment-two-agents and three hall missions (local errors 1-6 cm,
    0.1-0.3 deg); 2.45 and 2.54 / 4.09 deg (two places) on the 80x60 apartment pairs that
    merged 70 cm / 18 deg and 86 cm / 25 deg wrong. inf = measure and report only."""
    n_neighbors: int = 3
    """Keyframes before and after the matched keyframe fed to the aligner, per submap."""
    use_depth: bool = True
    """Give the submaps' metric depths to the view aligner when both submaps have them."""
    up_axis: str = "-y"
    """Camera axis used as the "up-vector" u of the virtual point p+ = p + lambda u. OpenCV's
    y points down, so "-y" is up; "y" gives the same answer (the sign cancels, both sides use
    the same convention)."""
    procrustes: bool = True
    """Two-stage Procrustes initialisation. Off: the matched keyframes' poses alone give
    T1 = T_S1_cam1[f1] T_V_cam1[f1]^-1 and T_S1_S2 from f2 (only sensible with a metric
    aligner, since no scale is estimated)."""
    procrustes_scale_at: str = "centroid"
    """Where the Sim(3) scale is removed: "centroid" keeps the overlap region in place (the
    centroid of submap 2's neighbour cameras maps where the similarity maps it); "origin"
    drops s from T2^-1 as literally written (exact only when s == 1)."""
    pose_refine: bool = True
    """Gradient refinement of T_S1_S2 over all neighbour poses (positions + orientations)."""
    pose_iters: int = 300
    pose_lr_trans: float = 0.01
    pose_lr_rot: float = 0.01
    pose_rot_weight: float = 1.0
    """Weight of the orientation term ||R(T P_j) - R(Q_j)||_F^2 against positions (m^2)."""
    render_refine: bool = False
    """Residual rigid correction through the rasterizer (depth discrepancy). Off by default:
    on agents' maps (monocular depth with per-frame scale errors) it moved good estimates away
    and costs seconds; the paper pipeline (init="view") is best run with it on."""
    render_guard: bool = True
    """Keep the render correction only if the pooled reprojection inliers do not drop."""
    render_iters: int = 20
    render_lr: float = 0.003
    render_scale: float = 0.5
    """Image scale of the render-refinement views (speed)."""
    render_views: int = 2
    """Common views: 1 = the matched keyframe of submap 1 (paper), 2 = also submap 2's."""
    render_opacity: float = 0.5
    """Pixels count when both renders' accumulated opacity exceeds this."""
    render_max_depth_diff_m: float = 0.5
    """Pixels whose depths differ more than this are outliers (occlusion edges) and ignored."""
    pose_graph: bool = True
    """After each merge, optimise all merged keyframe poses in one SE(3) pose graph (odometry +
    every verified inter-agent pair + loop edges) and deform each submap's Gaussians with their
    anchor keyframe's correction (server/pose_graph.py). Off: the paper's rigid merge.
    On by default since session 6: re-merging the six session-6 mission runs (the agents' own
    outputs, benchmarks/align_remerge.py) it lowered the global ATE on hall-two-squares from 34.4
    to 20.2 cm, apartment-two-agents 21.0 -> 14.7, hall-three-agents 53.2 -> 51.0, and changed
    the demo, hall Sq&FastStr and Sq&EgoCtr by <= 0.1 cm; it had been off since session 4, when
    it gave -2.5, +0.9, +1.5 and -0.3 cm on worse agents (benchmarks/results/align_pose_graph.md)."""
    loop_closure: bool = False
    """With ``pose_graph``: also search each submap for its own revisits (encoding similarity +
    the same geometric verification) and add them as loop edges."""
    pose_graph_config: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    max_pairs_tried: int = 3
    """Verified candidate pairs tried (best first) before an alignment is declared failed."""
    device: str = "cpu"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class MergeConfig:
    """GlobalMap merging."""

    prune_duplicates: bool = False
    """Drop new Gaussians whose centre lies within ``prune_radius_m`` of an existing one with a
    similar colour (the paper keeps duplicates, so this is off by default)."""
    prune_radius_m: float = 0.02
    prune_color_tol: float = 0.15
    """Max L-inf RGB difference (0..1) for a near Gaussian to count as a duplicate."""

    def to_dict(self) -> dict:
        return asdict(self)
