# The paper's Fig. 3 formation ("pentagon"), 2D, reconstructed; see docs/formations.md.
# The printed equalities only hold with lost minus signs restored; the reading below is the
# one whose shape is a regular hexagon of side 2 m above the leaders (leaders 1, 2 at the base).
name: pentagon
frame: enu
agents: [1, 2, 3, 4, 5, 6]
leaders: [1, 2]
edges:
  - [1, 2, [1, 0]]                 # printed: g12* = [1 0]
  - [3, 4, [-1, 0]]                # printed: g34* = g12* (minus lost)
  - [5, 6, [-1, 0]]                # printed: g56* = g12* (minus lost)
  - [3, 2, [-0.5, -0.8660254037844386]]   # printed: g32* = [1/2 sqrt3/2] (both signs lost)
  - [6, 4, [-0.5, -0.8660254037844386]]   # printed: g64*
  - [4, 1, [0.5, -0.8660254037844386]]    # printed: g41* = [1/2 sqrt3/2] (one sign lost)
  - [5, 3, [0.5, -0.8660254037844386]]    # printed: g53*
  - [3, 1, [-0.8660254037844386, -0.5]]   # printed: g31* = [sqrt3/2 1/2]
  - [5, 4, [-0.8660254037844386, -0.5]]   # printed: g54*
  - [3, 6, [-0.8660254037844386, 0.5]]    # printed: g36* = [sqrt3/2 1/2]
leader_positions:
  1: [1, 1]
  2: [3, 1]
