# Paper Section 4.2, external disturbance d = 10 sin(t) on every axis after t = 10 s (Fig. 7a,c).
name: case2_external_disturbance
description: Case 2, external disturbance 10 sin t (t > 10 s) - cube, v0 = [1, 1, 1], seeded random starts.
figure: 7
formation: ../formations/cube.yaml
leaders:
  positions: {1: [4, 0, 4], 2: [4, 4, 4]}
  velocity: {constant: [1, 1, 1]}
followers:
  positions: {random: {seed: 7, low: [0, 0, 0], high: [9, 9, 9], min_separation: 1.5}}
  velocities: zero
# "the equations describing the UAV system are presented in Equation (2)": the Case 1 plant
# (b = cos u + u, f of eq. 28) plus the disturbance.
plant:
  model: paper
  f: paper
  b: cos_plus_identity
  disturbance: {kind: sinusoid, t0: 10, amplitude: 10}
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 10], [10, 20]], threshold: 0.01}
