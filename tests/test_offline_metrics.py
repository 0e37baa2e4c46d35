"""Table 2 metric definitions on signals whose answers are known in closed form."""

import numpy as np
import pytest

from offboard.core.metrics import convergence_time, rms, window_mask

T = np.round(np.arange(0, 20.0001, 0.01), 10)


def test_window_mask_half_open_and_closed():
    m = window_mask(T, 0, 10)
    assert T[m][-1] == pytest.approx(9.99) and T[m][0] == 0.0
    m = window_mask(T, 10, 20, closed=True)
    assert T[m][0] == pytest.approx(10.0) and T[m][-1] == pytest.approx(20.0)


def test_rms_of_a_sinusoid_and_a_constant():
    m = window_mask(T, 0, 10)
    x = np.stack([3 * np.sin(2 * np.pi * T), np.full_like(T, 2.0)], axis=1)
    np.testing.assert_allclose(rms(x, m), [3 / np.sqrt(2), 2.0], rtol=1e-3)


def test_convergence_time_is_last_exit_from_the_band():
    e = np.exp(-T)                      # below 0.01 from ln(100) = 4.605 s on
    bump = e.copy()
    bump[(T > 6) & (T < 6.5)] = 0.02    # re-enters the band once: CT moves to the bump's end
    m = window_mask(T, 0, 10)
    assert convergence_time(T, e, m) == pytest.approx(np.log(100), abs=0.011)
    assert convergence_time(T, bump, m) == pytest.approx(6.5, abs=0.011)
    # already converged throughout the window: the window's start
    assert convergence_time(T, e, window_mask(T, 10, 20, closed=True)) == pytest.approx(10.0)
    # never converged, or NaN (a diverged run): inf
    assert convergence_time(T, np.ones_like(T), m) == np.inf
    nan = e.copy()
    nan[-1] = np.nan
    assert convergence_time(T, nan, window_mask(T, 0, 20, closed=True)) == np.inf


def test_convergence_time_is_vectorised_over_trailing_axes():
    e = np.stack([np.exp(-T), np.exp(-2 * T), np.ones_like(T)], axis=1)[:, None, :]   # (T, 1, 3)
    ct = convergence_time(T, e, window_mask(T, 0, 20, closed=True))
    assert ct.shape == (1, 3)
    np.testing.assert_allclose(ct[0, :2], [np.log(100), np.log(100) / 2], atol=0.011)
    assert ct[0, 2] == np.inf
