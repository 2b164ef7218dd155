"""Stage ``plan``: the day-ahead economic OCP for one date; the references the NMPC tracks."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.errors import GhcliError
from ghcli.model.economics import score
from ghcli.model.signals import DIST_NAMES, INPUT_NAMES, STATE_NAMES
from ghcli.solvers.factories import planner
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.interrupt import interruptible
from ghcli.store.keys import stage_key
from ghcli.weather.records import WeatherRecord, day_weather
from stages import STAGE_VERSIONS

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


def key(ctx: RunContext, weather_key: str, date: dt.date, x0: tuple[float, ...]) -> str:
    """``weather_key``: the record's weather artifact at ``plan.dt``."""
    return stage_key(STAGE, VERSION, ctx.config, READS, {"date": date.isoformat(), "x0": list(x0)},
                     {"weather": weather_key})


def from_artifact(art: Artifact) -> Plan:
    df = art.table().to_pandas()
    x = df[[f"{n}_ref" for n in STATE_NAMES]].to_numpy()
    x = np.vstack([x, np.asarray(art.meta["metrics"]["x_end"])])
    return Plan(art.key, x, df[[f"{n}_ref" for n in INPUT_NAMES]].to_numpy(), df[list(DIST_NAMES)].to_numpy(),
                art.meta["metrics"])


def solve(ctx: RunContext, rec: WeatherRecord, date: dt.date, x0: tuple[float, ...], k: str,
          record_key: str) -> tuple[Plan, bool]:
    """Solve the plan of ``date`` from ``x0`` and store it under ``k`` (``record_key``: the record's identity,
    kept in the payload); (plan, stored).  A solve that did not finish is used but never stored."""
    cfg = ctx.config
    times, d = day_weather(rec, date, cfg.plan.dt, cfg.plan.n_steps)
    solver = planner(cfg, ctx.store, notice=ctx.store.notice)
    ctx.log(f"solving the plan of {date} ({cfg.plan.n_steps} x {cfg.plan.dt:g} s, IPOPT)")
    with interruptible():
        sol = solver.solve(np.asarray(x0, float), d)
    m = score(sol.x, sol.u, cfg.plan.dt, cfg)
    metrics = {"date": date.isoformat(), "status": sol.status, "success": sol.success, "iterations": sol.iterations,
               "solve_s": sol.solve_s, "start": sol.start, "coarse_iterations": sol.coarse_iterations,
               "steps": cfg.plan.n_steps, **m, "B_start": float(sol.x[0, 3]), "B_end": float(sol.x[-1, 3]),
               "max_hard_slack": float(sol.slack.max()), "x_end": sol.x[-1].tolist()}
    df = pd.DataFrame({"time": times})
    for j, n in enumerate(STATE_NAMES):
        df[f"{n}_ref"] = sol.x[:-1, j]
    for j, n in enumerate(INPUT_NAMES):
        df[f"{n}_ref"] = sol.u[:, j]
    for j, n in enumerate(DIST_NAMES):
        df[n] = d[:, j]
    if sol.status in ABORTED or not np.all(np.isfinite(sol.x)):
        return Plan(k, sol.x, sol.u, d, metrics), False
    payload = {"version": VERSION, "date": date.isoformat(), "x0": list(x0), "weather": rec.name,
               "weather_key": record_key}
    art = ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                        metrics=metrics)
    return from_artifact(art), True


def figure(ctx: RunContext, plan: Plan, title: str, path: Path) -> Path:
    """The plan's states and inputs as a PNG."""
    from ghcli.plots import plot_day

    hours = np.arange(len(plan.x)) * ctx.config.plan.dt / 3600
    return plot_day(path, ctx.config, hours, {"plan": (plan.x, plan.u)}, None, None, title)
