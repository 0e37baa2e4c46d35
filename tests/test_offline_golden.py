"""Golden-file regression: small variants of the paper's scenarios (offboard/offline/reproduce.py
GOLDEN: Case 3 cut to 3 s with the step disturbance at 1.5 s, both laws; Case 1 static cut to 2 s;
Case 3 cut to 6 s with the step at 4.5 s, where the proposed law has converged (convergence times set))
must reproduce tests/golden/*.json. Tolerances: relative 1e-6 on every number (plus 1e-9 absolute),
one log sample (0.01 s) on convergence times; a null (never converged / non-finite) must stay null.

Regenerate after an intended change of the simulator, plants or control laws with
    python -m offboard.offline.reproduce --write-golden
and say in the commit why the numbers moved.
"""

import json
from pathlib import Path

import pytest

from offboard.offline.reproduce import GOLDEN, golden_metrics

GOLDEN_DIR = Path(__file__).parent / "golden"


def compare(got, want, path=""):
    if isinstance(want, dict):
        assert set(got) == set(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            compare(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: length"
        for k, (g, w) in enumerate(zip(got, want)):
            compare(g, w, f"{path}[{k}]")
    elif want is None or got is None:
        assert got is want, f"{path}: {got!r} != {want!r}"
    elif isinstance(want, str):
        assert got == want, path
    else:
        tol = 0.011 if ".ct_" in path else 1e-6 * abs(want) + 1e-9
        assert abs(got - want) <= tol, f"{path}: {got!r} != golden {want!r} (tolerance {tol:.3g})"


@pytest.mark.parametrize("name", list(GOLDEN))
def test_metrics_match_golden_file(name):
    want = json.loads((GOLDEN_DIR / f"{name}.json").read_text())
    got = json.loads(json.dumps(golden_metrics(name)))
    compare(got, want, name)
    # the golden run is not trivial: it starts far from the formation and moves
    for law, m in want["laws"].items():
        assert m["max_bearing_error"] > 1.0 and m["peak_u"] > 10.0, law


def test_table2_renders_paper_numbers_and_verdicts():
    from offboard.offline.reproduce import table2
    from offboard.offline.scenario import load_scenario, scenario_paths

    sc = load_scenario(scenario_paths()["case3_comparison"])
    golden = json.loads((GOLDEN_DIR / "case3_short.json").read_text())
    sc = sc.replace(windows=tuple(tuple(w["window"]) for w in golden["laws"]["bearing_pd"]["windows"]))
    text = table2(sc, golden["laws"])
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert len(lines) == 7                               # header + Table 2's six indices
    assert "(2.29)" in lines[1] and "(0.56)" in lines[2] and "(5.2 s)" in lines[6]
    prop = golden["laws"]["ndo_backstepping"]["windows"]
    pd = golden["laws"]["bearing_pd"]["windows"]
    want = "yes" if prop[1]["rms_bearing_error"] < pd[1]["rms_bearing_error"] else "NO"
    assert lines[3].rstrip(" |").endswith(want)
