"""GreenLight's greenhouse as the plant: the rebuild against GreenLight's own solver, the actuator mapping,
and a closed loop on it.  Needs GreenLight 2.0.5 in its own interpreter (GHCLI_GREENLIGHT_PYTHON)."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.plants.factory import greenlight_params
from ghcli.plants.greenlight import GreenLightPlant, export, plant_mods

PYTHON = os.environ.get("GHCLI_GREENLIGHT_PYTHON", "")
pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not (PYTHON and Path(PYTHON).expanduser().exists()),
    reason="GreenLight's interpreter is not configured: set GHCLI_GREENLIGHT_PYTHON to a python with greenlight 2.0.5")]
BENCH = Path(__file__).parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def gl_cfg() -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, model="greenlight",
                                                              greenlight_python=str(Path(PYTHON).expanduser())))


@pytest.fixture(scope="module")
def exported(gl_cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return export(gl_cfg.plant.greenlight_python, plant_mods(greenlight_params(gl_cfg), gl_cfg.economics),
                  tmp_path_factory.mktemp("greenlight"))


def _plant(exported: dict, cfg: Config) -> GreenLightPlant:
    plant = GreenLightPlant(exported, cfg.nmpc.dt, cfg.model)
    plant.set_state(np.array([exported["init"][k] for k in exported["states"]]))
    return plant


def _run(plant: GreenLightPlant, u: list[float], d: list[float], n: int = 10) -> np.ndarray:
    x = plant.measure()
    for _ in range(n):
        x = plant.step(x, np.array(u), np.array(d))
    return x


def test_a_segment_is_finite_and_the_commands_reach_greenlights_actuators(exported, gl_cfg):
    p, e, dt_s = gl_cfg.model, gl_cfg.economics, gl_cfg.nmpc.dt
    plant = _plant(exported, gl_cfg)
    y0 = plant.y.copy()
    x = _run(plant, [0.3, 0.5, 0.4, 0.0], [5.0, 420.0, 5.0, 200.0])
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(plant.y))
    assert 5.0 < x[0] < 40.0 and 100.0 < x[1] < 3000.0 and 0.0 < x[2] <= 105.0
    # GreenLight's own flows: heat into its pipes and CO2 injected, integrated over its solution
    assert plant.totals["heat_J"] == pytest.approx(0.4 * p.P_h_max * 10 * dt_s, rel=1e-6)
    assert plant.totals["co2_mg"] == pytest.approx(0.5 * p.C_max_area * 1e3 * 10 * dt_s, rel=1e-6)
    assert plant.totals["cool_el_J"] == 0.0
    # the vents: open, the air moves towards the cold, CO2-poor outside faster than shut
    shut, open_ = (_plant(exported, gl_cfg) for _ in range(2))
    for plant_ in (shut, open_):
        plant_.set_state(y0)
    xs = _run(shut, [0.0, 0.0, 0.0, 0.0], [0.0, 420.0, 4.0, 0.0])
    xo = _run(open_, [1.0, 0.0, 0.0, 0.0], [0.0, 420.0, 4.0, 0.0])
    assert xo[0] < xs[0] - 0.5 and abs(xo[1] - 420.0) < abs(xs[1] - 420.0)
    # the cooler: GreenLight's mechanical cooling draws COP-rated electricity and cools the air
    warm, cooled = (_plant(exported, gl_cfg) for _ in range(2))
    for plant_ in (warm, cooled):
        plant_.set_state(y0)
    xw = _run(warm, [0.0, 0.0, 0.0, 0.0], [25.0, 420.0, 12.0, 600.0])
    xc = _run(cooled, [0.0, 0.0, 0.0, 1.0], [25.0, 420.0, 12.0, 600.0])
    assert xc[0] < xw[0] - 0.5
    assert 0 < cooled.totals["cool_el_J"] <= p.P_c_max / e.COP_c * 10 * dt_s * (1 + 1e-9)


def test_the_rebuild_reproduces_greenlights_own_solver(tmp_path):
    """GreenLight's controller kept in its equations, the comparison's day on CVODES against GreenLight's own
    run cached by benchmarks/compare_greenlight.py: air temperature, heating and growth."""
    sys.path.insert(0, str(BENCH))
    from greenlight_plant_check import rebuild_day

    ref = {(v["record"], v["day"]): v
           for v in json.loads((BENCH / "results/greenlight_reference.json").read_text()).values()}
    got = rebuild_day(str(Path(PYTHON).expanduser()), "greensboro", dt.date(2001, 6, 15), tmp_path, tmp_path)
    r = ref[("greensboro", "2001-06-15")]
    assert np.max(np.abs(np.asarray(got["tAir"]) - np.asarray(r["series"]["tAir"]))) < 0.05
    assert got["growth_gDM_m2"] == pytest.approx(r["growth_gDM_m2"], rel=0.01)
    assert got["heat_kWh_m2"] == pytest.approx(r["heat_kWh_m2"], abs=0.01)


def test_a_closed_loop_on_greenlight_starts_from_its_spun_up_state(exported, gl_cfg):
    from ghcli.control.day import simulate_day
    from ghcli.control.rules import RulesController
    from ghcli.model.economics import score
    from ghcli.weather.records import load_weather

    rec = load_weather("greensboro")
    date = dt.date(2001, 4, 15)
    plant = GreenLightPlant(exported, gl_cfg.nmpc.dt, gl_cfg.model)
    plan_x = np.tile([20.0, 600.0, 75.0, 1.0], (289, 1))  # references the rules do not read
    plan_u = np.zeros((288, 4))
    day = simulate_day(gl_cfg, rec, date, plan_x, plan_u, RulesController(gl_cfg), 0.01, 0, 240, plant=plant)
    x = day.result.x
    assert np.all(np.isfinite(x)) and x[0, 3] == 1.0
    assert not np.allclose(x[0, :3], plan_x[0, :3])  # GreenLight's own midnight state, not the plan's start
    again = simulate_day(gl_cfg, rec, date, plan_x, plan_u, RulesController(gl_cfg), 0.01, 0, 240, plant=plant)
    assert np.array_equal(again.result.x, x)  # the same spun-up state for every controller and draw
    m = score(x, day.result.u, gl_cfg.nmpc.dt, gl_cfg)
    assert np.isfinite(m["S_eur"]) and m["V_eur"] != 0.0
