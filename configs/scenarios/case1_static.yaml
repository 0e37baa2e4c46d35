# Paper Section 4.1, static formation (Fig. 4). Cube, leaders at rest.
name: case1_static
description: Case 1, static formation - cube, v0 = 0, the paper's Case 1 plant (eq. 27/28).
figure: 4
formation: ../formations/cube.yaml
leaders:
  positions: {1: [4, 0, 4], 2: [4, 4, 4]}
  velocity: static
followers:
  # The printed starts, read literally (extraction may have dropped minus signs; the literal
  # values are six distinct points in a 10 m box, so nothing forces another reading).
  positions:
    3: [3, 7, 6]
    4: [4, 3, 9]
    5: [7, 3, 3]
    6: [6, 2, 3]
    7: [3, 5, 4]
    8: [0, 3, 2]
  velocities: zero
plant: {model: paper, f: paper, b: cos_plus_identity, disturbance: none}
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 20]], threshold: 0.01}
