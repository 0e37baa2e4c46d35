import os

os.environ.setdefault("MAVLINK20", "1")

import pytest

from offboard.ports import PortPlan, find_free_offset


@pytest.fixture
def port_plan() -> PortPlan:
    """A port plan on free ports (never assumes 14540 is free)."""
    return PortPlan(find_free_offset(32))
