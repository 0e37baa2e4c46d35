"""Plants: vectorised shapes, the paper's formulas, disturbance timing, build_plant errors."""

import numpy as np
import pytest

from offboard.core.plants import DoubleIntegrator, PaperPlant, PaperF, build_plant, paper_f, parameter_perturbation_f, sinusoid_disturbance, step_disturbance


@pytest.mark.parametrize("d", [2, 3])
def test_plants_are_vectorised_over_batch_and_agents(d):
    rng = np.random.default_rng(0)
    p, v, u = (rng.normal(size=(5, 4, d)) for _ in range(3))
    for plant in (DoubleIntegrator(step_disturbance(1.0, np.ones(d))), PaperPlant(),
                  build_plant({"model": "paper", "disturbance": {"kind": "sinusoid", "t0": 0, "amplitude": 3}})):
        a = plant.acceleration(2.0, p, v, u)
        assert a.shape == (5, 4, d)
        # batch entry k equals the unbatched call on entry k
        np.testing.assert_allclose(a[3], plant.acceleration(2.0, p[3], v[3], u[3]))


def test_paper_f_formula_and_perturbation_switch():
    p = np.array([[1.0, 2.0, 3.0]])
    v = np.array([[0.5, -1.0, 2.0]])
    t = 0.7
    want = [2 * 1 + 2 * 0.5 * np.sin(t), 2 * 2 + 2 * -1 * np.cos(t), 2 * 3 + 2 * 2 * np.sin(t) ** 2]
    np.testing.assert_allclose(paper_f(t, p, v)[0], want)
    np.testing.assert_allclose(parameter_perturbation_f(10.0, p, v), paper_f(10.0, p, v))
    np.testing.assert_allclose(parameter_perturbation_f(10.5, p, v) - paper_f(10.5, p, v), 8 * p)
    np.testing.assert_allclose(paper_f(t, p[:, :2], v[:, :2])[0], want[:2])


def test_case1_plant_is_cos_plus_u_plus_f():
    plant = build_plant({"model": "paper", "f": "paper", "b": "cos_plus_identity"})
    p, v, u = np.ones((2, 3)), np.zeros((2, 3)), np.full((2, 3), 0.3)
    np.testing.assert_allclose(plant.acceleration(1.0, p, v, u), np.cos(0.3) + 0.3 + 2.0)


def test_disturbances_start_strictly_after_t0():
    d = sinusoid_disturbance(10, 10)
    assert d(10.0) == 0.0 and d(10.5) == pytest.approx(10 * np.sin(10.5))
    s = step_disturbance(10, [1, 1])
    assert np.all(s(9.99) == 0.0) and s(10.01).tolist() == [1.0, 1.0]
    plant = build_plant({"model": "double_integrator", "disturbance": {"kind": "step", "t0": 10, "value": [1, 1]}})
    np.testing.assert_allclose(plant.acceleration(11.0, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2))), 1.0)
    assert isinstance(build_plant({"model": "paper", "f": {"kind": "paper", "position_gain": -2}}).f, PaperF)


@pytest.mark.parametrize("spec, field", [
    ({"model": "quad"}, "plant.model"),
    ({"model": "paper", "g": 1}, "plant.g"),
    ({"model": "paper", "f": "cubic"}, "plant.f"),
    ({"model": "paper", "f": {"kind": "paper", "gain": 3}}, "plant.f.gain"),
    ({"model": "paper", "b": "tanh"}, "plant.b"),
    ({"model": "paper", "disturbance": {"kind": "sinusoid", "t0": 10}}, "plant.disturbance.amplitude"),
    ({"model": "double_integrator", "disturbance": {"kind": "step", "value": "x"}}, "plant.disturbance.value"),
    ({"model": "double_integrator", "f": "paper"}, "plant.f"),
])
def test_build_plant_errors_name_where_and_field(spec, field):
    with pytest.raises(ValueError) as exc:
        build_plant(spec, "case.yaml:7")
    assert str(exc.value).startswith(f"case.yaml:7: {field}:")
