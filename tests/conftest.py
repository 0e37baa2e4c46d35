import asyncio
import os

os.environ.setdefault("MAVLINK20", "1")

import pytest

from offboard.core.ports import PortPlan
from offboard.ports import find_free_offset


@pytest.fixture(scope="session", autouse=True)
def compiled_controllers():
    """Fill numba's cache once (cold in a fresh clone: ~20 CPU-s) before any test starts daemons,
    so their start-up timing is the daemon's, not the compiler's."""
    from offboard.daemon.compile_cache import warm

    warm()


@pytest.fixture
def port_plan() -> PortPlan:
    """A port plan on free ports (never assumes 14540 is free)."""
    return PortPlan(find_free_offset(32))


async def full_frame(src, n_expected, timeout=3.0):
    """The first frame that holds all ``n_expected`` bearings (earlier frames may predate telemetry)."""
    async def first():
        async for frame in src:
            if len(frame) == n_expected:
                return frame
    return await asyncio.wait_for(first(), timeout)
