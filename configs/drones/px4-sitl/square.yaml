# A 4-vehicle square (side 4 m, 6 edges: 4 sides + 2 diagonals) for PX4 SITL with 4 SIH instances,
# the setup of docs/px4-sitl.md and /work/shared/px4-offboard-facts.md. Frame NED, 5 m up.
# Leaders 1 and 2 (the north-west and north-east corners), followers 3 and 4.
name: square
frame: ned
agents: [1, 2, 3, 4]
leaders: [1, 2]
edges:
  - [1, 2]
  - [2, 3]
  - [3, 4]
  - [4, 1]
  - [1, 3]
  - [2, 4]
nominal_positions:
  1: [4, 0, -5]
  2: [4, 4, -5]
  3: [0, 4, -5]
  4: [0, 0, -5]
