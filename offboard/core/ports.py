"""Port plans of a simulated swarm: which UDP port every link of vehicle k binds or sends to.
Pure arithmetic; finding a free base offset (sockets) is offboard/ports.py."""

from __future__ import annotations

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



@dataclass(frozen=True)
class CustomPortPlan(PortPlan):
    """A PortPlan with its own bases, for fleets so large that PX4's 14540+k / 14580+k ranges
    overlap (k >= 40), e.g. the capacity benchmark. ``offset`` is added to every base."""

    vehicle_base: int = 20000
    client_base: int = 24000
    gcs_vehicle_base: int = 28000
    gcs_port: int = 32000
    camera_base: int = 36000
    truth_base: int = 40000

    def vehicle_offboard(self, k: int) -> int:
        return self.vehicle_base + self.offset + k

    def client_offboard(self, k: int) -> int:
        return self.client_base + self.offset + k

    def vehicle_gcs(self, k: int) -> int:
        return self.gcs_vehicle_base + self.offset + k

    def gcs(self) -> int:
        return self.gcs_port + self.offset

    def camera(self, k: int) -> int:
        return self.camera_base + self.offset + k

    def truth(self, k: int) -> int:
        return self.truth_base + self.offset + k
