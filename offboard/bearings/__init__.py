"""Bearing measurements: the type, the wire format, the camera model, the per-observer book and
the sources that produce them (docs/bearings.md). ``SitlVirtualCamera`` (pymavlink) loads lazily."""

from offboard.core.rotation import AttitudeHistory
from .book import DROP_REASONS, BearingBook, BearingSnapshot, IngestReport
from offboard.core.camera_model import CameraFrame, CameraModel, CameraParams
from offboard.core.measurement import BearingMeasurement
from .sources import BearingSource, UdpBearingSource
from offboard.core.bearing_wire import WireError, WireFrame, decode, decode_frame, encode, encode_measurements

__all__ = ["AttitudeHistory", "BearingBook", "BearingMeasurement", "BearingSnapshot", "BearingSource",
           "CameraFrame", "CameraModel", "CameraParams", "DROP_REASONS", "GeoReference", "IngestReport",
           "SitlVirtualCamera", "UdpBearingSource", "WireError", "WireFrame", "decode", "decode_frame",
           "encode", "encode_measurements"]


def __getattr__(name: str):
    if name == "GeoReference":
        from offboard.core.geodesy import GeoReference

        return GeoReference
    if name == "SitlVirtualCamera":
        from . import virtual_camera

        return getattr(virtual_camera, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
