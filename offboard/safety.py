"""The safety envelope: every setpoint passes through here before it reaches the autopilot.

Pure numpy, no I/O. Two parts:

- ``Envelope.apply(setpoint, position, velocity) -> (setpoint, reasons)``: saturation (vector norm
  and a separate vertical limit, for velocity and acceleration), the geofence box and the
  non-finite guard. It never returns a setpoint with a non-finite number in it.
- ``Supervisor``: the daemon's flight-state machine for the failure paths (bearing loss, too few
  neighbours, link loss, geofence, leaving OFFBOARD). It turns observations into a ``Mode`` and reports each
  transition once with its reason; the daemon logs it and acts.

Frames: everything is local NED (metres, m/s, m/s^2), the MAVLink layer's frame.

Geofence (a box ``lo <= p <= hi`` in local NED):
- inside the box, the component of a velocity setpoint that points out of the box is scaled down
  linearly over the last ``margin`` metres and is zero on the wall (so the vehicle slides along a
  wall and never pushes through it); an acceleration setpoint in that band has its outward
  component replaced by a brake ``-brake_gain * v_out``;
- outside the box, whatever the law wanted is replaced by a velocity setpoint back towards the
  nearest point of the box shrunk by ``margin`` (speed ``return_speed``, still saturated);
- a position setpoint is clipped into the box.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .core.setpoint import KINDS, Setpoint  # noqa: F401  (the one Setpoint type)


@dataclass(frozen=True)
class Limits:
    """Saturation limits. Speeds in m/s, accelerations in m/s^2; vertical = |z| component."""

    max_speed: float = 3.0
    max_accel: float = 3.0
    max_vertical_speed: float = 1.5
    max_vertical_accel: float = 2.0


@dataclass(frozen=True)
class Geofence:
    """Axis-aligned box in local NED: ``min``/``max`` (3,) metres (z is down: altitude -z)."""

    min: tuple[float, float, float] = (-100.0, -100.0, -50.0)
    max: tuple[float, float, float] = (100.0, 100.0, 0.0)
    margin: float = 1.0  # slow-down band inside the walls, m
    return_speed: float = 1.0  # m/s back towards the box when outside
    brake_gain: float = 1.0  # 1/s, acceleration setpoints in the band

    def lo(self) -> np.ndarray:
        return np.asarray(self.min, float)

    def hi(self) -> np.ndarray:
        return np.asarray(self.max, float)

    def contains(self, p) -> bool:
        p = np.asarray(p, float)
        return bool(np.all(np.isfinite(p)) and np.all(p >= self.lo()) and np.all(p <= self.hi()))


def saturate(x: np.ndarray, max_norm: float, max_vertical: float) -> np.ndarray:
    """Clip the vertical component to +-max_vertical, then scale the vector to norm <= max_norm
    (direction kept). x (3,) finite -> (3,)."""
    f = _floats3(x)
    if f is None:  # not a finite (3,): the array version (its documented input is finite)
        y = np.array(x, float)
        y[2] = min(max(y[2], -max_vertical), max_vertical)
        big = float(np.max(np.abs(y)))
        if big > 0:
            n = float(np.linalg.norm(y / big)) * big  # scaled first: no overflow for huge inputs
            if n > max_norm:
                y = (y / big) * (max_norm / (n / big))
        return y
    return np.array(_saturate3(*f, max_norm, max_vertical))


# Envelope.apply works on 3-vectors as plain floats: numpy's per-call overhead (~1-10 us for each
# norm, clip, allclose on a (3,) array) was most of the envelope's cost, the arithmetic is nothing.


def _floats3(x) -> tuple[float, float, float] | None:
    """(x, y, z) as floats if ``x`` is a finite (3,) array (or sequence), else None."""
    x = np.asarray(x, float)
    if x.shape != (3,):
        return None
    a, b, c = x.tolist()
    return (a, b, c) if a - a == 0.0 and b - b == 0.0 and c - c == 0.0 else None  # x - x: nan for inf, nan


def _list3(x) -> list[float]:
    return np.asarray(x, float).tolist()


def _saturate3(x: float, y: float, z: float, max_norm: float, max_vertical: float) -> tuple[float, float, float]:
    """``saturate`` of finite floats (the same operations in the same order)."""
    z = min(max(z, -max_vertical), max_vertical)
    big = max(abs(x), abs(y), abs(z))
    if big > 0:
        a, b, c = x / big, y / big, z / big
        n = math.sqrt(a * a + b * b + c * c) * big  # scaled first: no overflow for huge inputs
        if n > max_norm:
            k = max_norm / (n / big)
            return a * k, b * k, c * k
    return x, y, z


def _close3(a, b) -> bool:
    """np.allclose(a, b) (rtol 1e-5, atol 1e-8) of two finite 3-tuples."""
    return (abs(a[0] - b[0]) <= 1e-8 + 1e-5 * abs(b[0]) and abs(a[1] - b[1]) <= 1e-8 + 1e-5 * abs(b[1])
            and abs(a[2] - b[2]) <= 1e-8 + 1e-5 * abs(b[2]))


def _finite_setpoint(sp: Setpoint) -> bool:
    """``sp.finite()``: some vector given, each a finite (3,)."""
    vs = [x for x in (sp.position, sp.velocity, sp.acceleration) if x is not None]
    return bool(vs) and all(_floats3(x) is not None for x in vs)


def _with(sp: Setpoint, position=None, velocity=None, acceleration=None) -> Setpoint:
    """``dataclasses.replace(sp, ...)`` of the given vectors (as (3,) arrays), without its overhead."""
    return Setpoint(sp.kind, sp.position if position is None else np.array(position),
                    sp.velocity if velocity is None else np.array(velocity),
                    sp.acceleration if acceleration is None else np.array(acceleration), sp.yaw, sp.yaw_rate, sp.frame)


@dataclass(frozen=True)
class Envelope:
    limits: Limits = field(default_factory=Limits)
    fence: Geofence = field(default_factory=Geofence)
    hold_kp: float = 1.0  # 1/s, position feedback of a hold

    def __post_init__(self) -> None:
        # the fence box as floats, once (apply runs every tick)
        object.__setattr__(self, "_box", (tuple(float(c) for c in self.fence.min),
                                          tuple(float(c) for c in self.fence.max)))

    def hold(self, target, position) -> Setpoint:
        """The defined hold: a velocity setpoint ``hold_kp * (target - position)`` towards
        ``target`` (clipped into the fence). A velocity loop with our own position feedback
        behaves the same on PX4 and on the simulator and goes through the same saturation as
        everything else. Unknown/non-finite target or position: zero velocity."""
        t = None if target is None else np.asarray(target, float)
        p = None if position is None else np.asarray(position, float)
        if t is None or p is None or t.shape != (3,) or p.shape != (3,) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            return Setpoint.vel(np.zeros(3))
        with np.errstate(over="ignore", invalid="ignore"):
            d = np.clip(t, self.fence.lo(), self.fence.hi()) - p
            v = self.hold_kp * d
        if not np.all(np.isfinite(v)):  # absurd distances: full speed towards the target
            v = _direction(d) * self.limits.max_speed
        return Setpoint.vel(v)

    def apply(self, sp: Setpoint, position, velocity, hold_position=None) -> tuple[Setpoint, list[str]]:
        """The safe version of ``sp`` given the current ``position``/``velocity`` (3,) NED.

        Returns (setpoint, reasons): reasons names every rule that changed something
        ("non-finite", "speed", "accel", "fence-band", "outside-fence"). Non-finite input (in the
        setpoint) gives ``hold(hold_position or position, position)``.
        """
        reasons: list[str] = []
        p = np.asarray(position, float) if position is not None else np.full(3, np.nan)
        v = np.asarray(velocity, float) if velocity is not None else None
        if sp.kind not in KINDS or not _finite_setpoint(sp):
            reasons.append("non-finite")
            sp = self.hold(hold_position if hold_position is not None else p, p)
        # from here every vector of sp is a finite (3,)
        L, F = self.limits, self.fence
        lo, hi = self._box
        pf = _floats3(p)
        inside = pf is not None and all(lo[i] <= pf[i] <= hi[i] for i in range(3))
        if pf is not None and not inside and sp.kind != "position":
            lo_a, hi_a = np.asarray(lo), np.asarray(hi)
            target = np.clip(p, lo_a + F.margin, np.maximum(hi_a - F.margin, lo_a + F.margin))
            sp = Setpoint.vel(_direction(target - p) * F.return_speed)
            reasons.append("outside-fence")
        elif pf is not None and sp.kind != "position":
            # distance to each wall: outward directions are +axis near hi, -axis near lo
            m = F.margin
            if m > 0:
                s_hi = [min(max((hi[i] - pf[i]) / m, 0.0), 1.0) for i in range(3)]
                s_lo = [min(max((pf[i] - lo[i]) / m, 0.0), 1.0) for i in range(3)]
            else:
                s_hi = [float(hi[i] - pf[i] > 0) for i in range(3)]
                s_lo = [float(pf[i] - lo[i] > 0) for i in range(3)]
            if sp.kind == "acceleration":
                a = _list3(sp.acceleration)
                vv = (_floats3(v) if v is not None else None) or (0.0, 0.0, 0.0)
                changed = False
                for i in range(3):
                    if s_hi[i] < 1.0 and a[i] > 0:
                        a[i], changed = -F.brake_gain * max(vv[i], 0.0), True
                    elif s_lo[i] < 1.0 and a[i] < 0:
                        a[i], changed = -F.brake_gain * min(vv[i], 0.0), True
                if changed:
                    sp = _with(sp, acceleration=a)
                    reasons.append("fence-band")
            else:
                w = _list3(sp.velocity)
                new = [w[i] * (s_hi[i] if w[i] > 0 else s_lo[i]) for i in range(3)]
                if not _close3(new, w):
                    reasons.append("fence-band")
                    sp = _with(sp, velocity=new)
        if sp.position is not None:
            q = _list3(sp.position)
            clipped = [min(max(q[i], lo[i]), hi[i]) for i in range(3)]
            if clipped != q:
                reasons.append("outside-fence")
                sp = _with(sp, position=clipped)
        if sp.velocity is not None:
            w = _list3(sp.velocity)
            s = _saturate3(*w, L.max_speed, L.max_vertical_speed)
            if not _close3(s, w):
                reasons.append("speed")
            sp = _with(sp, velocity=s)
        if sp.acceleration is not None:
            a = _list3(sp.acceleration)
            s = _saturate3(*a, L.max_accel, L.max_vertical_accel)
            if not _close3(s, a):
                reasons.append("accel")
            sp = _with(sp, acceleration=s)
        if not _finite_setpoint(sp):  # cannot happen with finite limits; belt and braces
            reasons.append("non-finite")
            sp = Setpoint.vel(np.zeros(3))
        return sp, reasons


# ---------------------------------------------------------------- supervisor


class Mode(str, enum.Enum):
    """What the daemon does this tick (the ``state`` column of the flight log)."""

    CONNECTING = "connecting"  # waiting for the autopilot's HEARTBEAT
    HANDSHAKE = "handshake"  # streaming, OFFBOARD, arm, climb
    WAIT_START = "wait_start"  # in the air, holding until the mission start time
    FLYING = "flying"  # leader reference / follower control law
    HOLD_BEARINGS = "hold_bearings"  # bearing loss or too few neighbours: position hold
    LINK_LOST = "link_lost"  # no HEARTBEAT: not streaming, waiting for the vehicle
    STOPPING = "stopping"  # on-stop action (HOLD/LAND) in progress
    STOPPED = "stopped"


@dataclass(frozen=True)
class Transition:
    t: float
    old: Mode
    new: Mode
    reason: str


@dataclass
class Supervisor:
    """Failure-path state machine (pure; the daemon feeds it and acts on ``mode``).

    ``bearing_loss_s``: a follower whose valid neighbour bearings have been fewer than
    ``min_neighbours`` for this long holds position; it resumes once enough are back.
    ``link_loss_s``: no HEARTBEAT for this long -> LINK_LOST (stop streaming).
    OFFBOARD exits in flight (``offboard``): after a gap in our own stream (a blocked loop), a
    short link outage or a stall of the sender, re-enter OFFBOARD; otherwise, out of OFFBOARD for longer than
    ``max(2 s, 2/3 link_loss_s)``, the vehicle is under external control and the daemon stops.
    """

    bearing_loss_s: float
    link_loss_s: float
    min_neighbours: int = 1
    mode: Mode = Mode.CONNECTING
    transitions: list[Transition] = field(default_factory=list)
    _short_since: float | None = None
    _last_tick: float = -1e9  # monotonic time of the last flight tick
    _own_gap_at: float = -1e9  # when our own setpoint stream last had a gap > OWN_GAP_S
    _not_offboard_since: float | None = None
    _link_gap_at: float = -1e9  # when a flight tick last saw the link silent > LINK_GAP_S (kept across flights)

    # a link outage shorter than link_loss_s but longer than PX4's COM_OF_LOSS_T (1 s) starves PX4
    # of setpoints too: an OFFBOARD exit this soon after one is its offboard-loss failsafe, which the
    # daemon undoes by re-entering OFFBOARD (as after a declared link loss), not a pilot taking over
    LINK_GAP_S = 0.5
    LINK_GAP_MEMORY_S = 5.0
    OWN_GAP_S = 0.5  # a tick this late means our own stream had a gap PX4 may have failed over on
    OWN_GAP_MEMORY_S = 5.0  # a mode change this soon after such a gap is ours to undo

    def to(self, now: float, new: Mode, reason: str) -> Transition | None:
        if new == self.mode:
            return None
        tr = Transition(now, self.mode, new, reason)
        self.mode = new
        self.transitions.append(tr)
        return tr

    def link(self, now: float, heartbeat_age: float) -> Transition | None:
        """Call every tick in every flying mode; returns the transition to LINK_LOST if any."""
        if self.mode in (Mode.CONNECTING, Mode.LINK_LOST, Mode.STOPPING, Mode.STOPPED):
            return None
        if not (heartbeat_age <= self.link_loss_s):  # also catches NaN
            return self.to(now, Mode.LINK_LOST, f"no HEARTBEAT or telemetry for {heartbeat_age:.1f} s (> {self.link_loss_s:g} s)")
        return None

    def begin_flight(self, mono: float) -> None:
        """Call when the flight loop starts (after every OFFBOARD entry); ``mono`` monotonic s."""
        self._last_tick, self._own_gap_at, self._not_offboard_since = mono, -1e9, None

    def offboard(self, now: float, mono: float, vehicle_mode: str | None, stalled: bool,
                 stall_timeout: float, link_age: float = 0.0) -> tuple[str, str, Transition | None] | None:
        """Call every flight tick after ``link``: None (carry on), ``("restart", reason, tr)``
        (a short link outage, or our own stream had a gap or stalled: -> HANDSHAKE, re-enter
        OFFBOARD) or ``("left", reason, None)`` (a pilot or a failsafe took over: stop, do not
        fight it). ``link_age``: s since the autopilot last sent anything."""
        if link_age > self.LINK_GAP_S:
            self._link_gap_at = mono
        elif vehicle_mode not in (None, "OFFBOARD") and mono - self._link_gap_at < self.LINK_GAP_MEMORY_S:
            reason = (f"vehicle in {vehicle_mode} after a link outage shorter than timeouts.link_loss_s "
                      f"(PX4's offboard-loss failsafe): re-entering OFFBOARD")
            return "restart", reason, self.to(now, Mode.HANDSHAKE, reason)
        if mono - self._last_tick > self.OWN_GAP_S:
            self._own_gap_at = mono
        self._last_tick = mono
        if vehicle_mode != "OFFBOARD" and mono - self._own_gap_at < self.OWN_GAP_MEMORY_S:
            reason = f"vehicle in {vehicle_mode} after a gap in our own setpoint stream: re-entering OFFBOARD"
            return "restart", reason, self.to(now, Mode.HANDSHAKE, reason)
        if vehicle_mode != "OFFBOARD":
            self._not_offboard_since = self._not_offboard_since or now
            if now - self._not_offboard_since > max(2.0, 2 * self.link_loss_s / 3):
                return "left", (f"vehicle left OFFBOARD (now {vehicle_mode}) without a link loss: "
                                f"a pilot or a failsafe took over; the daemon does not fight it"), None
        else:
            self._not_offboard_since = None
        if stalled:
            reason = f"setpoint stream stalled > {stall_timeout:g} s (control loop blocked): re-entering OFFBOARD"
            return "restart", reason, self.to(now, Mode.HANDSHAKE, reason)
        return None

    def bearings(self, now: float, n_valid: int, needed: bool = True) -> Transition | None:
        """Follower bearing check between FLYING and HOLD_BEARINGS (leaders pass needed=False)."""
        if self.mode not in (Mode.FLYING, Mode.HOLD_BEARINGS):
            self._short_since = None
            return None
        if not needed or n_valid >= self.min_neighbours:
            self._short_since = None
            if self.mode == Mode.HOLD_BEARINGS:
                return self.to(now, Mode.FLYING, f"{n_valid} valid neighbour bearings again (>= {self.min_neighbours})")
            return None
        if self._short_since is None:
            self._short_since = now
        if self.mode == Mode.FLYING and now - self._short_since >= self.bearing_loss_s:
            what = "bearing loss: no valid neighbour bearing" if n_valid == 0 else (
                f"formation cannot be flown: {n_valid} valid neighbour bearings < min_neighbours {self.min_neighbours}")
            return self.to(now, Mode.HOLD_BEARINGS, f"{what} for {now - self._short_since:.2f} s")
        return None


def _direction(d) -> np.ndarray:
    """Unit vector along d (zeros for a zero or non-finite d), without overflow."""
    d = np.asarray(d, float)
    with np.errstate(over="ignore", invalid="ignore"):
        big = float(np.max(np.abs(d)))
        if not (np.isfinite(big) and big > 0):
            return np.zeros(3)
        u = d / big
        return u / float(np.linalg.norm(u))


def finite_or(x, fallback) -> np.ndarray:
    """x as a float array if all finite, else ``fallback``."""
    a = np.asarray(x, float)
    return a if np.all(np.isfinite(a)) else np.asarray(fallback, float)


def isfinite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
