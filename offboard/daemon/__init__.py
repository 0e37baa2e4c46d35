"""The per-drone formation daemon (``offboard run``), a folder by job:

service.py  Daemon: the task tree, connect, handshake, link-loss wait (one TaskGroup per drone)
flight.py   the fixed-rate flight loop and one tick (bearings -> law -> policy -> envelope -> sender)
policy.py   the role policy, a pure state-in/state-out function
record.py   flight-log header and rows, outcome, summary and the one-line summary
stop.py     the on-stop action (HOLD or LAND, confirmed)
"""

from .policy import LEADER_POSITION_RANGE_M
from .record import (CONVERGENCE_THRESHOLD, EXIT_ERROR, EXIT_HANDSHAKE, EXIT_LEFT_OFFBOARD, EXIT_OK,
                     EXIT_STOP_UNCONFIRMED, Outcome, summary_line)
from .service import Daemon

__all__ = ["Daemon", "Outcome", "summary_line", "CONVERGENCE_THRESHOLD", "LEADER_POSITION_RANGE_M", "EXIT_OK",
           "EXIT_ERROR", "EXIT_HANDSHAKE", "EXIT_STOP_UNCONFIRMED", "EXIT_LEFT_OFFBOARD"]
