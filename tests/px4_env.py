"""Why real PX4 SITL cannot run here (or None): the one probe of the PX4 tests, cached per session."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

from offboard import px4_sitl

ROOT = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def px4_skip_reason(instances: int = 1, network_namespace: bool = True) -> str | None:
    why = px4_sitl.why_unavailable()
    if why:
        return why
    if os.geteuid() != 0:
        return "running PX4 SITL in a private network namespace needs root (unshare CLONE_NEWNET)"
    if network_namespace:
        probe = subprocess.run([sys.executable, "-c", "from offboard import px4_sitl; px4_sitl.enter_private_network()"],
                               capture_output=True, text=True, cwd=ROOT, timeout=30)
        if probe.returncode != 0:
            return f"cannot make a private network namespace here: {(probe.stderr.strip().splitlines() or ['?'])[-1]}"
    if px4_sitl.free_first_index(instances) is None:
        return f"no {instances} free PX4 instance index(es) (/tmp/px4_lock-0..9 held by other PX4 processes)"
    return None
