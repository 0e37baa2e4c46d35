# 2 leaders + 1 follower for a short PX4 SITL flight (the CI flight test): side 4 m, 5 m up, NED.
name: triangle
frame: ned
agents: [1, 2, 3]
leaders: [1, 2]
edges:
  - [1, 2]
  - [2, 3]
  - [1, 3]
nominal_positions:
  1: [4, 0, -5]
  2: [4, 4, -5]
  3: [0, 2, -5]
