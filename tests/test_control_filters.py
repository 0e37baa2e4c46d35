"""The closed-form Butterworth design equals scipy.signal's, and the control path does not import it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from offboard.control.filters import ButterworthFilter, butter_lowpass_sos, sos_steady_state

GRID = [(n, fs, frac) for n in range(1, 9) for fs in (20.0, 50.0, 100.0, 250.0, 1000.0, 333.3)
        for frac in (1e-3, 0.01, 0.04, 0.1, 0.2, 0.3, 0.4, 0.45, 0.49)]


@pytest.mark.parametrize("order,fs,frac", GRID)
def test_design_equals_scipy_butter(order, fs, frac):
    fc = frac * fs
    ours, ref = butter_lowpass_sos(order, fc, fs), signal.butter(order, fc, fs=fs, output="sos")
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=0.0)
    if frac >= 0.01:  # below, sosfilt_zi's linear solve is ill-conditioned (next test)
        np.testing.assert_allclose(sos_steady_state(ours), signal.sosfilt_zi(ref), rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("order,fc,fs", [(2, 0.01, 1000.0), (5, 0.01, 1000.0), (4, 0.5, 1000.0), (3, 0.01, 333.3)])
def test_steady_state_holds_a_unit_step_at_least_as_well_as_sosfilt_zi(order, fc, fs):
    # at fc / fs ~ 1e-5 sosfilt_zi's solve drifts by ~1e-8; the closed form is nearer the fixed point
    sos = butter_lowpass_sos(order, fc, fs)

    def drift(zi):
        y, _ = signal.sosfilt(sos, np.ones(200), zi=zi)
        return np.max(np.abs(y - 1.0))

    assert drift(sos_steady_state(sos)) <= drift(signal.sosfilt_zi(sos)) + 1e-15


def test_filter_output_equals_sosfilt_from_steady_state():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 5)) + 2.0
    for order in (1, 2, 3, 4):
        filt = ButterworthFilter(order, 12.0, (5,))
        filt.reset(2.0)
        y = np.array([filt.step(0.02, xi).copy() for xi in x])
        sos = signal.butter(order, 12.0, fs=50.0, output="sos")
        ref, _ = signal.sosfilt(sos, x, axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * np.full(5, 2.0))
        assert np.max(np.abs(y - ref)) < 1e-12


@pytest.mark.parametrize("args,needle", [((0, 5.0, 50.0), "order must be >= 1"),
                                         ((2, 25.0, 50.0), "cutoff_hz must be in (0, fs/2 = 25.0)"),
                                         ((2, -1.0, 50.0), "cutoff_hz")])
def test_bad_design_input_names_the_field(args, needle):
    with pytest.raises(ValueError, match="butter_lowpass_sos") as e:
        butter_lowpass_sos(*args)
    assert needle in str(e.value)


def test_daemon_import_chain_does_not_load_scipy_signal():
    code = "import sys, offboard.control, offboard.daemon; print(sorted(m for m in sys.modules if m.startswith('scipy.signal')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_jittered_dt_keeps_one_design_and_its_state():
    """The daemon's ticks are jittered (control.trigger frame: 0.5-1.5 periods): the filter runs at
    the nominal rate without restarting, i.e. exactly sosfilt of the 50 Hz design (it restarted at
    every new dt before, which made it a first-order smoother)."""
    rng = np.random.default_rng(3)
    filt = ButterworthFilter(2, 5.0, (3,))
    x = np.sin(2 * np.pi * 2.0 * 0.02 * np.arange(3000))[:, None] * [1.0, -2.0, 0.5] + rng.normal(0, 0.3, (3000, 3))
    dts = 0.02 * rng.uniform(0.5, 1.5, len(x))
    dts[0] = 0.02  # the daemon's first tick after a reset is one period
    y = np.array([filt.step(dt, xi).copy() for dt, xi in zip(dts, x)])
    assert list(filt._designs) == [0.02]
    ref = signal.sosfilt(butter_lowpass_sos(2, 5.0, 50.0), x, axis=0)
    assert np.max(np.abs(y - ref)) < 1e-12


def test_lasting_rate_change_redesigns_without_jump():
    filt = ButterworthFilter(2, 5.0, (2,))
    x = np.array([1.5, -0.5])
    for _ in range(500):
        filt.step(0.02, x)
    out = [filt.step(0.01, x).copy() for _ in range(1000)]  # the loop now runs at 100 Hz
    design_dt, new = filt.design_interval(0.01)
    assert abs(design_dt - 0.01) <= 0.2 * 0.01 and not new
    assert 2 <= len(filt._designs) <= 6
    assert np.max(np.abs(np.array(out) - x)) < 1e-9  # a constant input stays constant through every re-design
