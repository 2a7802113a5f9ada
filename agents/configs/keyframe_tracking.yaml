# Frame-to-keyframe tracking with a depth-model scale anchor (docs/slam.md "Session 8", "Session 11").
#   cgsim slam --dataset DIR --out OUT --config agents/configs/keyframe_tracking.yaml
# Not the default: lower mean ATE on hall fast-straight (three of five depth seeds under 5 cm),
# slow-straight and square, lower Sim(3) error on the hall, but higher on office desk-sweep and a
# little higher on the apartment room tour (there the same tracker without the anchor is best).
tracking:
  gn_template: keyframe          # align to the last keyframe's image, not to the map rendered at the prior
  gn_keyframe_depth: estimate    # with the keyframe's own (scale-aligned) depth estimate
  min_keyframe_template_overlap: 0.7
  gn_prior_sigma_translation_m: 0.03          # the IMU prediction holds the pose tighter (default 0.1): lower
                                              # mean ATE on all four cases over five seeds (session 11)
  gn_motion_prior_sigma_translation_m: 0.03   # without a gyro (constant velocity, a real TUM folder) a pose
  gn_motion_prior_sigma_rotation_rad: 0.02    # term too: the tracker failed by metres without it (session 11)
mapping:
  planar_depth: true             # the alignment reads the map's unbiased planar depth
  align_gain: 1.0                # new keyframes take the map's scale ...
  scale_anchor: true             # ... and the map's scale is held to the depth model's median over all keyframes
  scale_anchor_statistic: median
