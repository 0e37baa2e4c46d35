"""Bearing measurements: the type, the wire format and the sources that produce them."""

from .measurement import BearingMeasurement
from .wire import WireError, decode, encode

__all__ = ["BearingMeasurement", "WireError", "decode", "encode"]
