"""What PX4 reports is its EKF estimate, not the truth; and its loop answers a setpoint late.

``EstimateModel``: per vehicle a constant position offset plus Gauss-Markov position and
velocity biases and white noise per telemetry sample, fitted to PX4 SIH's LOCAL_POSITION_NED -
truth (docs/simulator.md, "Estimate-error and delay model", "Fidelity to PX4 SIH"). The physics
flies the biased estimate (``Fleet(estimator=...)``), telemetry reports ``estimate(pos, vel)``.

``DelayLine``: a pure transport delay between a received setpoint and ``Fleet.command``, separate
for the horizontal (x, y, yaw) and vertical (z) parts. Pure numpy/Python, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard.core.setpoint import Setpoint
from sim_bridge.dynamics import KIND_CODES, SetpointKind, as_kind, kind_name


def _check_nonneg(obj, names) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{type(obj).__name__}.{name}: must be a finite number >= 0, got {v!r}")


# (1 + x) exp(-x) = exp(-1): a cascade of two first-order lags with time constant tau / X_E has
# the autocorrelation (1 + t/T) exp(-t/T), T = tau / X_E, which falls to 1/e at tau.
_X_E = 2.146193


@dataclass(frozen=True)
class EstimateParams:
    """Estimate error model, per axis (n, e, d). Fitted to PX4 SIH in formation flight
    (docs/simulator.md, "Fidelity to PX4 SIH"; benchmarks/px4_sitl/flight_errors.py).

    Velocity error = a Gauss-Markov bias: std ``vel_bias_sigma`` north (and east unless
    ``vel_bias_sigma_e``), ``vel_bias_sigma_z`` down; correlation times ``vel_bias_tau_s`` north
    (and east unless ``vel_bias_tau_e_s``), ``vel_bias_tau_z_s`` down; the horizontal ones then
    high-passed with time constant ``vel_bias_highpass_s`` (0 = not): PX4's horizontal velocity
    error has little power below ~0.03 Hz (its autocorrelation goes negative after ~6 s); the
    sigmas are the std before the high-pass.
    Position error = a constant per-vehicle offset (the EKF origin's error; std
    ``pos_offset_sigma_m`` horizontal, ``pos_offset_sigma_z_m`` down) + the velocity bias
    integrated with a leak (the EKF integrates its velocity error, GPS pulls the position back:
    p' = v_bias - p / T, T = ``pos_follows_vel_s`` horizontal, ``pos_follows_vel_z_s`` down; 0 =
    not coupled) + an independent Gauss-Markov bias (std ``pos_bias_sigma_m`` horizontal,
    ``height_extra`` times that down, correlation time ``pos_bias_tau_s``).
    ``origin_sigma_m`` horizontal, ``origin_sigma_z_m`` down: the std of each vehicle's local
    frame error (PX4 places its EKF origin off the true home): the controllers hold the local
    estimate, so a position setpoint is held that far off in truth, while the global estimate
    (GLOBAL_POSITION_INT, ``estimate``) does not show it. ``bias()`` includes it, ``estimate`` not.
    ``common_share`` (n, e, d): share of each Gauss-Markov bias's variance that all vehicles of a
    world have in common (PX4 SIH instances draw their sensor noise from the same unseeded
    sequence); ``offset_common_share`` the same for the offsets. Only the rest differs between
    vehicles, and only that moves bearings.
    ``bias_order`` 2: white noise through two equal first-order lags (autocorrelation
    (1 + t/T) exp(-t/T), spectrum ~f^-4, as PX4's EKF output); 1: one lag (exp(-t/tau)). Either
    way tau is the 1/e time of the autocorrelation. White noise is drawn per ``estimate`` call
    (one telemetry sample)."""

    enabled: bool = True
    pos_bias_sigma_m: float = 0.06
    height_extra: float = 3.2
    pos_bias_tau_s: float = 5.0
    pos_offset_sigma_m: float = 0.0
    pos_offset_sigma_z_m: float = 0.40
    vel_bias_sigma: float = 0.18
    vel_bias_sigma_e: float | None = 0.50
    vel_bias_sigma_z: float = 0.175
    vel_bias_tau_s: float = 5.5
    vel_bias_tau_e_s: float | None = 6.5
    vel_bias_highpass_s: float = 8.0
    vel_bias_tau_z_s: float = 4.5
    pos_follows_vel_s: float = 0.75
    pos_follows_vel_z_s: float = 1.2
    common_share: tuple[float, float, float] = (0.3, 0.75, 0.6)
    offset_common_share: tuple[float, float, float] = (0.1, 0.8, 0.6)
    origin_sigma_m: float = 0.2
    origin_sigma_z_m: float = 0.37
    bias_order: int = 2
    pos_noise_m: float = 0.002
    vel_noise: float = 0.01

    def __post_init__(self) -> None:
        _check_nonneg(self, ("pos_bias_sigma_m", "height_extra", "pos_bias_tau_s", "pos_offset_sigma_m",
                             "pos_offset_sigma_z_m", "vel_bias_sigma", "vel_bias_sigma_z", "vel_bias_tau_s",
                             "vel_bias_tau_z_s", "vel_bias_highpass_s", "pos_follows_vel_s", "pos_follows_vel_z_s", "origin_sigma_m", "origin_sigma_z_m", "pos_noise_m",
                             "vel_noise"))
        if self.vel_bias_sigma_e is not None:
            _check_nonneg(self, ("vel_bias_sigma_e",))
        if self.vel_bias_tau_e_s is not None:
            _check_nonneg(self, ("vel_bias_tau_e_s",))
            if self.vel_bias_tau_e_s <= 0:
                raise ValueError("EstimateParams: vel_bias_tau_e_s must be > 0")
        if min(self.pos_bias_tau_s, self.vel_bias_tau_s, self.vel_bias_tau_z_s) <= 0:
            raise ValueError("EstimateParams: pos_bias_tau_s, vel_bias_tau_s and vel_bias_tau_z_s must be > 0")
        if self.bias_order not in (1, 2):
            raise ValueError(f"EstimateParams.bias_order: must be 1 or 2, got {self.bias_order!r}")
        for name in ("common_share", "offset_common_share"):
            v = getattr(self, name)
            if not (len(v) == 3 and all(isinstance(x, (int, float)) and 0.0 <= x <= 1.0 for x in v)):
                raise ValueError(f"EstimateParams.{name}: must be three numbers in [0, 1] (n, e, d), got {v!r}")

    @classmethod
    def off(cls) -> "EstimateParams":
        return cls(enabled=False)

    @classmethod
    def sih_hover(cls) -> "EstimateParams":
        """The earlier fit to one SIH vehicle hovering (tests/data/px4_sih): quieter and faster
        than PX4 in formation flight, one horizontal std, no coupling, no common part."""
        return cls(pos_bias_sigma_m=0.12, height_extra=1.45, pos_bias_tau_s=3.2, pos_offset_sigma_m=0.16,
                   pos_offset_sigma_z_m=0.33, vel_bias_sigma=0.185, vel_bias_sigma_e=None, vel_bias_sigma_z=0.16,
                   vel_bias_tau_s=2.4, vel_bias_tau_e_s=None, vel_bias_tau_z_s=3.4, vel_bias_highpass_s=0.0,
                   pos_follows_vel_s=0.0, pos_follows_vel_z_s=0.0, common_share=(0.0, 0.0, 0.0),
                   offset_common_share=(0.0, 0.0, 0.0), origin_sigma_m=0.0, origin_sigma_z_m=0.0)

    def vel_sigma(self) -> np.ndarray:
        e = self.vel_bias_sigma if self.vel_bias_sigma_e is None else self.vel_bias_sigma_e
        return np.array([self.vel_bias_sigma, e, self.vel_bias_sigma_z])

    def vel_tau(self) -> np.ndarray:
        e = self.vel_bias_tau_s if self.vel_bias_tau_e_s is None else self.vel_bias_tau_e_s
        return np.array([self.vel_bias_tau_s, e, self.vel_bias_tau_z_s])


class _GaussMarkov:
    """(n, 3) stationary Gauss-Markov processes with per-axis std ``sigma`` and 1/e time ``tau``
    (3,), order 1 or 2 (EstimateParams), started in the stationary distribution; a share
    ``common`` (3,) of each axis's variance is one process all n rows have in common."""

    def __init__(self, n: int, sigma: np.ndarray, tau: np.ndarray, order: int, rng: np.random.Generator,
                 common: np.ndarray | None = None):
        self.order, self.rng, self.n = order, rng, n
        c = np.zeros(3) if common is None else np.asarray(common, dtype=float)
        self.w_own, self.w_common = np.sqrt(1.0 - c), np.sqrt(c)
        self.tc = np.asarray(tau, dtype=float) / (1.0 if order == 1 else _X_E)
        self.s1 = sigma * (1.0 if order == 1 else math.sqrt(2.0))  # std of the first stage
        m = n + 1  # row n: the common process
        self.x1 = self.s1 * rng.standard_normal((m, 3))
        # second stage: variance s1^2 / 2, covariance with the first stage s1^2 / 2
        self._x = self.x1 if order == 1 else 0.5 * self.x1 + 0.5 * self.s1 * rng.standard_normal((m, 3))

    @property
    def x(self) -> np.ndarray:
        return self.w_own * self._x[:self.n] + self.w_common * self._x[self.n]

    def update(self, dt: float) -> None:
        phi = np.exp(-dt / self.tc)
        if self.order == 2:
            self._x *= phi
            self._x += (1.0 - phi) * self.x1
        self.x1 *= phi
        self.x1 += self.s1 * np.sqrt(1.0 - phi * phi) * self.rng.standard_normal(self.x1.shape)


class EstimateModel:
    """Estimate errors of ``n`` vehicles. ``update(dt)`` advances the biases (``Fleet.step`` does
    this when the model is attached to a Fleet); ``estimate(pos, vel)`` adds bias and noise."""

    def __init__(self, n: int, params: EstimateParams | None = None, rng: np.random.Generator | None = None):
        self.n = int(n)
        self.params = params or EstimateParams()
        self.rng = rng or np.random.default_rng()
        P = self.params
        self._pending_dt = 0.0
        pos_sigma = np.array([P.pos_bias_sigma_m, P.pos_bias_sigma_m, P.pos_bias_sigma_m * P.height_extra])
        self.pos_offset = np.zeros((self.n, 3))
        self.origin_error = np.zeros((self.n, 3))
        if P.enabled:  # start in the stationary distribution, so statistics hold from t = 0
            off_sigma = np.array([P.pos_offset_sigma_m, P.pos_offset_sigma_m, P.pos_offset_sigma_z_m])
            oc = np.asarray(P.offset_common_share, dtype=float)
            self.pos_offset = off_sigma * (np.sqrt(1.0 - oc) * self.rng.standard_normal((self.n, 3))
                                           + np.sqrt(oc) * self.rng.standard_normal(3))
            self.origin_error = (np.array([P.origin_sigma_m, P.origin_sigma_m, P.origin_sigma_z_m])
                                 * self.rng.standard_normal((self.n, 3)))
            self._pos = _GaussMarkov(self.n, pos_sigma, np.full(3, P.pos_bias_tau_s), P.bias_order, self.rng,
                                     P.common_share)
            self._vel = _GaussMarkov(self.n, P.vel_sigma(), P.vel_tau(), P.bias_order, self.rng, P.common_share)
            self._follow_t = np.array([P.pos_follows_vel_s, P.pos_follows_vel_s, P.pos_follows_vel_z_s])
            self._slow = np.zeros((self.n, 3))    # the high-pass's low-pass state
            self._follow = np.zeros((self.n, 3))
            # the high-pass and the leak start at zero: run them into their stationary state
            warm = 5.0 * max(P.vel_bias_highpass_s, P.pos_follows_vel_s, P.pos_follows_vel_z_s)
            for _ in range(int(math.ceil(warm / self.WARMUP_STEP_S))):
                self._advance(self.WARMUP_STEP_S)
            self._advance(0.0)
        else:
            self.pos_bias = np.zeros((self.n, 3))
            self.vel_bias = np.zeros((self.n, 3))

    @property
    def enabled(self) -> bool:
        return self.params.enabled

    UPDATE_PERIOD_S = 0.02  # the biases change over seconds: 50 Hz is plenty

    def update(self, dt: float) -> None:
        if not self.params.enabled or dt <= 0:
            return
        self._pending_dt += dt
        if self._pending_dt < self.UPDATE_PERIOD_S:
            return
        dt, self._pending_dt = self._pending_dt, 0.0
        self._advance(dt)

    WARMUP_STEP_S = 0.1

    def _advance(self, dt: float) -> None:
        P = self.params
        if dt > 0:
            self._pos.update(dt)
            self._vel.update(dt)
        x = self._vel.x
        if P.vel_bias_highpass_s > 0:  # horizontal: v = x - s, s' = (x - s) / T_hp
            if dt > 0:
                self._slow[:, :2] += (1.0 - math.exp(-dt / P.vel_bias_highpass_s)) * (x[:, :2] - self._slow[:, :2])
            x = x - self._slow
        if dt > 0:  # p' = v - p / T, exact for v constant over dt; T = 0: not coupled
            T = self._follow_t
            phi = np.exp(-dt / np.where(T > 0, T, 1.0)) * (T > 0)
            self._follow = phi * self._follow + T * (1.0 - phi) * x
        self.vel_bias = x
        self.pos_bias = self.pos_offset + self._follow + self._pos.x

    def bias(self) -> tuple[np.ndarray, np.ndarray]:
        """(position bias incl. the offset and the local frame's error (n, 3), velocity bias (n, 3)):
        the smooth part the controllers fly on."""
        return self.pos_bias - self.origin_error, self.vel_bias

    def estimate(self, pos: np.ndarray, vel: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Estimated position and velocity (n, 3) for truth (n, 3); disabled = exact copies."""
        pos = np.asarray(pos, dtype=float)
        vel = np.asarray(vel, dtype=float)
        if not self.params.enabled:
            return pos.copy(), vel.copy()
        pe = pos + self.pos_bias
        ve = vel + self.vel_bias
        if noise:
            P = self.params
            if P.pos_noise_m > 0:
                pe = pe + P.pos_noise_m * self.rng.standard_normal(pe.shape)
            if P.vel_noise > 0:
                ve = ve + P.vel_noise * self.rng.standard_normal(ve.shape)
        return pe, ve


@dataclass(frozen=True)
class DelayParams:
    """Setpoint transport delay (s) for the horizontal (x, y, yaw) and vertical (z) parts."""

    enabled: bool = True
    delay_s_xy: float = 0.02   # SIH: setpoint sent -> PX4's attitude setpoint moves, 0-0.02 s; the
    delay_s_z: float = 0.02    # attitude loop's own delay is in the physics (VehicleLimits.tilt_delay_s)

    def __post_init__(self) -> None:
        _check_nonneg(self, ("delay_s_xy", "delay_s_z"))

    @classmethod
    def off(cls) -> "DelayParams":
        return cls(enabled=False)


def _normalised(sp: Setpoint) -> tuple[SetpointKind, np.ndarray, np.ndarray, np.ndarray, float, float]:
    """A setpoint's fields with the ones its loop does not use set to NaN."""
    kind = as_kind(sp.kind)
    f = lambda x: np.full(3, np.nan) if x is None else np.asarray(x, dtype=float).reshape(3)  # noqa: E731
    pos, vel, acc = f(sp.position), f(sp.velocity), f(sp.acceleration)
    if kind in (SetpointKind.VELOCITY, SetpointKind.ACCELERATION):
        pos[:] = np.nan
    if kind == SetpointKind.ACCELERATION:
        vel[:] = np.nan
    y = math.nan if sp.yaw is None else float(sp.yaw)
    yr = math.nan if sp.yaw_rate is None else float(sp.yaw_rate)
    return kind, pos, vel, acc, y, yr


def compose(xy_sp: Setpoint, z_sp: Setpoint) -> Setpoint:
    """One setpoint from the horizontal (x, y, yaw) part of ``xy_sp`` and the z part of ``z_sp``.
    The kind is the highest loop any axis uses (POSITION > VELOCITY > ACCELERATION); per-axis NaN
    keeps each axis on its own loop, as in PX4's trajectory_setpoint."""
    _, p1, v1, a1, y, yr = _normalised(xy_sp)
    _, p2, v2, a2, _, _ = _normalised(z_sp)
    pos = np.array([p1[0], p1[1], p2[2]])
    vel = np.array([v1[0], v1[1], v2[2]])
    acc = np.array([a1[0], a1[1], a2[2]])
    if np.any(np.isfinite(pos)):
        kind = SetpointKind.POSITION
    elif np.any(np.isfinite(vel)):
        kind = SetpointKind.VELOCITY
    elif np.any(np.isfinite(acc)):
        kind = SetpointKind.ACCELERATION
    else:
        kind = SetpointKind.NONE
    none = lambda a: None if not np.any(np.isfinite(a)) else a  # noqa: E731
    return Setpoint(kind_name(kind), none(pos), none(vel), none(acc),
                    None if math.isnan(y) else y, None if math.isnan(yr) else yr)


_NAN3 = (math.nan, math.nan, math.nan)
# columns of a delay-line row: px py pz vx vy vz ax ay az yaw yaw_rate (NaN = not controlled)
_XY_COLS = np.array([0, 1, 3, 4, 6, 7, 9, 10])  # the horizontal part of a setpoint (with yaw)
_Z_COLS = np.array([2, 5, 8])


def _three(x) -> tuple:
    if x is None:
        return _NAN3
    if type(x) is np.ndarray and x.shape == (3,):
        return tuple(x.tolist())
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())


def _row(sp: Setpoint) -> tuple[float, ...]:
    """``_normalised`` as one flat row of 11 floats (the delay line's storage)."""
    kind = KIND_CODES.get(sp.kind)
    if kind is None:
        kind = as_kind(sp.kind)
    pos = _NAN3 if kind in (SetpointKind.VELOCITY, SetpointKind.ACCELERATION) else _three(sp.position)
    vel = _NAN3 if kind == SetpointKind.ACCELERATION else _three(sp.velocity)
    acc = _three(sp.acceleration)
    y = math.nan if sp.yaw is None else float(sp.yaw)
    yr = math.nan if sp.yaw_rate is None else float(sp.yaw_rate)
    return (*pos, *vel, *acc, y, yr)


def kinds_of(rows: np.ndarray) -> np.ndarray:
    """SetpointKind per composed row (m, 11): the highest loop any axis uses (as ``compose``)."""
    fin = np.isfinite(rows)
    has_p, has_v, has_a = fin[:, 0:3].any(1), fin[:, 3:6].any(1), fin[:, 6:9].any(1)
    return np.where(has_p, int(SetpointKind.POSITION),
                    np.where(has_v, int(SetpointKind.VELOCITY),
                             np.where(has_a, int(SetpointKind.ACCELERATION), int(SetpointKind.NONE))))


class DelayLine:
    """Delays setpoints of ``n`` vehicles: the horizontal part of a setpoint pushed at time t takes
    effect at t + delay_s_xy, its vertical part at t + delay_s_z.

    ``push(t, k, sp)``: sp a core Setpoint (offboard.core.setpoint). ``due(t)`` -> [(k, Setpoint)]
    to pass to ``Fleet.command_setpoint`` (each vehicle at most once, only when its effective
    setpoint changed); ``due_arrays(t)`` -> (ks, kinds, rows) the same for ``Fleet.command_rows``
    without per-vehicle objects, kinds as SetpointKind codes. ``clear(k)`` drops vehicle k's
    pending setpoints (call it when the vehicle leaves OFFBOARD, so a stale setpoint cannot override
    HOLD). Disabled or zero delay: a pushed setpoint is due at once.

    ``origin_ned`` (n, 3), optional: setpoints are pushed in each vehicle's LOCAL_NED (as received
    over MAVLink) and released in the physics' world NED: position += origin_ned[k] (the home).
    ``WorldConfig.make_delay_line()`` passes the homes, so the server must not add them again.

    Storage (vectorised over vehicles): one array of pending entries in push order (time, vehicle,
    sequence number, 11 values) and per vehicle the composed row in effect plus the sequence numbers
    of the entries its horizontal and vertical parts come from. ``due`` selects, per part, each
    vehicle's newest entry old enough in one pass, and drops entries older than both parts in effect.
    """

    def __init__(self, n: int, delay_s_xy: float = 0.02, delay_s_z: float = 0.02, enabled: bool = True,
                 origin_ned: np.ndarray | None = None):
        DelayParams(enabled, delay_s_xy, delay_s_z)  # validates
        self.n = int(n)
        self.origin = None if origin_ned is None else np.array(origin_ned, dtype=float).reshape(self.n, 3)
        self.enabled = bool(enabled)
        self.d_xy = float(delay_s_xy) if enabled else 0.0
        self.d_z = float(delay_s_z) if enabled else 0.0
        self._new: list[tuple] = []          # pushed since the last due(): (t, k, seq, 11 values)
        self._seq_next = 0
        self._t = np.empty(0)                # pending entries, push order
        self._k = np.empty(0, dtype=np.int64)
        self._seq = np.empty(0, dtype=np.int64)
        self._rows = np.empty((0, 11))
        self._cur = np.full((self.n, 11), np.nan)              # composed row in effect (LOCAL_NED)
        self._cur_seq = np.full((self.n, 2), -1, dtype=np.int64)  # (xy, z) entry in effect, -1 none

    @classmethod
    def from_params(cls, n: int, params: DelayParams, origin_ned: np.ndarray | None = None) -> "DelayLine":
        return cls(n, params.delay_s_xy, params.delay_s_z, params.enabled, origin_ned)

    def push(self, t: float, k: int, sp: Setpoint) -> None:
        if not 0 <= k < self.n:
            raise IndexError(f"DelayLine: vehicle {k} out of range (n = {self.n})")
        self._new.append((float(t), k, self._seq_next, *_row(sp)))
        self._seq_next += 1

    def clear(self, k: int) -> None:
        self._merge()
        keep = self._k != k
        self._t, self._k, self._seq, self._rows = self._t[keep], self._k[keep], self._seq[keep], self._rows[keep]
        self._cur[k] = np.nan
        self._cur_seq[k] = -1

    def _merge(self) -> None:
        if not self._new:
            return
        a = np.array(self._new, dtype=float)
        self._new = []
        self._t = np.concatenate([self._t, a[:, 0]])
        self._k = np.concatenate([self._k, a[:, 1].astype(np.int64)])
        self._seq = np.concatenate([self._seq, a[:, 2].astype(np.int64)])
        self._rows = np.concatenate([self._rows, a[:, 3:]])

    def due_arrays(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Vehicles whose effective setpoint changed at ``t``: (ks ascending, SetpointKind ints, rows
        (m, 11) world NED: px py pz vx vy vz ax ay az yaw yaw_rate, NaN = not controlled); None if none."""
        self._merge()
        if not self._t.size:
            return None
        eps = 1e-9
        changed = np.zeros(self.n, dtype=bool)
        for part, delay, cols in ((0, self.d_xy, _XY_COLS), (1, self.d_z, _Z_COLS)):
            idx = np.flatnonzero(self._t <= t - delay + eps)
            if not idx.size:
                continue
            rev = idx[::-1]
            ks, first = np.unique(self._k[rev], return_index=True)
            sel = rev[first]  # per vehicle its newest (last pushed) entry old enough for this part
            new = self._seq[sel] > self._cur_seq[ks, part]
            if not new.any():
                continue
            ks, sel = ks[new], sel[new]
            self._cur_seq[ks, part] = self._seq[sel]
            self._cur[ks[:, None], cols] = self._rows[sel[:, None], cols]
            changed[ks] = True
        # entries no newer than both parts in effect can never be selected again
        oldest = self._cur_seq.min(axis=1)
        keep = self._seq > oldest[self._k]
        if not keep.all():
            self._t, self._k, self._seq, self._rows = self._t[keep], self._k[keep], self._seq[keep], self._rows[keep]
        # until both parts exist nothing is released: a setpoint missing an axis would free it
        ks = np.flatnonzero(changed & (oldest >= 0))
        if not ks.size:
            return None
        rows = self._cur[ks]
        kinds = kinds_of(rows)
        if self.origin is not None:
            rows[:, 0:3] += self.origin[ks]  # NaN axes stay NaN
        return ks, kinds, rows

    def due(self, t: float) -> list[tuple[int, Setpoint]]:
        r = self.due_arrays(t)
        if r is None:
            return []
        out = []
        for k, kind, row in zip(r[0].tolist(), r[1].tolist(), r[2]):
            out.append((k, setpoint_of_row(kind, row)))
        return out


def setpoint_of_row(kind: int, row: np.ndarray) -> Setpoint:
    """A Setpoint from a delay-line row and its SetpointKind code (groups without a finite value
    -> None)."""
    none = lambda a: None if not np.any(np.isfinite(a)) else a  # noqa: E731
    y, yr = float(row[9]), float(row[10])
    return Setpoint(kind_name(kind), none(row[0:3].copy()), none(row[3:6].copy()), none(row[6:9].copy()),
                    None if math.isnan(y) else y, None if math.isnan(yr) else yr)
