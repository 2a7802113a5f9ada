# Four agents in the apartment, mixed motion, one on a lossy link.
name: apartment-four-agents
description: "apartment: four agents (room tours, a square, an ego-centric one on a lossy link)"
scene: apartment
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: room-tour}
  - {name: agent_1, profile: room-tour}
  - {name: agent_2, profile: square}
  - {name: agent_3, profile: ego-centric}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
  links:
    agent_3: {burst: {rate: 0.1, mean_len: 4}}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
