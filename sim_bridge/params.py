"""PX4-like parameter table and the MAVLink PARAM protocol (pure: no I/O).

PX4 uses *bytewise* encoding: an INT32 parameter travels as its four bytes reinterpreted as the
float of PARAM_VALUE.param_value / PARAM_SET.param_value (not as a float-converted integer).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: int  # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    default: float
    low: float = -math.inf
    high: float = math.inf
    read_only: bool = False


# PX4 defaults (PX4 main, 2026) unless noted; MPC_* defaults are replaced by the physics limits.
PX4_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_DISARM_LAND", MAV_PARAM_TYPE_REAL32, 2.0, -1.0, 20.0),
    ParamSpec("COM_DISARM_PRFLT", MAV_PARAM_TYPE_REAL32, 10.0, -1.0, 20.0),
    ParamSpec("COM_OBL_RC_ACT", MAV_PARAM_TYPE_INT32, 0, 0, 7),
    ParamSpec("COM_OF_LOSS_T", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 60.0),
    ParamSpec("MAV_SYS_ID", MAV_PARAM_TYPE_INT32, 1, 1, 250, read_only=True),
    ParamSpec("MIS_TAKEOFF_ALT", MAV_PARAM_TYPE_REAL32, 2.5, 0.0, 100.0),
    ParamSpec("MPC_ACC_DOWN_MAX", MAV_PARAM_TYPE_REAL32, 3.0, 2.0, 15.0),
    ParamSpec("MPC_ACC_HOR_MAX", MAV_PARAM_TYPE_REAL32, 5.0, 2.0, 15.0),
    ParamSpec("MPC_ACC_UP_MAX", MAV_PARAM_TYPE_REAL32, 4.0, 2.0, 15.0),
    ParamSpec("MPC_LAND_SPEED", MAV_PARAM_TYPE_REAL32, 0.7, 0.6, 4.0),
    ParamSpec("MPC_TILTMAX_AIR", MAV_PARAM_TYPE_REAL32, 45.0, 20.0, 89.0),
    ParamSpec("MPC_XY_VEL_MAX", MAV_PARAM_TYPE_REAL32, 12.0, 0.0, 20.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", MAV_PARAM_TYPE_REAL32, 1.5, 0.5, 4.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", MAV_PARAM_TYPE_REAL32, 3.0, 0.5, 8.0),
    ParamSpec("RTL_RETURN_ALT", MAV_PARAM_TYPE_REAL32, 30.0, 0.0, 150.0),  # the SIH build's (main 02e73e3b6f)
)


def int_to_wire(value: int) -> float:
    """PX4 bytewise encoding: the int32's four bytes as a float."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def wire_to_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def name_of(param_id) -> str:
    """PARAM_* param_id (bytes or str, NUL padded to 16) -> str."""
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.split(b"\0", 1)[0].decode("ascii", "replace")
    return str(param_id).split("\0", 1)[0]


@dataclass
class ParamValue:
    """One PARAM_VALUE reply: wire value already bytewise-encoded."""
    name: str
    wire_value: float
    kind: int
    count: int
    index: int


class ParamTable:
    """The parameters of one vehicle. ``on_change(name, value)`` runs after an accepted PARAM_SET."""

    def __init__(self, overrides: dict[str, float] | None = None,
                 on_change: Callable[[str, float], None] | None = None,
                 specs: tuple[ParamSpec, ...] = PX4_PARAMS):
        self.specs = tuple(sorted(specs, key=lambda s: s.name))
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self._values = {s.name: float(s.default) for s in self.specs}
        for k, v in (overrides or {}).items():
            if k not in self._index:
                raise KeyError(f"unknown parameter {k!r}")
            self._values[k] = float(v)
        self.on_change = on_change
        self.rejected_sets = 0

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def set_local(self, name: str, value: float) -> None:
        """Set from inside the simulator (no range check, no callback)."""
        self._values[name] = float(value)

    def _reply(self, i: int) -> ParamValue:
        s = self.specs[i]
        v = self._values[s.name]
        wire = int_to_wire(int(v)) if s.kind == MAV_PARAM_TYPE_INT32 else float(v)
        return ParamValue(s.name, wire, s.kind, len(self.specs), i)

    def request_list(self) -> list[ParamValue]:
        return [self._reply(i) for i in range(len(self.specs))]

    def request_read(self, param_id, param_index: int) -> list[ParamValue]:
        """PARAM_REQUEST_READ: by index when ``param_index >= 0``, else by name; unknown -> no reply (PX4)."""
        if param_index >= 0:
            return [self._reply(param_index)] if param_index < len(self.specs) else []
        i = self._index.get(name_of(param_id))
        return [] if i is None else [self._reply(i)]

    def set(self, param_id, wire_value: float, param_type: int) -> list[ParamValue]:
        """PARAM_SET. Decodes by the parameter's own type (as PX4 does), answers PARAM_VALUE with the
        value now in force. Unknown name -> no reply; read-only, non-finite or out-of-range -> the
        old value is echoed and the attempt counted."""
        name = name_of(param_id)
        i = self._index.get(name)
        if i is None:
            self.rejected_sets += 1
            return []
        s = self.specs[i]
        if s.kind == MAV_PARAM_TYPE_INT32:
            value = float(wire_to_int(wire_value))
        else:
            value = float(wire_value)
        if s.read_only or not math.isfinite(value) or not (s.low <= value <= s.high):
            self.rejected_sets += 1
            return [self._reply(i)]
        self._values[name] = value
        if self.on_change is not None:
            self.on_change(name, value)
        return [self._reply(i)]
