"""Stage ``plan``: the day-ahead economic OCP for one date; the references the NMPC tracks."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.context import RunContext, StageResult
from ghcli.economics import score
from ghcli.errors import GhcliError
from ghcli.interrupt import interruptible
from ghcli.keys import stage_key
from ghcli.model import DIST_NAMES, INPUT_NAMES, STATE_NAMES
from ghcli.simulate import planner
from ghcli.store import Artifact
from ghcli.weather import WeatherRecord, day_weather, resolve_day
from stages import STAGE_VERSIONS
from stages import weather as weather_stage

STAGE = "plan"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "economics", "bounds", "plan")
UPSTREAM = ("weather",)
ABORTED = ("NonIpopt_Exception_Thrown", "User_Requested_Stop", "Internal_Error", "Insufficient_Memory",
           "Unrecoverable_Exception")  # the solve did not finish: such a plan is never stored


@dataclass
class Plan:
    """A stored plan: x (N+1, 4), u (N, 4), forecast d (N, 4), and its metrics."""

    key: str
    x: np.ndarray
    u: np.ndarray
    d: np.ndarray
    metrics: dict


def parse_x0(text: str | None) -> list[float] | None:
    """x0 from 'T,C,RH,B' [degC, ppm, %, kg m-2]; the hard-box check is the configuration's (plan.x0)."""
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise GhcliError(f"--x0 {text!r}: expected four numbers T,C,RH,B") from None
    if len(vals) != 4:
        raise GhcliError(f"--x0 {text!r}: expected four numbers T,C,RH,B")
    return vals


def key(ctx: RunContext, rec: WeatherRecord, date: dt.date, x0: tuple[float, ...]) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {"date": date.isoformat(), "x0": list(x0)},
                     {"weather": weather_stage.key(ctx, rec, ctx.config.plan.dt)})


def from_artifact(art: Artifact) -> Plan:
    df = art.table().to_pandas()
    x = df[[f"{n}_ref" for n in STATE_NAMES]].to_numpy()
    x = np.vstack([x, np.asarray(art.meta["metrics"]["x_end"])])
    return Plan(art.key, x, df[[f"{n}_ref" for n in INPUT_NAMES]].to_numpy(), df[list(DIST_NAMES)].to_numpy(),
                art.meta["metrics"])


def get(ctx: RunContext, rec: WeatherRecord, date: dt.date, x0: tuple[float, ...] | None = None) -> tuple[Plan, bool]:
    """The plan for ``date`` from the store, computed if missing; (plan, cached)."""
    cfg = ctx.config
    x0 = tuple(cfg.plan.x0) if x0 is None else x0
    times, d = day_weather(rec, date, cfg.plan.dt, cfg.plan.n_steps)
    k = key(ctx, rec, date, x0)
    art = ctx.store.get(STAGE, k)
    if art is not None:
        return from_artifact(art), True
    solver = planner(cfg, ctx.store, notice=ctx.store.notice)
    ctx.log(f"solving the plan of {date} ({cfg.plan.n_steps} x {cfg.plan.dt:g} s, IPOPT)")
    with interruptible():
        sol = solver.solve(np.asarray(x0, float), d)
    m = score(sol.x, sol.u, cfg.plan.dt, cfg)
    metrics = {"date": date.isoformat(), "status": sol.status, "success": sol.success, "iterations": sol.iterations,
               "solve_s": sol.solve_s, "start": sol.start, "coarse_iterations": sol.coarse_iterations, "steps": cfg.plan.n_steps, **m, "B_start": float(sol.x[0, 3]),
               "B_end": float(sol.x[-1, 3]), "max_hard_slack": float(sol.slack.max()), "x_end": sol.x[-1].tolist()}
    df = pd.DataFrame({"time": times})
    for j, n in enumerate(STATE_NAMES):
        df[f"{n}_ref"] = sol.x[:-1, j]
    for j, n in enumerate(INPUT_NAMES):
        df[f"{n}_ref"] = sol.u[:, j]
    for j, n in enumerate(DIST_NAMES):
        df[n] = d[:, j]
    if sol.status in ABORTED or not np.all(np.isfinite(sol.x)):
        return Plan(k, sol.x, sol.u, d, metrics), False  # used, but never cached
    payload = {"version": VERSION, "date": date.isoformat(), "x0": list(x0), "weather": rec.name,
               "weather_key": weather_stage.key(ctx, rec, 300)}
    art = ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                        metrics=metrics)
    return from_artifact(art), False


def run(ctx: RunContext, date: dt.date, plot: Path | None = None) -> StageResult:
    """Plan ``date`` from ``plan.x0`` on the configured weather; optionally draw the plan."""
    rec = weather_stage.record(ctx)
    resolve_day(rec, date)
    x0 = tuple(ctx.config.plan.x0)
    with ctx.console.status(f"planning {date} (288 x 300 s, IPOPT)", spinner="dots") if not ctx.quiet else _null():
        plan, cached = get(ctx, rec, date, x0)
    artifacts = [str(ctx.store.path(STAGE, plan.key) / "data.parquet")]
    if plot is not None:
        from ghcli.plots import plot_day

        hours = np.arange(len(plan.x)) * ctx.config.plan.dt / 3600
        plot_day(plot, ctx.config, hours, {"plan": (plan.x, plan.u)}, None, None, f"plan {date} ({rec.name})")
        artifacts.append(str(plot))
    metrics = {k: v for k, v in plan.metrics.items() if k != "x_end"}
    return StageResult(STAGE, plan.key, cached, artifacts, metrics)


class _null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *a: object) -> None:
        return None
