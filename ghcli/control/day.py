"""One simulated day: plan -> day inputs (references, forecast, actual weather) -> closed loop on a plant.

Every place that runs a day of the closed loop (the ``nmpc``, ``generate``, ``train`` (DAgger) and
``evaluate`` stages, ``ghcli bench`` and the golden-file script) calls ``simulate_day``, so the information
pattern, the forecast-error draw and the perturbations are the same everywhere.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.control.loop import Controller, LoopResult, References, references, run_loop
from ghcli.control.rules import spin_up_rules
from ghcli.control.session import disturbance_source
from ghcli.plants.factory import cvodes_plant
from ghcli.solvers.planner import DayPlanner
from ghcli.weather.forecast_error import actual_weather, noise
from ghcli.weather.records import WeatherRecord, day_weather


def day_noise(cfg: Config, date: dt.date, draw: int, n: int, step: float) -> np.ndarray:
    """The forecast-error noise of one day and draw (independent of level and controller)."""
    return noise(cfg.seed, date.toordinal(), draw, n, step, cfg.weather.error_tau_s, cfg.weather.error_model)


def day_inputs(cfg: Config, rec: WeatherRecord, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, level: float,
               draw: int, n: int) -> tuple[References, np.ndarray, np.ndarray]:
    """References, forecast and actual weather (n + N rows each) of one day at the control step."""
    c = cfg.nmpc
    _, d_fc = day_weather(rec, date, c.dt, n + c.n_horizon)
    e = day_noise(cfg, date, draw, n + c.n_horizon, c.dt)
    d_act = actual_weather(d_fc, level, e, cfg.weather.error_T_floor)
    refs = references(plan_x, plan_u, d_fc, cfg.plan.dt, c.dt, n)
    return refs, d_fc, d_act


@dataclass
class Perturbation:
    """A labelled day's variations: forecast-error level [-], start state x0 (4,), kicks {step: dx (4,)}."""

    level: float
    x_start: np.ndarray
    kicks: dict[int, np.ndarray] = field(default_factory=dict)


def perturbation(cfg: Config, date: dt.date, x0: np.ndarray, n: int) -> Perturbation:
    """The seeded variations of a dataset day (depend only on the root seed and the date)."""
    ds, b = cfg.dataset, cfg.bounds
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, date.toordinal(), 0x6461]))
    level = float(rng.choice(ds.uncertainty_levels))
    lo, hi = np.array(b.x_hard_min), np.array(b.x_hard_max)
    x_start = np.clip(np.asarray(x0, float) + rng.uniform(-1, 1, 4) * np.array(ds.x0_spread), lo, hi)
    every = max(1, int(ds.kick_every_s // cfg.nmpc.dt))
    kicks = {k: rng.uniform(-1, 1, 4) * np.array(ds.kick_spread) for k in range(every, n, every)}
    return Perturbation(level, x_start, kicks)


@dataclass
class DayRun:
    """A simulated day: the loop's result, the references and the forecast and actual weather it saw."""

    result: LoopResult
    refs: References
    d_forecast: np.ndarray
    d_actual: np.ndarray
    replan: dict[str, float] = field(default_factory=dict)  # re-plans made, failed, iterations, time [s]


def simulate_day(cfg: Config, rec: WeatherRecord, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray,
                 ctrl: Controller, level: float, draw: int, n: int, x_start: np.ndarray | None = None,
                 kicks: dict[int, np.ndarray] | None = None, on_step: Callable[[int], None] | None = None,
                 replanner: DayPlanner | None = None, plant: Any = None, as_answered: bool = False) -> DayRun:
    """``n`` control steps of ``date`` under ``ctrl`` on a plant.

    The plan (x (N+1, 4), u (N, 4)) gives the references; the plant sees the forecast plus the seeded error
    of (seed, date, ``draw``) at ``level``; the loop starts from ``x_start`` (default the plan's x0) and
    ``kicks`` {step: dx} perturb the plant state (clipped to the hard box).  With ``replanner``
    (``ghcli.solvers.factories.replanner``) the rest of the day is re-planned every ``replan.every_s`` from
    the measured state (``ghcli.control.replan``); ``DayRun.replan`` has its facts.  ``plant`` (default
    ``ghcli.plants.factory.cvodes_plant`` of (date, draw): the model with the ``[plant]`` overrides and the
    random plant) may be ``evaluation_plant``'s GreenLight plant, which starts the day from its own spun-up
    state (``GreenLightPlant.start``, under the grower's rules) and takes no kicks.  ``as_answered``: the
    plant gets the commands as ``ghcli control`` answers them (``run_loop``).
    """
    refs, d_fc, d_act = day_inputs(cfg, rec, date, plan_x, plan_u, level, draw, n)
    kick = None
    if kicks:
        lo, hi = np.array(cfg.bounds.x_hard_min), np.array(cfg.bounds.x_hard_max)

        def kick(k: int, x: np.ndarray) -> np.ndarray:
            return np.clip(x + kicks[k], lo, hi) if k in kicks else x

    x0 = plan_x[0] if x_start is None else x_start
    sim = cvodes_plant(cfg, date, draw) if plant is None else plant
    if hasattr(sim, "start"):
        if kicks:
            raise ValueError("simulate_day: the GreenLight plant takes no kicks")
        x0 = sim.start(rec, date, x0, spin_up_rules(cfg))
    rp = None
    if replanner is not None and cfg.replan.every_s > 0:
        from ghcli.control.replan import Replanner

        _, d_plan = day_weather(rec, date, cfg.plan.dt, cfg.plan.n_steps)
        rp = Replanner(cfg, replanner, date, np.asarray(plan_x), np.asarray(plan_u), d_plan, n,
                       disturbance=disturbance_source(ctrl))
    res = run_loop(cfg, sim, ctrl, refs, d_fc, d_act, x0, n, kick=kick, on_step=on_step, replan=rp,
                   as_answered=as_answered)
    if rp is not None:  # the references the loop tracked
        refs = References(x_ref=res.x_ref, u_ref=res.u_ref, d_forecast=refs.d_forecast)
    return DayRun(res, refs, d_fc, d_act, rp.summary() if rp is not None else {})
