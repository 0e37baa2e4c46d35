"""The bearing wire format: one JSON object per UDP datagram (UTF-8). Documented in docs/bearings.md.

    {"type": "bearings", "v": 1, "vehicle": 3, "t": 1765678123.456, "frame": "frd",
     "bearings": [{"id": 2, "u": [0.99, 0.1, 0.0], "sigma": 0.0087},
                  {"id": 4, "u": [0.0, 1.0, 0.0], "cov": [[1e-4, 0], [0, 1e-4]], "predicted": true}]}

``vehicle`` is the observer's formation agent id, ``t`` the exposure time in UNIX seconds,
``frame`` "frd" (body) or "ned"; per bearing ``id`` (neighbour agent id), ``u`` (unit 3-vector),
optional ``sigma`` (rad) or ``cov`` (2x2 rad^2, tangent plane), optional ``predicted`` (bool),
optional ``t`` overriding the message time for that bearing; optional ``seq`` (integer frame
counter, required in authenticated frames: the replay check).

The decoder is pure (no clock, no sockets: ``now`` is passed in) and validates every field. A
datagram that cannot be a frame raises ``WireError`` with a ``reason`` in ``FRAME_REASONS``; a
frame is otherwise returned with its valid bearings in ``measurements`` and every invalid one in
``rejected`` (a ``Rejection`` with a reason in ``BEARING_REASONS``). Nothing a sender puts in a
datagram raises anything else.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .measurement import FRAMES, BearingMeasurement, covariance_problem_2x2

VERSION = 1
MAX_DATAGRAM = 65000
MAX_BEARINGS = 256  # per frame: bounds the work one datagram can cost (a formation has far fewer)

# Frame-level reasons (the whole datagram is rejected), in the order they are tested.
FRAME_REASONS = ("oversize", "bad_json", "bad_type", "bad_version", "bad_id", "bad_timestamp", "bad_frame",
                 "bad_bearings", "bad_seq", "wrong_observer", "future", "stale")
# Bearing-level reasons (that bearing is rejected, the others of the frame are kept), first that applies.
BEARING_REASONS = ("bad_bearing", "bad_id", "bad_shape", "nan", "zero", "non_unit", "bad_timestamp", "bad_sigma",
                   "bad_covariance", "bad_predicted", "self_bearing", "duplicate", "unknown_neighbour", "future",
                   "stale")


class WireError(ValueError):
    """A datagram that is not a valid bearing frame; ``reason`` is one of ``FRAME_REASONS`` and
    the message names the field."""

    def __init__(self, message: str, reason: str = "bad_type"):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Rejection:
    """One rejected bearing: ``index`` in the frame's ``bearings`` list, ``reason`` (one of
    ``BEARING_REASONS``), ``detail`` (one line naming the field)."""

    index: int
    neighbour: int | None
    reason: str
    detail: str

    def __str__(self) -> str:
        return f"bearings[{self.index}]: {self.detail} ({self.reason})"


@dataclass(frozen=True)
class WireFrame:
    """A decoded datagram: the observer (``vehicle``), message time, frame, the valid
    measurements (may be empty: a camera frame in which nothing was seen), the rejected bearings
    and the optional frame counter ``seq``."""

    vehicle: int
    t: float
    frame: str
    measurements: list
    rejected: tuple = ()
    seq: int | None = None


def encode(vehicle: int, t: float, frame: str, ids, vectors, sigma=None, predicted=None, seq: int | None = None) -> bytes:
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
    if seq is not None:
        msg["seq"] = int(seq)
    return json.dumps(msg, separators=(",", ":")).encode()


def encode_measurements(ms: list[BearingMeasurement], seq: int | None = None) -> bytes:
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
    if seq is not None:
        msg["seq"] = int(seq)
    return json.dumps(msg, separators=(",", ":")).encode()


def decode(data: bytes, **limits) -> list[BearingMeasurement]:
    """The valid measurements of one datagram (``decode_frame(data, **limits).measurements``).
    Raises WireError for a datagram that is not a frame."""
    return decode_frame(data, **limits).measurements


def _is_int(x) -> bool:
    return type(x) is int  # json gives exact types: bool is not an id


def _to_float(x) -> float | None:
    """A JSON number as float; None for anything else (bools, strings, integers beyond float)."""
    tx = type(x)
    if tx is float:
        return x
    if tx is int:
        try:
            return float(x)
        except OverflowError:
            return None
    return None


def _parse(data) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"datagram must be bytes, got {type(data).__name__}", "bad_json")
    if len(data) > MAX_DATAGRAM:
        raise WireError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}", "oversize")
    try:
        msg = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"not UTF-8 JSON: {exc}", "bad_json") from None
    except RecursionError:  # e.g. "[[[[...": nesting deeper than the parser's stack
        raise WireError("not UTF-8 JSON: nested too deeply", "bad_json") from None
    except ValueError as exc:  # e.g. an integer literal with more digits than int() accepts
        raise WireError(f"not UTF-8 JSON: {exc}", "bad_json") from None
    if not isinstance(msg, dict) or msg.get("type") != "bearings":
        raise WireError("type: must be \"bearings\"", "bad_type")
    if msg.get("v") != VERSION or isinstance(msg.get("v"), bool):
        raise WireError(f"v: unsupported version {msg.get('v')!r:.40} (expected {VERSION})", "bad_version")
    return msg


def decode_frame(data: bytes, *, observer: int | None = None, neighbours=None, now: float | None = None,
                 max_age_s: float | None = None, max_future_s: float | None = None,
                 unit_tol: float = 1e-3, clock_offset: float = 0.0) -> WireFrame:
    """Decode and validate one datagram.

    ``observer``: the frame's ``vehicle`` must be this id ("wrong_observer"); ``neighbours``:
    bearings to other ids are rejected ("unknown_neighbour"); ``now`` (UNIX s) with
    ``max_age_s`` / ``max_future_s``: stamps older / further ahead are rejected ("stale" /
    "future"), for the frame's ``t`` and every bearing's own ``t``. None skips that check.
    ``clock_offset``: subtracted from every stamp first (the sender's clock minus the one of
    ``now``; ``offboard.core.clock.system_step()`` for a sender on this host's system clock).
    """
    msg = _parse(data)
    vehicle = msg.get("vehicle")
    if not _is_int(vehicle):
        raise WireError(f"vehicle: must be an integer agent id, got {vehicle!r:.40}", "bad_id")
    t = _to_float(msg.get("t"))
    if t is None or not math.isfinite(t):
        raise WireError(f"t: must be a finite number (UNIX s), got {msg.get('t')!r:.40}", "bad_timestamp")
    t -= clock_offset
    frame = msg.get("frame")
    if frame not in FRAMES:
        raise WireError(f"frame: must be one of {FRAMES}, got {frame!r:.40}", "bad_frame")
    items = msg.get("bearings")
    if not isinstance(items, list):
        raise WireError("bearings: must be a list", "bad_bearings")
    if len(items) > MAX_BEARINGS:
        raise WireError(f"bearings: {len(items)} bearings in one frame (at most {MAX_BEARINGS})", "bad_bearings")
    seq = msg.get("seq")
    if seq is not None and not (_is_int(seq) and 0 <= seq < 2 ** 63):
        raise WireError(f"seq: must be an integer in [0, 2^63), got {seq!r:.40}", "bad_seq")
    if observer is not None and vehicle != observer:
        raise WireError(f"vehicle: frame of vehicle {vehicle} sent to the camera port of vehicle {observer}",
                        "wrong_observer")
    if now is not None and max_future_s is not None and t - now > max_future_s:
        raise WireError(f"t: {t - now:.3f} s ahead of now (max {max_future_s})", "future")
    if now is not None and max_age_s is not None and now - t > max_age_s:
        raise WireError(f"t: {now - t:.3f} s old (max {max_age_s})", "stale")
    ms, rejected = _bearings(items, vehicle, frame, t, neighbours, now, max_age_s, max_future_s, unit_tol,
                             clock_offset)
    return WireFrame(vehicle, t, frame, ms, rejected, seq)


def _structure(it, k: int):
    """Types of one bearing object: (id, u, t, sigma, cov, predicted) or a Rejection."""
    if not isinstance(it, dict):
        return Rejection(k, None, "bad_bearing", "must be an object")
    nid = it.get("id")
    if not _is_int(nid):
        return Rejection(k, None, "bad_id", f"id: must be an integer agent id, got {nid!r:.40}")
    u = it.get("u")
    vec = [_to_float(x) for x in u] if type(u) is list and len(u) == 3 else None
    if vec is None or None in vec:
        return Rejection(k, nid, "bad_shape", "u: must be a list of 3 numbers")
    ts = _to_float(it["t"]) if "t" in it else None
    if "t" in it and ts is None:
        return Rejection(k, nid, "bad_timestamp", f"t: must be a number, got {it['t']!r:.40}")
    sigma = _to_float(it["sigma"]) if "sigma" in it else None
    if "sigma" in it and sigma is None:
        return Rejection(k, nid, "bad_sigma", f"sigma: must be a number, got {it['sigma']!r:.40}")
    cov = None
    if "cov" in it:
        c = it["cov"]
        rows = [[_to_float(x) for x in r] if isinstance(r, list) and len(r) == 2 else None for r in c] \
            if isinstance(c, list) and len(c) == 2 else None
        if rows is None or None in rows or None in rows[0] + rows[1]:
            return Rejection(k, nid, "bad_covariance", "cov: must be a 2x2 list of numbers")
        cov = rows
    pred = it.get("predicted", False)
    if not isinstance(pred, bool):
        return Rejection(k, nid, "bad_predicted", f"predicted: must be true or false, got {pred!r:.40}")
    return nid, vec, ts, sigma, cov, pred


def _value_problem(vehicle, nid, u, ts, sigma, cov, known, now, max_age_s, max_future_s, unit_tol):
    """The first value problem of one structurally valid bearing, in the order of
    ``BearingMeasurement.check()``, as (reason, detail); None if it is valid. Plain floats: a
    frame holds a few bearings, for which numpy's per-call overhead is ~10x the work."""
    if not all(map(math.isfinite, u)):
        return "nan", "u: not finite"
    norm = math.hypot(u[0], u[1], u[2])
    if norm < 1e-9:
        return "zero", "u: zero vector"
    if abs(norm - 1.0) > unit_tol:
        return "non_unit", f"u: not unit (norm {norm:.4g})"
    if not math.isfinite(ts):
        return "bad_timestamp", "t: not finite"
    if sigma is not None and not (math.isfinite(sigma) and sigma >= 0):
        return "bad_sigma", f"sigma: must be finite and >= 0, got {sigma}"
    if cov is not None:
        (a, b), (c, d) = cov
        if not all(map(math.isfinite, (a, b, c, d))):
            return "bad_covariance", "cov: not finite"
        why = covariance_problem_2x2(a, b, c, d)
        if why:
            return "bad_covariance", "cov: " + why
    if nid == vehicle:
        return "self_bearing", "id: the observer itself"
    if known is not None and nid not in known:
        return "unknown_neighbour", f"id: {nid} is not a neighbour"
    if now is not None and max_future_s is not None and ts - now > max_future_s:
        return "future", f"t: {ts - now:.3f} s ahead of now (max {max_future_s})"
    if now is not None and max_age_s is not None and now - ts > max_age_s:
        return "stale", f"t: {now - ts:.3f} s old (max {max_age_s})"
    return None


def _bearings(items, vehicle, frame, t, neighbours, now, max_age_s, max_future_s, unit_tol, clock_offset=0.0):
    rejected: list[Rejection] = []
    valid = []  # (index, id, u, t, sigma, cov, predicted)
    known = None if neighbours is None else (neighbours if isinstance(neighbours, (set, frozenset))
                                             else set(int(a) for a in neighbours))
    for k, it in enumerate(items):
        s = _structure(it, k)
        if isinstance(s, Rejection):
            rejected.append(s)
            continue
        nid, u, ts, sigma, cov, pred = s
        ts = t if ts is None else ts - clock_offset  # no own "t": the frame's
        why = _value_problem(vehicle, nid, u, ts, sigma, cov, known, now, max_age_s, max_future_s, unit_tol)
        if why:
            rejected.append(Rejection(k, nid, *why))
        else:
            valid.append((k, nid, u, ts, sigma, cov, pred))
    # duplicates: every bearing to an id that occurs more than once among the otherwise valid ones
    seen = Counter(v[1] for v in valid)
    ms = []
    for k, nid, u, ts, sigma, cov, pred in valid:
        if seen[nid] > 1:
            rejected.append(Rejection(k, nid, "duplicate", f"id: {nid} appears more than once in the frame"))
        else:
            ms.append(BearingMeasurement(vehicle, nid, np.array(u), frame, ts, sigma,
                                         None if cov is None else np.array(cov), pred))
    if rejected:
        rejected.sort(key=lambda j: j.index)
    return ms, tuple(rejected)
