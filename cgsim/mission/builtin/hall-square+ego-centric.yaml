# Two agents in the gymnasium (UT-MM "square" and "ego-centric" sequences, the paper's
# Sq1&EgoCtr). The ego-centric walker looks around while it walks the square's second side
# (x = 9.7 m, from y = 1.6 m heading +y); the square walker passes there 9-17 s into the run.
# Without the start the planner put it on the hall's longest diagonal, 10 m from the square.
name: hall-square+ego-centric
description: "hall: one agent walking a square, one slow ego-centric (looking around) along its second side"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: square}
  - {name: agent_1, profile: ego-centric, start: {x: 9.7, y: 1.6, yaw_deg: 90}}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
