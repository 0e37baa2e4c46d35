# breaks: a single leader
# expect: line 6: leaders
name: triangle_plus
frame: ned
agents: [1, 2, 3, 4]
leaders: [1]  # <-- broken here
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
