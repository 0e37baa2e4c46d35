"""Flight log of one daemon: a CSV file whose first line is a JSON header.

    # {"format": "offboard-flightlog", "version": 1, "vehicle": 3, "neighbours": [2, 4, 7], ...}
    t,t_mission,mode,armed,state,x,y,z,vx,vy,vz,n_valid,g2_x,g2_y,g2_z,g2_ok,...,sp_kind,sp_x,sp_y,sp_z,event
    1765678123.456,...

The header carries the config document, the formation (ids, leaders, edges, desired bearings in
NED), the gains, the start time and the software versions. One row per control tick (or at
``log.rate_hz``); ``event`` holds a state transition's reason on the row where it happened.
Units SI, vectors local NED, bearings unit vectors (NED) with their validity flag.
Parquet would be nicer, but pyarrow is not a dependency; CSV reads everywhere.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "offboard-flightlog"
VERSION = 1
VEC = ("x", "y", "z")


def columns(neighbours) -> list[str]:
    cols = ["t", "t_mission", "mode", "armed", "state", "x", "y", "z", "vx", "vy", "vz", "n_valid"]
    for j in neighbours:
        cols += [f"g{j}_x", f"g{j}_y", f"g{j}_z", f"g{j}_ok"]
    cols += ["bearing_error", "velocity_error", "v0_x", "v0_y", "v0_z", "alpha_x", "alpha_y", "alpha_z",
             "ehat_x", "ehat_y", "ehat_z", "sp_kind", "sp_x", "sp_y", "sp_z", "event"]
    return cols


def versions() -> dict:
    import platform
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("bearing-offboard", "numpy", "pymavlink", "scipy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _fmt(x) -> str:
    if x is None:
        return ""
    if isinstance(x, (bool, np.bool_)):
        return "1" if x else "0"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return "nan" if not math.isfinite(x) else f"{float(x):.6g}"
    return str(x)


class FlightLog:
    """Append-only writer. ``row(...)`` buffers; ``flush()`` writes to disk (the daemon's logger
    task calls it every ``log.flush_s`` and on exit)."""

    def __init__(self, path: str | Path, header: dict, neighbours):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.neighbours = tuple(int(j) for j in neighbours)
        self.cols = columns(self.neighbours)
        head = {"format": FORMAT, "version": VERSION, "neighbours": list(self.neighbours), **header}
        self._fh = open(self.path, "w", newline="")
        self._fh.write("# " + json.dumps(head, default=_json_default, separators=(",", ":")) + "\n")
        self._buf = io.StringIO()
        self._csv = csv.writer(self._buf, lineterminator="\n")
        self._csv.writerow(self.cols)
        self.rows = 0
        self.closed = False

    def row(self, *, t, t_mission, mode, armed, state, pos, vel, g=None, g_ok=None, bearing_error=None,
            velocity_error=None, v0=None, alpha=None, ehat=None, sp_kind="none", sp=None, event="") -> None:
        """One record. Vectors (3,) or None; ``g`` (k, 3) and ``g_ok`` (k,) in ``neighbours`` order."""
        if self.closed:
            return
        nan3 = (math.nan,) * 3
        vec = lambda a: nan3 if a is None else tuple(float(x) for x in np.asarray(a, float).reshape(3))  # noqa: E731
        k = len(self.neighbours)
        g = np.full((k, 3), np.nan) if g is None else np.asarray(g, float).reshape(k, 3)
        g_ok = np.zeros(k, bool) if g_ok is None else np.asarray(g_ok, bool).reshape(k)
        stamp = lambda x: "" if x is None else f"{float(x):.3f}"  # noqa: E731 -- ms, not 6 digits of UNIX time
        vals = [stamp(t), stamp(t_mission), mode, bool(armed), state, *vec(pos), *vec(vel), int(g_ok.sum())]
        for r in range(k):
            vals += [*g[r], bool(g_ok[r])]
        vals += [bearing_error, velocity_error, *vec(v0), *vec(alpha), *vec(ehat), sp_kind, *vec(sp), event]
        self._csv.writerow([_fmt(x) for x in vals])
        self.rows += 1

    def flush(self) -> None:
        if self.closed:
            return
        self._fh.write(self._buf.getvalue())
        self._buf.seek(0)
        self._buf.truncate()
        self._fh.flush()

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self._fh.close()
            self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def formation_header(f) -> dict:
    """The formation as the header stores it (NED, 3D): enough to recompute bearing errors."""
    return {"name": f.name, "ids": list(f.ids), "leaders": list(f.leaders), "edges": f.edges.tolist(),
            "bearings": f.bearings.tolist(), "frame": f.frame, "source": f.source}


# ---------------------------------------------------------------- reading


@dataclass
class LogData:
    path: Path
    header: dict
    data: dict  # column -> np.ndarray (float, or str for mode/state/sp_kind/event)

    @property
    def vehicle(self) -> int:
        return int(self.header["vehicle"])

    @property
    def neighbours(self) -> list[int]:
        return list(self.header["neighbours"])

    def __len__(self) -> int:
        return len(self.data["t"])

    def vec(self, prefix: str) -> np.ndarray:
        """(N, 3) of columns prefix_x/y/z (or x, y, z for prefix "")."""
        names = VEC if prefix == "" else [f"{prefix}_{a}" for a in VEC]
        return np.column_stack([self.data[c] for c in names])

    def bearings(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, k, 3) logged bearings and (N, k) validity, in ``neighbours`` order."""
        g = np.stack([self.vec(f"g{j}") for j in self.neighbours], axis=1) if self.neighbours else np.zeros((len(self), 0, 3))
        ok = np.column_stack([self.data[f"g{j}_ok"] > 0.5 for j in self.neighbours]) if self.neighbours else np.zeros((len(self), 0), bool)
        return g, ok


TEXT_COLUMNS = ("mode", "state", "sp_kind", "event")


def read_log(path: str | Path) -> LogData:
    """Parse a flight log; raises ValueError naming the file and line for a malformed one."""
    path = Path(path)
    with open(path, newline="") as fh:
        first = fh.readline()
        if not first.startswith("# "):
            raise ValueError(f"{path}:1: not an offboard flight log (no JSON header line)")
        try:
            header = json.loads(first[2:])
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:1: header is not JSON: {exc}") from None
        if header.get("format") != FORMAT:
            raise ValueError(f"{path}:1: format is {header.get('format')!r}, expected {FORMAT!r}")
        reader = csv.reader(fh)
        try:
            cols = next(reader)
        except StopIteration:
            raise ValueError(f"{path}:2: no column line") from None
        rows = [r for r in reader if len(r) == len(cols)]  # a torn last line (crash) is skipped
    data: dict = {}
    for c, vals in zip(cols, zip(*rows) if rows else [()] * len(cols)):
        if c in TEXT_COLUMNS:
            data[c] = np.array(vals, dtype=object)
        else:
            data[c] = np.array([float(v) if v != "" else math.nan for v in vals], dtype=float)
    return LogData(path, header, data)
