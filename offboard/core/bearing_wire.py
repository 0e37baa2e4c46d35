"""The bearing wire format: one JSON object per UDP datagram (UTF-8). Documented in docs/bearings.md.

    {"type": "bearings", "v": 1, "vehicle": 3, "t": 1765678123.456, "frame": "frd",
     "bearings": [{"id": 2, "u": [0.99, 0.1, 0.0], "sigma": 0.0087},
                  {"id": 4, "u": [0.0, 1.0, 0.0], "cov": [[1e-4, 0], [0, 1e-4]], "predicted": true}]}

``vehicle`` is the observer's formation agent id, ``t`` the exposure time in UNIX seconds,
``frame`` "frd" (body) or "ned"; per bearing ``id`` (neighbour agent id), ``u`` (unit 3-vector),
optional ``sigma`` (rad) or ``cov`` (2x2 rad^2, tangent plane), optional ``predicted`` (bool),
optional ``t`` overriding the message time for that bearing.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from .measurement import FRAMES, BearingMeasurement

VERSION = 1
MAX_DATAGRAM = 65000


class WireError(ValueError):
    """A datagram that is not a valid bearing message; says which field is wrong."""


def encode(vehicle: int, t: float, frame: str, ids, vectors, sigma=None, predicted=None) -> bytes:
    """Encode one camera frame: ``ids`` (k,), ``vectors`` (k, 3), ``sigma`` scalar or (k,)."""
    vectors = np.asarray(vectors, dtype=float).reshape(-1, 3)
    k = len(vectors)
    sig = np.broadcast_to(np.asarray(sigma if sigma is not None else np.nan, dtype=float), (k,))
    pred = np.broadcast_to(np.asarray(predicted if predicted is not None else False, dtype=bool), (k,))
    items = []
    for a, u, s, p in zip(ids, vectors.tolist(), sig.tolist(), pred.tolist()):
        item = {"id": int(a), "u": u}
        if not math.isnan(s):
            item["sigma"] = s
        if p:
            item["predicted"] = True
        items.append(item)
    msg = {"type": "bearings", "v": VERSION, "vehicle": int(vehicle), "t": float(t), "frame": frame,
           "bearings": items}
    return json.dumps(msg, separators=(",", ":")).encode()


def encode_measurements(ms: list[BearingMeasurement]) -> bytes:
    """Encode measurements of one observer (each keeps its own timestamp and uncertainty)."""
    if not ms:
        raise WireError("no measurements to encode")
    items = []
    for m in ms:
        item = {"id": m.neighbour, "u": np.asarray(m.vector, float).tolist(), "t": m.timestamp}
        if m.sigma is not None:
            item["sigma"] = m.sigma
        if m.covariance is not None:
            item["cov"] = np.asarray(m.covariance, float).tolist()
        if m.predicted:
            item["predicted"] = True
        items.append(item)
    msg = {"type": "bearings", "v": VERSION, "vehicle": ms[0].observer, "t": ms[0].timestamp,
           "frame": ms[0].frame, "bearings": items}
    return json.dumps(msg, separators=(",", ":")).encode()


def _num(x, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise WireError(f"{what}: must be a number, got {x!r}")
    try:
        return float(x)
    except OverflowError:  # a JSON integer beyond float range
        raise WireError(f"{what}: number out of range") from None


def decode(data: bytes) -> list[BearingMeasurement]:
    """Parse one datagram. Raises WireError for malformed messages; values are NOT validated
    here beyond types (a NaN or non-unit vector is returned and rejected by ``problem()``)."""
    return decode_frame(data).measurements


@dataclass(frozen=True)
class WireFrame:
    """A decoded datagram: the observer (``vehicle``), message time, frame and measurements
    (which may be empty: a camera frame in which nothing was seen)."""

    vehicle: int
    t: float
    frame: str
    measurements: list


def decode_frame(data: bytes) -> WireFrame:
    """Like ``decode`` but keeps the message header, so an empty frame still names its observer."""
    if len(data) > MAX_DATAGRAM:
        raise WireError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
    try:
        msg = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"not UTF-8 JSON: {exc}") from None
    except RecursionError:  # e.g. "[[[[...": nesting deeper than the parser's stack
        raise WireError("not UTF-8 JSON: nested too deeply") from None
    if not isinstance(msg, dict) or msg.get("type") != "bearings":
        raise WireError("type: must be \"bearings\"")
    if msg.get("v") != VERSION:
        raise WireError(f"v: unsupported version {msg.get('v')!r} (expected {VERSION})")
    vehicle = msg.get("vehicle")
    if not isinstance(vehicle, int) or isinstance(vehicle, bool):
        raise WireError(f"vehicle: must be an integer agent id, got {vehicle!r}")
    t = _num(msg.get("t"), "t")
    frame = msg.get("frame")
    if frame not in FRAMES:
        raise WireError(f"frame: must be one of {FRAMES}, got {frame!r}")
    items = msg.get("bearings")
    if not isinstance(items, list):
        raise WireError("bearings: must be a list")
    out = []
    for k, it in enumerate(items):
        if not isinstance(it, dict):
            raise WireError(f"bearings[{k}]: must be an object")
        nid = it.get("id")
        if not isinstance(nid, int) or isinstance(nid, bool):
            raise WireError(f"bearings[{k}].id: must be an integer agent id, got {nid!r}")
        u = it.get("u")
        if not isinstance(u, list) or len(u) != 3:
            raise WireError(f"bearings[{k}].u: must be a list of 3 numbers")
        vec = np.array([_num(x, f"bearings[{k}].u") for x in u])
        sigma = _num(it["sigma"], f"bearings[{k}].sigma") if "sigma" in it else None
        cov = None
        if "cov" in it:
            try:
                cov = np.array(it["cov"], dtype=float)
            except (TypeError, ValueError, OverflowError):
                raise WireError(f"bearings[{k}].cov: must be a 2x2 list of numbers") from None
            if cov.shape != (2, 2):
                raise WireError(f"bearings[{k}].cov: must be 2x2")
        ts = _num(it["t"], f"bearings[{k}].t") if "t" in it else t
        out.append(BearingMeasurement(vehicle, nid, vec, frame, ts, sigma, cov, bool(it.get("predicted", False))))
    return WireFrame(vehicle, t, frame, out)
