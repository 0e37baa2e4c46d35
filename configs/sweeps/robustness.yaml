# Beyond the paper: how the two paper laws (Case 3 gains) hold up with an imperfect camera.
# Full grid: bearing noise x dropout x field of view, 3 seeded starts per point (the same starts at
# every point), the cube and the pentagon, leaders moving at 1 m/s. The camera takes a frame every control step
# (1 kHz, the paper's simulation rate; see configs/sweeps/camera_rate.yaml for slower cameras).
# Cost: 720 runs of 15 s at dt = 1 ms, a few minutes on 2 cores (docs/sweeps.md).
name: robustness
description: success rate and steady bearing error vs bearing noise, dropout and field of view, both paper laws
seed: 2026
mode: grid
starts: 3
batch_size: 30
formations: [cube, pentagon]
laws:
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
  bearing_pd: {kp: 98.7, kd: 87.4}
parameters:
  noise_deg: [0, 0.5, 1, 2, 4]          # per tangent axis (angular error RMS = sqrt(2) x this)
  dropout: [0, 0.5, 0.9]                # a missing bearing is held up to max_age_s, as the daemon does
  fov_half_angle_deg: [null, 90, 65, 50] # about each agent's camera axis (its neighbours' mean direction)
  max_age_s: 0.5
  leader_speed: 1.0
  disturbance: none
plant: {model: double_integrator}       # the paper's Case 3 plant
start: {spread: 2.0, min_separation: 0.8}
sim: {dt: 1.0e-3, duration: 15, log_interval: 0.01}
# threshold: the summed bearing error over the cube's 11 edges; 0.05 is about 0.26 deg per edge
# (1.8 cm at the cube's 4 m side). The project's 0.01 (the paper's CT) is below the noise floor of
# a 0.5 deg camera, so with it every noisy run would count as failed (docs/sweeps.md).
metrics: {threshold: 0.05, steady_window: 3, collision_distance: 0.1}
