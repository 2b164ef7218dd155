"""Stage ``nmpc``: one day of the closed loop, tracking NMPC on the CVODES plant."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.closed_loop import loop_table, timing_stats, tracking_rmse
from ghcli.config import Config
from ghcli.context import RunContext, StageResult
from ghcli.economics import score
from ghcli.errors import GhcliError
from ghcli.interrupt import interruptible
from ghcli.keys import stage_key
from ghcli.simulate import controller, replanner, simulate_day
from ghcli.weather import resolve_day
from stages import STAGE_VERSIONS
from stages import plan as plan_stage
from stages import weather as weather_stage

STAGE = "nmpc"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "bounds", "nmpc", "weather.error_model", "weather.error_tau_s", "weather.error_T_floor", "seed", "dataset.steps_per_day",
         "replan", "plant.error", "plant.overrides")  # the re-planner's NLP reads what the upstream plan's key covers
UPSTREAM = ("plan",)


def parse_levels(text: str) -> list[float]:
    """'0.01,0.1' -> [0.01, 0.1]; each a finite fraction in [0, 1], no empty items, no repeats."""
    items = [v.strip() for v in text.split(",")]
    if any(not v for v in items):
        raise GhcliError(f"--uncertainty {text!r}: an empty item; expected fractions like 0.1 or 0.01,0.1")
    try:
        vals = [float(v) for v in items]
    except ValueError:
        raise GhcliError(f"--uncertainty {text!r}: expected fractions like 0.1 or 0.01,0.1") from None
    if len(set(vals)) != len(vals):
        raise GhcliError(f"--uncertainty {text!r}: a level is repeated")
    if not vals or any(not 0 <= v <= 1 for v in vals):  # also refuses nan
        raise GhcliError(f"--uncertainty {text!r}: each level must be a fraction in [0, 1] (0.1 = 10 %)")
    return vals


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


def run(ctx: RunContext, date: dt.date, level: float, plot: Path | None = None) -> StageResult:
    """Simulate the 1440-step closed loop of ``date`` at forecast-error ``level`` (re-planning every
    ``replan.every_s`` if that is set)."""
    cfg = ctx.config
    rec = weather_stage.record(ctx)
    resolve_day(rec, date)
    n = cfg.dataset.steps_per_day
    plan, _ = plan_stage.get(ctx, rec, date)
    k = key(ctx, plan.key, date, level)
    art = ctx.store.get(STAGE, k)
    cached = art is not None
    if art is None:
        from ghcli.progress import stage_progress

        with stage_progress(ctx.console, "nmpc", disable=ctx.quiet) as prog, interruptible() as guard:
            task = prog.add_task(f"NMPC {date}", total=n, unit="steps")
            ctx.log(f"closed loop of {date}: {n} NMPC steps of {cfg.nmpc.dt:g} s")

            def on_step(_k: int) -> None:
                guard.check()
                prog.advance(task)

            rp = replanner(cfg, ctx.store, ctx.store.notice) if cfg.replan.every_s > 0 else None
            day = simulate_day(cfg, rec, date, plan.x, plan.u, controller(cfg, ctx.store, ctx.store.notice), level, 0, n,
                               on_step=on_step, replanner=rp)
        res, refs = day.result, day.refs
        t0 = resolve_day(rec, date)
        times = t0 + (np.arange(n) * cfg.nmpc.dt).astype("timedelta64[s]")
        df = pd.DataFrame(loop_table(res, refs, times))
        m = summarise(cfg, res.x, res.u, refs.x_ref, res.info, "wall_ms")
        m.update(timing_stats(res.info["solver_ms"], "solver_ms"))
        m.update({"date": date.isoformat(), "uncertainty": level, "fallbacks": int(res.info["fallback"].sum())})
        m.update(day.replan)
        payload = {"version": VERSION, "date": date.isoformat(), "level": level, "seed": cfg.seed,
                   "weather": rec.name, "weather_key": weather_stage.key(ctx, rec, 300)}
        art = ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                            metrics=m)
    artifacts = [str(art.file("data.parquet"))]
    if plot is not None:
        from ghcli.plots import plot_day

        df = art.table().to_pandas()
        x = np.vstack([df[["T", "C", "RH", "B"]].to_numpy(), df[["T_next", "C_next", "RH_next", "B_next"]].to_numpy()[-1:]])
        u = df[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy()
        hours = np.arange(len(x)) * cfg.nmpc.dt / 3600
        hp = np.arange(len(plan.x)) * cfg.plan.dt / 3600
        runs = {"NMPC": (x, u)}
        if cfg.replan.every_s > 0:  # the reference each step tracked: the newest plan's
            runs["re-planned reference"] = (df[["T_ref", "C_ref", "RH_ref", "B_ref"]].to_numpy(), np.full((0, 4), np.nan))
        plot_day(plot, cfg, hours, runs, plan.x, hp, f"NMPC {date}, uncertainty {level:g}"
                 + (f", re-planned every {cfg.replan.every_s / 3600:g} h" if cfg.replan.every_s > 0 else ""))
        artifacts.append(str(plot))
    return StageResult(STAGE, k, cached, artifacts, art.meta["metrics"])
