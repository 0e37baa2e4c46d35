# breaks: edge (2, 1) contradicts edge (1, 2)
# expect: line 9: edges[1]
name: triangle_plus
frame: ned
agents: [1, 2, 3, 4]
leaders: [1, 2]
edges:
  - [1, 2, [1, 0, 0]]
  - [2, 1, [1, 0, 0]]  # <-- broken here
  - [1, 3]
  - [2, 3]
  - [3, 4]
  - [1, 4]
nominal_positions:
  1: [0, 0, 0]
  2: [4, 0, 0]
  3: [2, 3, 0]
  4: [2, 1, -2]
