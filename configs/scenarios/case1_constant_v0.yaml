# Paper Section 4.1, constant-velocity formation tracking (Fig. 5).
name: case1_constant_v0
description: Case 1, constant v0 = [1, 0, 0] - cube, followers start at seeded random positions.
figure: 5
formation: ../formations/cube.yaml
leaders:
  positions: {1: [4, 0, 4], 2: [4, 4, 4]}
  velocity: {constant: [1, 0, 0]}
followers:
  # "randomly selected": uniform in the box that holds the printed static starts, seeded,
  # at least 1.5 m from each other and from the leaders.
  positions: {random: {seed: 5, low: [0, 0, 0], high: [9, 9, 9], min_separation: 1.5}}
  velocities: zero
plant: {model: paper, f: paper, b: cos_plus_identity, disturbance: none}
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 20]], threshold: 0.01}
