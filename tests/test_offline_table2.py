"""Case 3 (Table 2): the proposed NDO-backstepping law against the bearing-only PD law.

Shortened for CI: the step disturbance [1, 1] moves from t = 10 s to t = 6 s and the run ends at
12 s (windows [0, 6) and [6, 12]); the full 20 s table is docs/results/table2.md.

Asserted: the proposed law beats PD on every bearing-error index, every convergence time, and every
index of the disturbed window. Not asserted, and reported in docs/reproduction.md: the undisturbed
window's RMS(sum_i v~_i1) and RMS(sum_i v~_i2). From the scenario's start (the sign restoration of
the printed starts with the smallest initial bearing error) the proposed law's large initial
virtual velocity (k1 = 90, no distance scaling) gives the larger velocity RMS; over all 96 sign
restorations of the printed starts it wins the axis-2 cell in none, so the paper's ordering there
depends on a start the text does not give.
"""

import numpy as np

from offboard.core.plants import build_plant
from offboard.offline.runs import run_scenario, scenario_metrics
from offboard.offline.scenario import load_scenario, scenario_paths

T_DIST, END = 6.0, 12.0


def test_proposed_beats_pd_on_table2_indices():
    sc = load_scenario(scenario_paths()["case3_comparison"])
    spec = dict(sc.plant_spec, disturbance=dict(sc.plant_spec["disturbance"], t0=T_DIST))
    sc = sc.replace(plant=build_plant(spec, "case3"), plant_spec=spec, duration=END,
                    windows=((0.0, T_DIST), (T_DIST, END)))
    m = {law: scenario_metrics(sc, run_scenario(sc, law)) for law in ("ndo_backstepping", "bearing_pd")}
    prop, pd = m["ndo_backstepping"]["windows"], m["bearing_pd"]["windows"]
    checked = 0
    for w in range(2):
        assert prop[w]["rms_bearing_error"][0] < pd[w]["rms_bearing_error"][0], f"window {w}: RMS bearing"
        assert prop[w]["ct_bearing_error"][0] <= pd[w]["ct_bearing_error"][0], f"window {w}: CT bearing"
        for axis in range(2):
            assert prop[w]["ct_velocity_error"][0, axis] <= pd[w]["ct_velocity_error"][0, axis], \
                f"window {w}: CT v~ axis {axis + 1}"
            if w == 1:
                assert prop[w]["rms_velocity_error"][0, axis] < pd[w]["rms_velocity_error"][0, axis], \
                    f"disturbed window: RMS v~ axis {axis + 1}"
                checked += 1
        checked += 4
    assert checked == 10
    # the substance behind the ordering: the observer rejects the step, PD keeps a bearing offset
    assert np.isfinite(prop[1]["ct_bearing_error"][0]) and m["ndo_backstepping"]["final_bearing_error"][0] < 1e-4
    assert m["bearing_pd"]["final_bearing_error"][0] > 0.05
