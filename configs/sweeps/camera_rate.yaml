# Beyond the paper: the paper's laws (Case 3 gains, designed at 1 kHz) fed by a slower camera.
# Between frames each bearing is held (zero-order hold, as the daemon holds its latest bearing).
# 36 runs of 15 s, a few minutes on 2 shared cores.
name: camera_rate
description: success rate and steady bearing error vs the camera's frame rate, both paper laws, the cube
seed: 2026
mode: grid
starts: 3
batch_size: 15
formations: [cube]
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
  bearing_pd: {kp: 98.7, kd: 87.4}
parameters:
  camera_rate_hz: [null, 250, 100, 50, 40, 30]   # null: every control step (1 kHz)
  leader_speed: 1.0
plant: {model: double_integrator}
start: {spread: 2.0, min_separation: 0.8}
sim: {dt: 1.0e-3, duration: 15, log_interval: 0.01}
metrics: {threshold: 0.05, steady_window: 3, collision_distance: 0.1}
