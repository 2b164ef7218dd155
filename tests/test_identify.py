"""``ghcli identify``: recovery of a known plant's parameters, a parameter the data cannot see, bad input, the
written TOML, and repeated --config.  Real CVODES plant, real IPOPT, the real command line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ghcli.config import Config, load_config
from ghcli.control.rules import RuleSettings, rules
from ghcli.model.signals import INPUT_NAMES
from ghcli.plants.cvodes import CvodesPlant
from ghcli.weather.records import day_weather, load_weather, rh_from_h
from stages.cli import app

TRUE = {"k_U": 7.3, "k_C_gh": 8.6e4, "k_u_vent": 0.024, "P_h_max": 215.0}
HOURS = 6


def _log(params: dict[str, float], start: str = "2001-04-10", hours: int = HOURS, seed: int = 0,
         cooling: bool = True) -> pd.DataFrame:
    """``hours`` of a compartment with ``params`` under the grower's rules with random steps in the set-points (so
    that every actuator moves), at 60 s, as a climate computer's export."""
    cfg = Config()
    model = dataclasses.replace(cfg.model, **params)
    plant = CvodesPlant(model, 60.0)
    n = hours * 60
    times, d = day_weather(load_weather("greensboro"), pd.Timestamp(start).date(), 60.0, n)
    rng = np.random.default_rng(seed)
    x = np.array([19.0, 650.0, 72.0, 1.0])
    rows = []
    settings = RuleSettings.inside_band(cfg, cooling=cooling)
    for k in range(n):
        if k % 30 == 0:  # a new set-point every half hour
            settings = dataclasses.replace(settings, T_heat=float(rng.uniform(16, 22)),
                                           T_vent=float(rng.uniform(18, 24)), CO2_day=float(rng.uniform(500, 1000)))
        u = rules(x, d[k, 3] + 1.0, settings)  # CO2 dosed at night too: it excites the CO2 balance
        rows.append({"time": str(times[k]), "T": x[0], "C": x[1], "RH": x[2],
                     **{n_: float(u[j]) for j, n_ in enumerate(INPUT_NAMES)},
                     "T_out": d[k, 0], "RH_out": float(rh_from_h(d[k, 2], d[k, 0])), "Q_rad": d[k, 3],
                     "C_out": d[k, 1]})
        x = plant.step(x, u, d[k])
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    p = tmp_path_factory.mktemp("identify") / "climate.csv"
    _log(TRUE).to_csv(p, index=False)
    return p


def _run(args: list[str]) -> dict:
    res = CliRunner().invoke(app, ["identify", *args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.mark.slow
def test_a_known_plants_parameters_are_recovered_and_written(export, tmp_path):
    out = tmp_path / "identified.toml"
    m = _run(["--data", str(export), "--params", ",".join(TRUE), "--cache-dir", str(tmp_path / "c"),
              "--write", str(out)])["metrics"]
    for name, want in TRUE.items():
        got = m["params"][name]
        assert got["identified"], name
        assert abs(got["value"] - want) <= max(2 * got["std"], 0.01 * want), (name, got, want)
    assert m["fit_rmse"]["after"]["T"] < 0.1 * m["fit_rmse"]["before"]["T"]
    cfg = load_config([out])  # the written [model] table is a configuration
    for name, want in TRUE.items():
        assert getattr(cfg.model, name) == pytest.approx(want, rel=0.01)
        assert getattr(cfg.model, name) == m["params"][name]["value"]


@pytest.mark.slow
def test_a_parameter_the_data_cannot_see_stays_at_its_prior(tmp_path):
    p = tmp_path / "no_cooling.csv"
    _log({"k_U": 7.3}, hours=3, cooling=False).to_csv(p, index=False)  # the cooler never runs
    m = _run(["--data", str(p), "--params", "k_U,P_c_max", "--cache-dir", str(tmp_path / "c")])["metrics"]
    cooler = m["params"]["P_c_max"]
    assert not cooler["identified"] and cooler["value"] == cooler["prior"] == Config().model.P_c_max
    assert m["not_identified"] == ["P_c_max"] and m["params"]["k_U"]["identified"]


@pytest.mark.slow
def test_validation_reports_the_open_loop_rmse_before_and_after(export, tmp_path):
    other = tmp_path / "other.csv"
    _log(TRUE, start="2001-04-12", hours=3, seed=1).to_csv(other, index=False)
    m = _run(["--data", str(export), "--params", ",".join(TRUE), "--validate", str(other), "--cache-dir",
              str(tmp_path / "c")])["metrics"]
    v = m["validation"]
    assert set(v["before"]) == set(v["after"]) == {"T", "C", "RH"}
    assert v["after"]["T"] < 0.2 * v["before"]["T"] and v["hourly"]["after"]["T"] <= v["after"]["T"] + 1e-9


def _bad(df: pd.DataFrame, tmp_path, words: str, name: str = "bad.csv") -> None:
    p = tmp_path / name
    df.to_csv(p, index=False)
    cache = tmp_path / "c"
    res = CliRunner().invoke(app, ["identify", "--data", str(p), "--cache-dir", str(cache)])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("ghcli: error:"), res.output
    assert words in lines[0] and str(p) in lines[0], lines[0]
    assert not (cache / "identify").exists()  # nothing half-written


@pytest.fixture(scope="module")
def short():
    return _log({}, hours=2)


@pytest.mark.parametrize("change,words", [
    (lambda df: df.drop(columns=["u_Qh"]), "missing column(s) u_Qh"),
    (lambda df: df.drop(columns=["RH_out"]), "no outdoor columns"),
    (lambda df: df.assign(time=df["time"].iloc[::-1].to_numpy()), "column time is not increasing"),
    (lambda df: pd.concat([df.iloc[:10], df.iloc[9:]]), "column time is not increasing"),
    (lambda df: df.assign(T=df["T"].where(df.index != 5)), "column T has a missing or non-numeric value in row 6"),
    (lambda df: df.assign(RH=df["RH"].where(df.index != 7, 180.0)), "column RH = 180"),
    (lambda df: df.assign(C=df["C"].where(df.index != 3, -5.0)), "column C = -5"),
    (lambda df: df.assign(u_V=df["u_V"].where(df.index != 9, 1.5)), "column u_V = 1.5"),
    (lambda df: df.iloc[:50], "minutes of contiguous measurements"),
])
def test_bad_measurements_are_refused_in_one_line(short, tmp_path, change, words):
    _bad(change(short.copy()), tmp_path, words)


def test_repeated_config_files_apply_in_order_and_name_the_bad_one(tmp_path):
    a, b, bad = tmp_path / "a.toml", tmp_path / "b.toml", tmp_path / "bad.toml"
    a.write_text("[model]\nk_U = 7.0\nk_LAI = 2.5\n[plant]\nmodel = \"ghcli\"\n")
    b.write_text("[model]\nk_U = 8.0\n")
    bad.write_text("[model]\nk_U = -1\n")
    cfg = load_config([a, b])
    assert cfg.model.k_U == 8.0 and cfg.model.k_LAI == 2.5  # the later file wins; the earlier one's others stay
    assert load_config([b, a]).model.k_U == 7.0
    res = CliRunner().invoke(app, ["plan", "--date", "2001-06-15", "--config", str(a), "--config", str(bad),
                                   "--cache-dir", str(tmp_path / "c")])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "model.k_U" in lines[0] and str(bad) in lines[0], res.output


@pytest.mark.slow
def test_plant_sim_logs_what_its_noisy_sensors_sent_and_identify_reads_that(small_toml, shared_store, tmp_path):
    import subprocess
    import sys

    from ghcli.control.measurements import read

    out = tmp_path / "rules.parquet"
    res = subprocess.run([sys.executable, "-m", "stages.cli", "plant-sim", "--date", "2001-07-11", "--controller",
                          "rules", "--sensor-noise", "0.2,15,1.5", "--config", str(small_toml), "--cache-dir",
                          str(shared_store.root), "--out", str(out), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    df = pd.read_parquet(out)
    noise = {"T": 0.2, "C": 15.0, "RH": 1.5}
    for ch, sd in noise.items():
        e = df[f"{ch}_measured"] - df[ch]
        assert 0.5 * sd < e.std() < 1.5 * sd and abs(e.mean()) < sd, (ch, e.std())
    seg = read(out)[0]
    assert np.array_equal(seg.x, df[["T_measured", "C_measured", "RH_measured"]].to_numpy())
    bad = subprocess.run([sys.executable, "-m", "stages.cli", "plant-sim", "--date", "2001-07-11", "--sensor-noise",
                          "0.2,15", "--config", str(small_toml), "--cache-dir", str(shared_store.root)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--sensor-noise" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("params,words", [("k_floor", "is 0 in the configuration"), ("k_U,k_U", "distinct"),
                                           ("heater", "not a numeric"), ("k_nope", "not a numeric")])
def test_bad_parameter_lists_are_refused_in_one_line(short, tmp_path, params, words):
    p = tmp_path / "ok.csv"
    short.to_csv(p, index=False)
    res = CliRunner().invoke(app, ["identify", "--data", str(p), "--params", params, "--cache-dir",
                                   str(tmp_path / "c")])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and words in lines[0], res.output
