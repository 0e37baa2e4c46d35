"""The daemon's compiled controller, built before arming: on a cold numba cache one process
compiles while the others wait (a file lock) and then load its result, so daemons started together
pay one compile, not one each. ``warm()`` fills the cache in a parent before it spawns daemons;
``python -m offboard.daemon.compile_cache [LAW ...]`` does it from a shell (CI, install)."""

from __future__ import annotations

import fcntl
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..control import EdgeSet
from ..control.fast import FAST_LAWS, kernel_cached, make_fast_controller


@contextmanager
def compile_lock(law: str):
    """On a cold cache, one process compiles while the others wait (no CPU) and then load its
    result: daemons started together pay one compile, not one each."""
    if kernel_cached(law):
        yield
        return
    with open(Path(tempfile.gettempdir()) / f"offboard-numba-{os.getuid()}.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        if kernel_cached(law):  # another process compiled it meanwhile: load in parallel
            fcntl.flock(fh, fcntl.LOCK_UN)
            yield
            return
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def build_controller(law: str, edges: EdgeSet, gains_dict: dict | None = None):
    """The daemon's controller for ``law``: the compiled twin (compiled under the lock if the cache
    is cold), or the numpy class for a law without one."""
    if law not in FAST_LAWS:
        return make_fast_controller(law, edges, gains_dict)
    with compile_lock(law):
        return make_fast_controller(law, edges, gains_dict)


def warm(laws=tuple(FAST_LAWS), m: int = 3) -> None:
    """Compile (or load from numba's cache) every law's kernel once, for one agent with m edges
    in 3-D: a parent process calls this before it starts daemons, so they find the cache filled."""
    edges = EdgeSet(np.zeros(1, int), np.zeros(m, int), np.arange(1, m + 1), np.tile([1.0, 0.0, 0.0], (m, 1)))
    for law in laws:
        build_controller(law, edges)


if __name__ == "__main__":  # python -m offboard.daemon.compile_cache [LAW ...]: fill numba's cache (CI, install)
    warm(sys.argv[1:] or tuple(FAST_LAWS))
