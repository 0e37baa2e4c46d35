# The demo's cube: the paper's Fig. 2 cube (configs/formations/cube.yaml, same places, same 11
# edges: `offboard reproduce` flies that file) braced with diagonals so that every follower sees
# both leaders (two leader bearings: the drift estimate of `ndo_px4` needs them) and none hangs on
# vertical/parallel bearings only. With the paper's edges the weakest
# bearing mode (the lower layer moving vertically with the west face moving east-west) has a
# stiffness of 0.0082 /m (40 s time constant at k1 = 3) and a leaders' height difference or a
# 0.05 m/s velocity-estimate bias moves the lower layer metres (benchmarks/demo_altitude/).
# Side 4 m. Frame ENU as in the paper's figures (z up): leaders 1, 2 on the top face.
name: cube_braced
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
  # braces (not in the paper): a diagonal per follower without one
  - [3, 1, [0.7071067811865476, -0.7071067811865476, 0]]   # top face
  - [4, 2, [0.7071067811865476, 0.7071067811865476, 0]]    # top face
  - [5, 2, [0, 0.7071067811865476, 0.7071067811865476]]    # east face
  - [6, 1, [0, -0.7071067811865476, 0.7071067811865476]]   # east face
  - [7, 2, [0.7071067811865476, 0, 0.7071067811865476]]    # north face
  - [7, 1, [0.5773502691896258, -0.5773502691896258, 0.5773502691896258]]   # body diagonal
  - [8, 1, [0.7071067811865476, 0, 0.7071067811865476]]    # south face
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
