# The paper's tracking (CGS-SLAM sec. 3.2.1): every frame aligned to the Gaussian map rendered at
# the motion prior (frame-to-model), with the alignment settings that belong to it. This was the
# default until session 14 (docs/slam.md "Session 14").
#   cgsim slam --dataset DIR --out OUT --config agents/configs/paper.yaml
# Why it is not the default any more: the map's newest detail lags the images, so the rendered
# template pulls every step short (-10 % per step on hall fast-straight against a map built at the
# true poses, docs/slam.md "Session 8"); with oracle depth it scores 8.8 cm on hall fast-straight
# where the default scores 2.2 cm. Depth seeds 0-4 (session 12): office 1.86 cm, hall slow 4.74,
# hall fast 10.54, square 9.42 (default: 1.74 / 4.07 / 8.00 / 5.26).
# For the paper's optimiser as well (Adam through the rasterizer, ~10x slower) add
#   tracking: {method: adam}
tracking:
  gn_template: render                         # the map rendered at the prior
  gn_keyframe_depth: planar                   # (only read with gn_template: keyframe)
  gn_prior_sigma_translation_m: 0.1           # the IMU prediction's expected accuracy
  gn_motion_prior_sigma_translation_m: 0.0    # no pose term for constant velocity: the paper's ablation
  gn_motion_prior_sigma_rotation_rad: 0.0
mapping:
  planar_depth: false            # the alignment reads the map's expected depth
  align_gain: 0.5                # new keyframes take half the map's scale (chained drift otherwise)
  scale_anchor: false
  scale_anchor_statistic: mean
