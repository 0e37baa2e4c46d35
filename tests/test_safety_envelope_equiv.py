"""The envelope's float fast path against the numpy envelope it replaced (kept here verbatim as
the reference): same setpoint (to rounding) and the same reasons, for every kind, inside, in the
band, outside the fence, unknown position or velocity and non-finite setpoints (hypothesis)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.safety import KINDS, Envelope, Geofence, Limits, Setpoint, _direction

LIM = Limits(max_speed=3.0, max_accel=2.5, max_vertical_speed=1.0, max_vertical_accel=1.5)
FENCES = [Geofence(min=(-10.0, -10.0, -20.0), max=(10.0, 10.0, 0.0), margin=1.0, return_speed=1.0),
          Geofence(min=(-5.0, -3.0, -8.0), max=(4.0, 6.0, -0.5), margin=0.0, return_speed=0.7, brake_gain=2.0)]


def reference_saturate(x, max_norm, max_vertical):
    y = np.array(x, float)
    y[2] = min(max(y[2], -max_vertical), max_vertical)
    big = float(np.max(np.abs(y)))
    if big > 0:
        n = float(np.linalg.norm(y / big)) * big
        if n > max_norm:
            y = (y / big) * (max_norm / (n / big))
    return y


def reference_apply(self, sp: Setpoint, position, velocity, hold_position=None) -> tuple[Setpoint, list[str]]:
    """The safe version of ``sp`` given the current ``position``/``velocity`` (3,) NED.

    Returns (setpoint, reasons): reasons names every rule that changed something
    ("non-finite", "speed", "accel", "fence-band", "outside-fence"). Non-finite input (in the
    setpoint) gives ``hold(hold_position or position, position)``.
    """
    reasons: list[str] = []
    p = np.asarray(position, float) if position is not None else np.full(3, np.nan)
    v = np.asarray(velocity, float) if velocity is not None else np.full(3, np.nan)
    if sp.kind not in KINDS or not sp.finite():
        reasons.append("non-finite")
        sp = self.hold(hold_position if hold_position is not None else p, p)
    L, F = self.limits, self.fence
    lo, hi = F.lo(), F.hi()
    p_ok = p.shape == (3,) and bool(np.all(np.isfinite(p)))
    if p_ok and not F.contains(p) and sp.kind != "position":
        target = np.clip(p, lo + F.margin, np.maximum(hi - F.margin, lo + F.margin))
        sp = Setpoint.vel(_direction(target - p) * F.return_speed)
        reasons.append("outside-fence")
    elif p_ok and sp.kind in ("velocity", "position_velocity", "acceleration"):
        # distance to each wall: outward directions are +axis near hi, -axis near lo
        room_hi, room_lo = hi - p, p - lo
        scale_hi = np.clip(room_hi / F.margin, 0.0, 1.0) if F.margin > 0 else (room_hi > 0).astype(float)
        scale_lo = np.clip(room_lo / F.margin, 0.0, 1.0) if F.margin > 0 else (room_lo > 0).astype(float)
        if sp.kind == "acceleration":
            a = sp.acceleration.copy()
            v_ok = v.shape == (3,) and bool(np.all(np.isfinite(v)))
            vv = v if v_ok else np.zeros(3)
            out_hi = (scale_hi < 1.0) & (a > 0)
            out_lo = (scale_lo < 1.0) & (a < 0)
            if np.any(out_hi | out_lo):
                a[out_hi] = -F.brake_gain * np.maximum(vv[out_hi], 0.0)
                a[out_lo] = -F.brake_gain * np.minimum(vv[out_lo], 0.0)
                sp = replace(sp, acceleration=a)
                reasons.append("fence-band")
        else:
            w = sp.velocity.copy()
            new = np.where(w > 0, w * scale_hi, w * scale_lo)
            if not np.allclose(new, w):
                reasons.append("fence-band")
                sp = replace(sp, velocity=new)
    if sp.position is not None:
        clipped = np.clip(sp.position, lo, hi)
        if not np.array_equal(clipped, sp.position):
            reasons.append("outside-fence")
            sp = replace(sp, position=clipped)
    if sp.velocity is not None:
        s = reference_saturate(sp.velocity, L.max_speed, L.max_vertical_speed)
        if not np.allclose(s, sp.velocity):
            reasons.append("speed")
        sp = replace(sp, velocity=s)
    if sp.acceleration is not None:
        s = reference_saturate(sp.acceleration, L.max_accel, L.max_vertical_accel)
        if not np.allclose(s, sp.acceleration):
            reasons.append("accel")
        sp = replace(sp, acceleration=s)
    if not sp.finite():  # cannot happen with finite limits; belt and braces
        reasons.append("non-finite")
        sp = Setpoint.vel(np.zeros(3))
    return sp, reasons


anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=64)
coord = st.one_of(st.floats(-12, 12), st.sampled_from([-10.0, -9.5, -9.0, 0.0, -0.5, -1.0, 9.0, 9.5, 10.0, -20.0, -19.5]))
vec = st.lists(st.one_of(st.floats(-8, 8), st.floats(-1e6, 1e6), st.sampled_from([0.0, 1e-9, -1e-9])),
               min_size=3, max_size=3).map(np.array)
vec_any = st.lists(anyfloat, min_size=3, max_size=3).map(np.array)
pos = st.one_of(st.lists(coord, min_size=3, max_size=3).map(np.array), vec_any, st.none())


def same(a: Setpoint, b: Setpoint) -> None:
    assert a.kind == b.kind and a.yaw == b.yaw and a.frame == b.frame
    for name in ("position", "velocity", "acceleration"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.shape == (3,) and np.allclose(x, y, rtol=1e-12, atol=1e-300), (name, x, y)


@settings(max_examples=1500, deadline=None)
@given(kind=st.sampled_from(KINDS), a=st.one_of(vec, vec_any), b=st.one_of(vec, vec_any), p=pos,
       v=st.one_of(vec, vec_any, st.none()), hold=st.one_of(st.none(), vec_any, vec), fence=st.sampled_from(FENCES),
       yaw=st.one_of(st.none(), st.floats(-3, 3)))
def test_fast_envelope_equals_the_numpy_envelope(kind, a, b, p, v, hold, fence, yaw):
    env = Envelope(LIM, fence, hold_kp=0.8)
    sp = {"velocity": Setpoint.vel(a, yaw=yaw), "acceleration": Setpoint.acc(a, yaw=yaw),
          "position": Setpoint.pos(a, yaw=yaw), "position_velocity": Setpoint.pos_vel(a, b, yaw=yaw)}[kind]
    got, why = env.apply(sp, p, v, hold_position=hold)
    with np.errstate(all="ignore"):
        want, why_ref = reference_apply(env, sp, p, v, hold_position=hold)
    assert why == why_ref
    same(got, want)


def test_unknown_kind_is_a_hold_in_both():
    env = Envelope(LIM, FENCES[0])
    sp = replace(Setpoint.vel([1.0, 0, 0]), kind="warp")
    got, why = env.apply(sp, np.array([0.0, 0.0, -5.0]), np.zeros(3))
    want, why_ref = reference_apply(env, sp, np.array([0.0, 0.0, -5.0]), np.zeros(3))
    assert why == why_ref == ["non-finite"]
    same(got, want)
