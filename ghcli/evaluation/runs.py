"""Every controller of an evaluation on one day: each level x draw x controller on the same plant and weather."""

from __future__ import annotations

import datetime as dt
import time
from typing import Any

import numpy as np
import pandas as pd

from ghcli.config import Config
from ghcli.control.assembly import evaluated_controllers, offset_free_config, rules_controller, with_minimum
from ghcli.control.day import DayRun, simulate_day
from ghcli.control.loop import timing_stats, tracking_rmse
from ghcli.control.rules import RuleSettings
from ghcli.learning.policy import PolicyWeights
from ghcli.model.economics import score
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.plants.drawn import plant_factors
from ghcli.plants.factory import evaluation_plant
from ghcli.solvers.factories import replanner, tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.weather.records import cached_record

REPLAN_REPORT = ("replans", "replans_skipped", "replans_tracking", "replan_failures", "replan_iterations", "replan_s",
                 "replan_s_max")


def greenlight_figures(totals: dict[str, float], cfg: Config) -> dict[str, float]:
    """GreenLight's own use of the day for the compartment: heat into its pipes, CO2 injected, cooling
    electricity [kWh, kg], its crop's net CH2O gain [g m-2] and transpiration [kg m-2]."""
    A = cfg.model.k_A_gh
    return {"gl_heat_kWh": totals["heat_J"] / 3.6e6 * A, "gl_co2_kg": totals["co2_mg"] / 1e6 * A,
            "gl_cool_el_kWh": totals["cool_el_J"] / 3.6e6 * A, "gl_ch2o_g_m2": totals["ch2o_mg"] / 1e3,
            "gl_transpiration_kg_m2": totals["transpiration_kg"]}


def greenlight_costs(m: dict[str, float], cfg: Config) -> dict[str, float]:
    """L's energy and CO2 parts priced on GreenLight's own use (``greenlight_figures``) instead of the
    commands, and L and S again [EUR].  Heat and CO2 equal the commanded use; the cooler's electricity is
    at most it (its command is limited by the coil, ``ghcli.plants.greenlight``)."""
    e, p = cfg.economics, cfg.model
    heat_price = e.p_gas / p.eta_gas if p.heater == "gas" else e.p_E / e.COP_h  # [EUR per kWh of heat]
    out = {"L_heat": m["gl_heat_kWh"] * heat_price, "L_co2": m["gl_co2_kg"] * e.p_C,
           "L_cool": m["gl_cool_el_kWh"] * e.p_E, "heat_kWh": m["gl_heat_kWh"], "co2_kg": m["gl_co2_kg"],
           "cool_kWh": m["gl_cool_el_kWh"] * e.COP_c}
    out["L_eur"] = m["L_vent"] + out["L_heat"] + out["L_co2"] + out["L_cool"] + m["L_penalty"]
    out["S_eur"] = m["V_eur"] - out["L_eur"]
    return out


def variants(cfg: Config, store: Store, weights: PolicyWeights | None, ext: str | None,
             policy_override: Any = None, tuned_rules: RuleSettings | None = None) -> list[tuple[str, Any, Any]]:
    """(name, controller, re-planner or None) of every run of a day: the rules (tuned, with ``tuned_rules``,
    and then the rules as written beside them as ``rules_untuned``), the NMPC, the offset-free NMPC
    (``evaluate.offset_free``) and the network on the static plan and, with ``replan.every_s`` > 0, the
    model-based ones again re-planning (``nmpc_replan``, ``network_replan``, ...); only those of
    ``evaluate.controllers``."""
    chosen = cfg.evaluate.controller_set
    nmpc, net = evaluated_controllers(cfg, store, weights if "network" in chosen else None, ext, policy_override)
    tracking = [(name, ctrl) for name, ctrl in (("nmpc", nmpc), ("network", net)) if name in chosen]
    if cfg.evaluate.offset_free and "nmpc" in chosen:
        tracking.insert(1, ("nmpc_of", with_minimum(cfg, tracking_nmpc(offset_free_config(cfg), store))))
    rules = [("rules", rules_controller(cfg), None)] if "rules" in chosen else []
    if tuned_rules is not None and rules:
        rules = [("rules", rules_controller(cfg, tuned_rules), None), ("rules_untuned", rules_controller(cfg), None)]
    out = [*rules, *[(name, ctrl, None) for name, ctrl in tracking]]
    if cfg.replan.every_s > 0:
        rp = replanner(cfg, store)
        out += [(f"{name}_replan", ctrl, rp) for name, ctrl in tracking]
    return out


def run_metrics(cfg: Config, day: DayRun, sim: Any, wall_s: float) -> dict[str, Any]:
    """S, L, V and their parts, tracking, step times, fallbacks and re-plans of one simulated day."""
    res, refs = day.result, day.refs
    m = score(res.x, res.u, cfg.nmpc.dt, cfg)
    m["wall_s"] = wall_s  # the simulated day, plant and controller [s]
    if hasattr(sim, "params"):  # the drawn plant, relative to the controllers' model
        m.update(plant_factors(cfg, sim.params))
    if hasattr(sim, "totals"):  # GreenLight's own figures of the day price L
        m.update(greenlight_figures(sim.totals, cfg))
        m.update(greenlight_costs(m, cfg))
    m.update(tracking_rmse(res.x, refs.x_ref))
    m.update({k.replace("wall_ms", "step_ms"): v for k, v in timing_stats(res.info["wall_ms"], "wall_ms").items()})
    m["fallbacks"] = int(np.sum(res.info["fallback"]))
    m["guard_fallbacks"] = int(np.sum(res.info.get("guarded", np.zeros(0))))  # network steps outside its region
    m["band_fallbacks"] = int(np.sum(res.info.get("banded", np.zeros(0))))  # predicted to leave the soft band
    m["clipped_steps"] = int(np.sum(res.info.get("clipped", np.zeros(0))))
    m["failures"] = int(np.sum(~res.info["success"].astype(bool)))
    if "safety_ms" in res.info:
        m["safety_ms_mean"] = float(np.mean(res.info["safety_ms"]))
    m.update({k: 0.0 for k in REPLAN_REPORT} | day.replan)
    return m


def trajectory(day: DayRun, level: float, date: dt.date, draw: int, name: str) -> pd.DataFrame:
    """One run's states, commands and references per step."""
    res, refs, n = day.result, day.refs, len(day.result.u)
    tr = pd.DataFrame(res.x[:-1], columns=list(STATE_NAMES))
    tr[list(INPUT_NAMES)] = res.u
    tr[[f"{s}_ref" for s in STATE_NAMES]] = refs.x_ref[:-1]
    tr[[f"{s}_next" for s in STATE_NAMES]] = res.x[1:]
    tr.insert(0, "step", np.arange(n))
    tr.insert(0, "controller", name)
    tr.insert(0, "draw", draw)
    tr.insert(0, "date", date.isoformat())
    tr.insert(0, "uncertainty", level)
    return tr


def eval_date(cfg: Config, root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, levels: list[float],
              seeds: int, weights: PolicyWeights | None, ext: str | None, policy_override: Any = None,
              on_step: Any = None, tuned_rules: RuleSettings | None = None) -> tuple[list[dict], list[pd.DataFrame]]:
    """Every level x draw x controller (``variants``) of one day, in a worker process or in-process: rows and
    trajectories, all on the same plant and actual weather."""
    store = Store(root)
    n = cfg.dataset.steps_per_day
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    runs, trajs = [], []
    todo = variants(cfg, store, weights, ext, policy_override, tuned_rules)
    for level in levels:
        for draw in range(seeds):
            sim = evaluation_plant(cfg, store, date, draw)  # the same plant for every controller and level
            for name, ctrl, planner in todo:
                t_day = time.perf_counter()
                day = simulate_day(cfg, rec, date, plan_x, plan_u, ctrl, level, draw, n, on_step=on_step,
                                   replanner=planner, plant=sim, as_answered=True)
                m = run_metrics(cfg, day, sim, time.perf_counter() - t_day)
                runs.append({"uncertainty": level, "date": date.isoformat(), "draw": draw, "controller": name, **m})
                trajs.append(trajectory(day, level, date, draw, name))
    return runs, trajs
