# Three agents in the gymnasium: fast-straight, square and ego-centric together.
name: hall-three-agents
description: "hall: fast-straight, square and ego-centric agents"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: fast-straight}
  - {name: agent_1, profile: square}
  - {name: agent_2, profile: ego-centric}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
