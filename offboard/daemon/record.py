"""The flight record: the log header, one log row per tick (rate-limited), the outcome and the
one-line summary that ``offboard run`` prints last (docs/daemon.md, docs/flight-logs)."""

from __future__ import annotations

import json
import math
import os
import re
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


class _DaemonLog(FlightLog):
    """The flight log with one more way in: a row already formatted (``FlightRecord.row``)."""

    def write_line(self, line: str) -> None:
        if not self.closed:
            self._buf.write(line)
            self.rows += 1


_CSV_SPECIAL = re.compile(r'[,"\r\n]')  # a text field with one of these is quoted by the csv writer
_NAN3 = [math.nan] * 3


def _l3(a) -> list:
    return _NAN3 if a is None else np.asarray(a, float).reshape(3).tolist()


class FlightRecord:
    """Rows of one flight. Bearings come in the controller's edge order (``edge_ids``); the log
    keeps its columns in ascending neighbour id (``log_ids``), so rows are placed by id here.

    A row is formatted here in one ``%`` template, byte for byte what ``FlightLog.row`` writes
    (``_fmt``: ``%.6g``, "nan" for any non-finite, 1/0 for flags); a row whose text needs csv
    quoting goes through ``FlightLog.row`` itself."""

    def __init__(self, path, head: dict, edge_ids, log_ids, g_star: np.ndarray, rate_hz: float | None) -> None:
        self.flog = _DaemonLog(path, head, log_ids)
        pos = {a: k for k, a in enumerate(log_ids)}
        self._to_log = np.array([pos[a] for a in edge_ids], dtype=int)
        self._pairs = list(enumerate(self._to_log.tolist()))  # (edge index, log column)
        self._g_star_a = np.asarray(g_star, float).reshape(-1, 3)
        self.rate_hz = rate_hz
        self.event = ""  # transition reasons for the next row
        self._last_log_t = -1e9
        k = len(self.flog.neighbours)
        # pos, vel, n_valid, k x (g, ok), bearing_error, velocity_error, v0, alpha, ehat
        self._numbers = ",".join(["%.6g"] * 6 + ["%d"] + ["%.6g,%.6g,%.6g,%d"] * k + ["%.6g"] * 11)

    def note(self, text: str) -> None:
        self.event = f"{self.event} | {text}" if self.event else text

    def row(self, now, tm, *, mode: str, armed: bool, state, p, v, g, valid, sp, v0, alpha=None, ehat=None,
            history: list | None = None, force: bool = False) -> None:
        """One tick: ``g`` (m, 3), ``valid`` (m,) in edge order; ``sp`` the setpoint sent or None;
        ``history`` (while flying) gets (t_mission, own bearing error, velocity error)."""
        ga, ok = np.asarray(g, float).reshape(-1, 3), np.asarray(valid, bool).reshape(-1)
        # formation.bearing_error of the valid ones: sum of |g - g*|
        err = float(bearing_error(ga[ok], self._g_star_a[ok])) if ok.any() else math.nan
        pl, vel, v0l = _l3(p), _l3(v), _l3(v0)
        dx, dy, dz = vel[0] - v0l[0], vel[1] - v0l[1], vel[2] - v0l[2]
        verr = math.sqrt(dx * dx + dy * dy + dz * dz)
        if history is not None:
            history.append((tm, err, verr))
        event, self.event = self.event, ""
        if not (self.rate_hz is None or force or event or now - self._last_log_t >= 1.0 / self.rate_hz):
            return
        self._last_log_t = now
        gl, vl = ga.tolist(), ok.tolist()
        k = len(self.flog.neighbours)
        gb, vb = [_ZERO3] * k, [False] * k
        for e, r in self._pairs:
            gb[r], vb[r] = gl[e], vl[e]
        sp_kind = sp.kind if sp is not None else "none"
        mode = mode or ""
        if not (isinstance(mode, str) and isinstance(state, str) and isinstance(sp_kind, str) and isinstance(event, str)) \
                or _CSV_SPECIAL.search(f"{mode}{state}{sp_kind}{event}"):
            self.flog.row(t=now, t_mission=tm, mode=mode, armed=armed, state=state, pos=p, vel=v, g=np.array(gb),
                          g_ok=np.array(vb), bearing_error=err, velocity_error=verr, v0=v0, alpha=alpha, ehat=ehat,
                          sp_kind=sp_kind, sp=sp.vector() if sp is not None else None, event=event)
            return
        vals = [*pl, *vel, sum(vb)]
        for r in range(k):
            vals += gb[r]
            vals.append(vb[r])
        vals += [err, verr, *v0l, *_l3(alpha), *_l3(ehat)]
        numbers = self._numbers % tuple(vals)
        spv = "%.6g,%.6g,%.6g" % tuple(_l3(sp.vector() if sp is not None else None))
        if "inf" in numbers or "inf" in spv:  # _fmt writes every non-finite number as nan
            numbers, spv = _nan_for_inf(numbers), _nan_for_inf(spv)
        self.flog.write_line(f"{_stamp(now)},{_stamp(tm)},{mode},{1 if armed else 0},{state},{numbers},{sp_kind},"
                             f"{spv},{event}\n")

    def flush(self) -> None:
        self.flog.flush()

    def close(self) -> None:
        self.flog.close()


_ZERO3 = [0.0, 0.0, 0.0]


def _stamp(x) -> str:
    return "" if x is None else f"{float(x):.3f}"  # ms, as FlightLog.row


def _nan_for_inf(text: str) -> str:
    return text.replace("-inf", "nan").replace("inf", "nan")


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
