"""The runtime's planning worker, a process of its own, so that no answer waits for IPOPT: a day's plan on the
forecast read now, re-plans of the rest of the day, and the solvers loaded once."""

from __future__ import annotations

import dataclasses
import datetime as dt
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.errors import GhcliError
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext

_WORKER: dict[str, Any] = {}  # the worker process's re-planner of the current plan


def plan(cfg: Config, root: str, date: str, x0: tuple[float, ...] | None, key: str | None = None) -> dict[str, Any]:
    """The plan of ``date`` from ``x0`` (None: plan.x0) on the forecast read now, or the stored plan ``key`` (a
    resumed run's); what the runtime needs of it."""
    from ghcli.weather.records import day_weather
    from stages import pipeline
    from stages import plan as plan_stage

    if x0 is not None:
        cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, x0=tuple(float(v) for v in x0)))
    ctx = RunContext(config=cfg, store=Store(root), quiet=True)
    day = dt.date.fromisoformat(date)
    try:
        rec = pipeline.record(ctx)
        art = ctx.store.get(plan_stage.STAGE, key) if key is not None else None
        p = plan_stage.from_artifact(art) if art is not None else pipeline.plan(ctx, rec, day)[0]
        _, d_fc = day_weather(rec, day, cfg.nmpc.dt, cfg.dataset.steps_per_day + cfg.nmpc.n_horizon)
    except GhcliError as exc:
        return {"date": date, "ok": False, "status": str(exc)}
    ok = bool(p.metrics.get("success")) and bool(np.all(np.isfinite(p.x)))
    return {"date": date, "ok": ok, "status": p.metrics.get("status"), "key": p.key, "x": p.x, "u": p.u,
            "d_plan": p.d, "d_forecast": d_fc, "weather_key": pipeline.record_key(ctx, rec)}


def replan(cfg: Config, root: str, plan: dict[str, Any], k: int, x: np.ndarray, d_now: np.ndarray,
           f_now: np.ndarray, dist: np.ndarray | None = None) -> dict[str, Any]:
    """Re-plan the rest of ``plan``'s day at control step ``k`` (``ghcli.control.replan.Replanner``, one per plan
    and worker, so that re-plans warm-start from the previous one); ``dist``: the offset-free NMPC's disturbance
    estimate for the re-plan's model, or None."""
    from ghcli.control.replan import Replanner
    from ghcli.solvers.factories import replanner

    key = (plan["key"], cfg.replan)
    rp = _WORKER.get("replanner")
    if rp is None or _WORKER.get("replan_key") != key:
        rp = Replanner(cfg, replanner(cfg, Store(root)), dt.date.fromisoformat(plan["date"]), plan["x"], plan["u"],
                       plan["d_plan"], cfg.dataset.steps_per_day)
        _WORKER["replanner"], _WORKER["replan_key"] = rp, key
    before = len(rp.records)
    new = rp(k, x, d_now, f_now, dist=dist)
    rec = rp.records[-1] if len(rp.records) > before else None
    return {"step": k, "refs": new, "skipped": rec is None and new is None,
            "status": None if rec is None else rec.status, "success": None if rec is None else rec.success,
            "solve_s": None if rec is None else rec.solve_s}


def warm(cfg: Config, root: str) -> bool:
    """Load the compiled planners once, so that the first plan does not pay for it."""
    from ghcli.solvers.factories import planner, replanner

    planner(cfg, Store(root))
    if cfg.replan.every_s > 0:
        replanner(cfg, Store(root))
    return True
