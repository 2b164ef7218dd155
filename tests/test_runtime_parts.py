"""The runtime's parts without solvers: protocol parsing, the session's horizon, the crash-safe log, and
plain progress lines (fast; the end-to-end runtime is in test_control.py)."""

from __future__ import annotations

import datetime as dt
import io
import json

import numpy as np
import pytest
from rich.console import Console

from ghcli.config import Config
from ghcli.control.protocol import SCHEMA, ProtocolError, answer, parse_request
from ghcli.control.session import ControlSession
from ghcli.errors import GhcliError
from ghcli.model.greenhouse import h_sat_exact
from ghcli.store.progress import PlainProgress

REQ = {"time": "2001-06-15T00:01:00", "x": {"T": 18.2, "C": 610.0, "RH": 71.0, "B": 1.0},
       "d": {"T_out": 12.1, "C_out": 415.0, "RH_out": 80.0, "Q_rad": -3.0}}


def test_request_parses_into_the_model_units():
    m = parse_request(json.dumps(REQ), 415.0)
    assert m.time == dt.datetime(2001, 6, 15, 0, 1)
    assert m.x.tolist() == [18.2, 610.0, 71.0, 1.0] and m.estimated == []
    assert m.d[2] == pytest.approx(0.8 * float(h_sat_exact(12.1)))  # RH_out -> H_out [g m-3]
    assert m.d[3] == 0.0  # small negative night radiation is 0


def test_missing_b_and_c_out_are_marked_estimated():
    req = {**REQ, "x": {k: v for k, v in REQ["x"].items() if k != "B"},
           "d": {k: v for k, v in REQ["d"].items() if k != "C_out"}}
    m = parse_request(req, 420.0)
    assert np.isnan(m.x[3]) and m.d[1] == 420.0 and m.estimated == ["B", "C_out"]


def test_supersaturated_air_is_a_measurement_and_nonsense_is_not():
    """The model has no condensation, so its plants (and a hygrometer near saturation) report RH above 100;
    the controller takes it, and refuses what no air can be."""
    m = parse_request({**REQ, "x": {**REQ["x"], "RH": 100.011}}, 415.0)
    assert m.x[2] == 100.011
    with pytest.raises(ProtocolError, match="x.RH = 180"):
        parse_request({**REQ, "x": {**REQ["x"], "RH": 180.0}}, 415.0)


def test_a_time_with_an_offset_is_refused():
    with pytest.raises(ProtocolError, match="UTC offset"):
        parse_request({**REQ, "time": "2001-06-15T00:01:00+02:00"}, 415.0)


def test_times_must_increase():
    m = parse_request(REQ, 415.0)
    with pytest.raises(ProtocolError, match="not after the previous"):
        parse_request(REQ, 415.0, previous=m.time)


def test_answer_is_always_inside_the_unit_box():
    out = answer(None, 3, np.array([1.5, -0.2, np.nan, 0.3]), "hold", None, error="bad\nthing")
    assert list(out["u"].values()) == [1.0, 0.0, 0.0, 0.3] and out["error"] == "bad thing"


def test_schema_names_the_fields_the_parser_requires():
    schema = json.loads(SCHEMA.read_text())
    req = schema["$defs"]["request"]
    assert req["required"] == ["time", "x", "d"]
    assert set(req["properties"]["x"]["properties"]) == {"T", "C", "RH", "B"}
    from ghcli.control.protocol import SOURCES

    assert schema["$defs"]["answer"]["properties"]["source"]["enum"] == list(SOURCES)  # answer() refuses others


class _Echo:
    """A controller that returns what it was given (its horizon), to see the session's bookkeeping."""

    def reset(self) -> None:
        self.resets = getattr(self, "resets", 0) + 1

    def step(self, x, xref, uref, d):
        class R:
            pass

        r = R()
        r.u, r.xref, r.uref, r.d = uref[0], xref, uref, d
        return r


def test_session_horizon_and_adoption():
    cfg = Config()
    N, n = cfg.nmpc.n_horizon, 10
    x_ref = np.arange((n + 1) * 4, dtype=float).reshape(n + 1, 4)
    u_ref = np.full((n, 4), 0.1)
    d = np.arange((n + N) * 4, dtype=float).reshape(n + N, 4)
    ctrl = _Echo()
    s = ControlSession(cfg, ctrl, x_ref, u_ref, d, n)
    assert ctrl.resets == 1
    w, r = s.step(n - 1, np.zeros(4), np.full(4, -1.0))
    assert r.xref.shape == (N + 1, 4) and np.all(r.xref[1:] == x_ref[-1])  # held past the end of the day
    assert np.all(r.d[0] == -1.0) and np.all(r.d[1:] == d[n:n + N - 1])  # the measured weather first
    assert w.shape == (16,) and np.all(w[4:8] == x_ref[n - 1])
    s.adopt(5, x_ref[5:] + 100, np.full((n - 5, 4), 0.7))
    _, r = s.step(6, np.zeros(4), np.zeros(4))
    assert np.all(r.uref[0] == 0.7) and np.all(r.xref[0] == x_ref[6] + 100)
    xs, us = s.references()
    assert np.all(us[:5] == 0.1) and np.all(us[5:] == 0.7)


def test_log_chunks_survive_and_read_back(tmp_path):
    from ghcli.control.runlog import CHUNK_STEPS, RunLog, read_log
    from ghcli.store.artifacts import Store

    store = Store(tmp_path / "cache")
    log = RunLog.create(store, "r1", {"controller": "nmpc"})
    with pytest.raises(GhcliError, match="exists"):
        RunLog.create(store, "r1", {})
    with pytest.raises(GhcliError, match="run name"):
        RunLog.create(store, "../escape", {})
    for i in range(CHUNK_STEPS + 3):
        log.append(i, {"index": i, "step": i, "time": f"t{i}", "T": float(i)})
    log.close()
    df = read_log(log.path)
    assert df["step"].tolist() == list(range(CHUNK_STEPS + 3))
    assert RunLog.latest(store) == "r1" and RunLog.open(store, "r1").about == {"controller": "nmpc"}
    assert store.entries() == []  # runs are not artifacts: never listed, verified or cleaned


def test_plain_progress_prints_timed_lines():
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=False, width=200)
    with PlainProgress(console, "generate", every_s=0.0) as prog:
        task = prog.add_task("labelling", total=3, unit="days")
        for _ in range(3):
            prog.advance(task)
    lines = buf.getvalue().strip().splitlines()
    assert lines[0].startswith("ghcli: generate: labelling 0/3 days, elapsed 0:00")
    assert "1/3 days" in lines[1] and "ETA" in lines[1]
    assert lines[-1].endswith("3/3 days, elapsed 0:00, done") and len(lines) == 4
