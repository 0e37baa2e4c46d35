"""Follower plants: acceleration models ``a = plant.acceleration(t, p, v, u)``. Pure numpy, no I/O.

Defined once and reused by ``sim_bridge`` (the MAVLink simulator) and the offline simulator.
Every plant is vectorised: ``p``, ``v``, ``u`` have shape ``(..., n, d)`` (leading axes batch over
runs), ``d`` is 2 or 3, and the result has the broadcast shape of the inputs. SI units.

The paper's models (Ding, Zhang, Zhang 2023, Section 4):
- Case 1 / Case 2 (eq. 27): ``a = b(u) + f(t, p, v) + d(t)`` with ``b(u) = cos(u) + u`` elementwise;
- eq. 28: ``f = [2 p1 + 2 v1 sin t, 2 p2 + 2 v2 cos t, 2 p3 + 2 v3 sin^2 t]``;
- parameter perturbation (Case 2b): the position gain switches from 2 to 10 after t = 10 s;
- Case 3 (eq. 31): the double integrator ``a = u + d(t)``.

Sign reading of eq. 28 (documented in docs/reproduction.md): the extracted text prints
``2 eta_i1 + 2 v_i1 sin(t)``. Extraction drops minus signs, so a leading minus could have been lost,
but the ``+`` between the terms survived and nothing in the text (no stability claim about f, which
the observer treats as an unknown disturbance) needs a minus; we read it literally, ``+2 p``.
``position_gain`` exposes the choice (``-2.0`` gives the other reading). In 2D the first two
axes are used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

__all__ = [
    "Plant", "DoubleIntegrator", "PaperPlant", "paper_f", "parameter_perturbation_f",
    "PaperF", "ParameterPerturbationF", "StepDisturbance", "SinusoidDisturbance",
    "step_disturbance", "sinusoid_disturbance", "no_disturbance", "cos_plus_identity", "identity",
    "build_plant", "PLANT_MODELS", "F_MODELS", "B_MODELS", "DISTURBANCE_KINDS",
]


class Plant(Protocol):
    def acceleration(self, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Acceleration (..., n, d) of followers at time t, position p, velocity v, input u."""
        ...


# ---------------------------------------------------------------- disturbances d(t)
# A disturbance maps t (float) to something that broadcasts against (..., n, d): a scalar or a
# (d,) vector. Both are applied strictly after t0 ("d = 0 for t <= 10, ... for t > 10").

@dataclass(frozen=True)
class StepDisturbance:
    t0: float
    value: tuple[float, ...] | float

    def __call__(self, t: float):
        return np.asarray(self.value, float) if t > self.t0 else 0.0


@dataclass(frozen=True)
class SinusoidDisturbance:
    t0: float
    amplitude: float
    omega: float = 1.0

    def __call__(self, t: float):
        return self.amplitude * np.sin(self.omega * t) if t > self.t0 else 0.0


def step_disturbance(t0: float, value) -> StepDisturbance:
    """d(t) = value for t > t0 else 0 (Case 3: value [1, 1], t0 = 10)."""
    v = np.asarray(value, float)
    return StepDisturbance(float(t0), float(v) if v.ndim == 0 else tuple(v.tolist()))


def sinusoid_disturbance(t0: float, amplitude: float, omega: float = 1.0) -> SinusoidDisturbance:
    """d(t) = amplitude sin(omega t) on every axis for t > t0 (Case 2: 10 sin t after 10 s)."""
    return SinusoidDisturbance(float(t0), float(amplitude), float(omega))


def no_disturbance(t: float) -> float:
    return 0.0


# ---------------------------------------------------------------- f(t, p, v)

def _velocity_coefficients(t: float, d: int) -> np.ndarray:
    if d not in (1, 2, 3):
        raise ValueError(f"paper f is defined for d <= 3, got d = {d}")
    return np.array([np.sin(t), np.cos(t), np.sin(t) ** 2])[:d]


def paper_f(t: float, p: np.ndarray, v: np.ndarray, position_gain: float = 2.0,
            velocity_gain: float = 2.0) -> np.ndarray:
    """Eq. 28: f = position_gain * p + velocity_gain * v * [sin t, cos t, sin^2 t] (per axis)."""
    p = np.asarray(p, float)
    v = np.asarray(v, float)
    return position_gain * p + velocity_gain * v * _velocity_coefficients(t, v.shape[-1])


def parameter_perturbation_f(t: float, p: np.ndarray, v: np.ndarray, switch_time: float = 10.0,
                             before: float = 2.0, after: float = 10.0) -> np.ndarray:
    """Case 2b: eq. 28 with position gain ``before`` for t <= switch_time and ``after`` later."""
    return paper_f(t, p, v, position_gain=before if t <= switch_time else after)


@dataclass(frozen=True)
class PaperF:
    position_gain: float = 2.0
    velocity_gain: float = 2.0

    def __call__(self, t, p, v):
        return paper_f(t, p, v, self.position_gain, self.velocity_gain)


@dataclass(frozen=True)
class ParameterPerturbationF:
    switch_time: float = 10.0
    before: float = 2.0
    after: float = 10.0

    def __call__(self, t, p, v):
        return parameter_perturbation_f(t, p, v, self.switch_time, self.before, self.after)


# ---------------------------------------------------------------- b(u)

def cos_plus_identity(u: np.ndarray) -> np.ndarray:
    """Case 1's input map b(u) = cos(u) + u, elementwise (monotone: b' = 1 - sin u >= 0)."""
    return np.cos(u) + u


def identity(u: np.ndarray) -> np.ndarray:
    return u


# ---------------------------------------------------------------- plants

@dataclass(frozen=True)
class DoubleIntegrator:
    """a = u + d(t)  (eq. 31)."""

    disturbance: Callable[[float], object] | None = None

    def acceleration(self, t, p, v, u):
        a = np.array(u, float) if self.disturbance is None else np.asarray(u, float) + self.disturbance(t)
        shape = np.shape(p)
        return a if a.shape == shape else np.broadcast_to(a, np.broadcast_shapes(shape, a.shape)).copy()


@dataclass(frozen=True)
class PaperPlant:
    """a = b(u) + f(t, p, v) + d(t)  (eqs. 2, 27); ``f`` or ``disturbance`` None means zero."""

    f: Callable[[float, np.ndarray, np.ndarray], np.ndarray] | None = PaperF()
    b: Callable[[np.ndarray], np.ndarray] = cos_plus_identity
    disturbance: Callable[[float], object] | None = None

    def acceleration(self, t, p, v, u):
        a = self.b(np.asarray(u, float))
        if self.f is not None:
            a = a + self.f(t, np.asarray(p, float), np.asarray(v, float))
        if self.disturbance is not None:
            a = a + self.disturbance(t)
        shape = np.broadcast_shapes(np.shape(p), np.shape(v), np.shape(u))
        return a if a.shape == shape else np.broadcast_to(a, shape).copy()


# ---------------------------------------------------------------- from a scenario's `plant:` mapping

PLANT_MODELS = ("double_integrator", "paper")
F_MODELS = ("none", "paper", "parameter_perturbation")
B_MODELS = ("identity", "cos_plus_identity")
DISTURBANCE_KINDS = ("none", "step", "sinusoid")

_F_PARAMS = {"none": set(), "paper": {"position_gain", "velocity_gain"},
             "parameter_perturbation": {"switch_time", "before", "after"}}
_D_PARAMS = {"none": set(), "step": {"t0", "value"}, "sinusoid": {"t0", "amplitude", "omega"}}


def _locator(where) -> Callable[[str], str]:
    if callable(where):
        return where
    return (lambda fld: f"{where}: {fld}") if where else (lambda fld: fld)


def _number(spec: dict, key: str, loc, field: str, default=None) -> float:
    if key not in spec:
        if default is None:
            raise ValueError(f"{loc(f'{field}.{key}')}: missing")
        return default
    x = spec[key]
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        raise ValueError(f"{loc(f'{field}.{key}')}: must be a finite number, got {x!r}")
    return float(x)


def _kind(spec, field: str, loc, allowed, params: dict) -> tuple[str, dict]:
    """A component given as a name ("paper") or a mapping ({kind: paper, ...})."""
    if spec is None:
        return "none", {}
    if isinstance(spec, str):
        name, rest = spec, {}
    elif isinstance(spec, dict):
        if "kind" not in spec:
            raise ValueError(f"{loc(field)}: missing 'kind' (one of {', '.join(allowed)})")
        name, rest = spec["kind"], {k: v for k, v in spec.items() if k != "kind"}
    else:
        raise ValueError(f"{loc(field)}: must be a name or a mapping with 'kind', got {spec!r}")
    if name not in allowed:
        raise ValueError(f"{loc(field)}: unknown {field.rsplit('.', 1)[-1]} {name!r} (known: {', '.join(allowed)})")
    unknown = set(rest) - params[name]
    if unknown:
        k = sorted(unknown)[0]
        raise ValueError(f"{loc(f'{field}.{k}')}: unknown field for {name!r} "
                         f"(known: {', '.join(sorted(params[name])) or 'none'})")
    return name, rest


def _build_disturbance(spec, loc, field="plant.disturbance"):
    name, rest = _kind(spec, field, loc, DISTURBANCE_KINDS, _D_PARAMS)
    if name == "none":
        return None
    t0 = _number(rest, "t0", loc, field, default=0.0)
    if name == "sinusoid":
        return sinusoid_disturbance(t0, _number(rest, "amplitude", loc, field),
                                    _number(rest, "omega", loc, field, default=1.0))
    value = rest.get("value")
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) or (
        isinstance(value, list) and value and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value))
    if not ok or not np.all(np.isfinite(np.asarray(value, float))):
        raise ValueError(f"{loc(f'{field}.value')}: must be a number or a list of finite numbers, got {value!r}")
    return step_disturbance(t0, value)


def build_plant(spec: dict, where="") -> Plant:
    """A plant from a scenario's ``plant:`` mapping.

    ``{"model": "double_integrator", "disturbance": {"kind": "step", "t0": 10, "value": [1, 1]}}``
    ``{"model": "paper", "f": "paper" | {"kind": "paper", "position_gain": 2}
                             | {"kind": "parameter_perturbation", "switch_time": 10, "before": 2, "after": 10},
       "b": "cos_plus_identity" | "identity",
       "disturbance": "none" | {"kind": "sinusoid", "t0": 10, "amplitude": 10}}``

    ``where`` is a location prefix (``"file.yaml:12"``) or a callable ``field -> "file:line: field"``;
    bad input raises ValueError naming it and the field (``plant.f``, ``plant.disturbance.t0``...).
    """
    loc = _locator(where)
    if not isinstance(spec, dict):
        raise ValueError(f"{loc('plant')}: must be a mapping with 'model', got {spec!r}")
    model = spec.get("model")
    if model not in PLANT_MODELS:
        raise ValueError(f"{loc('plant.model')}: {'missing' if model is None else f'unknown model {model!r}'} "
                         f"(known: {', '.join(PLANT_MODELS)})")
    known = {"model", "disturbance"} | ({"f", "b"} if model == "paper" else set())
    unknown = set(spec) - known
    if unknown:
        k = sorted(unknown)[0]
        raise ValueError(f"{loc(f'plant.{k}')}: unknown field for model {model!r} (known: {', '.join(sorted(known))})")
    disturbance = _build_disturbance(spec.get("disturbance"), loc)
    if model == "double_integrator":
        return DoubleIntegrator(disturbance)
    f_name, f_rest = _kind(spec.get("f", "paper"), "plant.f", loc, F_MODELS, _F_PARAMS)
    if f_name == "none":
        f = None
    elif f_name == "paper":
        f = PaperF(_number(f_rest, "position_gain", loc, "plant.f", 2.0),
                   _number(f_rest, "velocity_gain", loc, "plant.f", 2.0))
    else:
        f = ParameterPerturbationF(_number(f_rest, "switch_time", loc, "plant.f", 10.0),
                                   _number(f_rest, "before", loc, "plant.f", 2.0),
                                   _number(f_rest, "after", loc, "plant.f", 10.0))
    b_name = spec.get("b", "cos_plus_identity")
    if b_name not in B_MODELS:
        raise ValueError(f"{loc('plant.b')}: unknown b {b_name!r} (known: {', '.join(B_MODELS)})")
    return PaperPlant(f, cos_plus_identity if b_name == "cos_plus_identity" else identity, disturbance)
