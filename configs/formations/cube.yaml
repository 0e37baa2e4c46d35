# The paper's Fig. 2 cube (Ding, Zhang, Zhang 2023), reconstructed; see docs/formations.md.
# Side 4 m. Frame ENU as in the paper's figures (z up): leaders 1, 2 on the top face.
name: cube
frame: enu
agents: [1, 2, 3, 4, 5, 6, 7, 8]
leaders: [1, 2]
# [i, j, g*_ij] with g*_ij = (p_j - p_i) / |p_j - p_i|
edges:
  - [3, 2, [1, 0, 0]]        # printed: g32* = [1 0 0]
  - [4, 1, [1, 0, 0]]        # printed: g41*
  - [7, 6, [1, 0, 0]]        # printed: g76*
  - [8, 5, [1, 0, 0]]        # printed: g85*
  - [5, 1, [0, 0, 1]]        # printed: g51* = [0 0 1]
  - [6, 2, [0, 0, 1]]        # printed: g62*
  - [7, 3, [0, 0, 1]]        # printed: g73*
  - [8, 4, [0, 0, 1]]        # printed: g84*
  - [8, 2, [0.5773502691896258, 0.5773502691896258, 0.5773502691896258]]   # printed: g82* = 1/sqrt3 [1 1 1]
  - [4, 3, [0, 1, 0]]        # replaces the misprinted "g32* = g64* = [1/2 sqrt3/2]" (a y-edge)
  - [8, 7, [0, 1, 0]]        # second y-edge: makes B_ff nonsingular
leader_positions:
  1: [4, 0, 4]
  2: [4, 4, 4]
nominal_positions:
  1: [4, 0, 4]
  2: [4, 4, 4]
  3: [0, 4, 4]
  4: [0, 0, 4]
  5: [4, 0, 0]
  6: [4, 4, 0]
  7: [0, 4, 0]
  8: [0, 0, 0]
