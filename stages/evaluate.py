"""Stage ``evaluate``: NMPC against the network in closed loop (paper Sec. V, Tables I-II, Figs. 1-2).

For every uncertainty level, day and noise draw, both controllers run from the same initial
state on the same plant under the same actual weather.  Days default to the trained
network's held-out test days.  Results: per-run rows, per (level, controller) means with
95 % confidence intervals, and the paired difference network - NMPC.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli import greenlight
from ghcli.closed_loop import MinimumInput, timing_stats, tracking_rmse
from ghcli.config import Config
from ghcli.context import RunContext, StageResult
from ghcli.economics import PART_NAMES, score
from ghcli.errors import GhcliError
from ghcli.export import ExtensionPolicy, compile_extension, compiler
from ghcli.interrupt import interruptible
from ghcli.keys import stage_key
from ghcli.model import INPUT_NAMES, STATE_NAMES
from ghcli.network_controller import NetworkController
from ghcli.nmpc import TrackingNmpc
from ghcli.plant import plant_factors
from ghcli.policy import NumpyPolicy, PolicyWeights
from ghcli.rules import RulesController
from ghcli.simulate import (
    compile_solvers,
    controller,
    controller_library,
    evaluation_plant,
    greenlight_export,
    replanner,
    simulate_day,
)
from ghcli.simulate import record as sim_record
from ghcli.store import Store
from ghcli.weather import parse_date, resolve_day
from stages import STAGE_VERSIONS
from stages import generate as generate_stage
from stages import plan as plan_stage
from stages import train as train_stage
from stages import weather as weather_stage

STAGE = "evaluate"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "economics", "bounds", "plan", "nmpc", "weather.error_model", "weather.error_tau_s", "weather.error_T_floor", "seed",
         "dataset.steps_per_day", "evaluate", "replan", "plant.model", "plant.error", "plant.overrides")
UPSTREAM = ("train", "weather")
# nmpc_of: the offset-free NMPC (evaluate.offset_free); *_replan with replan.every_s > 0
CONTROLLERS = ("rules", "nmpc", "nmpc_of", "network", "nmpc_replan", "nmpc_of_replan", "network_replan")
PAIRED_VS_NMPC = ("S_eur", "rmse_T", "rmse_C", "rmse_RH", "hard_violation_min")
REPLAN_REPORT = ("replans", "replans_skipped", "replan_failures", "replan_iterations", "replan_s", "replan_s_max")
GREENLIGHT_REPORT = ("gl_heat_kWh", "gl_co2_kg", "gl_cool_el_kWh", "gl_ch2o_g_m2", "gl_transpiration_kg_m2")
REPORT = ("S_eur", "L_eur", "V_eur", *PART_NAMES, "biomass_kg_m2", "heat_kWh", "cool_kWh", "co2_kg", "soft_violation_min",
          "hard_violation_min", "rmse_T", "rmse_C", "rmse_RH", "step_ms_mean", "step_ms_sd", "step_ms_median",
          "step_ms_p95", "step_ms_max", "fallbacks", "guard_fallbacks", "band_fallbacks", "clipped_steps", "failures", "wall_s",
          *REPLAN_REPORT, *GREENLIGHT_REPORT)
T975 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23, 15: 2.13,
        20: 2.09, 30: 2.04}


def t975(df: int) -> float:
    """Two-sided 95 % Student t quantile (table; 1.96 beyond 30 degrees of freedom)."""
    if df <= 0:
        return float("nan")
    keys = [k for k in sorted(T975) if k >= df]
    return T975[keys[0]] if keys else 1.96


def mean_ci(v: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (nan for one value)."""
    v = np.asarray(v, float)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(t975(len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))


def key(ctx: RunContext, train_key: str, weather_key: str, levels: list[float], dates: list[dt.date],
        policy_override: Any = None) -> str:
    extra = {"levels": levels, "dates": [d.isoformat() for d in dates], "override": repr(policy_override)}
    if ctx.config.evaluate.offset_free:  # the offset-free NMPC beside the plain one: its estimator's settings
        extra["offset_free"] = offset_free_config(ctx.config).key_dict()["nmpc"]
    if ctx.config.plant.model == "greenlight":  # GreenLight's version, ghcli's actuators on it, the exporter
        extra["greenlight"] = greenlight.model_key(greenlight.plant_mods(ctx.config.model, ctx.config.economics))
    return stage_key(STAGE, VERSION, ctx.config, READS, extra, {"train": train_key, "weather": weather_key})


def spread(days: list[dt.date], n: int) -> list[dt.date]:
    """``n`` days spread evenly over ``days`` (all of them if fewer)."""
    pick = np.unique(np.linspace(0, len(days) - 1, min(n, len(days))).round().astype(int))
    return [days[i] for i in pick]


def record_days(rec: Any) -> list[dt.date]:
    """Every day of a record (a typical year: its 365 days)."""
    return [rec.first_day + dt.timedelta(days=i) for i in range((rec.last_day - rec.first_day).days + 1)]


def run(ctx: RunContext, levels: list[float], date: str | None = None, plot: Path | None = None,
        jobs: int | None = None, policy_override: Any = None, model: str | None = None,
        window: bool = False) -> StageResult:
    """Evaluate both controllers on ``evaluate.days`` days (or ``date``) x ``evaluate.seeds`` noise draws.

    Without ``model``: the configured pipeline (dataset and network on ``weather.source``, generated
    and trained if missing), on the network's held-out test days.  With ``model`` (a train key):
    that network, not retrained, on days of the configured weather, which may be another climate:
    spread over the ``dataset.start``/``dataset.months`` window if ``window`` (the user gave one),
    else over the network's held-out test days if this is the record it was trained on, else over
    the whole record.  Every input is checked before any work.
    """
    cfg = ctx.config
    ev = cfg.evaluate
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    generate_stage.check_args(jobs)
    if cfg.plant.model == "greenlight":  # GreenLight's interpreter and its export, before any work
        greenlight_export(cfg, ctx.store)
    if model is not None:
        rec = weather_stage.record(ctx)
        train_art = ctx.store.get(train_stage.STAGE, ctx.store.resolve(train_stage.STAGE, model, "--model"))
        if train_art is None:
            raise GhcliError(f"--model {model}: the train artifact was damaged and is quarantined; retrain it")
        season = generate_stage.plan_days(ctx)[1] if window else record_days(rec)
        home = train_art.meta["payload"].get("weather_key") == weather_stage.key(ctx, rec, 300)
        if home and not window and date is None:  # its own climate: the network's held-out test days
            season = [dt.date.fromisoformat(d) for d in train_art.meta["metrics"]["test_days"]]
    else:
        rec, season = generate_stage.plan_days(ctx)
        train_art = None
    dates = None
    if date is not None:
        dates = [parse_date(date)]
        resolve_day(rec, dates[0])
    if train_art is None:
        nominal = ctx  # random plants are an evaluation's: the network is trained on the configured plant without them
        if cfg.plant.error > 0:
            nominal = dataclasses.replace(ctx, config=dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, error=0.0)))
        train_art, _ = train_stage.get(nominal, train_stage.default_dataset(nominal, jobs))
        if dates is None:
            dates = spread([dt.date.fromisoformat(d) for d in train_art.meta["metrics"]["test_days"]], ev.days)
    weights = train_stage.load_weights(train_art)
    if dates is None:
        dates = spread(season, ev.days)
    seeds, safety = ev.seeds, ev.safety
    k = key(ctx, train_art.key, weather_stage.key(ctx, rec, cfg.plan.dt), levels, dates, policy_override)
    art = ctx.store.get(STAGE, k) if policy_override is None else None
    cached = art is not None
    if art is None:
        art = _compute(ctx, rec, dates, levels, seeds, safety, weights, train_art, k, policy_override, jobs)
    artifacts = [str(art.file(n)) for n in ("runs.parquet", "trajectories.parquet", "results.md", "results.json")]
    if plot is not None:
        artifacts += _plots(ctx, art, plot)
    p = art.meta["payload"]
    about = {"weather": p.get("weather"), "trained_on": p.get("trained_on"), "dates": p.get("dates"),
             "seeds": p.get("seeds")}
    metrics = {**art.meta["metrics"], "weather": about["weather"], "trained_on": about["trained_on"],
               "dates": about["dates"]}
    return StageResult(STAGE, k, cached, artifacts, metrics, {"about": about})


def _compute(ctx: RunContext, rec: Any, dates: list[dt.date], levels: list[float], seeds: int, safety: bool,
             weights: PolicyWeights, train_art: Any, key: str, policy_override: Any, jobs: int = 1) -> Any:
    from joblib import Parallel, delayed, parallel_config

    from ghcli.progress import stage_progress

    cfg = generate_stage.worker_config(ctx.config)
    compile_solvers(cfg, ctx.store, ("nmpc", "replan") if cfg.replan.every_s > 0 else ("nmpc",),
                    ctx.store.notice)  # once here, side by side, not in every worker
    if cfg.evaluate.offset_free:
        compile_solvers(offset_free_config(cfg), ctx.store, ("nmpc",), ctx.store.notice)
    if policy_override is not None:
        ext, path = None, "override"
    else:
        ext, path = policy_extension(ctx, weights, train_art.key)
    plans = {d: plan_stage.get(ctx, rec, d)[0] for d in dates}
    root = str(ctx.store.root.resolve())
    tasks = [(d, plans[d].x, plans[d].u) for d in dates]
    out: dict[dt.date, tuple[list[dict], list[pd.DataFrame]]] = {}
    with stage_progress(ctx.console, "evaluate", disable=ctx.quiet) as prog, interruptible() as guard:
        task = prog.add_task(f"closed loops ({len(dates)} days x {len(levels)} levels x {seeds} draws)",
                             total=len(dates), unit="days")
        if jobs <= 1 or len(dates) == 1 or policy_override is not None:
            for d, px, pu in tasks:
                out[d] = eval_date(cfg, root, d, px, pu, levels, seeds, safety, weights, ext, policy_override,
                                   on_step=lambda _k: guard.check())
                prog.advance(task)
        else:
            with parallel_config(backend="loky", n_jobs=min(jobs, len(dates))):
                par = Parallel(return_as="generator_unordered")
                for d, res in par(delayed(_eval_date_job)(cfg, root, d, px, pu, levels, seeds, safety, weights, ext)
                                  for d, px, pu in tasks):
                    out[d] = res
                    prog.advance(task)
    order = {d: i for i, d in enumerate(dates)}
    runs = [r for d in dates for r in out[d][0]]
    runs.sort(key=lambda r: (r["uncertainty"], order[dt.date.fromisoformat(r["date"])]))  # stable: draw, controller
    trajs = [t for d in dates for t in out[d][1]]
    trajs.sort(key=lambda t: (float(t["uncertainty"].iloc[0]), order[dt.date.fromisoformat(t["date"].iloc[0])]))
    runs_df = pd.DataFrame(runs)
    summary = summarise(runs_df, cfg.model.k_A_gh)
    summary["policy_path"] = path
    summary["min_input"] = cfg.evaluate.min_input
    md = markdown(summary, runs_df)
    payload = {"version": VERSION, "levels": levels, "dates": [d.isoformat() for d in dates], "seeds": seeds,
               "weather": rec.name, "weather_key": weather_stage.key(ctx, rec, 300),
               "trained_on": train_art.meta["payload"].get("weather"),
               "trained_on_key": train_art.meta["payload"].get("weather_key"),
               "replan_every_s": cfg.replan.every_s}
    tables = {"runs.parquet": pa.Table.from_pandas(runs_df, preserve_index=False),
              "trajectories.parquet": pa.Table.from_pandas(pd.concat(trajs, ignore_index=True), preserve_index=False)}
    files = {"results.md": md.encode(), "results.json": json.dumps(summary, indent=1, default=float).encode()}
    return ctx.store.put(STAGE, key, payload, tables=tables, files=files, metrics=summary)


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
    at most it (its command is limited by the coil, ``ghcli.greenlight``)."""
    e, p = cfg.economics, cfg.model
    heat_price = e.p_gas / p.eta_gas if p.heater == "gas" else e.p_E / e.COP_h  # [EUR per kWh of heat]
    out = {"L_heat": m["gl_heat_kWh"] * heat_price, "L_co2": m["gl_co2_kg"] * e.p_C,
           "L_cool": m["gl_cool_el_kWh"] * e.p_E, "heat_kWh": m["gl_heat_kWh"], "co2_kg": m["gl_co2_kg"],
           "cool_kWh": m["gl_cool_el_kWh"] * e.COP_c}
    out["L_eur"] = m["L_vent"] + out["L_heat"] + out["L_co2"] + out["L_cool"] + m["L_penalty"]
    out["S_eur"] = m["V_eur"] - out["L_eur"]
    return out


def _eval_date_job(cfg: Config, root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray,
                   levels: list[float], seeds: int, safety: bool, weights: PolicyWeights,
                   ext: str | None) -> tuple[dt.date, tuple[list[dict], list[pd.DataFrame]]]:
    return date, eval_date(cfg, root, date, plan_x, plan_u, levels, seeds, safety, weights, ext, None)


def eval_date(cfg: Config, root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, levels: list[float],
              seeds: int, safety: bool, weights: PolicyWeights, ext: str | None, policy_override: Any,
              on_step: Any = None) -> tuple[list[dict], list[pd.DataFrame]]:
    """Every level x draw x controller of one day (in a worker process or in-process): rows and trajectories.

    Controllers: the NMPC and the network on the static plan and, with ``replan.every_s`` > 0, both
    again re-planning (``nmpc_replan``, ``network_replan``), all on the same actual weather.
    """
    store = Store(root)
    n = cfg.dataset.steps_per_day
    rec = sim_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    nmpc, net = controllers(cfg, store, weights, safety, ext, policy_override)
    rules = RulesController(cfg) if cfg.evaluate.min_input <= 0 else MinimumInput(RulesController(cfg), cfg.evaluate.min_input)
    rp = replanner(cfg, store) if cfg.replan.every_s > 0 else None
    tracking = [("nmpc", nmpc), ("network", net)]
    if cfg.evaluate.offset_free:
        of = controller(offset_free_config(cfg), store)
        tracking.insert(1, ("nmpc_of", of if cfg.evaluate.min_input <= 0 else MinimumInput(of, cfg.evaluate.min_input)))
    variants = [("rules", rules, None), *[(name, ctrl, None) for name, ctrl in tracking]]
    if rp is not None:
        variants += [(f"{name}_replan", ctrl, rp) for name, ctrl in tracking]
    runs, trajs = [], []
    for level in levels:
        for draw in range(seeds):
            sim = evaluation_plant(cfg, store, date, draw)  # the same plant for every controller and level
            for name, ctrl, planner_ in variants:
                t_day = time.perf_counter()
                day = simulate_day(cfg, rec, date, plan_x, plan_u, ctrl, level, draw, n, on_step=on_step,
                                   replanner=planner_, plant_=sim)
                res, refs = day.result, day.refs
                m = score(res.x, res.u, cfg.nmpc.dt, cfg)
                m["wall_s"] = time.perf_counter() - t_day  # the simulated day, plant and controller [s]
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
                runs.append({"uncertainty": level, "date": date.isoformat(), "draw": draw, "controller": name, **m})
                tr = pd.DataFrame(res.x[:-1], columns=list(STATE_NAMES))
                tr[list(INPUT_NAMES)] = res.u
                tr[[f"{s}_ref" for s in STATE_NAMES]] = refs.x_ref[:-1]
                tr[[f"{s}_next" for s in STATE_NAMES]] = res.x[1:]
                tr.insert(0, "step", np.arange(n))
                tr.insert(0, "controller", name)
                tr.insert(0, "draw", draw)
                tr.insert(0, "date", date.isoformat())
                tr.insert(0, "uncertainty", level)
                trajs.append(tr)
    return runs, trajs


def offset_free_config(cfg: Config) -> Config:
    """``cfg`` with the offset-free NMPC (``nmpc.disturbance = "estimated"``)."""
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, disturbance="estimated"))


def band_fallback_config(cfg: Config) -> Config:
    """The fallback NMPC's configuration: with the band check on, ``nmpc.c_soft = evaluate.band_c_soft`` (the
    NMPC also weighs leaving the soft band); else ``cfg``."""
    if not cfg.evaluate.band or cfg.evaluate.band_c_soft == cfg.nmpc.c_soft:
        return cfg
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, c_soft=cfg.evaluate.band_c_soft))


def controllers(cfg: Config, store: Store, weights: PolicyWeights | None, safety: bool, ext: str | None,
                policy_override: Any = None) -> tuple[Any, Any]:
    """The evaluated controllers (NMPC, network with its safety layer and NMPC fallback), as ``evaluate``
    and ``ghcli control`` run them; the network is None without ``weights``.  ``ext``: the compiled policy
    extension (numpy without one); ``evaluate.min_input`` wraps both alike."""
    nmpc = controller(cfg, store)
    net = None
    if weights is not None:
        guard = weights.guard if cfg.evaluate.guard else None
        fb_cfg = band_fallback_config(cfg)
        fallback = (TrackingNmpc(fb_cfg, library=controller_library(fb_cfg, store))  # its own warm start
                    if safety or guard is not None or cfg.evaluate.band else None)
        ref = NumpyPolicy(weights)
        if policy_override is not None:
            policy = policy_override
        else:
            policy = ExtensionPolicy(Path(ext)) if ext is not None else NumpyPolicy(weights)
        net = NetworkController(cfg, policy, ref, safety, fallback, guard, cfg.evaluate.band)
    if cfg.evaluate.min_input > 0:  # the actuators' minimum part load, for both controllers alike
        nmpc = MinimumInput(nmpc, cfg.evaluate.min_input)
        net = None if net is None else MinimumInput(net, cfg.evaluate.min_input)
    return nmpc, net


def policy_extension(ctx: RunContext, weights: PolicyWeights, train_key: str) -> tuple[str | None, str]:
    """The compiled policy extension of ``weights`` (built once per store), or None without a compiler;
    and the path's name ("c" or "numpy")."""
    if compiler() is None:
        return None, "numpy"
    ctx.store.ensure_store()
    return str(compile_extension(weights, ctx.store.root / ".build" / train_key[:16])), "c"


def _paired(g: pd.DataFrame, a: str, b: str, col: str) -> tuple[float, float]:
    """Mean and 95 % CI half-width of b - a in ``col``, paired by (date, draw)."""
    va = g[g["controller"] == a].sort_values(["date", "draw"])[col].to_numpy()
    vb = g[g["controller"] == b].sort_values(["date", "draw"])[col].to_numpy()
    return mean_ci(vb - va)


def imitation_gap(g: pd.DataFrame, nmpc: str, network: str, area_m2: float) -> dict[str, float]:
    """The network's shortfall in S against the NMPC, paired by (date, draw): EUR per day with its 95 % CI,
    as a share of the NMPC's mean cost L [%], the worst single run's shortfall as a share of that run's
    L [%], and EUR per m2 of floor and year (365 such days)."""
    a = g[g["controller"] == nmpc].sort_values(["date", "draw"])
    b = g[g["controller"] == network].sort_values(["date", "draw"])
    short = a["S_eur"].to_numpy() - b["S_eur"].to_numpy()
    L = a["L_eur"].to_numpy()
    m, ci = mean_ci(short)
    return {"eur_day": m, "eur_day_ci95": ci, "pct_L": 100 * m / float(np.mean(L)),
            "pct_L_ci95": 100 * ci / float(np.mean(L)), "pct_L_worst_run": float(np.max(100 * short / L)),
            "eur_m2_year": 365 * m / area_m2,
            **{f"{c}_day": float(b[c].mean()) if c in b else 0.0 for c in ("guard_fallbacks", "band_fallbacks")}}


def summarise(runs: pd.DataFrame, area_m2: float = 1000.0) -> dict[str, Any]:
    """Per level and controller: mean and CI95 of the report columns; paired differences.

    ``paired_vs_rules``: each controller's S less the rules' S, paired by (date, draw).

    ``paired_S_diff_eur``: network - NMPC on the static plan; with re-planning also
    ``paired_S_diff_replan_eur`` (network - NMPC, both re-planning) and ``replan_gain``: re-planned
    minus static, per controller, for S and the violation minutes.
    """
    out: dict[str, Any] = {}
    for level, g in runs.groupby("uncertainty"):
        entry: dict[str, Any] = {}
        present = [c for c in CONTROLLERS if (g["controller"] == c).any()]
        for name in present:
            sub = g[g["controller"] == name]
            stats = {}
            for col in REPORT:
                if col in sub:
                    m, ci = mean_ci(sub[col].to_numpy())
                    stats[col] = m
                    stats[f"{col}_ci95"] = ci
            stats["runs"] = len(sub)
            entry[name] = stats
        entry["paired_S_diff_eur"], entry["paired_S_diff_ci95"] = _paired(g, "nmpc", "network", "S_eur")
        entry["paired_vs_nmpc"] = {name: {col: dict(zip(("mean", "ci95"), _paired(g, "nmpc", name, col), strict=True))
                                          for col in PAIRED_VS_NMPC}
                                   for name in present if name not in ("nmpc", "rules")}
        if "rules" in present:  # what optimal control gains over the grower's rules, paired
            entry["paired_vs_rules"] = {name: dict(zip(("mean", "ci95"), _paired(g, "rules", name, "S_eur"), strict=True))
                                        for name in present if name != "rules"}
        entry["gap"] = imitation_gap(g, "nmpc", "network", area_m2)
        if "network_replan" in present:
            entry["gap_replan"] = imitation_gap(g, "nmpc_replan", "network_replan", area_m2)
        a, b = entry["nmpc"]["S_eur"], entry["network"]["S_eur"]
        entry["S_ratio"] = float(b / a) if a != 0 else float("nan")
        entry["speedup"] = entry["nmpc"]["step_ms_mean"] / entry["network"]["step_ms_mean"]
        if "nmpc_replan" in present:
            entry["paired_S_diff_replan_eur"], entry["paired_S_diff_replan_ci95"] = _paired(
                g, "nmpc_replan", "network_replan", "S_eur")
            entry["replan_gain"] = {
                name: {col: dict(zip(("mean", "ci95"), _paired(g, name, f"{name}_replan", col), strict=True))
                       for col in ("S_eur", "soft_violation_min", "hard_violation_min")}
                for name in ("nmpc", "network")}
        out[f"{level:g}"] = entry
    return out


def markdown(summary: dict[str, Any], runs: pd.DataFrame) -> str:
    """Tables I and II of the paper, as measured here (and static against re-planned, if run)."""
    lines = ["| uncertainty | controller | S [EUR] | L [EUR] | V [EUR] | soft viol. [min] | hard viol. [min] | "
             "step mean [ms] | step SD [ms] | fallbacks | runs |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for level, entry in summary.items():
        if not isinstance(entry, dict):
            continue
        for name in CONTROLLERS:
            if name not in entry:
                continue
            s = entry[name]
            ci = s.get("S_eur_ci95", float("nan"))
            lines.append(f"| {float(level) * 100:g} % | {name} | {s['S_eur']:.2f} ± {ci:.2f} | {s['L_eur']:.2f} | "
                         f"{s['V_eur']:.2f} | {s['soft_violation_min']:.1f} | {s['hard_violation_min']:.1f} | "
                         f"{s['step_ms_mean']:.4f} | {s['step_ms_sd']:.4f} | {s['fallbacks']:.1f} | {s['runs']} |")
    lines.append("")
    lines.append("| uncertainty | controller | paired S - rules' S [EUR] |")
    lines.append("|---|---|---|")
    for level, entry in summary.items():
        for name, d in (entry.get("paired_vs_rules", {}) if isinstance(entry, dict) else {}).items():
            lines.append(f"| {float(level) * 100:g} % | {name} | {d['mean']:+.2f} ± {d['ci95']:.2f} |")
    lines.append("")
    lines.append("| uncertainty | paired S diff network - NMPC [EUR] | S ratio network/NMPC | speed-up per step |")
    lines.append("|---|---|---|---|")
    for level, entry in summary.items():
        if isinstance(entry, dict):
            lines.append(f"| {float(level) * 100:g} % | {entry['paired_S_diff_eur']:.2f} ± "
                         f"{entry['paired_S_diff_ci95']:.2f} | {entry['S_ratio']:.4f} | {entry['speedup']:.0f}x |")
    if any(isinstance(e, dict) and "replan_gain" in e for e in summary.values()):
        lines += ["", "| uncertainty | controller | re-planned - static: S [EUR] | soft viol. [min] | hard viol. [min] | "
                  "re-plans/day | re-plan time [s/day] |", "|---|---|---|---|---|---|---|"]
        for level, entry in summary.items():
            if not (isinstance(entry, dict) and "replan_gain" in entry):
                continue
            for name, gain in entry["replan_gain"].items():
                r = entry[f"{name}_replan"]
                cells = [f"{gain[c]['mean']:+.2f} ± {gain[c]['ci95']:.2f}" for c in
                         ("S_eur", "soft_violation_min", "hard_violation_min")]
                lines.append(f"| {float(level) * 100:g} % | {name} | {' | '.join(cells)} | {r['replans']:.0f} | "
                             f"{r['replan_s']:.1f} |")
    u_min = summary.get("min_input", 0.0)
    lines += ["", f"Actuator minimum (both controllers): commands below {u_min:g} of full scale applied as 0."
              if u_min else "Raw commands applied (no actuator minimum)."]
    return "\n".join(lines) + "\n"


def _plots(ctx: RunContext, art: Any, out_dir: Path) -> list[str]:
    from ghcli.plots import plot_day

    cfg = ctx.config
    tr = art.table("trajectories.parquet").to_pandas()
    paths = []
    for (level, date), g in tr[tr["draw"] == 0].groupby(["uncertainty", "date"]):
        runs = {}
        for name, sub in g.groupby("controller"):
            runs[name] = (sub[list(STATE_NAMES)].to_numpy(), sub[list(INPUT_NAMES)].to_numpy())
        xr = g[g["controller"] == "nmpc"][[f"{s}_ref" for s in STATE_NAMES]].to_numpy()
        hours = np.arange(len(xr)) * cfg.nmpc.dt / 3600
        p = Path(out_dir) / f"evaluate_{date}_u{float(level) * 100:g}.png"
        plot_day(p, cfg, hours, runs, xr, hours, f"NMPC vs network, {date}, uncertainty {float(level) * 100:g} %")
        paths.append(str(p))
        if len(paths) >= 8:
            break
    return paths

