# Two agents walking the same rectangle in the gymnasium from opposite corners (the hall
# analogue of apartment-two-agents: same route, different times). Each walks a little more than half of
# the rectangle in 20 s, so the last few metres of each agent's walk retrace the first
# metres of the other's: short-baseline overlap on near walls and floor. The other hall
# missions overlap only in views of far walls (docs/alignment.md).
name: hall-two-squares
description: "hall: two agents walking the same square, starting at opposite corners"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: square}
  - {name: agent_1, profile: square}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
