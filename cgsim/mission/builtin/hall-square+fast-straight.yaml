# Two agents in the gymnasium (UT-MM "square" and "fast straight" sequences, the paper's
# Sq1&FastStr). As in the real gym, the fast-straight walk runs where the square walker goes:
# along the square's first side (y = 1 m, from x = 2.4 m heading +x to the free end at
# x = 11.1 m and back). Without the start the planner put the line on the hall's longest
# diagonal, 10 m from the square, and the only overlap was far walls (docs/alignment.md).
name: hall-square+fast-straight
description: "hall: one agent walking a square, one walking fast and straight along its first side"
scene: hall
seed: 0
duration_s: 20.0
fps: 10
camera: {width: 160, height: 120, fovy_deg: 60}
agents:
  - {name: agent_0, profile: square}
  - {name: agent_1, profile: fast-straight, start: {x: 2.4, y: 1.0, yaw_deg: 0}}
network:
  default: {latency_s: 0.02, jitter_s: 0.005, bandwidth_bps: 10.0e6}
models: {depth: simulated, encoder: vlad, view_alignment: geometric}
