"""Every paper case converges in the offline simulator (the proposed law, the paper's gains).

Durations are shortened, and in Case 2/3 the disturbance / parameter switch is moved from t = 10 s
to t = 4 s, so that each run shows convergence, the disturbance and the recovery in 8 s
(the full-length runs are `offboard reproduce`'s; their figures are in docs/reproduction.md).
Bounds are stated per case: the total bearing error at the end of the shortened run.
"""

import numpy as np
import pytest

from offboard.core.plants import build_plant
from offboard.offline.runs import run_scenario
from offboard.offline.scenario import load_scenario, scenario_paths

SHIFT = 4.0
# scenario -> (duration s, bound on the final total bearing error, what moves to t = SHIFT).
# Case 2's bounds are larger on purpose: Theorem 1 only promises a neighbourhood of zero (UUB),
# and with the paper's gains the observer's lag leaves a residual of about 2e-3 under 10 sin t and
# about 5e-3 under the 10*eta perturbation (eta grows as the formation flies v0 = [1, 1, 1]);
# the full 20 s runs end at 2.1e-3 and 4.6e-3 (docs/reproduction.md).
CASES = {
    "case1_static": (10.0, 1e-3, None),
    "case1_constant_v0": (11.0, 1e-3, None),
    "case1_time_varying_v0": (12.0, 1e-3, None),
    "case2_external_disturbance": (8.0, 5e-3, "disturbance"),
    "case2_parameter_perturbation": (8.0, 1e-2, "f"),
    "case3_comparison": (8.0, 1e-3, None),   # disturbance moved to t = 4 s too, see shortened()
}


def shortened(name):
    sc = load_scenario(scenario_paths()[name])
    duration, bound, moved = CASES[name]
    spec = dict(sc.plant_spec)
    if moved == "disturbance" or name == "case3_comparison":
        spec["disturbance"] = dict(spec["disturbance"], t0=SHIFT)
    elif moved == "f":
        spec["f"] = dict(spec["f"], switch_time=SHIFT)
    return sc.replace(plant=build_plant(spec, name), plant_spec=spec, duration=duration), bound, moved


@pytest.mark.parametrize("name", list(CASES))
def test_case_converges_below_bound(name):
    sc, bound, moved = shortened(name)
    res = run_scenario(sc, "ndo_backstepping")
    err = res.bearing_error[:, 0]
    assert np.all(np.isfinite(err)), f"{name}: diverged"
    assert err[0] > 0.5, "the run must start away from the formation"
    assert err[-1] < bound, f"{name}: final bearing error {err[-1]:.3g} >= {bound}"
    vel = np.abs(res.velocity_error[:, 0])
    assert vel[-1].max() < 0.1, f"{name}: final velocity error {vel[-1].max():.3g}"
    if moved is not None:   # the Case 2 event really disturbs the formation, and is rejected
        t = res.t
        before = vel[(t > SHIFT - 0.5) & (t <= SHIFT)].max()
        after = vel[(t > SHIFT) & (t < SHIFT + 2)].max()
        assert after > before, f"{name}: the {moved} change at t = {SHIFT} s left no trace"
