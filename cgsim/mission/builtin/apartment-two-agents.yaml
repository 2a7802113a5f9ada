# Two agents touring the apartment (the paper's two-agent Replica-style setting).
name: apartment-two-agents
description: "apartment: two agents touring the rooms"
scene: apartment
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: room-tour}
  - {name: agent_1, profile: room-tour}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
