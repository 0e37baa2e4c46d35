# Cube on the ground (target shape's horizontal layout, >= 2 m apart) in a 3 m/s wind from the
# west (blowing east, NED [0, 3, 0]) with 0.8 m/s Gauss-Markov gusts (2 s correlation time).
# The wind acts through the airframe's linear drag (sim_bridge.physics): PX4's velocity loop must
# hold against it, as on a real vehicle.
description: cube on the ground, 3 m/s east wind + gusts
seed: 2
spawn:
  airborne: false
  shape: target
  spacing_m: 2.0
wind:
  velocity_ned: [0.0, 3.0, 0.0]
  gust_sigma: 0.8
  gust_tau_s: 2.0
