# breaks: formation without leaders
# expect: line 3: leaders
name: triangle_plus
frame: ned
agents: [1, 2, 3, 4]
edges:
  - [1, 2]
  - [1, 3]
  - [2, 3]
  - [3, 4]
  - [1, 4]
nominal_positions:
  1: [0, 0, 0]
  2: [4, 0, 0]
  3: [2, 3, 0]
  4: [2, 1, -2]
