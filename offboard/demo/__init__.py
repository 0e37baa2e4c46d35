"""``offboard demo``: fly a formation in the built-in simulator with one daemon process per drone.

The simulator (``sim_bridge``) runs inside this process; each vehicle's daemon is a separate
``python -m offboard.cli run CONFIG`` process talking MAVLink 2 over UDP to it, exactly as it would
to PX4 SITL. The demo samples the simulator's TRUTH positions and velocities at 10 Hz, prints a
status line per second, and at the end writes a per-follower table and PNG figures to ``--out``.

Convergence criterion (exit status 0 only if it holds, see docs/demo.md): for every follower, its
bearing error e_i(t) = sum over its edges (i, j) of |g_ij - g*_ij| (truth positions) stays below
``--bound`` during the final ``--final-window`` seconds of the formation flight.

By job: ``setup`` (formation, ports, world, the swarm's drone configs), ``run`` (simulator,
daemons, truth sampling, orderly stop), ``processes`` (the child processes), ``report`` (metrics,
tables, figures, verdict), ``status`` (the live status line), ``cli`` (arguments, exit codes;
the ``offboard demo`` subcommand module).
"""

from __future__ import annotations



from .report import (Trace, FollowerRow, agent_bearing_errors, convergence_time, edge_errors,
                     follower_table, incidence, report, table_text, write_figures, write_table_csv, write_trace_csv)
from .setup import (DEFAULT_EDGE_BOUND, FORMATIONS, LAWS, PROFILE_REFERENCE, PROFILES, DemoError,
                    build_world, choose_port_offset, config_extra, default_lead, formation_targets,
                    leader_start_positions, reference_document, resolve_formation, spawn_positions,
                    swarm_configs, swarm_documents, write_swarm_configs)
from .run import RunResult
from .status import StatusPrinter

__all__ = ["report", "Trace", "FollowerRow", "agent_bearing_errors", "convergence_time", "edge_errors", "follower_table", "incidence", "table_text", "write_figures", "write_table_csv", "write_trace_csv", "DEFAULT_EDGE_BOUND", "FORMATIONS", "LAWS", "PROFILE_REFERENCE", "PROFILES", "DemoError", "build_world", "choose_port_offset", "config_extra", "default_lead", "formation_targets", "leader_start_positions", "reference_document", "resolve_formation", "spawn_positions", "swarm_configs", "swarm_documents", "write_swarm_configs", "RunResult", "StatusPrinter"]
