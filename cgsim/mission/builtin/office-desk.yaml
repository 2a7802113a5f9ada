# Single agent sweeping the office desk (the paper's TUM fr1/desk analogue).
name: office-desk
description: "single agent, desk sweep in the office (TUM fr1/desk analogue)"
scene: office
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: desk-sweep}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
