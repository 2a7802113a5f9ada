# Three agents in the gymnasium (the paper's FastStr&Sq1&EC): fast-straight along the square's
# first side, the square walker, ego-centric along the square's second side (the same starts
# as hall-square+fast-straight and hall-square+ego-centric).
name: hall-three-agents
description: "hall: fast-straight, square and ego-centric agents on overlapping routes"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: fast-straight, start: {x: 2.4, y: 1.0, yaw_deg: 0}}
  - {name: agent_1, profile: square}
  - {name: agent_2, profile: ego-centric, start: {x: 9.7, y: 1.6, yaw_deg: 90}}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
