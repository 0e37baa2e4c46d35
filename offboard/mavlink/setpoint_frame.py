"""SET_POSITION_TARGET_LOCAL_NED packed from a precompiled layout, without building a pymavlink
message: the daemon sends one every tick, and pymavlink's encode (a message object, a header
object, bytearray concatenation) cost several times the packing itself. The bytes are pymavlink's
(``tests/test_link_setpoint_frame.py`` checks them byte for byte against its encoder); a signed
link, or MAVLink 1, goes through pymavlink.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

_MSG = mavlink2.MAVLink_set_position_target_local_ned_message
_PAYLOAD = struct.Struct("<" + _MSG.unpacker.format.lstrip("<"))  # pymavlink's wire order (IfffffffffffHBBB)
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bits)
_CRC_EXTRA = bytes((_MSG.crc_extra,))
_ID_LO, _ID_HI = _MSG.id & 0xFFFF, _MSG.id >> 16
_V2 = float(mavlink2.WIRE_PROTOCOL_VERSION) == 2.0


class PackedSetpoint:
    """What ``MavlinkLink.send`` needs of a message (``pack(mav)``, ``target_system``) for one
    SET_POSITION_TARGET_LOCAL_NED; fields as pymavlink's ``set_position_target_local_ned_encode``
    takes them (time_boot_ms, target_system, target_component, coordinate_frame, type_mask,
    x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)."""

    __slots__ = ("target_system", "target_component", "_wire")

    def __init__(self, time_boot_ms: int, target_system: int, target_component: int, coordinate_frame: int,
                 type_mask: int, x: float, y: float, z: float, vx: float, vy: float, vz: float,
                 afx: float, afy: float, afz: float, yaw: float, yaw_rate: float) -> None:
        self.target_system, self.target_component = target_system, target_component
        # the payload's field order (largest types first), as pymavlink's pack() passes them
        self._wire = (time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, type_mask, target_system,
                      target_component, coordinate_frame)

    def message(self, mav: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
        """The same as a pymavlink message (for signing, MAVLink 1, or anyone who wants fields)."""
        (t, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, mask, ts, tc, frame) = self._wire
        return mav.set_position_target_local_ned_encode(t, ts, tc, frame, mask, x, y, z, vx, vy, vz, afx, afy, afz,
                                                        yaw, yaw_rate)

    def get_type(self) -> str:
        return "SET_POSITION_TARGET_LOCAL_NED"

    def pack(self, mav: mavlink2.MAVLink, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1 or not _V2 or mav.signing.sign_outgoing:
            return self.message(mav).pack(mav, force_mavlink1=force_mavlink1)
        payload = _PAYLOAD.pack(*self._wire).rstrip(b"\0") or b"\0"  # MAVLink 2 drops trailing zeros (keeps one)
        head = _HEADER.pack(0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, _ID_LO, _ID_HI)
        body = head + payload
        return body + struct.pack("<H", x25crc(body[1:] + _CRC_EXTRA).crc)
