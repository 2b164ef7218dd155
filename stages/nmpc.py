"""Stage ``nmpc``: one day of the closed loop, tracking NMPC on the CVODES plant."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.control.loop import loop_table, timing_stats, tracking_rmse
from ghcli.model.economics import score
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.solvers.factories import replanner, tracking_nmpc
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.interrupt import interruptible
from ghcli.store.keys import stage_key
from ghcli.store.progress import stage_progress
from ghcli.weather.records import WeatherRecord, resolve_day
from stages import STAGE_VERSIONS
from stages.plan import Plan

STAGE = "nmpc"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "bounds", "nmpc", "weather.error_model", "weather.error_tau_s", "weather.error_T_floor", "seed",
         "dataset.steps_per_day", "replan", "plant.error",
         "plant.overrides")  # the re-planner reads what the plan's key covers
UPSTREAM = ("plan",)


def summarise(cfg: Config, x: np.ndarray, u: np.ndarray, x_ref: np.ndarray, info: dict, ms_key: str) -> dict:
    """Economics, tracking and timing of a closed loop."""
    m = score(x, u, cfg.nmpc.dt, cfg)
    m.update(tracking_rmse(x, x_ref))
    m["steps"] = len(u)
    if "success" in info:
        m["failures"] = int((~info["success"].astype(bool)).sum())
    if ms_key in info:
        m.update(timing_stats(info[ms_key], "solve_ms"))
    return m


def key(ctx: RunContext, plan_key: str, date: dt.date, level: float) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {"date": date.isoformat(), "level": level}, {"plan": plan_key})


def simulate(ctx: RunContext, rec: WeatherRecord, date: dt.date, level: float, plan: Plan, k: str,
             record_key: str) -> Artifact:
    """The 1440-step closed loop of ``date`` at forecast-error ``level`` tracking ``plan`` (re-planning every
    ``replan.every_s`` if that is set), stored under ``k``."""
    cfg = ctx.config
    n = cfg.dataset.steps_per_day
    with stage_progress(ctx.console, "nmpc", disable=ctx.quiet) as prog, interruptible() as flag:
        task = prog.add_task(f"NMPC {date}", total=n, unit="steps")
        ctx.log(f"closed loop of {date}: {n} NMPC steps of {cfg.nmpc.dt:g} s")

        def on_step(_k: int) -> None:
            flag.check()
            prog.advance(task)

        rp = replanner(cfg, ctx.store, ctx.store.notice) if cfg.replan.every_s > 0 else None
        day = simulate_day(cfg, rec, date, plan.x, plan.u, tracking_nmpc(cfg, ctx.store, ctx.store.notice), level, 0, n,
                           on_step=on_step, replanner=rp)
    res, refs = day.result, day.refs
    times = resolve_day(rec, date) + (np.arange(n) * cfg.nmpc.dt).astype("timedelta64[s]")
    df = pd.DataFrame(loop_table(res, refs, times))
    m = summarise(cfg, res.x, res.u, refs.x_ref, res.info, "wall_ms")
    m.update(timing_stats(res.info["solver_ms"], "solver_ms"))
    m.update({"date": date.isoformat(), "uncertainty": level, "fallbacks": int(res.info["fallback"].sum())})
    m.update(day.replan)
    payload = {"version": VERSION, "date": date.isoformat(), "level": level, "seed": cfg.seed, "weather": rec.name,
               "weather_key": record_key}
    return ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                         metrics=m)


def figure(ctx: RunContext, art: Artifact, plan: Plan, date: dt.date, level: float, path: Path) -> Path:
    """The day's states and inputs against the plan (and the re-planned reference) as a PNG."""
    from ghcli.plots import plot_day

    cfg = ctx.config
    df = art.table().to_pandas()
    x = np.vstack([df[list(STATE_NAMES)].to_numpy(), df[[f"{n}_next" for n in STATE_NAMES]].to_numpy()[-1:]])
    u = df[list(INPUT_NAMES)].to_numpy()
    hours = np.arange(len(x)) * cfg.nmpc.dt / 3600
    hp = np.arange(len(plan.x)) * cfg.plan.dt / 3600
    runs = {"NMPC": (x, u)}
    if cfg.replan.every_s > 0:  # the reference each step tracked: the newest plan's
        runs["re-planned reference"] = (df[[f"{n}_ref" for n in STATE_NAMES]].to_numpy(), np.full((0, 4), np.nan))
    return plot_day(path, cfg, hours, runs, plan.x, hp,
                    f"NMPC {date}, uncertainty {level:g}"
                    + (f", re-planned every {cfg.replan.every_s / 3600:g} h" if cfg.replan.every_s > 0 else ""))
