# Cube airborne at its target shape (5 m up); follower 3 carries the paper's Case 2 external
# disturbance d(t) = 10 sin t (m/s^2, every NED axis, for t > 10 s) on top of its thrust
# (a = u + d(t), offboard.core.plants.DoubleIntegrator); follower 4 carries the paper's full
# eq. 27 plant a = b(u) + f(t, p, v) + d(t) with b = cos u + u and f of eq. 28 evaluated on its
# world-NED state. The other vehicles are nominal (a = thrust).
description: cube airborne, follower 3 with d(t) = 10 sin t after 10 s, follower 4 with the paper plant
seed: 3
spawn:
  airborne: true
  shape: target
  altitude_m: 5.0
plants:
  3: {model: double_integrator, disturbance: {kind: sinusoid, t0: 10, amplitude: 10}}
  4: {model: paper, f: paper, b: cos_plus_identity, disturbance: {kind: sinusoid, t0: 10, amplitude: 10}}
