"""Scenario files: the shipped ones load; broken ones fail with one line naming file:line: field."""

import textwrap

import numpy as np
import pytest

from offboard.offline.scenario import load_scenario, scenario_paths
from offboard.configfile import ConfigError

FORMATIONS = scenario_paths()["case3_comparison"].parents[1] / "formations"

GOOD = f"""\
name: tiny
formation: {FORMATIONS / 'pentagon.yaml'}
leaders:
  velocity: {{constant: [1, 1]}}
followers:
  positions: {{3: [2, 1], 4: [-3, 1], 5: [0, 2], 6: [-3, 3]}}
plant:
  model: double_integrator
  disturbance: {{kind: step, t0: 1, value: [1, 1]}}
laws:
  ndo_backstepping: {{k1: 90}}
  bearing_pd: {{kp: 98.7, kd: 87.4}}
sim: {{dt: 1.0e-3, duration: 2}}
metrics: {{windows: [[0, 1], [1, 2]]}}
"""


def write(tmp_path, text):
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def test_every_shipped_scenario_loads():
    names = set(scenario_paths())
    assert {"case1_static", "case1_constant_v0", "case1_time_varying_v0", "case2_external_disturbance",
            "case2_parameter_perturbation", "case3_comparison"} <= names
    for name, path in scenario_paths().items():
        sc = load_scenario(path)
        assert sc.positions0.shape == (sc.formation.n, sc.formation.dim)
        assert sc.windows[-1][1] <= sc.duration


def test_good_file_and_random_starts_are_seeded(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.name == "tiny" and set(sc.laws) == {"ndo_backstepping", "bearing_pd"}
    np.testing.assert_allclose(sc.positions0[sc.formation.leader_idx], [[1, 1], [3, 1]])
    a = load_scenario(scenario_paths()["case1_constant_v0"])
    b = load_scenario(scenario_paths()["case1_constant_v0"])
    np.testing.assert_array_equal(a.positions0, b.positions0)
    dist = np.linalg.norm(a.positions0[:, None] - a.positions0[None], axis=-1) + np.eye(a.formation.n) * 99
    assert dist.min() >= 1.5


@pytest.mark.parametrize("old, new, line, field", [
    ("name: tiny", "name: tiny\ncolour: red", 2, "colour"),
    ("plant:\n  model: double_integrator", "plant:\n  model: quadrotor", 8, "plant.model"),
    ("disturbance: {kind: step, t0: 1, value: [1, 1]}", "disturbance: {kind: step, t0: 1, value: [1, x]}", 9,
     "plant.disturbance.value"),
    ("disturbance: {kind: step,", "disturbance: {kind: gust,", 9, "plant.disturbance"),
    ("bearing_pd: {kp: 98.7, kd: 87.4}", "bearing_pd: {kp: 98.7, kd: 87.4, ki: 3}", 12, "laws.bearing_pd"),
    ("ndo_backstepping: {k1: 90}", "lqr: {k1: 90}", 11, "laws.lqr"),
    ("sim: {dt: 1.0e-3, duration: 2}", "sim: {dt: 1.0e-3, duration: 2.0005}", 13, "sim.duration"),
    ("sim: {dt: 1.0e-3, duration: 2}", "sim: {dt: -1, duration: 2}", 13, "sim.dt"),
    ("positions: {3: [2, 1], 4: [-3, 1], 5: [0, 2], 6: [-3, 3]}",
     "positions: {3: [2, 1], 4: [-3, 1], 5: [0, 2], 6: [-3]}", 6, "followers.positions.6"),
    ("positions: {3: [2, 1], 4: [-3, 1], 5: [0, 2], 6: [-3, 3]}",
     "positions: {3: [2, 1], 4: [-3, 1], 5: [0, 2]}", 6, "followers.positions"),
    ("velocity: {constant: [1, 1]}", "velocity: {constant: [1, 1], amplitude: [1, 0]}", 4, "leaders.velocity"),
    ("metrics: {windows: [[0, 1], [1, 2]]}", "metrics: {windows: [[0, 1], [1, 3]]}", 14, "metrics.windows[1]"),
])
def test_bad_fields_name_file_line_and_field(tmp_path, old, new, line, field):
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}: {field}"), msg
    assert "\n" not in msg


def test_bad_formation_path_and_yaml(tmp_path):
    path = write(tmp_path, GOOD.replace(str(FORMATIONS / "pentagon.yaml"), "nowhere.yaml"))
    with pytest.raises(ConfigError, match=rf"^{path}:2: formation: .*cannot read"):
        load_scenario(path)
    path = write(tmp_path, GOOD.replace("sim: {dt", "sim: {{dt"))
    with pytest.raises(ConfigError, match=rf"^{path}:\d+: sim: invalid YAML"):
        load_scenario(path)
