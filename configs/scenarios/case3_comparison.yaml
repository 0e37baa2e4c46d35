# Paper Section 4.3 (Fig. 8, Table 2): proposed law vs bearing-only PD on a disturbed double integrator.
name: case3_comparison
description: Case 3, proposed NDO-backstepping vs bearing-only PD - pentagon (2D), v0 = [1, 1], step disturbance [1, 1] after 10 s.
figure: 8
formation: ../formations/pentagon.yaml
leaders:
  positions: {1: [1, 1], 2: [3, 1]}
  velocity: {constant: [1, 1]}
followers:
  # printed: eta3 = [2 1], eta4 = [3 1], eta5 = [0 2], eta6 = [3 3]; literal eta4 = eta2 (a
  # collision at t = 0), so minus signs were lost. Of the 96 sign restorations with all agents
  # >= 0.5 m apart we take the one with the smallest initial bearing error (5.0): minus signs on
  # the x of eta4 and eta6 (see docs/reproduction.md).
  positions:
    3: [2, 1]
    4: [-3, 1]
    5: [0, 2]
    6: [-3, 3]
  velocities: zero
plant:
  model: double_integrator
  disturbance: {kind: step, t0: 10, value: [1, 1]}
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
  bearing_pd: {kp: 98.7, kd: 87.4}
sim: {dt: 1.0e-3, duration: 20, log_interval: 0.01}
metrics: {windows: [[0, 10], [10, 20]], threshold: 0.01}
# Table 2 as printed: [without disturbance 0 <= t < 10, input disturbance 10 <= t <= 20]
paper:
  table2:
    ndo_backstepping:
      rms_velocity_error: [[2.29, 2.15], [0.1, 0.12]]
      rms_bearing_error: [0.5, 0.02]
      ct_velocity_error: [[1.0, 0.96], [10.3, 10.3]]
      ct_bearing_error: [0.8, 10.0]
    bearing_pd:
      rms_velocity_error: [[2.51, 3.56], [0.24, 0.56]]
      rms_bearing_error: [1.08, 0.20]
      ct_velocity_error: [[8.31, 8.8], [13.2, 14.0]]
      ct_bearing_error: [5.2, 10.0]
