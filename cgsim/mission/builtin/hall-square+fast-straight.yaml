# Two agents in the gymnasium (UT-MM "square" and "fast straight" sequences).
name: hall-square+fast-straight
description: "hall: one agent walking a square, one walking fast and straight"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: square}
  - {name: agent_1, profile: fast-straight}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
