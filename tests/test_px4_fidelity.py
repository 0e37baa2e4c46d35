"""The built-in simulator against recorded PX4 SIH flights (tests/data/px4_sih, made by
benchmarks/px4_sitl/identify.py): the recorded setpoint sequence replayed through sim_bridge's
physics with its default VehicleLimits / DelayParams, from the recorded initial state, with PX4's
recorded estimate error and attitude-estimate error replayed as exogenous signals (they are what
PX4 flew on); and EstimateModel's stationary statistics against the recorded hover.

The bounds are set from the fit with about 10 % margin; the previous defaults and the perturbed
models listed in docs/simulator.md ("Fidelity to PX4 SIH") fail at least one of them, and
test_bounds_reject_the_previous_model checks that for the previous defaults. Pure numpy, no PX4.
"""

import importlib.util
import math
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("px4_sih_trace", ROOT / "benchmarks" / "px4_sitl" / "sih_trace.py")
st = sys.modules.setdefault("px4_sih_trace", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(st)

# (key of sih_trace.fidelity's result, bound on its absolute value)
BOUNDS = {
    # horizontal velocity steps (16: +-1, +-2 m/s north and east, 4 s each)
    "rms_h": 0.039,            # m/s, pooled RMS of sim - PX4 truth (fit: 0.035)
    "rms_h_max": 0.07,         # m/s, worst step (0.060)
    "gain_diff_h_max": 0.04,   # gain after 4 s, worst step (0.024)
    "t63_diff_h_mean": 0.05,   # s, mean 63 % rise-time difference (0.000)
    "t63_diff_h_max": 0.2,     # s, worst step (0.12)
    # vertical velocity steps (8: -0.5, +0.5, -1, +1 m/s); PX4's descent response is not fully
    # reproduced (docs), hence looser
    "rms_v": 0.107,            # m/s (0.102)
    "rms_v_max": 0.2,          # m/s (0.184)
    "gain_diff_v_mean": 0.05,  # (-0.017)
    "t63_diff_v_mean": 0.05,   # s (-0.025)
    # acceleration steps (8: +-1 m/s^2 north and east, 1.5 s, mask 3135)
    "rms_a": 0.045,            # m/s (0.040)
    "acc_diff_max": 0.06,      # m/s^2 per unit setpoint, mean acceleration 0.3-1.2 s (0.047)
    "acc_diff_mean": 0.02,     # (0.004)
    # hover: 30 s on a zero-velocity setpoint (drift), 30 s position hold
    "hover_vel_rms": 0.06,     # m/s, worst axis (0.041)
    "hold_pos_err": 0.05,      # m, last 10 s of the hold (0.016)
}

# EstimateModel / recorded hover statistic: (low, high) factor
FACTORS = {"sd": (0.8, 1.25), "tau": (0.75, 1.33), "hf": (0.5, 2.0), "offset": (0.4, 2.5)}


@pytest.fixture(scope="module")
def traces():
    if not all((st.DATA / f"{r}.csv.gz").exists() for r in st.RUNS):
        pytest.skip(f"recorded traces missing in {st.DATA}")
    return [st.load(r) for r in st.RUNS]


def violations(f: dict) -> list[str]:
    return [f"{k} = {f[k]:.3f} (bound {b})" for k, b in BOUNDS.items() if k in f and not abs(f[k]) <= b]


def test_replay_matches_px4_within_the_bounds(traces):
    f = st.fidelity(traces)
    assert len([r for r in f["steps"] if r["group"] == "h"]) == 16
    assert len([r for r in f["steps"] if r["group"] == "v"]) == 8
    assert len([r for r in f["steps"] if r["group"] == "a"]) == 8
    assert all(math.isfinite(r.get("t63_sim", 0.0)) for r in f["steps"])
    assert violations(f) == []


def test_bounds_reject_the_previous_model(traces):
    limits, delay, _ = st.previous_model()
    f = st.fidelity(traces, limits, delay, t_stop=st.step_section_end(traces))
    bad = violations(f)
    assert any(b.startswith("t63_diff_h_mean") for b in bad), bad  # too slow horizontally
    assert any(b.startswith("rms_h ") for b in bad), bad


def test_estimate_model_matches_the_recorded_hover(traces):
    rec = st.recorded_stats(traces)
    assert 0.1 < rec["pos_sd_h"] < 0.13 and 0.15 < rec["vel_sd_h"] < 0.2  # the recording itself
    model = st.model_stats()
    off = [(k, round(model[k] / rec[k], 2)) for k in rec
           if not FACTORS[k.split("_")[1]][0] <= model[k] / rec[k] <= FACTORS[k.split("_")[1]][1]]
    assert off == []
    _, _, previous = st.previous_model()
    old = st.model_stats(previous, n=100)
    off = [k for k in rec if not FACTORS[k.split("_")[1]][0] <= old[k] / rec[k] <= FACTORS[k.split("_")[1]][1]]
    assert {"vel_sd_h", "vel_tau_h", "vel_hf_h", "pos_tau_h"} <= set(off)
