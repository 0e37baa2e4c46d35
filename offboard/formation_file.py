"""Formation files (YAML) -> validated ``Formation``. See docs/formations.md for the format.

Read with the one config mechanism (``offboard.configfile``); every error is a
``FormationError`` (a ``ConfigError``) naming ``file:line: field``."""

from __future__ import annotations

from pathlib import Path

import math

import numpy as np

from .configfile import ConfigError, LocatedYaml, show
from .formation import Formation, FormationError, make_formation

KNOWN_KEYS = {"name", "description", "frame", "agents", "leaders", "edges", "normalize",
              "leader_positions", "nominal_positions", "interpretation"}


def _positions(y: LocatedYaml, key: str, wanted, d_hint=None):
    raw = y.data.get(key)
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise y.error(key, "must map agent id -> position")
    out = []
    for a in wanted:
        if a not in raw:
            raise y.error(key, f"missing agent {a}")
        v = raw[a]
        if not isinstance(v, list) or not all(_number(x) for x in v):
            raise y.error(f"{key}.{a}", f"must be a list of finite numbers, got {show(v)}")
        out.append(v)
    extra = set(raw) - set(wanted)
    if extra:
        raise y.error(key, f"unknown agents {sorted(extra)}")
    try:
        pos = np.array(out, dtype=float)
    except ValueError:
        raise y.error(key, "positions must all have the same dimension") from None
    same = np.flatnonzero(np.all(pos[:, None] == pos[None, :], axis=-1).sum(axis=1) > 1)
    if same.size:
        raise y.error(f"{key}.{wanted[same[-1]]}", f"same position as agent {wanted[same[0]]}: {out[same[-1]]}")
    return pos


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _ids(x) -> bool:
    return isinstance(x, list) and all(isinstance(a, int) and not isinstance(a, bool) for a in x)


def load_formation(path: str | Path) -> Formation:
    """Read and validate a formation file; raises FormationError naming file:line: field."""
    try:
        y = LocatedYaml(path)
        data = y.mapping("agents, leaders, edges, frame")
        unknown = [k for k in data if k not in KNOWN_KEYS]
        if unknown:
            raise y.error(str(unknown[0]), f"unknown field (known: {', '.join(sorted(KNOWN_KEYS))})")
        for key in ("name", "description", "interpretation"):
            if key in data and not isinstance(data[key], str):
                raise y.error(key, f"must be a string, got {show(data[key])}")
        for key in ("frame", "agents", "leaders", "edges"):
            if key not in data:
                raise y.error(key, "missing (every formation file states it)")
        agents = data["agents"]
        if not _ids(agents):
            raise y.error("agents", f"must be a list of integer ids, got {show(agents)}")
        if len(set(agents)) != len(agents):
            raise y.error("agents", f"duplicate ids in {agents}")
        leaders = data["leaders"]
        if not _ids(leaders):
            raise y.error("leaders", f"must be a list of integer ids, got {show(leaders)}")
        pairs, bears = [], []
        if not isinstance(data["edges"], list):
            raise y.error("edges", "must be a list of [i, j] or [i, j, [g*_ij]]")
        for k, e in enumerate(data["edges"]):
            if not (isinstance(e, list) and len(e) in (2, 3) and _ids(e[:2])):
                raise y.error(f"edges[{k}]", f"must be [i, j] or [i, j, [bearing]], got {show(e)}")
            if len(e) == 3 and not (isinstance(e[2], list) and all(_number(x) for x in e[2])):
                raise y.error(f"edges[{k}]", f"bearing must be a list of finite numbers, got {show(e[2])}")
            pairs.append((e[0], e[1]))
            bears.append(e[2] if len(e) == 3 else None)
        nominal = _positions(y, "nominal_positions", agents)
        lp = _positions(y, "leader_positions", leaders)
        if lp is None and nominal is not None:
            lp = nominal[[agents.index(a) for a in leaders]]
        normalize = data.get("normalize", False)
        if not isinstance(normalize, bool):
            raise y.error("normalize", f"must be true or false, got {show(normalize)}")
    except FormationError:
        raise
    except ConfigError as exc:
        raise FormationError(str(exc)) from None
    return make_formation(data.get("name", Path(path).stem), agents, leaders, pairs, bears, data["frame"],
                          nominal_positions=nominal, leader_positions=lp, normalize=normalize,
                          source=str(path), locate=y.where)
