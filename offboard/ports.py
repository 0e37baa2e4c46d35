"""Finding a free base-port offset for a simulated swarm, so runs never collide (binds UDP
sockets to probe). The port plans themselves are offboard.core.ports."""

from __future__ import annotations

import random
import socket

from offboard.core.ports import PortPlan




def ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for automatically bound ports (Linux; elsewhere the IANA range)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(x) for x in f.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 49152, 65535


def udp_port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def busy_ports(plan: PortPlan, n: int) -> list[int]:
    return [p for p in plan.all_ports(n) if not udp_port_free(p)]


def find_free_offset(n: int, *, attempts: int = 200, low: int = 100, high: int | None = None,
                     rng: random.Random | None = None) -> int:
    """A base-port offset whose every port for ``n`` vehicles is free right now, and (by default)
    below the kernel's ephemeral range, so no outgoing socket of another program takes one between
    this probe and its bind.

    The camera block (15540+) starts 960 above the offboard client block, so offsets are
    chosen such that no two blocks overlap for n < 40 vehicles.
    """
    rng = rng or random.Random()
    if high is None:
        top = max(PortPlan(0).all_ports(n))
        high = max(ephemeral_ports()[0] - top, low + 10)
    for _ in range(attempts):
        off = rng.randrange(low, high, 10)
        if max(PortPlan(off).all_ports(n)) > 65535:
            continue
        if not busy_ports(PortPlan(off), n):
            return off
    raise RuntimeError(f"no free port offset found for {n} vehicles after {attempts} attempts")
