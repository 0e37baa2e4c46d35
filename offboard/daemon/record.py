"""The flight record: the log header, one log row per tick (rate-limited), the outcome and the
one-line summary that ``offboard run`` prints last (docs/daemon.md, docs/flight-logs)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..core.metrics import convergence_time
from ..flightlog import FlightLog, formation_header, versions
from ..formation import bearing_error

CONVERGENCE_THRESHOLD = 0.1  # own-edge bearing error that counts as "converged" (summary)
EXIT_OK, EXIT_ERROR, EXIT_HANDSHAKE, EXIT_STOP_UNCONFIRMED, EXIT_LEFT_OFFBOARD = 0, 1, 3, 4, 5


@dataclass
class Outcome:
    exit_code: int = EXIT_OK
    reason: str = ""
    stop_mode: str | None = None
    history: list = field(default_factory=list)  # (t_mission, own bearing error, velocity error)


def header(cfg, edges, backend: str, start_at: float | None) -> dict:
    """The flight log's JSON header."""
    f = cfg.formation
    return {"vehicle": cfg.vehicle.id, "sysid": cfg.vehicle.sysid, "role": cfg.role, "backend": backend,
            "law": cfg.control.law, "setpoint": cfg.control.setpoint,
            "rate_hz": cfg.control.rate_hz, "start_time": start_at, "config": cfg.summary(),
            "formation": formation_header(f), "gains": cfg.control.controller_gains(cfg.limits),
            "edges": {"neighbours": [f.ids[j] for j in edges.neighbour], "g_star": edges.g_star.tolist()},
            "versions": versions(), "pid": os.getpid()}


class FlightRecord:
    """Rows of one flight. Bearings come in the controller's edge order (``edge_ids``); the log
    keeps its columns in ascending neighbour id (``log_ids``), so rows are placed by id here."""

    def __init__(self, path, head: dict, edge_ids, log_ids, g_star: np.ndarray, rate_hz: float | None) -> None:
        self.flog = FlightLog(path, head, log_ids)
        pos = {a: k for k, a in enumerate(log_ids)}
        self._to_log = np.array([pos[a] for a in edge_ids], dtype=int)
        self.g_star = g_star
        self.rate_hz = rate_hz
        self.event = ""  # transition reasons for the next row
        self._last_log_t = -1e9

    def note(self, text: str) -> None:
        self.event = f"{self.event} | {text}" if self.event else text

    def row(self, now, tm, *, mode: str, armed: bool, state, p, v, g, valid, sp, v0, alpha=None, ehat=None,
            history: list | None = None, force: bool = False) -> None:
        """One tick: ``g`` (m, 3), ``valid`` (m,) in edge order; ``sp`` the setpoint sent or None;
        ``history`` (while flying) gets (t_mission, own bearing error, velocity error)."""
        err = float(bearing_error(g[valid], self.g_star[valid])) if valid.any() else math.nan
        verr = float(np.linalg.norm(v - v0))
        if history is not None:
            history.append((tm, err, verr))
        k = len(self.flog.neighbours)
        gb, vb = np.zeros((k, 3)), np.zeros(k, bool)
        gb[self._to_log], vb[self._to_log] = g, valid
        row = dict(t=now, t_mission=tm, mode=mode or "", armed=armed, state=state, pos=p, vel=v,
                   g=gb, g_ok=vb, bearing_error=err, velocity_error=verr, v0=v0, alpha=alpha, ehat=ehat,
                   sp_kind=sp.kind if sp is not None else "none", sp=sp.vector() if sp is not None else None,
                   event=self.event)
        self.event = ""
        if self.rate_hz is None or force or row["event"] or now - self._last_log_t >= 1.0 / self.rate_hz:
            self._last_log_t = now
            self.flog.row(**row)

    def flush(self) -> None:
        self.flog.flush()

    def close(self) -> None:
        self.flog.close()


def summary(vehicle_id: int, role: str, outcome: Outcome, sup, book, loop, log_path) -> dict:
    """The summary dict (``loop``: ticks, overruns, max_tick_s of the flight loop)."""
    h = outcome.history
    tail = [r for r in h if r[0] >= (h[-1][0] - 2.0)] if h else []
    finite_mean = lambda xs: float(np.mean(xs)) if xs else math.nan  # noqa: E731
    be = finite_mean([r[1] for r in tail if math.isfinite(r[1])])
    ve = finite_mean([r[2] for r in tail if math.isfinite(r[2])])
    conv = None
    if h:  # the paper's CT: time after which the own-edge error stays below the threshold
        t = np.array([r[0] for r in h])
        ct = float(convergence_time(t, np.array([r[1] for r in h]), np.ones(t.size, bool), CONVERGENCE_THRESHOLD))
        conv = ct if math.isfinite(ct) else None
    return {"vehicle": vehicle_id, "role": role, "bearing_error": _num(be), "velocity_error": _num(ve),
            "convergence_time_s": _num(conv), "convergence_threshold": CONVERGENCE_THRESHOLD,
            "exit_code": outcome.exit_code, "reason": outcome.reason,
            "final_mode": outcome.stop_mode, "state": sup.mode.value,
            "bearings_accepted": book.accepted_total, "bearings_dropped": dict(book.dropped_totals),
            "ticks": loop.ticks, "overruns": loop.overruns, "max_tick_ms": round(1e3 * loop.max_tick_s, 2),
            "log": str(log_path),
            "transitions": [[round(t.t, 3), t.new.value, t.reason] for t in sup.transitions]}


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else round(float(x), 6)


def summary_line(summary: dict) -> str:
    keep = {k: summary[k] for k in ("vehicle", "role", "bearing_error", "velocity_error", "convergence_time_s",
                                    "exit_code", "final_mode", "log")}
    return json.dumps(keep, separators=(",", ":"))
