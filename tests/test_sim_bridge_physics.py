"""sim_bridge physics, estimate-error model, delay line and world config against PX4/SIH facts
(/work/shared/px4-offboard-facts.md) and their own contracts."""

import math
import textwrap

import numpy as np
import pytest

from offboard.formation_file import load_formation
from offboard.core.plants import build_plant
from offboard.configfile import ConfigError
from sim_bridge.estimator import DelayLine, DelayParams, EstimateModel, EstimateParams, compose
from offboard.core.setpoint import KINDS, Setpoint
from sim_bridge.dynamics import Fleet, SetpointKind, as_kind, kind_name, quaternion_to_rotation
from sim_bridge.position_control import G, VehicleLimits
from sim_bridge.wind import Wind
from sim_bridge.world_config import WorldConfig, geodetic_to_ned, ned_to_geodetic
from sim_bridge.world_loader import load_world

DT = 0.004  # the server's 250 Hz physics step
V, P, A = SetpointKind.VELOCITY, SetpointKind.POSITION, SetpointKind.ACCELERATION


def hover(n=1, limits=None, **kw) -> Fleet:
    pos = np.column_stack([np.arange(n) * 5.0, np.zeros(n), np.full(n, -10.0)])
    return Fleet(n, limits or VehicleLimits(), pos, np.ones(n, bool), **kw)


def run(fleet: Fleet, seconds: float, dt: float = DT, every=None):
    events = []
    for _ in range(int(round(seconds / dt))):
        events += [(fleet.t, k, e) for k, e in fleet.step(dt)]
        if every is not None:
            every(fleet)
    return events


# ---------------------------------------------------------------- velocity / acceleration loops

def test_velocity_step_matches_sih_through_the_default_delay():
    """Recorded SIH (tests/data/px4_sih, 1 m/s north from a position hold, PX4's estimate): 0.65 of
    the step after 1 s, 0.77-0.80 after 3 s (tests/test_px4_fidelity.py replays the recording)."""
    f = hover()
    line = DelayLine.from_params(1, DelayParams())
    line.push(0.0, 0, Setpoint.vel(np.array([2.0, 0.0, 0.0])))
    seen = {}
    for i in range(int(3 / DT)):
        for k, sp in line.due(f.t):
            f.command_setpoint(k, sp)
        f.step(DT)
        for t in (1.0, 3.0):
            if abs(f.t - t) < DT / 2:
                seen[t] = f.vel[0, 0]
    assert seen[1.0] / 2 == pytest.approx(0.65, abs=0.03)
    assert seen[3.0] / 2 == pytest.approx(0.785, abs=0.03)
    assert abs(f.pos[0, 2] + 10.0) < 0.05  # height held meanwhile


def test_loop_behaves_like_the_observed_delays():
    """Facts: the velocity loop behaves like ~0.5 s of delay horizontally, ~0.25 s vertically.
    Measured as the lag that maximises the cross-correlation of setpoint and response for
    band-limited random velocity setpoints, through the default delay line."""
    n, dt, steps = 8, 0.01, 3000
    rng = np.random.default_rng(0)
    sp = rng.normal(size=(steps, n, 3))
    a = 1 - math.exp(-2 * math.pi * 0.5 * dt)  # two first-order low-passes at 0.5 Hz
    for _ in range(2):
        for i in range(1, steps):
            sp[i] = sp[i - 1] + a * (sp[i] - sp[i - 1])
    sp *= 0.6 / sp.std()
    sp[..., 2] *= 0.5
    f = hover(n)
    line = DelayLine.from_params(n, DelayParams())
    resp = np.zeros((steps, n, 3))
    for i in range(steps):
        if i % 4 == 0:  # setpoints at 25 Hz, like the daemon
            for k in range(n):
                line.push(i * dt, k, Setpoint.vel(sp[i, k]))
        for k, s in line.due(i * dt):
            f.command_setpoint(k, s)
        f.step(dt)
        resp[i] = f.vel
    lags = np.arange(100)

    def lag(a, b):
        return lags[np.argmax([np.sum(a[:steps - l] * b[l:]) for l in lags])] * dt
    assert lag(sp[..., :2], resp[..., :2]) == pytest.approx(0.5, abs=0.07)
    assert lag(sp[..., 2], resp[..., 2]) == pytest.approx(0.25, abs=0.05)


def test_acceleration_setpoint_is_tracked_through_a_short_lag():
    f = hover(limits=VehicleLimits(drag_per_s=0.0))
    f.command(0, A, acc=[1.0, -0.5, 0.0])
    run(f, 0.08)
    assert f.acc[0, 0] == 0.0  # the attitude loop's delay (tilt_delay_s 0.09 s), then its lag
    run(f, 1.0)
    np.testing.assert_allclose(f.acc[0], [1.0, -0.5, 0.0], atol=0.01)
    # with SIH's drag the acceleration peaks near 0.73 of the setpoint after 0.4 s and fades
    # toward v = a/drag (SIH recorded, replayed in tests/test_px4_fidelity.py)
    g = hover()
    g.command(0, A, acc=[1.0, 0.0, 0.0])
    peak = []
    run(g, 0.6, every=lambda fl: peak.append(fl.acc[0, 0]))
    assert 0.65 < max(peak) < 0.8
    run(g, 8.0, dt=0.01)
    assert g.vel[0, 0] == pytest.approx(1.0 / g.limits.drag_per_s, rel=0.02)


@pytest.mark.parametrize("drag", [0.0, VehicleLimits().drag_per_s])
def test_speed_acceleration_and_tilt_limits_hold(drag):
    L = VehicleLimits(drag_per_s=drag)
    f = hover(4, limits=L)
    f.command(0, V, vel=[30.0, 30.0, 0.0])
    f.command(1, V, vel=[0.0, 0.0, -20.0])
    f.command(2, V, vel=[0.0, 0.0, 20.0])
    f.command(3, A, acc=[50.0, 0.0, -50.0])
    worst = {"vh": 0.0, "up": 0.0, "dn": 0.0, "tilt": 0.0, "acc_h": 0.0, "acc_up": 0.0}
    lim_tilt = math.radians(L.mpc_tiltmax_air_deg)

    def watch(fl):
        if round(fl.t / 0.01) % 5 == 0:
            _, e = fl.attitude()
            tilt = np.arccos(np.cos(e[:, 0]) * np.cos(e[:, 1]))
            worst["tilt"] = max(worst["tilt"], float(tilt.max()))
        worst["vh"] = max(worst["vh"], float(np.hypot(*fl.vel[0, :2])))
        worst["up"] = max(worst["up"], float(-fl.vel[1, 2]))
        worst["dn"] = max(worst["dn"], float(fl.vel[2, 2]))
        worst["acc_h"] = max(worst["acc_h"], float(np.hypot(fl.acc[:, 0], fl.acc[:, 1]).max()))
        worst["acc_up"] = max(worst["acc_up"], float(-fl.acc[:, 2].min()))
    run(f, 6.0, dt=0.01, every=watch)
    # the velocity *setpoint* is limited; PX4's PI loop (zero at -Ki/Kp) overshoots a step by a
    # few per cent, most without drag
    over = 1.08 if drag == 0 else 1.03
    assert worst["vh"] <= over * L.mpc_xy_vel_max
    if drag == 0:
        assert worst["vh"] > 0.95 * L.mpc_xy_vel_max  # the limit, not something slower, binds
    else:  # with SIH's drag the tilt limit caps the speed first
        assert worst["vh"] == pytest.approx(G * math.tan(lim_tilt) / drag, rel=0.02)
        assert worst["tilt"] == pytest.approx(lim_tilt, abs=1e-3)
    assert L.mpc_z_vel_max_up * 0.95 < worst["up"] <= L.mpc_z_vel_max_up * over
    assert L.mpc_z_vel_max_dn * 0.95 < worst["dn"] <= L.mpc_z_vel_max_dn * over
    # the thrust lag keeps the vehicle under the limits while drag grows (the attitude lag more)
    assert L.mpc_acc_hor_max * (0.9 if drag == 0 else 0.75) < worst["acc_h"] <= L.mpc_acc_hor_max + 1e-6
    assert L.mpc_acc_up_max * 0.9 < worst["acc_up"] <= L.mpc_acc_up_max + 1e-6
    assert worst["tilt"] <= lim_tilt + 1e-6


def test_tilt_limit_binds_when_it_is_tighter_than_the_acceleration_limit():
    L = VehicleLimits(mpc_tiltmax_air_deg=20.0, mpc_acc_hor_max=15.0, drag_per_s=0.0)
    f = hover(limits=L)
    f.command(0, A, acc=[10.0, 0.0, 0.0])
    run(f, 2.0, dt=0.01)
    assert f.acc[0, 0] == pytest.approx(G * math.tan(math.radians(20.0)), rel=1e-3)
    _, e = f.attitude()
    assert -e[0, 1] == pytest.approx(math.radians(20.0), abs=1e-6)  # nose down to go north


def test_position_setpoint_and_hold_hold_against_wind():
    wind = Wind(2, mean_ned=(3.0, -2.0, 0.0))
    f = hover(2, wind=wind)
    f.command(0, P, pos=[5.0, 2.0, -8.0])
    f.hold(1)
    start = f.pos[1].copy()
    run(f, 30.0, dt=0.01)
    np.testing.assert_allclose(f.pos[0], [5.0, 2.0, -8.0], atol=0.05)
    np.testing.assert_allclose(f.pos[1], start, atol=0.05)  # the velocity integrator beats the drag
    assert np.all(np.abs(f.vel) < 0.02)


def test_hold_brakes_a_moving_vehicle_and_stays():
    f = hover()
    f.command(0, V, vel=[8.0, 0.0, 0.0])
    run(f, 5.0, dt=0.01)
    x0 = f.pos[0, 0]
    f.hold(0)
    run(f, 4.0, dt=0.01)
    assert x0 + 3.0 < f.pos[0, 0] < x0 + 12.0  # braked to a stop ahead, not pulled back
    run(f, 16.0, dt=0.01)
    assert abs(f.pos[0, 0] - f.pos_sp[0, 0]) < 0.3 and np.all(np.abs(f.vel[0]) < 0.1)


def test_yaw_setpoint_is_rate_limited():
    f = hover()
    f.command(0, V, vel=[0, 0, 0], yaw=math.radians(170))
    rates = []
    run(f, 6.0, dt=0.01, every=lambda fl: rates.append(abs(fl.yaw_rate[0])))
    assert f.yaw[0] == pytest.approx(math.radians(170), abs=1e-3)
    assert max(rates) <= math.radians(45.0) + 1e-9
    f.command(0, V, vel=[0, 0, 0], yaw_rate=-0.3)
    run(f, 2.0, dt=0.01)
    assert f.yaw_rate[0] == pytest.approx(-0.3, abs=1e-3)


# ---------------------------------------------------------------- ground, takeoff, landing

def test_offboard_climb_lifts_off_after_spool_up_and_lands_with_touchdown():
    f = Fleet(2, VehicleLimits(), np.zeros((2, 3)) + [[0, 0, 0], [3, 0, 0]], np.zeros(2, bool))
    assert f.landed.all() and not f.armed.any()
    f.command(0, V, vel=[0.0, 0.0, -1.0])
    f.command(1, V, vel=[0.0, 0.0, -1.0])  # never armed: stays on the ground
    f.arm(0, True)
    events = run(f, 6.0, dt=0.01)
    lift = [t for t, k, e in events if e == "liftoff"]
    assert len(lift) == 1 and lift[0] == pytest.approx(3.0, abs=0.01)
    assert f.pos[1, 2] == 0.0 and f.landed[1]
    assert not f.landed[0] and f.pos[0, 2] < -2.0
    f.land(0)
    descent = []
    events = run(f, 15.0, dt=0.01, every=lambda fl: descent.append(fl.vel[0, 2]))
    assert [(k, e) for _, k, e in events] == [(0, "touchdown")]
    assert f.landed[0] and f.pos[0, 2] == 0.0 and np.all(f.vel[0] == 0.0)
    assert max(descent) <= f.limits.land_speed + 0.05
    f.hold(0)  # HOLD on the ground does not take off
    run(f, 2.0, dt=0.01)
    assert f.landed[0]


def test_takeoff_climbs_at_takeoff_speed_then_holds():
    f = Fleet(1, VehicleLimits(), np.zeros((1, 3)), np.zeros(1, bool))
    f.arm(0, True)
    f.takeoff(0, 4.0)
    climb = []
    events = run(f, 12.0, dt=0.01, every=lambda fl: climb.append(-fl.vel[0, 2]))
    names = [e for _, _, e in events]
    assert names == ["liftoff", "takeoff_complete"]
    assert max(climb) <= f.limits.takeoff_speed + 1e-6
    assert f.pos[0, 2] == pytest.approx(-4.0, abs=0.05)


def test_disarmed_in_air_falls_to_a_touchdown():
    f = hover()
    f.arm(0, False)
    events = run(f, 3.0, dt=0.01)
    assert [(k, e) for _, k, e in events] == [(0, "touchdown")]
    assert f.landed[0] and f.pos[0, 2] == 0.0


def test_no_liftoff_without_spool_up_or_in_hold():
    f = Fleet(1, VehicleLimits(spool_up_s=3.0), np.zeros((1, 3)), np.zeros(1, bool))
    f.arm(0, True)
    f.hold(0)
    run(f, 4.0, dt=0.01)
    assert f.landed[0]  # armed and spooled, but HOLD
    f.command(0, P, pos=[0.0, 0.0, -3.0])
    run(f, 0.1)
    assert not f.landed[0]


def test_airborne_spawn_is_armed_and_holding():
    f = hover(3)
    assert f.armed.all() and not f.landed.any()
    start = f.pos.copy()
    run(f, 5.0, dt=0.01)
    np.testing.assert_allclose(f.pos, start, atol=1e-6)


def test_command_rejects_infinite_values():
    f = hover()
    with pytest.raises(ValueError, match="vehicle 0: vel is infinite"):
        f.command(0, V, vel=[math.inf, 0, 0])
    with pytest.raises(ValueError, match="3 components"):
        f.command(0, P, pos=[1.0, 2.0])


# ---------------------------------------------------------------- attitude

def test_attitude_is_consistent_with_thrust_and_yaw():
    f = hover(3)
    f.command(0, A, acc=[2.0, 0.0, 0.0], yaw=0.0)
    f.command(1, A, acc=[0.0, 2.0, -1.0], yaw=math.pi / 2)
    run(f, 4.0, dt=0.01)
    q, e = f.attitude()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    R = quaternion_to_rotation(q)
    up = -R[:, :, 2]  # body -z in NED: along the thrust
    thrust = f.thrust_specific_force()
    np.testing.assert_allclose(up, thrust / np.linalg.norm(thrust, axis=1, keepdims=True), atol=1e-9)
    np.testing.assert_allclose(e[:, 2], f.yaw, atol=1e-9)
    assert e[0, 1] < -0.1 and abs(e[0, 0]) < 1e-9   # north: nose down
    assert e[1, 1] < -0.1 and abs(e[1, 0]) < 1e-3   # east while heading east: nose down too
    np.testing.assert_allclose(e[2, :2], 0.0, atol=1e-9)  # hovering: level


# ---------------------------------------------------------------- plants, vectorisation

def test_plant_terms_act_through_the_loop():
    L = VehicleLimits(drag_per_s=0.0)
    plant = build_plant({"model": "double_integrator", "disturbance": {"kind": "step", "t0": 0.0, "value": [1.0, 0.0, 0.5]}})
    f = hover(2, limits=L, plants=[plant, None])
    f.command(0, A, acc=[0.5, 0.0, 0.0])
    f.command(1, A, acc=[0.5, 0.0, 0.0])
    run(f, 1.0)
    np.testing.assert_allclose(f.acc[0], [1.5, 0.0, 0.5], atol=0.01)
    np.testing.assert_allclose(f.acc[1], [0.5, 0.0, 0.0], atol=0.01)
    # position hold rejects the constant disturbance (PX4's integrator)
    f.command(0, P, pos=f.pos[0] + [1.0, 0.0, 0.0])
    target = f.pos_sp[0].copy()
    run(f, 30.0, dt=0.01)
    np.testing.assert_allclose(f.pos[0], target, atol=0.05)


def test_a_plant_that_blows_up_does_not_poison_the_state():
    class Broken:
        def acceleration(self, t, p, v, u):
            return np.where(t > 0.1, np.nan, 1e9) * np.ones_like(u)
    f = hover(2, plants=[Broken(), None])
    f.hold(0)
    run(f, 0.5, dt=0.01)
    assert np.all(np.isfinite(f.pos)) and np.all(np.isfinite(f.vel)) and f.plant_faults > 0
    assert np.all(np.abs(f.acc[0]) <= 100.0 + 1e-9 + f.limits.drag_per_s * np.abs(f.vel[0]))


def test_vectorised_step_equals_per_vehicle_steps():
    rng = np.random.default_rng(3)
    n = 6
    pos = np.column_stack([rng.uniform(-5, 5, (n, 2)), -rng.uniform(2, 8, n)])
    plant = build_plant({"model": "paper", "f": {"kind": "paper", "position_gain": -0.5}, "b": "identity"})
    plants = [plant if k % 3 == 0 else None for k in range(n)]
    many = Fleet(n, VehicleLimits(), pos, np.ones(n, bool), plants=plants, wind=None)
    single = [Fleet(1, VehicleLimits(), pos[k:k + 1], np.ones(1, bool), plants=[plants[k]]) for k in range(n)]
    cmds = [(V, dict(vel=rng.normal(size=3), yaw=0.3)), (P, dict(pos=rng.normal(size=3) - [0, 0, 5])),
            (A, dict(acc=rng.normal(size=3), yaw_rate=0.2)), (P, dict(pos=[1.0, 1.0, -3.0], vel=[0.5, 0, 0])),
            (V, dict(vel=[0, 0, 5.0])), (A, dict(acc=[0, 0, 2.0]))]
    for k, (kind, kw) in enumerate(cmds):
        many.command(k, kind, **kw)
        single[k].command(0, kind, **kw)
    many.arm(5, False)
    single[5].arm(0, False)
    ev_many, ev_single = run(many, 4.0, dt=0.01), []
    for k, s in enumerate(single):
        ev_single += [(t, k, e) for t, _, e in run(s, 4.0, dt=0.01)]
    np.testing.assert_allclose(many.pos, np.vstack([s.pos for s in single]), atol=1e-9)
    np.testing.assert_allclose(many.vel, np.vstack([s.vel for s in single]), atol=1e-9)
    np.testing.assert_allclose(many.yaw, np.concatenate([s.yaw for s in single]), atol=1e-9)
    assert sorted(ev_many) == sorted(ev_single) and ev_many  # vehicles 4 and 5 touch down
    np.testing.assert_allclose(many.attitude()[0], np.vstack([s.attitude()[0] for s in single]), atol=1e-9)


# ---------------------------------------------------------------- estimate model

def test_estimate_errors_have_the_observed_size():
    n = 200
    est = EstimateModel(n, EstimateParams.sih_hover(), np.random.default_rng(1))  # the facts are hover figures; the defaults: tests/test_px4_fidelity.py
    truth_p = np.zeros((n, 3))
    truth_v = np.zeros((n, 3))
    perr, verr = [], []
    for i in range(3000):  # 150 s at 20 Hz telemetry
        est.update(0.05)
        if i % 10 == 0:
            pe, ve = est.estimate(truth_p, truth_v)
            perr.append(pe - truth_p)
            verr.append(ve - truth_v)
    perr, verr = np.array(perr), np.array(verr)
    pn = np.linalg.norm(perr, axis=-1)
    assert 0.3 <= pn.mean() <= 0.5          # facts: 0.3-0.5 m on average
    assert np.percentile(pn, 99) <= 1.5     # up to ~1.2 m
    assert perr[..., 2].std() > 1.5 * perr[..., :2].std()  # mostly height (SIH recorded: 1.9-2.1x)
    assert 0.2 <= np.linalg.norm(verr, axis=-1).mean() <= 0.3  # facts: 0.2-0.3 m/s
    # slowly varying: consecutive samples (0.5 s apart) are strongly correlated
    c = np.corrcoef(perr[:-1, :, 2].ravel(), perr[1:, :, 2].ravel())[0, 1]
    assert c > 0.9


def test_estimate_disabled_is_the_truth():
    est = EstimateModel(3, EstimateParams.off(), np.random.default_rng(0))
    p = np.arange(9.0).reshape(3, 3)
    v = -p
    est.update(1.0)
    pe, ve = est.estimate(p, v)
    np.testing.assert_array_equal(pe, p)
    np.testing.assert_array_equal(ve, v)
    assert not np.any(est.bias()[0]) and not np.any(est.bias()[1])


def test_the_loop_flies_the_estimate_so_zero_velocity_drifts():
    """Facts: leaders on zero-velocity setpoints drift by metres; position hold holds the estimate."""
    n = 20
    est = EstimateModel(n, EstimateParams.sih_hover(), np.random.default_rng(5))  # hover facts; formation flight: tests/test_px4_fidelity.py
    f = hover(n, estimator=est)
    for k in range(n // 2):
        f.command(k, V, vel=[0.0, 0.0, 0.0])
    start = f.pos.copy()
    run(f, 25.0, dt=0.01)
    drift = np.linalg.norm(f.pos - start, axis=1)
    assert 1.0 < drift[: n // 2].mean() < 8.0
    assert drift[n // 2:].max() < 1.5  # HOLD: bounded by the position-estimate error
    pe, _ = est.estimate(f.pos, f.vel, noise=False)
    # HOLD holds the estimate (up to velocity bias / MPC_XY_P; SIH recorded up to 0.68 m); the
    # truth sits off by the bias
    est_err = np.linalg.norm(pe[n // 2:] - f.pos_sp[n // 2:], axis=1)
    truth_err = np.linalg.norm(f.pos[n // 2:] - f.pos_sp[n // 2:], axis=1)
    assert est_err.max() < 1.0 and truth_err.mean() > est_err.mean()


# ---------------------------------------------------------------- delay line

def test_delay_line_delays_horizontal_and_vertical_parts():
    line = DelayLine(2, delay_s_xy=0.5, delay_s_z=0.2)
    line.push(0.0, 0, Setpoint.vel(np.array([1.0, 2.0, 3.0]), yaw=0.5))
    assert line.due(0.19) == []
    assert line.due(0.49) == []  # z is due but x, y are not: nothing is released half-built
    (k, sp), = line.due(0.5)
    assert k == 0 and sp.kind == "velocity" and sp.yaw == 0.5
    np.testing.assert_allclose(sp.velocity, [1.0, 2.0, 3.0])
    line.push(1.0, 0, Setpoint.pos(np.array([5.0, 6.0, -7.0])))
    (k, sp), = line.due(1.2)  # new z (position), old x, y (velocity)
    assert sp.kind == "position"
    np.testing.assert_allclose(sp.position, [np.nan, np.nan, -7.0])
    np.testing.assert_allclose(sp.velocity, [1.0, 2.0, np.nan])
    assert line.due(1.3) == []  # nothing changed
    (k, sp), = line.due(1.5)
    np.testing.assert_allclose(sp.position, [5.0, 6.0, -7.0])
    assert sp.velocity is None
    line.push(2.0, 1, Setpoint.acc(np.array([1.0, 0, 0])))
    line.clear(1)
    assert line.due(5.0) == []


def test_delay_line_disabled_is_immediate_and_composition_keeps_axes():
    line = DelayLine(1, enabled=False)
    line.push(3.0, 0, Setpoint.acc(np.array([0.1, 0.2, 0.3]), yaw_rate=0.1))
    (k, sp), = line.due(3.0)
    assert sp.kind == "acceleration" and sp.yaw_rate == 0.1
    sp = compose(Setpoint.pos_vel(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.1, 0.1])),
                 Setpoint.acc(np.array([0.0, 0.0, -1.0])))
    np.testing.assert_allclose(sp.position, [1.0, 2.0, np.nan])
    np.testing.assert_allclose(sp.acceleration, [np.nan, np.nan, -1.0])


def test_delay_line_converts_local_positions_to_world():
    f = load_formation(f"{FORMATIONS}/pentagon.yaml")
    w = WorldConfig.default(f)
    line = w.make_delay_line()
    k = 2
    assert np.any(w.home_ned[k] != 0)
    line.push(0.0, k, Setpoint("position", position=np.array([1.0, 2.0, -4.0]), velocity=np.array([0.5, 0.0, 0.0])))
    (kk, sp), = line.due(1.0)
    np.testing.assert_allclose(sp.position, w.home_ned[k] + [1.0, 2.0, -4.0])
    np.testing.assert_allclose(sp.velocity, [0.5, 0.0, 0.0])  # velocities are frame-free
    np.testing.assert_allclose(w.to_local(w.home_ned)[k], 0.0)


def test_kind_codes_follow_the_core_setpoint_kinds():
    # one Setpoint type: the physics' codes are the core kinds' loops (position_velocity flies position)
    assert [as_kind(k) for k in KINDS] == [V, A, P, P]
    assert [Setpoint("velocity").loop, Setpoint("position_velocity").loop] == ["velocity", "position"]
    assert [kind_name(c) for c in SetpointKind] == ["none", "position", "velocity", "acceleration"]
    line = DelayLine(1, enabled=False)
    line.push(0.0, 0, Setpoint.pos_vel([1.0, 2.0, -3.0], [0.5, 0.0, 0.0], yaw=0.2))
    ks, kinds, rows = line.due_arrays(0.0)
    assert kinds.tolist() == [P] and rows[0, :6].tolist() == [1.0, 2.0, -3.0, 0.5, 0.0, 0.0]
    with pytest.raises(ValueError, match="unknown setpoint kind 'hover'"):
        as_kind("hover")


def test_delay_line_in_the_loop_shifts_the_response():
    def t_cross(delay):
        f = hover()
        line = DelayLine(1, delay_s_xy=delay, delay_s_z=delay)
        line.push(0.0, 0, Setpoint.vel(np.array([1.0, 0.0, 0.0])))
        while f.vel[0, 0] < 0.3:
            for k, sp in line.due(f.t):
                f.command_setpoint(k, sp)
            f.step(DT)
        return f.t
    assert t_cross(0.3) - t_cross(0.0) == pytest.approx(0.3, abs=DT * 1.5)


# ---------------------------------------------------------------- world config

FORMATIONS = "configs/formations"


@pytest.mark.parametrize("name", ["cube", "pentagon", "lattice27"])
def test_default_world_spawns_apart_with_distinct_homes(name):
    f = load_formation(f"{FORMATIONS}/{name}.yaml")
    w = WorldConfig.default(f)
    p = w.spawn_ned
    assert np.all(p[:, 2] == 0.0) and not any(w.airborne)
    d = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1) + np.eye(f.n) * 1e9
    assert d.min() >= 2.0 - 1e-9
    lat, lon, alt = w.home_geodetic()
    assert len(set(zip(np.round(lat, 9), np.round(lon, 9)))) == f.n
    np.testing.assert_allclose(alt, w.origin_alt_m)
    wa = WorldConfig.default(f, airborne=True, altitude_m=6.0)
    assert wa.spawn_ned[:, 2].max() == pytest.approx(-6.0)
    fleet, est = wa.make_fleet()
    assert fleet.armed.all() and fleet.estimator is est


def test_geodetic_round_trip_and_scale():
    ned = np.array([[111.0, -50.0, -20.0], [0.0, 0.0, 0.0]])
    lat, lon, alt = ned_to_geodetic(ned)
    np.testing.assert_allclose(geodetic_to_ned(lat, lon, alt), ned, atol=1e-6)
    assert (lat[0] - lat[1]) * 111_320 == pytest.approx(111.0, rel=0.01)  # ~111 km per degree
    assert alt[0] == pytest.approx(488.0 + 20.0)


def test_world_yaml_loads_and_errors_name_file_line_field(tmp_path):
    f = load_formation(f"{FORMATIONS}/pentagon.yaml")
    good = tmp_path / "world.yaml"
    good.write_text(textwrap.dedent("""\
        seed: 4
        origin: {lat: 47.0, lon: 8.0, alt: 400}
        spawn: {airborne: true, altitude_m: 7, offset: [1, 2, 0]}
        estimate: {enabled: false}
        delay: {delay_s_xy: 0.1}
        camera: {noise_deg: 1.0, fov_half_angle_deg: none, range_m: 30}
        wind: {velocity_ned: [2, 0, 0], gust_sigma: 0.3}
        plant: {model: double_integrator}
        plants: {3: none}
        """))
    w = load_world(good, f)
    assert w.seed == 4 and w.origin == (47.0, 8.0, 400.0)
    assert w.spawn_ned[:, 2].max() == pytest.approx(-7.0) and all(w.airborne)
    assert not w.estimate.enabled and w.delay.delay_s_xy == 0.1 and w.camera.range_m == 30
    assert w.camera.fov_half_angle_deg is None and w.wind.velocity_ned == (2.0, 0.0, 0.0)
    specs = dict(zip(w.ids, w.plant_specs))
    assert specs[1] is None and specs[3] is None and specs[4] == {"model": "double_integrator"}
    fleet, _ = w.make_fleet()
    assert fleet.plants[w.ids.index(4)] is fleet.plants[w.ids.index(5)]  # shared -> one batched call
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("spawn:\n  shape: positions\n  airborne: {3: true}\n  positions: {1: [0, 0, 0], 2: [0, 3, 0], "
                     "3: [3, 0, -4], 4: [3, 3, 0], 5: [6, 0, 0], 6: [6, 3, 0]}\n")
    m = load_world(mixed, f)
    assert m.airborne == (False, False, True, False, False, False) and m.spawn_ned[2, 2] == -4.0
    fleet, _ = m.make_fleet()
    assert list(fleet.landed) == [True, True, False, True, True, True]
    bad = tmp_path / "bad.yaml"
    for text, where in [("camera:\n  noise_deg: -1\n", r"bad.yaml:2: camera.noise_deg"),
                        ("spawn:\n  shape: circle\n", r"bad.yaml:2: spawn.shape"),
                        ("limits:\n  mpc_xy_vel_max: fast\n", r"bad.yaml:2: limits.mpc_xy_vel_max"),
                        ("wind: {gust_sigma: 1}\nestimate:\n  bogus: 1\n", r"bad.yaml:3: estimate.bogus"),
                        ("plants:\n  9: none\n", r"bad.yaml:2: plants.9"),
                        ("spawn:\n  airborne: {1: yes please}\n", r"bad.yaml:2: spawn.airborne.1"),
                        ("spawn:\n  airborne: true\n  offset: [0, 0, 9]\n",
                         r"bad.yaml:1: spawn: vehicle 1: airborne spawn must be above the ground"),
                        ("spawn:\n  shape: positions\n  airborne: true\n  positions: {1: [0, 0, 0]}\n",
                         r"bad.yaml:4: spawn.positions: missing agents"),
                        ("plant:\n  model: paper\n  b: sideways\n", r"bad.yaml:3: plant.b")]:
        bad.write_text(text)
        with pytest.raises(ConfigError, match=where):
            load_world(bad, f)
