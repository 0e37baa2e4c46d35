# breaks: a YAML alias bomb (10^10 'lol's if expanded) as the agent list; must stay cheap
# expect: line 5: agents
name: triangle_plus
frame: ned
agents: [&a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol], &a1 [*a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0], &a2 [*a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1], &a3 [*a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2], &a4 [*a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3], &a5 [*a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4], &a6 [*a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5], &a7 [*a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6], &a8 [*a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7], &a9 [*a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8]]  # <-- broken here
leaders: [1, 2]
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
