# Paper Section 4.1, time-varying velocity formation tracking (Fig. 6).
name: case1_time_varying_v0
description: Case 1, time-varying v0 = [3 sin(2 pi t / 20), 0, 1] - cube, seeded random starts.
figure: 6
formation: ../formations/cube.yaml
leaders:
  positions: {1: [4, 0, 4], 2: [4, 4, 4]}
  # printed: v1(0) = v2(0) = [3 sin(2 pi t/20) 0 1]; read literally (no sign is visibly lost).
  velocity: {constant: [0, 0, 1], amplitude: [3, 0, 0], period: 20}
followers:
  positions: {random: {seed: 6, low: [0, 0, 0], high: [9, 9, 9], min_separation: 1.5}}
  velocities: zero
plant: {model: paper, f: paper, b: cos_plus_identity, disturbance: none}
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 20]], threshold: 0.01}
