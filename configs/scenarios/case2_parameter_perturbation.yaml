# Paper Section 4.2, parameter perturbation: f's position gain 2 -> 10 after t = 10 s (Fig. 7b,d).
name: case2_parameter_perturbation
description: Case 2, parameter perturbation (2 eta -> 10 eta at t = 10 s) - cube, v0 = [1, 1, 1], seeded random starts.
figure: 7
formation: ../formations/cube.yaml
leaders:
  positions: {1: [4, 0, 4], 2: [4, 4, 4]}
  # not stated for this run; the external-disturbance run's v0 is reused
  velocity: {constant: [1, 1, 1]}
followers:
  positions: {random: {seed: 8, low: [0, 0, 0], high: [9, 9, 9], min_separation: 1.5}}
  velocities: zero
plant:
  model: paper
  f: {kind: parameter_perturbation, switch_time: 10, before: 2, after: 10}
  b: cos_plus_identity
  disturbance: none
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
# dt = 1e-3 suffices with the controller's predicted-hold observer (dt study in docs/reproduction.md)
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 10], [10, 20]], threshold: 0.01}
