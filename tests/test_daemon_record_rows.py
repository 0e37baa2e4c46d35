"""The flight record's formatted rows against the ``FlightLog.row`` path they replaced (the old
FlightRecord, kept here verbatim as the reference): the same bytes in the file for random rows,
NaN/inf/None vectors, edge order vs log order, events that need csv quoting, rate limiting."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.core.setpoint import Setpoint
from offboard.daemon.record import FlightRecord
from offboard.flightlog import FlightLog, read_log
from offboard.formation import bearing_error


class ReferenceRecord:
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



anyfloat = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10),
                     st.sampled_from([0.0, -0.0, 1e-7, 123456789.0, -1e300]))
vec = st.lists(anyfloat, min_size=3, max_size=3).map(np.array)
text = st.one_of(st.sampled_from(["", "OFFBOARD", "POSCTL", "flying", "hold_bearings", "MODE(3/4)"]),
                 st.text(max_size=12))
setpoint = st.one_of(st.none(), vec.map(Setpoint.vel), vec.map(Setpoint.acc), vec.map(Setpoint.pos),
                     st.tuples(vec, vec).map(lambda pv: Setpoint.pos_vel(*pv)))
G_STAR = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [0.0, 0.0, -1.0]])
EDGE_IDS, LOG_IDS = [7, 2, 4], [2, 4, 7]  # the controller's order is not the log's


def row_args(draw):
    g = np.array([draw(vec) for _ in range(3)])
    return dict(mode=draw(st.one_of(st.none(), text)), armed=draw(st.booleans()), state=draw(text),
                p=draw(vec), v=draw(vec), g=g, valid=np.array(draw(st.lists(st.booleans(), min_size=3, max_size=3))),
                sp=draw(setpoint), v0=draw(vec), alpha=draw(st.one_of(st.none(), vec)),
                ehat=draw(st.one_of(st.none(), vec)))


@settings(max_examples=60, deadline=None)
@given(data=st.data(), rate=st.sampled_from([None, 20.0]))
def test_rows_are_the_bytes_flightlog_row_writes(tmp_path_factory, data, rate):
    d = tmp_path_factory.mktemp("rec")
    head = {"vehicle": 3}
    new = FlightRecord(d / "new.csv", head, EDGE_IDS, LOG_IDS, G_STAR, rate)
    ref = ReferenceRecord(d / "ref.csv", head, EDGE_IDS, LOG_IDS, G_STAR, rate)
    h_new, h_ref = [], []
    t = 1797312951.4733112
    for k in range(data.draw(st.integers(1, 6))):
        args = row_args(data.draw)
        event = data.draw(st.one_of(st.just(""), text, st.just('a, "quoted"\nline')))
        tm = data.draw(st.one_of(st.none(), st.floats(-5, 100)))
        t += data.draw(st.sampled_from([0.02, 0.001, 0.07]))
        force = data.draw(st.booleans())
        for rec, h in ((new, h_new), (ref, h_ref)):
            if event:
                rec.note(event)
            with np.errstate(all="ignore"):
                rec.row(t, tm, history=h, force=force, **args)
    new.close()
    ref.close()
    assert (d / "new.csv").read_bytes() == (d / "ref.csv").read_bytes()
    assert len(h_new) == len(h_ref)
    for a, b in zip(h_new, h_ref):
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:]):
            assert (math.isnan(x) and math.isnan(y)) or math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-12)
    if b"\r" not in (d / "new.csv").read_bytes():  # (the reader's csv splits a quoted CR: not ours to test)
        assert len(read_log(d / "new.csv")) == new.flog.rows
