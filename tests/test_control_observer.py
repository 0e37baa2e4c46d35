"""Disturbance observer (eq. 6), Butterworth filter and dirty differentiator of offboard.control."""

import numpy as np
import pytest
from scipy import signal

from offboard.control import ButterworthFilter, DirtyDerivative, NonlinearDisturbanceObserver, sinh_limited


def _observe(E_of_t, u_of_t, dt, T, shape=(2, 3), r=100.0, **kw):
    """Exact plant v' = E(t) + u (u held over each step), observer (paper gains) stepped at dt.
    Returns times and estimation errors Ehat - E (at the sample times)."""
    obs = NonlinearDisturbanceObserver(r, 5.0, 2.0, 2.0, 2.0, shape, **kw)
    v = np.zeros(shape)
    obs.reset(v)
    ts, errs = [], []
    n_fine = 5
    for k in range(int(round(T / dt))):
        t = k * dt
        ts.append(t)
        errs.append(obs.E_hat - E_of_t(t))
        u = u_of_t(t)
        obs.step(dt, v, u)
        # integrate the true plant finely (midpoint rule) over the step
        h = dt / n_fine
        for i in range(n_fine):
            v = v + h * (E_of_t(t + (i + 0.5) * h) + u)
    return np.array(ts), np.array(errs)


@pytest.mark.parametrize("hold,bound", [("predicted", 1e-6), ("zoh", 0.012)])
def test_observer_estimates_constant_disturbance(hold, bound):
    # Stated bounds, relative to |E| + max|u|: the predicted-measurement hold is unbiased
    # (< 1e-6); holding v over a 1 ms step leaves a sawtooth bias of about
    # r^2 m1 m2 dt^2 / 12 = 0.8 % of |E + u|.
    E = np.array([[3.0, -2.0, 1.0], [0.5, 10.0, -7.0]])
    ts, err = _observe(lambda t: E, lambda t: np.full((2, 3), 1.5) * np.sin(3 * t), 1e-3, 0.3, hold=hold)
    rel = np.abs(err[ts > 0.1]) / (np.abs(E) + 1.5)
    assert rel.max() < bound, rel.max()
    assert np.abs(err[0]).max() > 5  # it did start wrong (Ehat(0) = 0)


def test_observer_tracks_sinusoidal_disturbance():
    # The paper's Case 2 disturbance 10 sin(t); linear theory: |error| ~ |E| w (r m3 m4)/(r^2 m1 m2)
    # = 10 * 1 * 0.004 = 0.04. Stated bound 0.06.
    E = lambda t: np.full((2, 3), 10.0 * np.sin(t))  # noqa: E731
    ts, err = _observe(E, lambda t: np.zeros((2, 3)), 1e-3, 4.0)
    late = np.abs(err[ts > 0.5]).max()
    assert late < 0.06, late
    assert late > 0.02  # a sine is not tracked exactly: the linear estimate is a real one


@pytest.mark.parametrize("r,ok", [(50.0, True), (100.0, False)])
def test_observer_at_daemon_rate_needs_r_dt_below_limit(r, ok):
    # 50 Hz outer step. Sub-stepping makes each update a faithful integration, but the sampled
    # observer (predicted hold) is only stable for r * dt <= 1.2: r = 50 learns a constant,
    # the paper's r = 100 does not -- the controller reports it through rate_problems().
    from offboard.control import BacksteppingGains, EdgeSet, NDOBacksteppingController

    E = np.full((1, 3), 4.0)
    ts, err = _observe(lambda t: E, lambda t: np.zeros((1, 3)), 0.02, 3.0, shape=(1, 3), r=r)
    assert (np.abs(err[-1]).max() < 1e-3) == ok
    edges = EdgeSet(np.array([0]), np.array([0]), np.array([1]), np.array([[1.0, 0.0, 0.0]]))
    problems = NDOBacksteppingController(edges, BacksteppingGains(r=r)).rate_problems(0.02)
    assert any("r * dt" in msg for msg in problems) == (not ok)


def test_observer_substep_bound_uses_argument_limit():
    lim = NonlinearDisturbanceObserver(100.0, 5.0, 2.0, 2.0, 2.0, (1, 3), arg_limit=3.0, max_substep=1.0)
    lim.reset(np.zeros((1, 3)))
    lim.E_hat = np.full((1, 3), 1e6)  # argument 2e4: far beyond the limit
    h = lim.substep_bound(np.zeros((1, 3)))
    assert h == pytest.approx(2.0 / (100 * 2 * 2 * np.cosh(3.0)))
    lim.step(0.02, np.zeros((1, 3)), np.zeros((1, 3)))
    assert np.all(np.isfinite(lim.E_hat)) and lim.last_substeps == np.ceil(0.02 / h)


def test_sinh_limited_is_c1_and_exact_inside():
    x = np.linspace(-5, 5, 1001)
    assert np.array_equal(sinh_limited(x, None), np.sinh(x))
    y = sinh_limited(x, 2.0)
    inside = np.abs(x) <= 2.0
    assert np.array_equal(y[inside], np.sinh(x[inside]))
    assert y[-1] == pytest.approx(np.sinh(2.0) + np.cosh(2.0) * 3.0)
    slope = np.diff(y) / np.diff(x)
    assert np.max(np.abs(np.diff(slope))) < 0.05  # no kink at +-c


@pytest.mark.parametrize("order,fc,dt", [(2, 10.0, 1e-3), (4, 5.0, 2e-3), (2, 10.0, 0.02)])
def test_butterworth_response_matches_design(order, fc, dt):
    filt = ButterworthFilter(order, fc, (2, 3))
    sos = filt.design(dt)
    fs = 1.0 / dt
    for f in (0.5 * fc, fc, 2.0 * min(fc, 0.2 * fs)):
        n = int(round(40.0 / f / dt))  # 40 periods
        t = np.arange(n) * dt
        x = np.sin(2 * np.pi * f * t)
        filt.reset()
        y = np.array([filt.step(dt, np.full((2, 3), xi))[1, 2] for xi in x])
        keep = t > 20.0 / f  # after the transient
        A = np.column_stack([np.sin(2 * np.pi * f * t[keep]), np.cos(2 * np.pi * f * t[keep])])
        coef = np.linalg.lstsq(A, y[keep], rcond=None)[0]
        measured = np.hypot(*coef)
        _, h = signal.sosfreqz(sos, worN=[f], fs=fs)
        assert measured == pytest.approx(abs(h[0]), rel=2e-3, abs=1e-4)
    _, h = signal.sosfreqz(sos, worN=[filt.effective_cutoff_hz(dt)], fs=fs)
    assert abs(h[0]) == pytest.approx(2 ** -0.5, rel=1e-6)  # -3 dB at the (effective) cut-off


def test_butterworth_cutoff_clamped_below_nyquist_and_redesign_without_jump():
    filt = ButterworthFilter(2, 40.0, (3,))
    assert filt.effective_cutoff_hz(0.02) == pytest.approx(0.45 * 50)
    x = np.array([1.0, -2.0, 3.0])
    for _ in range(2000):
        y = filt.step(1e-3, x)
    assert np.allclose(y, x, atol=1e-9)
    y2 = filt.step(0.02, x)  # redesign: state restarts at steady state, no jump
    assert np.allclose(y2, x, atol=1e-9)
    assert len(filt._designs) == 2


def test_dirty_derivative_of_ramp_and_restart():
    d = DirtyDerivative(0.02, (2,))
    dt = 1e-3
    out = [d.step(dt, np.array([2.0, -1.0]) * k * dt) for k in range(400)]
    assert np.allclose(out[0], 0.0)
    assert np.allclose(out[-1], [2.0, -1.0], atol=1e-9)  # exact on ramps after the transient
    y = d.step(dt, np.array([100.0, 100.0]), restart=np.array([True, False]))
    assert y[0] == 0.0 and y[1] > 1000  # restarted element ignores the jump; the other does not


def test_butterworth_step_equals_scipy_sosfilt():
    # The per-sample recursion is sosfilt's (transposed direct form II, same zi layout).
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4))
    filt = ButterworthFilter(4, 30.0, (4,))
    y = np.array([filt.step(1e-3, xi).copy() for xi in x])
    ref = signal.sosfilt(filt.design(1e-3), x, axis=0)
    assert np.max(np.abs(y - ref)) < 1e-12
