"""Child processes of ``offboard demo``; moved to offboard/demo/processes.py (issue 10); shim removed in the final pass."""

from .demo.processes import *  # noqa: F401,F403
from .demo.processes import Child, Swarm, children_cpu_seconds, proc_cpu_seconds, self_cpu_seconds, tail  # noqa: F401
