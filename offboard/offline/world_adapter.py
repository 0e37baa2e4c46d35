"""The paper's scenario files (configs/scenarios/, offboard/offline/scenario.py) as simulator worlds, and
``offboard sim``: the MAVLink simulator (sim_bridge) reading world files or these scenario files.

A scenario flies airborne at its start positions (ENU formations converted to NED; a 2D scenario
in a horizontal plane), its ``plant`` on the followers. sim_bridge itself reads world files only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offboard.configfile import LocatedYaml
from offboard.core.rotation import enu_to_ned
from offboard.formation import Formation
from sim_bridge.world_config import WorldConfig, _tuple3
from sim_bridge.world_loader import PAPER_SCENARIO_KEYS
from sim_bridge.world_loader import load_world as load_world_file


def _plant_spec_ned(spec, frame: str):
    """A scenario's plant spec for the simulator's 3D NED state: a step disturbance's vector
    ``value`` (2D: [e, n] or [x, y]; 3D ENU: [e, n, u]) becomes the NED vector (the 2D vertical 0).
    Scalars and sinusoids (the same on every axis) and f, b are kept as they are."""
    d = spec.get("disturbance") if isinstance(spec, dict) else None
    if not (isinstance(d, dict) and d.get("kind") == "step" and isinstance(d.get("value"), list)):
        return spec
    v = [float(x) for x in d["value"]] + [0.0] * (3 - len(d["value"]))
    if frame == "enu":  # a 2D ENU formation embeds as (e, n, 0), like its positions
        v = enu_to_ned(v).tolist()
    return {**spec, "disturbance": {**d, "value": v[:3]}}


def world_from_scenario(scenario, *, min_altitude_m: float = 2.0, **overrides) -> WorldConfig:
    """Airborne at an offline scenario's start positions (offboard.offline.scenario.Scenario),
    converted to NED when the scenario's formation is ENU (a 2D scenario flies in a horizontal
    plane). The positions are kept as they are; only if the lowest vehicle would fly below
    ``min_altitude_m`` is the whole set lifted (by the shortfall, the geometry is kept). A batched
    scenario (random starts per run) spawns its first run. Its plant acts on the followers."""
    f = scenario.formation
    p0 = np.asarray(scenario.positions0, dtype=float)
    p0 = p0[0] if p0.ndim == 3 else p0
    if p0.shape[1] == 2:
        p0 = np.column_stack([p0, np.zeros(len(p0))])
    if f.frame == "enu":
        p0 = enu_to_ned(p0)
    lowest = float(-p0[:, 2].max())  # height of the lowest vehicle
    spawn = p0 - np.array([0.0, 0.0, max(0.0, min_altitude_m - lowest)])
    spec = _plant_spec_ned(scenario.plant_spec, f.frame)
    specs = [None] * f.n
    for k in f.follower_idx:
        specs[int(k)] = spec
    return WorldConfig(ids=tuple(f.ids), spawn=_tuple3(spawn), airborne=(True,) * f.n, plant_specs=tuple(specs),
                       source=scenario.source, **overrides)


def is_paper_scenario(path: str | Path) -> bool:
    """True if ``path`` is an offline scenario file rather than a simulator world file: it has one
    of sim_bridge.world_loader.PAPER_SCENARIO_KEYS at its top level."""
    data = LocatedYaml(path).data
    return isinstance(data, dict) and any(k in data for k in PAPER_SCENARIO_KEYS)


def load_world(path: str | Path, formation: Formation) -> WorldConfig:
    """A world from either file kind: a world file (sim_bridge.world_loader) or a paper scenario
    file (``world_from_scenario``). The scenario's formation must have the same agents as
    ``formation``; errors are ConfigError naming ``file:line: field``."""
    if not is_paper_scenario(path):
        return load_world_file(path, formation)
    from offboard.offline.scenario import load_scenario
    scenario = load_scenario(path)
    if tuple(scenario.formation.ids) != tuple(formation.ids):
        raise LocatedYaml(path).error(
            "formation", f"agents {list(scenario.formation.ids)} differ from {formation.source}'s "
                         f"{list(formation.ids)}")
    try:
        return world_from_scenario(scenario)
    except ValueError as exc:
        raise LocatedYaml(path).error("followers.positions", str(exc).split(": ", 1)[-1]) from None


# ---------------------------------------------------------------- ``offboard sim``

SCENARIO_HELP = ("world YAML (configs/worlds/: spawn, homes, estimate/delay/camera, wind, plants) or a paper "
                 "scenario file (configs/scenarios/: airborne at its start positions, its plant on the followers)")


def add_arguments(p) -> None:
    from sim_bridge import cli
    cli.add_arguments(p, scenario_help=SCENARIO_HELP)


def run(args) -> int:
    from sim_bridge import cli
    return cli.run(args, load_world=load_world)
