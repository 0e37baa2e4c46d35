"""The built-in simulator against recorded PX4 SIH flights (tests/data/px4_sih, made by
benchmarks/px4_sitl/identify.py): the recorded setpoint sequence replayed through sim_bridge's
physics with its default VehicleLimits / DelayParams, from the recorded initial state, with PX4's
recorded estimate error and attitude-estimate error replayed as exogenous signals (they are what
PX4 flew on); EstimateModel's hover fit (EstimateParams.sih_hover) against the recorded hover; and
EstimateModel's defaults against PX4's estimate error in formation flight (26 harness trials,
tests/data/px4_sih/formation_errors.csv.gz, benchmarks/px4_sitl/flight_errors.py).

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
_spec = importlib.util.spec_from_file_location("px4_flight_errors", ROOT / "benchmarks" / "px4_sitl" / "flight_errors.py")
fe = sys.modules.setdefault("px4_flight_errors", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(fe)

from sim_bridge.estimator import EstimateParams  # noqa: E402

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
    """The hover fit (EstimateParams.sih_hover) against the two recorded hovers. The defaults are
    fitted to formation flight (next test), where PX4's errors are larger and slower: they fail
    here, as the hover fit fails there."""
    rec = st.recorded_stats(traces)
    assert 0.1 < rec["pos_sd_h"] < 0.13 and 0.15 < rec["vel_sd_h"] < 0.2  # the recording itself
    model = st.model_stats(EstimateParams.sih_hover())
    assert _outside(model, rec, FACTORS) == []
    _, _, previous = st.previous_model()
    old = st.model_stats(previous, n=100)
    assert {"vel_sd_h", "vel_tau_h", "vel_hf_h", "pos_tau_h"} <= set(_outside(old, rec, FACTORS))
    assert {"vel_sd_h", "vel_tau_h"} <= set(_outside(st.model_stats(n=100), rec, FACTORS))


def _outside(model: dict, rec: dict, factors: dict) -> list[str]:
    """Keys whose model / recorded ratio is outside factors[kind] (kind: "sd", "tau", ...)."""
    out = []
    for k in rec:
        kind = _kind(k)
        if kind in factors and not factors[kind][0] <= model[k] / rec[k] <= factors[kind][1]:
            out.append(k)
    return out


def _kind(key: str) -> str:
    parts = key.split("_")
    if parts[0] in ("pos", "vel"):
        return parts[1] if parts[1] != "offset" else "offset"
    return "_".join(parts[:-1])


# formation flight (26 PX4 trials x 4 vehicles, mission time 30-60 s, tests/data/px4_sih/
# formation_errors.csv.gz): EstimateModel / recorded, per axis. The fit is within 0.8-1.12 of
# every figure (docs/simulator.md); hf (white noise, 5 Hz extract) is not compared.
FORMATION_FACTORS = {"sd": (0.85, 1.15), "tau": (0.72, 1.3), "xc": (0.8, 1.2), "pv": (0.85, 1.15),
                     "offset": (0.75, 1.33), "offset_rel": (0.75, 1.33)}


def _decimated(groups, every: int):
    return [[w[::every] for w in g] for g in groups]


def test_estimate_model_matches_formation_flight():
    path = st.DATA / "formation_errors.csv.gz"
    if not path.exists():
        pytest.skip(f"{path} missing")
    groups, roles, dt = fe.load_export(path)
    assert sum(map(len, groups)) == 104 and {"leader", "follower"} == {r for g in roles for r in g}
    rec = fe.error_stats(groups, dt)
    # the recording itself: east velocity error 2.7x north, common to the vehicles of a trial
    assert 2.3 < rec["vel_sd_e"] / rec["vel_sd_n"] < 3.0 and rec["vel_xc_e"] > 0.6 and rec["pv_e"] > 0.85
    every = int(round(dt / fe.DT))
    model = fe.error_stats(_decimated(fe.model_windows(worlds=30, warmup_s=5.0), every), dt)
    assert _outside(model, rec, FORMATION_FACTORS) == []
    hover = fe.error_stats(_decimated(fe.model_windows(EstimateParams.sih_hover(), worlds=30, warmup_s=5.0), every), dt)
    assert {"vel_sd_e", "vel_tau_e", "vel_xc_e", "pv_e", "offset_rel_e"} <= set(_outside(hover, rec, FORMATION_FACTORS))
