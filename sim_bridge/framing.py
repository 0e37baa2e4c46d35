"""Fast MAVLink 2 framing for the simulator's hot paths, byte-identical to pymavlink.

``FrameEncoder(msg_class)``: frames of one message type for many senders at once. The payloads are
one numpy structured array in pymavlink's wire order (``msg_class.unpacker.format`` and
``ordered_fieldnames``); the header, pymavlink's trailing-zero truncation and the X.25 CRC with
``crc_extra`` (fastcrc's CRC-16/MCRF4XX is the same CRC as pymavlink's ``x25crc``) are applied per
frame. No signing (the simulator does not sign). ``tests/test_sim_bridge_fastpath.py`` checks the
output against ``msg.pack(mav)`` byte for byte.

``decode_set_position_target_local_ned(data)``: the fields of a datagram that is exactly one
valid, unsigned MAVLink 2 SET_POSITION_TARGET_LOCAL_NED frame (CRC checked), else None so the
caller falls back to pymavlink's parser (which then counts or handles whatever it is).
"""

from __future__ import annotations



import re
import struct

import numpy as np
from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2

_NP_TYPES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
             "f": "<f4", "d": "<f8"}
HEADER_LEN = 10


def msg_id_of(msg_class) -> int:
    """The class's message id (``msgId`` in some pymavlink versions, ``id`` in others)."""
    return int(getattr(msg_class, "msgId", None) if hasattr(msg_class, "msgId") else msg_class.id)


def payload_dtype(msg_class) -> np.dtype:
    """numpy dtype of a message's full (untruncated) payload, fields in wire order."""
    fmt = msg_class.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    parts = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    if len(parts) != len(msg_class.ordered_fieldnames):
        raise ValueError(f"{msg_class.msgname}: format {fmt} does not match its fields")
    fields = []
    for name, (count, code) in zip(msg_class.ordered_fieldnames, parts):
        if code not in _NP_TYPES:
            raise ValueError(f"{msg_class.msgname}.{name}: type {code!r} not supported by the fast encoder")
        fields.append((name, _NP_TYPES[code], (int(count),)) if count else (name, _NP_TYPES[code]))
    dt = np.dtype(fields)  # packed: no alignment padding, as struct's '<'
    if dt.itemsize != msg_class.unpacker.size:
        raise ValueError(f"{msg_class.msgname}: dtype size {dt.itemsize} != {msg_class.unpacker.size}")
    return dt


class FrameEncoder:
    """MAVLink 2 frames of one message type (a pymavlink ``MAVLink_<name>_message`` class)."""

    def __init__(self, msg_class):
        self.msg_class = msg_class
        self.msg_id = msg_id_of(msg_class)
        self.crc_extra = int(msg_class.crc_extra)
        self.dtype = payload_dtype(msg_class)
        self.size = self.dtype.itemsize

    def payloads(self, m: int) -> np.ndarray:
        """A zeroed (m,) record array to fill, one row per frame."""
        return np.zeros(m, dtype=self.dtype)

    def frames(self, rec: np.ndarray, seq, src_system, src_component) -> list[bytes]:
        """One frame per record; seq / src_system / src_component are scalars or (m,) arrays."""
        m = len(rec)
        if m == 0:
            return []
        L = self.size
        pay = rec.view(np.uint8).reshape(m, L)
        nz = pay != 0
        # pymavlink strips trailing zero bytes, keeping at least one payload byte
        plen = np.where(nz.any(axis=1), L - np.argmax(nz[:, ::-1], axis=1), 1)
        W = HEADER_LEN + L + 1  # + 1: room for crc_extra after the longest payload
        buf = np.zeros((m, W), dtype=np.uint8)
        buf[:, 0] = 0xFD
        buf[:, 1] = plen
        buf[:, 4] = np.asarray(seq) & 0xFF
        buf[:, 5] = src_system
        buf[:, 6] = src_component
        buf[:, 7] = self.msg_id & 0xFF
        buf[:, 8] = (self.msg_id >> 8) & 0xFF
        buf[:, 9] = (self.msg_id >> 16) & 0xFF
        buf[:, HEADER_LEN:HEADER_LEN + L] = pay
        ends = HEADER_LEN + plen
        buf[np.arange(m), ends] = self.crc_extra  # bytes after the payload are zero (truncated)
        raw = buf.tobytes()
        out = []
        pack_crc = _CRC.pack
        for i, e in enumerate(ends.tolist()):
            o = i * W
            out.append(raw[o:o + e] + pack_crc(mcrf4xx(raw[o + 1:o + e + 1])))
        return out


_CRC = struct.Struct("<H")

# ------------------------------------------------------------------ receive: setpoints

SPT = mavlink2.MAVLink_set_position_target_local_ned_message
_SPT_ID = msg_id_of(SPT)
_SPT_CRC_EXTRA = bytes([SPT.crc_extra])
_SPT_SIZE = SPT.unpacker.size
_SPT_UNPACK = SPT.unpacker.unpack
_SPT_ORDER = tuple(SPT.ordered_fieldnames)
_ZEROS = bytes(_SPT_SIZE)


def decode_set_position_target_local_ned(data: bytes) -> tuple | None:
    """(srcSystem, srcComponent, fields in wire order: time_boot_ms, x, y, z, vx, vy, vz, afx, afy,
    afz, yaw, yaw_rate, type_mask, target_system, target_component, coordinate_frame) if ``data`` is
    exactly one unsigned MAVLink 2 SET_POSITION_TARGET_LOCAL_NED frame with a good CRC; else None."""
    n = len(data)
    if n < HEADER_LEN + 3 or data[0] != 0xFD or data[2] != 0:
        return None
    plen = data[1]
    if n != HEADER_LEN + plen + 2 or plen > _SPT_SIZE or plen == 0:
        return None
    if data[7] | (data[8] << 8) | (data[9] << 16) != _SPT_ID:
        return None
    if mcrf4xx(data[1:HEADER_LEN + plen] + _SPT_CRC_EXTRA) != data[n - 2] | (data[n - 1] << 8):
        return None
    payload = data[HEADER_LEN:HEADER_LEN + plen]
    if plen < _SPT_SIZE:  # MAVLink 2 truncation: missing bytes are zero
        payload = payload + _ZEROS[plen:]
    return data[5], data[6], _SPT_UNPACK(payload)
