"""Formation files (YAML) -> validated ``Formation``. See docs/formations.md for the format."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .formation import Formation, FormationError, make_formation
from .yamlfile import ConfigError, LocatedYaml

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
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) for x in v):
            raise y.error(f"{key}.{a}", f"must be a list of numbers, got {v!r}")
        out.append(v)
    extra = set(raw) - set(wanted)
    if extra:
        raise y.error(key, f"unknown agents {sorted(extra)}")
    try:
        return np.array(out, dtype=float)
    except ValueError:
        raise y.error(key, "positions must all have the same dimension") from None


def load_formation(path: str | Path) -> Formation:
    """Read and validate a formation file; raises FormationError naming file:line: field."""
    try:
        y = LocatedYaml(path)
    except ConfigError as exc:
        raise FormationError(str(exc)) from None
    data = y.data
    if not isinstance(data, dict):
        raise FormationError(f"{path}: must be a YAML mapping with agents, leaders, edges, frame")
    unknown = set(data) - KNOWN_KEYS
    if unknown:
        k = sorted(unknown)[0]
        raise FormationError(str(y.error(k, f"unknown field (known: {', '.join(sorted(KNOWN_KEYS))})")))
    try:
        for key in ("frame", "agents", "leaders", "edges"):
            if key not in data:
                raise y.error(key, "missing (every formation file states it)")
        agents = data["agents"]
        if not isinstance(agents, list) or not all(isinstance(a, int) for a in agents):
            raise y.error("agents", "must be a list of integer ids")
        leaders = data["leaders"]
        if not isinstance(leaders, list) or not all(isinstance(a, int) for a in leaders):
            raise y.error("leaders", "must be a list of integer ids")
        pairs, bears = [], []
        if not isinstance(data["edges"], list):
            raise y.error("edges", "must be a list of [i, j] or [i, j, [g*_ij]]")
        for k, e in enumerate(data["edges"]):
            if not (isinstance(e, list) and len(e) in (2, 3) and all(isinstance(a, int) for a in e[:2])):
                raise y.error(f"edges[{k}]", f"must be [i, j] or [i, j, [bearing]], got {e!r}")
            if len(e) == 3 and not (isinstance(e[2], list) and all(isinstance(x, (int, float)) for x in e[2])):
                raise y.error(f"edges[{k}]", f"bearing must be a list of numbers, got {e[2]!r}")
            pairs.append((e[0], e[1]))
            bears.append(e[2] if len(e) == 3 else None)
        nominal = _positions(y, "nominal_positions", agents)
        lp = _positions(y, "leader_positions", leaders)
        if lp is None and nominal is not None:
            lp = nominal[[agents.index(a) for a in leaders]]
        normalize = data.get("normalize", False)
        if not isinstance(normalize, bool):
            raise y.error("normalize", f"must be true or false, got {normalize!r}")
    except ConfigError as exc:
        raise FormationError(str(exc)) from None
    return make_formation(data.get("name", Path(path).stem), agents, leaders, pairs, bears, data["frame"],
                          nominal_positions=nominal, leader_positions=lp, normalize=normalize,
                          source=str(path), locate=y.where)
