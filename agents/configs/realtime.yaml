# Real-time agent: the default frame-to-keyframe tracker and depth-model scale anchor
# (session 8; the default since session 14, spelled out below), with mapping in its own thread
# that a new keyframe preempts (docs/slam.md "Session 9").
#   cgsim slam --dataset DIR --out OUT --config agents/configs/realtime.yaml [--stream-rate 1]
# The tracker aligns to the last keyframe's image, so it does not wait for the map, and mapping
# takes as many steps per keyframe as the keyframe rate leaves (2-3 on hall fast/square, 10 when
# synchronous) with about the same ATE. On the 2-core machine type with AVX-512 (session 12,
# depth seeds 0-4) the whole agent runs at 12.5-48.4 frames/s unpaced on the office and hall
# cases (the synchronous default: 7.0-25.0); live at 10 Hz (--stream-rate 1) the median latency
# is 10-53 ms, a keyframe frame not waiting for its own insertion (sessions 9-10 on a slower
# machine type: 9.9-22 frames/s, 56-76 ms).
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
