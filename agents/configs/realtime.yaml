# Real-time agent: the default frame-to-keyframe tracker and depth-model scale anchor
# (session 8; the default since session 14, spelled out below), with mapping in its own thread that a new keyframe preempts
# (docs/slam.md "Session 9").
#   cgsim slam --dataset DIR --out OUT --config agents/configs/realtime.yaml [--stream-rate 1]
# The tracker aligns to the last keyframe's image, so it does not wait for the map: on the
# 2-core machine the whole agent runs at 9.9-22 frames/s on the hall and office cases (the
# synchronous paper config: 3.3-4.8 per CPU second on hall fast and square), and mapping takes as many steps per keyframe as the keyframe rate
# leaves (2-3 on hall fast/square, 10 when synchronous) with about the same ATE.
# Live at 10 Hz (--stream-rate 1) a keyframe frame no longer waits for its own insertion: median
# latency 56-76 ms on hall fast, 59-71 on square in 9 of 10 runs (session 10; 78-121 / 88-107 without).
# Not the default: a threaded run is not reproducible to the bit (it depends on timing).
tracking:
  gn_template: keyframe          # align to the last keyframe's image, not to the map rendered at the prior
  gn_keyframe_depth: estimate    # with the keyframe's own (scale-aligned) depth estimate
  min_keyframe_template_overlap: 0.7
  gn_prior_sigma_translation_m: 0.03          # the IMU prediction holds the pose tighter (paper config 0.1; session 11)
  gn_motion_prior_sigma_translation_m: 0.03   # without a gyro (constant velocity, a real TUM folder) a pose
  gn_motion_prior_sigma_rotation_rad: 0.02    # term too: the tracker failed by metres without it (session 11)
mapping:
  planar_depth: true             # the alignment reads the map's unbiased planar depth
  align_gain: 1.0                # new keyframes take the map's scale ...
  scale_anchor: true             # ... and the map's scale is held to the depth model's median over all keyframes
  scale_anchor_statistic: median
  threaded: true                 # mapping in a background thread ...
  threaded_preempt: true         # ... whose keyframe schedule a new keyframe cuts short
  deferred_insertion: true       # a keyframe's insertion runs after its pose is out (session 10)
