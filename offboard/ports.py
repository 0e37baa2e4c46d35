"""Finding a free base-port offset for a simulated swarm, so runs never collide (binds UDP
sockets to probe). The port plans themselves are offboard.core.ports."""

from __future__ import annotations

import random
import socket

from offboard.core.ports import PortPlan




def udp_port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def busy_ports(plan: PortPlan, n: int) -> list[int]:
    return [p for p in plan.all_ports(n) if not udp_port_free(p)]


def find_free_offset(n: int, *, attempts: int = 200, low: int = 100, high: int = 30000,
                     rng: random.Random | None = None) -> int:
    """A base-port offset whose every port for ``n`` vehicles is free right now.

    The camera block (15540+) starts 960 above the offboard client block, so offsets are
    chosen such that no two blocks overlap for n < 40 vehicles.
    """
    rng = rng or random.Random()
    for _ in range(attempts):
        off = rng.randrange(low, high, 10)
        if max(PortPlan(off).all_ports(n)) > 65535:
            continue
        if not busy_ports(PortPlan(off), n):
            return off
    raise RuntimeError(f"no free port offset found for {n} vehicles after {attempts} attempts")
