# Frame-to-keyframe tracking with a depth-model scale anchor (docs/slam.md "Session 8",
# "Session 11"). The default since session 14 ("Session 14"): this file only spells the
# default's values out, for scripts and older commands that name it.
#   cgsim slam --dataset DIR --out OUT --config agents/configs/keyframe_tracking.yaml
# The paper's frame-to-model tracking is agents/configs/paper.yaml.
tracking:
  gn_template: keyframe          # align to the last keyframe's image, not to the map rendered at the prior
  gn_keyframe_depth: estimate    # with the keyframe's own (scale-aligned) depth estimate
  min_keyframe_template_overlap: 0.7
  gn_prior_sigma_translation_m: 0.03          # the IMU prediction holds the pose tighter (paper config: 0.1)
  gn_motion_prior_sigma_translation_m: 0.03   # without a gyro (constant velocity, a real TUM folder) a pose
  gn_motion_prior_sigma_rotation_rad: 0.02    # term too: the tracker failed by metres without it (session 11)
mapping:
  planar_depth: true             # the alignment reads the map's unbiased planar depth
  align_gain: 1.0                # new keyframes take the map's scale ...
  scale_anchor: true             # ... and the map's scale is held to the depth model's median over all keyframes
  scale_anchor_statistic: median
