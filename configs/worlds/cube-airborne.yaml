# Cube (configs/formations/cube.yaml): all 8 vehicles spawn armed and hovering in the cube's target
# shape, the lowest 10 m above the ground. Homes are the ground points under the spawns.
# offboard sim --formation configs/formations/cube.yaml --scenario configs/worlds/cube-airborne.yaml
description: cube, airborne at the target shape, 10 m up
seed: 1
spawn:
  airborne: true
  shape: target
  altitude_m: 10.0
