"""Property-based tests of the bearing decoder (hypothesis): over arbitrary JSON, arbitrary bytes and
near-valid frames it either rejects the datagram with a frame reason or returns a frame whose
every bearing is either a valid measurement or a rejection with a bearing reason -- nothing else
raises, nothing invalid gets through, and its verdicts agree with ``BearingMeasurement.check``."""

import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.core.bearing_wire import (BEARING_REASONS, FRAME_REASONS, MAX_BEARINGS, WireError, decode_frame,
                                        encode)
from offboard.core.measurement import BearingMeasurement

NOW = 1765678123.0
LIMITS = dict(now=NOW, max_age_s=0.5, max_future_s=0.05)

json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=20)
numbers = st.floats() | st.integers(-3, 3) | st.sampled_from([0.0, 1.0, -1.0, 1e308, -0.0, 2 ** 70])


def unit_vectors():
    return st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: (np.asarray(v) / np.linalg.norm(v)).tolist())


def near_valid_bearing():
    """Bearing objects that are valid, or wrong in one or more fields (types and values)."""
    vec = unit_vectors() | st.lists(numbers, min_size=0, max_size=4) | json_values
    cov = (st.tuples(st.floats(0, 1e-2), st.floats(0, 1e-2), st.floats(-1e-2, 1e-2))
           .map(lambda a: [[a[0], a[2]], [a[2], a[1]]])
           | st.lists(st.lists(numbers, min_size=2, max_size=2), min_size=2, max_size=2) | json_values)
    return st.fixed_dictionaries(
        {"id": mostly(st.integers(0, 6), json_values), "u": mostly(unit_vectors(), vec)},
        optional={"sigma": mostly(st.floats(0, 0.1), numbers | json_values), "cov": cov,
                  "predicted": mostly(st.booleans(), json_values),
                  "t": mostly(st.floats(NOW - 0.45, NOW + 0.04), st.floats(NOW - 1, NOW + 0.2) | numbers | json_values)})


def mostly(valid, other):
    """``valid`` about 9 times in 10 (a header field wrong in every frame hides the bearings)."""
    return st.integers(0, 9).flatmap(lambda k: other if k == 0 else valid)


def near_valid_frame():
    return st.fixed_dictionaries(
        {"type": mostly(st.just("bearings"), json_values), "v": mostly(st.just(1), json_values),
         "vehicle": mostly(st.just(1), st.integers(0, 3) | json_values),
         "t": mostly(st.floats(NOW - 0.45, NOW + 0.04), st.floats(NOW - 0.7, NOW + 0.1) | numbers | json_values),
         "frame": mostly(st.sampled_from(["frd", "ned"]), json_values),
         "bearings": mostly(st.lists(mostly(near_valid_bearing(), json_values), max_size=6), json_values)},
        optional={"seq": mostly(st.integers(0, 2 ** 62), st.integers(-2, 2 ** 64) | json_values)})


def check_outcome(data: bytes, **kw):
    """The decoder's contract, for any input."""
    try:
        wf = decode_frame(data, **kw)
    except WireError as exc:
        assert exc.reason in FRAME_REASONS, exc.reason
        assert str(exc)
        return None
    msg = json.loads(data)
    assert isinstance(msg["bearings"], list) and len(msg["bearings"]) <= MAX_BEARINGS
    # every bearing accounted for exactly once: kept or rejected
    assert len(wf.measurements) + len(wf.rejected) == len(msg["bearings"])
    assert len({r.index for r in wf.rejected}) == len(wf.rejected)
    for r in wf.rejected:
        assert r.reason in BEARING_REASONS and str(r)
    kept_ids = [m.neighbour for m in wf.measurements]
    assert len(set(kept_ids)) == len(kept_ids)  # no duplicates survive
    for m in wf.measurements:
        assert m.check() is None, m.check()
        assert m.observer == wf.vehicle and m.frame in ("frd", "ned")
        assert math.isfinite(m.timestamp) and abs(np.linalg.norm(m.vector) - 1) <= 1e-3
        if m.covariance is not None:
            scale = np.max(np.abs(m.covariance))
            assert scale == 0 or np.all(np.linalg.eigvalsh(m.covariance / scale) >= -1e-9)  # PSD
        if "now" in kw:
            assert NOW - 0.5 <= m.timestamp <= NOW + 0.05
        if kw.get("neighbours") is not None:
            assert m.neighbour in kw["neighbours"]
    return wf


@settings(max_examples=400, deadline=None)
@given(json_values)
def test_arbitrary_json_is_rejected_with_a_reason_or_decoded_into_valid_measurements(value):
    check_outcome(json.dumps(value).encode(), **LIMITS)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_raise_anything_but_wire_error(data):
    try:
        decode_frame(data)
    except WireError as exc:
        assert exc.reason in FRAME_REASONS


@settings(max_examples=1500, deadline=None)
@given(near_valid_frame(), st.booleans())
def test_near_valid_frames_every_bearing_kept_valid_or_rejected_with_a_reason(msg, limits):
    kw = dict(LIMITS, observer=1, neighbours=(2, 3, 4)) if limits else {}
    check_outcome(json.dumps(msg).encode(), **kw)


VALUE_REASONS = ("nan", "zero", "non_unit", "bad_timestamp", "bad_sigma", "bad_covariance", "self_bearing")


@settings(max_examples=800, deadline=None)
@given(st.integers(0, 3), st.lists(numbers, min_size=3, max_size=3), st.none() | numbers,
       st.none() | st.lists(st.lists(numbers, min_size=2, max_size=2), min_size=2, max_size=2), numbers)
def test_decoder_and_measurement_check_agree(nid, u, sigma, cov, t):
    """A structurally valid bearing: the decoder's verdict is ``BearingMeasurement.check``'s."""
    item = {"id": nid, "u": u, "t": t}
    if sigma is not None:
        item["sigma"] = sigma
    if cov is not None:
        item["cov"] = cov
    try:
        data = json.dumps({"type": "bearings", "v": 1, "vehicle": 1, "t": NOW, "frame": "ned",
                           "bearings": [item]}).encode()
        wf = decode_frame(data)
    except WireError as exc:
        assert exc.reason in FRAME_REASONS
        return
    if wf.rejected and wf.rejected[0].reason not in VALUE_REASONS:
        return  # a type-level rejection (e.g. an integer beyond float range)

    def f(x):
        try:
            return float(x)
        except OverflowError:
            return math.inf
    m = BearingMeasurement(1, nid, np.array([f(x) for x in u]), "ned", f(t),
                           None if sigma is None else f(sigma),
                           None if cov is None else np.array([[f(x) for x in r] for r in cov]))
    expected = m.check()
    got = wf.rejected[0].reason if wf.rejected else None
    assert got == (expected[0] if expected else None), (got, expected)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(2, 50), unit_vectors(), st.floats(0, 0.1)), max_size=8,
                unique_by=lambda x: x[0]),
       st.sampled_from(["frd", "ned"]), st.integers(0, 2 ** 62))
def test_valid_frames_round_trip_completely(items, frame, seq):
    ids = [a for a, _, _ in items]
    vec = np.array([u for _, u, _ in items]).reshape(-1, 3)
    sig = [s for _, _, s in items]
    wf = decode_frame(encode(1, NOW, frame, ids, vec, sigma=sig if sig else None, seq=seq), **LIMITS)
    assert wf.rejected == () and wf.seq == seq
    assert [m.neighbour for m in wf.measurements] == ids
    np.testing.assert_array_equal(np.array([m.vector for m in wf.measurements]).reshape(-1, 3), vec)
