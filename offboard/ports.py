"""Port plan of a simulated swarm, and finding a free base offset so runs never collide."""

from __future__ import annotations

import random
import socket
from dataclasses import dataclass

OFFBOARD_VEHICLE_BASE = 14580  # vehicle binds 14580+k (PX4 SITL)
OFFBOARD_CLIENT_BASE = 14540  # vehicle sends to 14540+k; the daemon listens here
GCS_VEHICLE_BASE = 18570  # vehicle binds 18570+k
GCS_PORT = 14550  # every vehicle sends its GCS link here
CAMERA_BASE = 15540  # simulated camera of vehicle k sends bearings to 15540+k
TRUTH_BASE = 19410  # SIH display link: vehicle k sends its truth (HIL_STATE_QUATERNION) to 19410+k


@dataclass(frozen=True)
class PortPlan:
    offset: int = 0

    def vehicle_offboard(self, k: int) -> int:
        return OFFBOARD_VEHICLE_BASE + self.offset + k

    def client_offboard(self, k: int) -> int:
        return OFFBOARD_CLIENT_BASE + self.offset + k

    def vehicle_gcs(self, k: int) -> int:
        return GCS_VEHICLE_BASE + self.offset + k

    def gcs(self) -> int:
        return GCS_PORT + self.offset

    def camera(self, k: int) -> int:
        return CAMERA_BASE + self.offset + k

    def truth(self, k: int) -> int:
        return TRUTH_BASE + self.offset + k

    def all_ports(self, n: int) -> list[int]:
        out = [self.gcs()]
        for k in range(n):
            out += [self.vehicle_offboard(k), self.client_offboard(k), self.vehicle_gcs(k), self.camera(k),
                    self.truth(k)]
        return out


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
