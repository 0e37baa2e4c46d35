"""Compiled batch simulator (numba): the numpy path's equations over runs x agents x edges.

``simulate`` takes offboard.offline.simulator.simulate's inputs and returns its ``SimResult``;
``inputs`` holds the Monte-Carlo inputs both paths read (bearing noise, random disturbance);
``montecarlo`` draws them for a formation. See docs/performance.md.
"""

from .inputs import BearingNoise, NoisyBearings, RandomDisturbance
from .simulate import simulate

__all__ = ["simulate", "BearingNoise", "NoisyBearings", "RandomDisturbance"]
