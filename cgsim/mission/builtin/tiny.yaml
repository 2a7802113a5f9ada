# The test mission: two agents in the apartment, 64x48 pixels, two seconds at 5 fps.
# Cheap SLAM settings (few mapping iterations) so that a whole run takes well under a minute.
name: tiny
description: "test mission: 2 agents, 64x48, 2 s at 5 fps, cheap SLAM settings"
scene: apartment
seed: 0
duration_s: 2.0
fps: 5
camera: {width: 64, height: 48, fovy_deg: 60}
agents:
  - {name: agent_0, profile: square}
  - {name: agent_1, profile: ego-centric, imu_noise: false}
network:
  default: {latency_s: 0.01, jitter_s: 0.002, bandwidth_bps: 2.0e6}
  links:
    "agent_1:up": {loss: 0.1}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
slam:
  mapping: {iterations_per_keyframe: 4}
  tracking: {gn_iterations: 4}
align:
  pose_iters: 30
  render_iters: 2
collab: {upload_deadline_s: 120}
record: true
