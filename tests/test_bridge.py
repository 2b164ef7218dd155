"""``ghcli bridge opcua``: the bridge is the evaluated controller (plant-sim's OPC UA server, the bridge and the
controller reproduce evaluate's trajectory), and it holds on every fault a climate computer can show: a NaN,
a wrong-typed node, a time that does not advance, a stale measurement, an implausible jump, the server gone
and back.  Real asyncua servers and clients on 127.0.0.1, real processes, real signals."""

from __future__ import annotations

import datetime as dt
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from stages import plant_opcua
from stages.plant_sim import free_port
from tests.climate_computer import ClimateComputer

DATE = "2001-07-11"


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stages.cli", *args], capture_output=True, text=True, **kw)


def _popen(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "stages.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _log(store_root: Path, run: str) -> pd.DataFrame:
    from ghcli.control.runlog import read_log

    return read_log(store_root / "runs" / run)


@pytest.mark.slow
def test_the_bridge_is_the_evaluated_controller(small_toml, shared_store, tmp_path):
    from tests.test_control import _evaluated

    root = shared_store.root
    rounded = tmp_path / "rounded.toml"  # answers to 1e-6, and evaluate applying them so
    rounded.write_text(small_toml.read_text() + "\n[control]\ncommand_decimals = 6\n")
    want, _ = _evaluated(rounded, root, "nmpc")
    assert np.array_equal(want[list(INPUT_NAMES)], np.round(want[list(INPUT_NAMES)], 6))
    port = free_port()
    bmap = tmp_path / "sim.toml"
    bmap.write_text(plant_opcua.map_text(f"opc.tcp://127.0.0.1:{port}/", period_s=0.02, max_age_s=30.0))
    out = tmp_path / "traj.parquet"
    common = ["--config", str(rounded), "--cache-dir", str(root)]
    sim = _popen("plant-sim", "--opcua", f"127.0.0.1:{port}", "--date", DATE, "--uncertainty", "0.1", *common,
                 "--out", str(out), "--json")
    bridge = _popen("bridge", "opcua", "--map", str(bmap), "--controller", "nmpc", "--date", DATE, "--wait-for-plans",
                    "--steps", "60", "--run", "bridge-nmpc", *common, "--json")
    try:
        s_out, s_err = sim.communicate(timeout=600)
        b_out, b_err = bridge.communicate(timeout=120)
    finally:
        for p in (sim, bridge):
            if p.poll() is None:
                p.kill()
    assert sim.returncode == 0, s_err
    assert bridge.returncode == 0, b_err
    summary = json.loads(b_out.strip().splitlines()[-1])
    assert summary["answered"] == summary["written"] == 60 and summary["held"] == 0, summary
    got = pd.read_parquet(out)
    assert len(got) == len(want) == 60 and (got["source"] == "opcua").all()
    for col in (*STATE_NAMES, *INPUT_NAMES):  # to the bit: the same plant, commands and order of arithmetic
        a, b = want[col].to_numpy(), got[col].to_numpy()
        assert np.array_equal(a, b), (col, np.max(np.abs(a - b)))
    log = _log(root, "bridge-nmpc")
    assert log["time"].is_unique and (log["step"] >= 0).all() and log["written"].all()
    u = log[list(INPUT_NAMES)].to_numpy()
    assert np.array_equal(u, np.round(u, 6))  # control.command_decimals = 6: no 9.99e-147 on the wire


def _values(T: float = 20.0, C: float = 600.0, RH: float = 75.0) -> dict[str, float]:
    m = plant_opcua.MEASURE
    return {m["x.T"]: T, m["x.C"]: C, m["x.RH"]: RH, m["d.T_out"]: 18.0, m["d.C_out"]: 415.0, m["d.H_out"]: 10.0,
            m["d.Q_rad"]: 200.0}


@pytest.fixture
def climate_computer():
    cc = ClimateComputer(free_port())
    cc.start()
    yield cc
    cc.close()


def _start_bridge(cc: ClimateComputer, small_toml: Path, root: Path, tmp_path: Path, run: str,
                  command: bool = True) -> subprocess.Popen:
    bmap = tmp_path / f"{run}.toml"
    bmap.write_text(plant_opcua.map_text(f"opc.tcp://127.0.0.1:{cc.port}/", period_s=0.05, max_age_s=5.0,
                                         command=command))
    return _popen("bridge", "opcua", "--map", str(bmap), "--controller", "rules", "--date", DATE, "--run", run,
                  "--config", str(small_toml), "--cache-dir", str(root), "--json")


def _stop(bridge: subprocess.Popen) -> tuple[dict, str]:
    bridge.send_signal(signal.SIGTERM)
    out, err = bridge.communicate(timeout=60)
    assert bridge.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1]), err


@pytest.mark.slow
def test_the_bridge_holds_on_every_fault_and_survives_the_server_going_away(climate_computer, small_toml,
                                                                            shared_store, tmp_path):
    from asyncua import ua

    cc, root = climate_computer, shared_store.root
    t0 = dt.datetime.fromisoformat(f"{DATE}T06:00:00")
    at = [t0 + dt.timedelta(minutes=k) for k in range(12)]
    bridge = _start_bridge(cc, small_toml, root, tmp_path, "faults")
    try:
        warm = t0 - dt.timedelta(hours=2)  # fresh measurements until the controller is up and answers
        while cc.command_after(cc.publish(warm, _values()), 1.0) is None and warm < t0 - dt.timedelta(minutes=1):
            warm += dt.timedelta(minutes=1)
        assert warm < t0 - dt.timedelta(minutes=1), "the bridge never answered"
        assert cc.command_after(cc.publish(at[0], _values()), 20.0) is not None

        def answered(k: int, values: dict, quiet: bool = False, **kw) -> bool:
            since = cc.publish(at[k], values, **kw)
            return cc.command_after(since, 1.0 if quiet else 20.0) is not None

        assert not answered(1, {**_values(), plant_opcua.MEASURE["x.T"]: float("nan")}, quiet=True)  # NaN: held
        assert answered(2, _values(T=20.2))
        wrong = ua.Variant("wet", ua.VariantType.String)
        assert not answered(3, {**_values(), plant_opcua.MEASURE["x.RH"]: wrong}, quiet=True)  # a wrong type
        assert answered(4, _values(T=20.3))
        assert not answered(4, _values(T=20.4), quiet=True)  # the same time again: nothing new
        assert not answered(3, _values(T=20.4), quiet=True)  # an older time: nothing new
        assert answered(5, _values(T=20.4))
        old = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=60)
        assert not answered(6, _values(T=20.4), quiet=True, stamp=old)  # a minute old: stale
        cc.stop()  # the climate computer goes away for a few seconds ...
        time.sleep(3)
        cc.start()  # ... and comes back with its last values: nothing new
        assert answered(7, _values(T=20.5))  # reconnected
        assert not answered(8, _values(T=55.0), quiet=True)  # 34.5 K in a minute: a sensor fault, held
        assert answered(9, _values(T=20.6))
    finally:
        summary, err = _stop(bridge)
    warm_up = int((log["step"] >= 0).sum()) - 7 if len(log := _log(root, "faults")) else 0
    assert summary["connections"] >= 2 and summary["answered"] == 7 + warm_up, summary
    assert summary["written"] == 6 + warm_up, summary
    assert summary["held_by_reason"].get("bad value") == 2 and summary["held_by_reason"].get("stale") == 1, summary
    assert "not a finite number" in err and "str 'wet', not a number" in err and "implausible" in err
    ok = log[log["step"] >= 0]
    assert ok["time"].is_unique  # no step twice
    want = {at[k].isoformat() for k in (0, 2, 4, 5, 7, 8, 9)}
    assert set(ok["time"][ok["time"] >= at[0].isoformat()]) == want  # and none invented
    held = log[log["step"] < 0]["error"]
    assert held.str.contains("not a finite number").sum() == 1 and held.str.contains("not a number").sum() == 1
    assert held.str.contains("old").sum() == 1
    assert ok.set_index("time").loc[at[8].isoformat(), "source"] == "hold"


@pytest.mark.slow
def test_a_dry_run_writes_nothing_and_logs_the_climate_computers_own_control(climate_computer, small_toml,
                                                                             shared_store, tmp_path):
    from ghcli.control.measurements import read

    cc, root = climate_computer, shared_store.root
    t0 = dt.datetime.fromisoformat(f"{DATE}T08:00:00")
    positions = {plant_opcua.ACTUATORS[n]: v for n, v in zip(INPUT_NAMES, (30.0, 50.0, 0.0, 10.0), strict=True)}
    cc.publish(t0, {**_values(), **positions})
    bridge = _start_bridge(cc, small_toml, root, tmp_path, "dry", command=False)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and len(_log(root, "dry")) == 0:
            cc.publish(cc.at + dt.timedelta(minutes=1), {**_values(), **positions})
            time.sleep(0.3)
        for k in range(3):
            cc.publish(cc.at + dt.timedelta(minutes=1), {**_values(T=20.0 + 0.1 * k), **positions})
            time.sleep(0.3)
    finally:
        summary, err = _stop(bridge)
    assert summary["written"] == 0 and summary["answered"] >= 3 and summary["dry_run"], summary
    assert not cc.server.written  # nothing reached a command node
    log = _log(root, "dry")
    assert not log["written"].any() and np.allclose(log["applied_u_V"], 0.3) and np.allclose(log["applied_u_C"], 0.5)
    seg = read(root / "runs" / "dry")[0]
    assert np.allclose(seg.u, [0.3, 0.5, 0.0, 0.1])  # identify fits to what the climate computer applied


_OK = plant_opcua.map_text("opc.tcp://127.0.0.1:4840/", command=False)
BAD_MAPS = [
    ("", "endpoint"),
    ('endpoint = "http://x"\n', "endpoint"),
    ('endpoint = "opc.tcp://127.0.0.1:4840/"\nperiod = 5\n', "period: unknown key"),
    ('endpoint = "opc.tcp://127.0.0.1:4840/"\n[measure]\n"x.C" = "ns=2;s=C"\n', 'measure."x.T": missing'),
    ('endpoint = "opc.tcp://127.0.0.1:4840/"\n[measure]\n"x.Tair" = "ns=2;s=T"\n', "measure.x.Tair: unknown field"),
    ('endpoint = "opc.tcp://127.0.0.1:4840/"\nperiod_s = -1\n', "period_s"),
    (_OK + '[command]\nu_V = {node = "ns=2;s=V", scale = 0}\n', "command.u_V.scale"),
    (_OK + "[command]\nu_V = 5\n", "command.u_V"),
    (_OK + '[command]\nu_Vent = "ns=2;s=V"\n', "command.u_Vent: unknown field"),
    (_OK.replace('"d.H_out"', '"d.RH_out" = "ns=2;s=RH"\n"d.H_out"'), "exactly one of"),
    ("endpoint = [\n", "not valid TOML"),
]


@pytest.mark.parametrize("text,words", BAD_MAPS)
def test_a_bad_map_is_refused_in_one_line(text, words, tmp_path):
    from typer.testing import CliRunner

    from stages.cli import app

    p = tmp_path / "bad.toml"
    p.write_text(text)
    res = CliRunner().invoke(app, ["bridge", "opcua", "--map", str(p), "--controller", "rules",
                                   "--cache-dir", str(tmp_path / "c")])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and words in lines[0] and str(p) in lines[0], res.output
    assert not (tmp_path / "c" / "runs").exists()


def test_a_password_file_others_can_read_is_refused(tmp_path):
    from typer.testing import CliRunner

    from stages.cli import app

    good = plant_opcua.map_text("opc.tcp://127.0.0.1:4840/")
    (tmp_path / "user.txt").write_text("grower:secret\n")
    (tmp_path / "user.txt").chmod(0o644)
    p = tmp_path / "map.toml"
    p.write_text('user_file = "user.txt"\n' + good)
    res = CliRunner().invoke(app, ["bridge", "opcua", "--map", str(p), "--controller", "rules"])
    assert res.exit_code == 2 and "readable by others" in res.stderr, res.output


def test_tuned_set_points_belong_to_the_controller_connect_reaches(tmp_path):
    from typer.testing import CliRunner

    from stages.cli import app

    p = tmp_path / "map.toml"
    p.write_text(plant_opcua.map_text("opc.tcp://127.0.0.1:4840/"))
    res = CliRunner().invoke(app, ["bridge", "opcua", "--map", str(p), "--connect", "http://127.0.0.1:9",
                                   "--tuned", "abcdef12"])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "--connect reaches" in lines[0], res.output
