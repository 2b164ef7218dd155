"""``ghcli control``: the runtime is the evaluated controller, and it survives bad input, failed plans,
replaced forecasts, ``kill -9`` and unauthorised HTTP requests.  Real processes, real pipes, a real HTTP
server on 127.0.0.1 and a real client throughout."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from stages.plant_sim import free_port, wait_for_server

pytestmark = pytest.mark.slow

DATE = "2001-07-11"
REPLAN_TOML = "\n[replan]\nevery_s = 600\nmin_error = 0\n"  # re-plans inside the 60-step test day


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stages.cli", *args], capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def replan_toml(small_toml: Path, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("ctl") / "replan.toml"
    p.write_text(small_toml.read_text() + REPLAN_TOML)
    return p


def _evaluated(cfg_path: Path, store_root: Path, controller: str) -> tuple[pd.DataFrame, str | None]:
    """The trajectory ``evaluate`` gives for ``controller`` on DATE at 10 % (draw 0), and the key of the tuning
    its ``rules`` row ran (``rules_tuned``: that row; ``rules``: the rules as written)."""
    from ghcli.config import load_config
    from ghcli.store.artifacts import Store
    from ghcli.store.context import RunContext
    from stages import pipeline

    ctx = RunContext(config=load_config(cfg_path), store=Store(store_root), quiet=True)
    res = pipeline.evaluation(ctx, [0.1], date=DATE, jobs=1)
    t = pd.read_parquet(res.artifacts[1])
    # control runs the rules as written, and with --tuned KEY the tuned ones
    name = {"rules": "rules_untuned", "rules_tuned": "rules"}.get(controller, controller)
    tuned = [Path(a).parent.name for a in res.artifacts if Path(a).parent.parent.name == "tune"]
    return t[t["controller"] == name].sort_values("step").reset_index(drop=True), (tuned or [None])[0]


@pytest.mark.parametrize("controller,replan,connect", [  # each controller, each protocol, static and re-planning
    ("nmpc", False, "stdio"), ("network", True, "stdio"), ("network", False, "http"), ("nmpc", True, "http"),
    ("rules", False, "stdio"), ("rules_tuned", False, "stdio"),
])
def test_runtime_is_the_evaluated_controller(controller, replan, connect, small_toml, replan_toml, shared_store,
                                             small_policy, tmp_path):
    """plant-sim driving ghcli control reproduces evaluate's closed loop (states and commands)."""
    cfg = replan_toml if replan else small_toml
    root = shared_store.root
    want, tune_key = _evaluated(cfg, root, f"{controller}_replan" if replan else controller)
    who = {"network": ["--model", small_policy.key],
           "rules_tuned": ["--controller", "rules", "--tuned", str(tune_key)]}.get(controller,
                                                                                   ["--controller", controller])
    out = tmp_path / "traj.parquet"
    common = ["--config", str(cfg), "--cache-dir", str(root)]
    if connect == "stdio":
        res = _cli("plant-sim", "--date", DATE, "--uncertainty", "0.1", *who, *common, "--out", str(out), "--json")
        assert res.returncode == 0, res.stderr
    else:
        port = free_port()
        server = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", *who, *common, "--date", DATE,
                                   "--wait-for-plans", "--http", f"127.0.0.1:{port}"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for_server(port, server)
            res = _cli("plant-sim", "--date", DATE, "--uncertainty", "0.1", "--connect", f"http://127.0.0.1:{port}",
                       *common, "--out", str(out), "--json")
            assert res.returncode == 0, res.stderr
        finally:
            server.send_signal(signal.SIGINT)
            server.wait(timeout=60)
    got = pd.read_parquet(out)
    assert len(got) == len(want) == 60
    if controller == "rules_tuned":  # the tuned set-points drive another day than the rules as written
        written, _ = _evaluated(cfg, root, "rules")
        assert not np.allclose(written[list(INPUT_NAMES)].to_numpy(), want[list(INPUT_NAMES)].to_numpy())
    if replan:
        assert got["plan"].str.contains("replan").any()  # the references did change during the day
    for col in (*STATE_NAMES, *INPUT_NAMES):
        a, b = want[col].to_numpy(), got[col].to_numpy()
        assert np.all(np.abs(a - b) <= 1e-6 * np.maximum(1.0, np.abs(a))), (col, np.max(np.abs(a - b)))


# ---------------------------------------------------------------- faults: bad requests over stdio

GOOD = {"x": {"T": 20.0, "C": 600.0, "RH": 75.0, "B": 1.0},
        "d": {"T_out": 20.0, "C_out": 415.0, "RH_out": 80.0, "Q_rad": 0.0}}
BAD = [("not json", "not valid JSON"), ("[1, 2, 3]", "JSON object"),
       (json.dumps({"x": GOOD["x"], "d": GOOD["d"]}), "time is missing"),
       (json.dumps({"time": "{t}", "d": GOOD["d"]}), "x is missing"),
       (json.dumps({"time": "{t}", "x": {"C": 600.0, "RH": 75.0}, "d": GOOD["d"]}), "x.T is missing"),
       (json.dumps({"time": "{t}", "x": GOOD["x"], "d": {"T_out": 5.0, "RH_out": 80.0}}), "d.Q_rad is missing"),
       ('{"time": "{t}", "x": {"T": NaN, "C": 600.0, "RH": 75.0}, "d": ' + json.dumps(GOOD["d"]) + "}", "finite"),
       ('{"time": "{t}", "x": {"T": 1e999, "C": 600.0, "RH": 75.0}, "d": ' + json.dumps(GOOD["d"]) + "}", "finite"),
       (json.dumps({"time": "{t}", "x": {**GOOD["x"], "RH": 180.0}, "d": GOOD["d"]}), "x.RH = 180"),
       (json.dumps({"time": "{t}", "x": {**GOOD["x"], "C": -5.0}, "d": GOOD["d"]}), "x.C = -5"),
       (json.dumps({"time": "{t}", "x": {**GOOD["x"], "T": "warm"}, "d": GOOD["d"]}), "must be a number"),
       (json.dumps({"time": "{t}", "x": GOOD["x"], "d": {**GOOD["d"], "H_out": 8.0}}), "exactly one of RH_out"),
       (json.dumps({"time": "{t}", "x": GOOD["x"], "d": GOOD["d"], "path": "/etc/passwd"}), "unknown field"),
       (json.dumps({"time": "yesterday", **GOOD}), "not an ISO 8601 time"),
       (json.dumps({"time": "{prev}", **GOOD}), "is not after the previous request"),
       ('{"time": "{t}", "pad": "' + "x" * 70000 + '"}', "over the limit")]


@pytest.fixture(scope="module")
def stdio_nmpc(small_toml, shared_store, small_policy):
    """One ghcli control --controller nmpc over stdio for all the fault cases."""
    proc = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--controller", "nmpc", "--date", DATE,
                             "--config", str(small_toml), "--cache-dir", str(shared_store.root), "--wait-for-plans"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    hello = json.loads(proc.stdout.readline())
    assert hello["hello"] == "ghcli control" and hello["protocol"] == 1
    state = {"proc": proc, "minute": 0}

    def send(line: str) -> dict:
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    state["send"] = send
    first = send(json.dumps({"time": f"{DATE}T00:00:00", **GOOD}))
    assert first["source"] == "nmpc" and "error" not in first
    yield state
    proc.stdin.close()
    assert proc.wait(timeout=60) == 0  # end of input ends the run cleanly


@pytest.mark.parametrize("line,words", BAD, ids=[w for _, w in BAD])
def test_bad_request_gets_an_error_and_a_safe_command(stdio_nmpc, line, words):
    send = stdio_nmpc["send"]
    m = stdio_nmpc["minute"]
    t, prev = (dt.datetime.fromisoformat(f"{DATE}T00:00:00") + dt.timedelta(minutes=v) for v in (m + 1, m))
    bad = send(line.replace("{t}", t.isoformat()).replace("{prev}", prev.isoformat()))
    assert words in bad["error"], bad
    assert bad["source"] == "hold" and len(bad["error"].splitlines()) == 1
    assert all(0.0 <= v <= 1.0 and np.isfinite(v) for v in bad["u"].values())
    ok = send(json.dumps({"time": t.isoformat(), **GOOD}))  # alive, and the next good request is answered
    assert "error" not in ok and ok["source"] == "nmpc" and ok["step"] == m + 1
    stdio_nmpc["minute"] = m + 1


def test_missing_crop_weight_and_outdoor_co2_are_estimated(stdio_nmpc):
    send = stdio_nmpc["send"]
    m = stdio_nmpc["minute"] + 1
    t = dt.datetime.fromisoformat(f"{DATE}T00:00:00") + dt.timedelta(minutes=m)
    out = send(json.dumps({"time": t.isoformat(), "x": {"T": 20.0, "C": 600.0, "RH": 75.0},
                           "d": {"T_out": 20.0, "RH_out": 80.0, "Q_rad": 0.0}}))
    assert out["estimated"] == ["B", "C_out"] and "error" not in out
    stdio_nmpc["minute"] = m


# ---------------------------------------------------------------- a failed plan, a replaced forecast


def _forecast_csv(path: Path, days: list[str], dT: float = 0.0) -> None:
    """A dated forecast file in ghcli's CSV schema, from the bundled Greensboro record (+ dT on T_out)."""
    from ghcli.weather.records import load_weather, table

    df = table(load_weather("greensboro", 415.0, 3600.0), 3600)
    df["time"] = pd.to_datetime(df["time"])
    keep = df[df["time"].dt.strftime("%Y-%m-%d").isin(days)].copy()
    keep["T_out"] = keep["T_out"] + dT
    keep["time"] = keep["time"].dt.strftime("%Y-%m-%dT%H:%M:%S")
    keep[["time", "T_out", "RH_out", "Q_rad", "C_out"]].to_csv(path, index=False)


def test_failed_plan_keeps_the_previous_plan_and_a_replaced_forecast_is_used(small_toml, shared_store, tmp_path):
    """Day 2's plan comes from the forecast file as it is at its planning time; day 3 is not in the file, so
    its plan fails, and the controller keeps tracking day 2's plan's end and says so."""
    days = ["2001-07-11", "2001-07-12", "2001-07-13"]
    fc = tmp_path / "forecast.csv"
    _forecast_csv(fc, days)
    cfg = tmp_path / "day.toml"
    cfg.write_text("[dataset]\nsteps_per_day = 1440\n")
    run = f"forecast-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--controller", "nmpc", "--date", days[0],
                             "--forecast", str(fc), "--config", str(cfg), "--cache-dir", str(shared_store.root),
                             "--wait-for-plans", "--run", run],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    try:
        json.loads(proc.stdout.readline())

        def send(t: str) -> dict:
            proc.stdin.write(json.dumps({"time": t, **GOOD}) + "\n")
            proc.stdin.flush()
            return json.loads(proc.stdout.readline())

        a = send(f"{days[0]}T00:00:00")
        _forecast_csv(fc, days[:2], dT=3.0)  # an external job writes the newest forecast (days 1-2 only)
        b = send(f"{days[0]}T23:00:00")  # tomorrow is planned now, from the new file
        c = send(f"{days[1]}T00:00:00")
        assert "error" not in b and c["plan"] != a["plan"] and not c["warnings"]
        d = send(f"{days[2]}T00:00:00")  # no forecast for this day: its plan fails
        assert d["source"] == "nmpc" and any("failed" in w for w in d["warnings"]), d
        assert d["plan"] == c["plan"]  # still the previous plan
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=120) == 0
    from ghcli.store.artifacts import Store
    from ghcli.weather.records import load_weather
    from stages import weather as weather_stage

    about = json.loads((shared_store.root / "runs" / run / "run.json").read_text())
    store = Store(shared_store.root)
    day2 = store.get("plan", about["plans"][days[1]])
    from ghcli.config import load_config
    from ghcli.store.context import RunContext

    ctx = RunContext(config=load_config(cfg), store=store, quiet=True)
    new = weather_stage.key(ctx, load_weather(str(fc), 415.0, 3600.0), 300)
    assert day2.meta["payload"]["weather_key"] == new  # planned from the replaced file


# ---------------------------------------------------------------- kill -9, then --resume


def test_kill_then_resume_loses_at_most_the_open_chunk(small_toml, shared_store, tmp_path):
    env = {**os.environ, "GHCLI_CONTROL_CHUNK_STEPS": "10"}
    args = [sys.executable, "-m", "stages.cli", "control", "--controller", "nmpc", "--date", DATE, "--config",
            str(small_toml), "--cache-dir", str(shared_store.root), "--wait-for-plans", "--run", f"crash-{os.getpid()}"]

    def start(*extra: str) -> subprocess.Popen:
        p = subprocess.Popen([*args, *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, bufsize=1, env=env)
        json.loads(p.stdout.readline())
        return p

    def send(p: subprocess.Popen, k: int) -> dict:
        t = dt.datetime.fromisoformat(f"{DATE}T00:00:00") + dt.timedelta(minutes=k)
        p.stdin.write(json.dumps({"time": t.isoformat(), **GOOD}) + "\n")
        p.stdin.flush()
        return json.loads(p.stdout.readline())

    p = start()
    first = [send(p, k) for k in range(25)]
    time.sleep(1.0)  # the two full chunks reach the disk
    p.send_signal(signal.SIGKILL)
    p.wait()
    q = start("--resume")
    later = [send(q, k) for k in range(25, 41)]
    q.stdin.close()
    assert q.wait(timeout=60) == 0
    assert later[0]["plan"] == first[-1]["plan"]  # the same plan after the crash
    from ghcli.control.runlog import read_log

    log = read_log(shared_store.root / "runs" / f"crash-{os.getpid()}")
    steps = log["step"].tolist()
    assert len(steps) == len(set(steps))  # nothing twice
    assert steps == [*range(20), *range(25, 41)]  # only the open chunk (20-24) is missing
    rep = _cli("control", "--report", f"crash-{os.getpid()}", "--config", str(small_toml), "--cache-dir",
               str(shared_store.root), "--json")
    assert rep.returncode == 0, rep.stderr
    day = json.loads(rep.stdout)["days"][DATE]
    assert day["steps"] == 36 and day["sources"] == {"nmpc": 36} and np.isfinite(day["S_eur"])


# ---------------------------------------------------------------- HTTP: the token and the limits


def test_http_needs_the_token_and_refuses_large_bodies(small_toml, shared_store, tmp_path):
    import http.client

    token = tmp_path / "token"
    token.write_text("s3cret-token-of-some-length\n")
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--controller", "nmpc", "--date", DATE,
                               "--config", str(small_toml), "--cache-dir", str(shared_store.root), "--http",
                               f"127.0.0.1:{port}", "--token-file", str(token)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_server(port, server)
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        c.request("GET", "/v1/health")
        r = c.getresponse()
        r.read()
        assert r.status == 401
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        body = json.dumps({"time": f"{DATE}T00:00:00", **GOOD}).encode()
        c.request("POST", "/v1/step", body=body, headers={"Content-Type": "application/json"})
        r = c.getresponse()
        assert r.status == 401 and "token" in json.loads(r.read())["error"]
        auth = {"Authorization": "Bearer s3cret-token-of-some-length"}
        c.request("GET", "/v1/health", headers=auth)
        r = c.getresponse()
        health = json.loads(r.read())
        assert r.status == 200 and health["steps"] == 0  # the refused POST changed nothing
        c.request("POST", "/v1/step", body=b"{" + b" " * 70000 + b"}", headers=auth)
        r = c.getresponse()
        assert r.status == 413
        r.read()
        c.request("POST", "/v1/step", body=body, headers=auth)
        r = c.getresponse()
        ans = json.loads(r.read())
        assert r.status == 200 and ans["source"] == "nmpc" and ans["step"] == 0
        c.request("GET", "/v1/plan", headers=auth)
        r = c.getresponse()
        plan = json.loads(r.read())
        assert r.status == 200 and len(plan["T_ref"]) == 60 and plan["plan"] == ans["plan"]
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=60)


def test_http_off_loopback_needs_a_token(small_toml, tmp_path):
    res = _cli("control", "--controller", "nmpc", "--date", DATE, "--http", "0.0.0.0:8080",
               "--cache-dir", str(tmp_path / "c"))
    assert res.returncode == 2 and "needs --token-file" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "c").exists()


def test_background_replans_never_block_and_are_adopted(replan_toml, shared_store, small_policy):
    """Without --wait-for-plans a due re-plan is solved by the worker while answers go on from the current
    plan (and say so); the first answer after it is done tracks the new plan."""
    proc = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--controller", "nmpc", "--date", DATE,
                             "--config", str(replan_toml), "--cache-dir", str(shared_store.root)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    try:
        json.loads(proc.stdout.readline())

        def send(k: int) -> dict:
            t = dt.datetime.fromisoformat(f"{DATE}T00:00:00") + dt.timedelta(minutes=k)
            proc.stdin.write(json.dumps({"time": t.isoformat(), **GOOD}) + "\n")
            proc.stdin.flush()
            return json.loads(proc.stdout.readline())

        answers = [send(k) for k in range(11)]  # the re-plan due at step 10 goes to the worker
        assert "replan" not in answers[10]["plan"]
        k, deadline = 11, time.monotonic() + 300
        while "replan" not in answers[-1]["plan"]:
            assert time.monotonic() < deadline and k < 60, "the background re-plan was never adopted"
            time.sleep(0.5)
            answers.append(send(k))
            k += 1
        waiting = [a for a in answers[11:-1]]
        assert all("re-plan being solved" in " ".join(a["warnings"]) for a in waiting)
        assert answers[-1]["plan"].endswith("replan@10") and answers[-1]["source"] == "nmpc"
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=120) == 0


def test_band_check_answers_with_its_source(small_toml, shared_store, small_policy):
    """With ``--band`` (guard off, so it cannot take the step first) a measurement 1.5 K below the soft band's
    18 degC, which no 60 s step can bring back, is answered by the NMPC with ``"source": "band"``; an ordinary
    one stays the network's."""
    proc = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--model", small_policy.key, "--band",
                             "--no-guard", "--date", DATE, "--config", str(small_toml), "--cache-dir",
                             str(shared_store.root), "--wait-for-plans"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    assert json.loads(proc.stdout.readline())["controller"] == "network"
    answers = []
    for minute, T in ((0, 20.0), (1, 16.5)):
        m = {"x": {**GOOD["x"], "T": T}, "d": GOOD["d"]}
        proc.stdin.write(json.dumps({"time": f"{DATE}T00:{minute:02d}:00", **m}) + "\n")
        proc.stdin.flush()
        answers.append(json.loads(proc.stdout.readline()))
    proc.stdin.close()
    assert proc.wait(timeout=60) == 0
    assert all("error" not in a for a in answers), answers
    assert answers[0]["source"] == "network" and answers[1]["source"] == "band"
