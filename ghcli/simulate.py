"""One simulated day: plan -> perturbation -> day inputs -> closed loop, and the per-process solvers.

Every place that runs a day of the closed loop (the ``nmpc``, ``generate``, ``train`` (DAgger)
and ``evaluate`` stages, ``ghcli bench`` and the golden-file script) calls ``simulate_day``, so
the information pattern, the forecast-error draw and the perturbations are the same everywhere.
Building a planner or an NMPC costs seconds, so each process keeps one per configuration.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ghcli import compiled
from ghcli.closed_loop import Controller, LoopResult, References, day_inputs, run_loop
from ghcli.config import Config
from ghcli.nmpc import TrackingNmpc, disturbance_source
from ghcli.ocp import DayPlanner, coarse_config, mid_config, nlp_config
from ghcli.plant import Plant, plant_params
from ghcli.store import Store
from ghcli.weather import WeatherRecord, load_weather

_PLANNERS: dict[tuple, DayPlanner] = {}


def compile_solvers(cfg: Config, store: Store, kinds: tuple[str, ...] = ("plan", "nmpc"),
                    notice: Callable[[str], None] | None = None) -> dict[str, Path | None]:
    """The solvers ``kinds`` ("plan", "replan", "nmpc") of ``cfg`` compiled in ``store``, the missing ones
    now and side by side (``compiled.libraries``): a stage calls this once before its workers load them.
    With ``plan.start = "coarse"`` the coarser planners that start it ("plan_coarse", "plan_mid") come with "plan".  The NMPC
    is compiled only for ``nmpc.solver = "sqp"`` (None otherwise)."""
    nlp = nlp_config(cfg)  # both plan.start settings share one compiled NLP
    levels = {kind: nlp_config(level) for kind, level in coarse_levels(cfg)}
    cfgs = {"plan": nlp, "replan": nlp, **levels, "nmpc": cfg}
    build = {"plan": lambda path: DayPlanner(nlp, solver=False).generate_c(path),
             "replan": lambda path: DayPlanner(nlp, solver=False, shrinking=True).generate_c(path),
             **{kind: (lambda path, c=c: DayPlanner(c, solver=False).generate_c(path)) for kind, c in levels.items()},
             "nmpc": lambda path: TrackingNmpc(cfg).generate_c(path)}
    wanted = [k for k in kinds if k != "nmpc" or cfg.nmpc.solver == "sqp"]
    twins = [k for k in levels if "plan" in wanted and k not in wanted]
    wanted += twins  # compiled side by side with the planner they start
    libs = compiled.libraries([(k, cfgs[k], build[k]) for k in wanted], store, notice)
    return {k: libs.get(k) for k in (*kinds, *twins)}


def coarse_levels(cfg: Config) -> list[tuple[str, Config]]:
    """(compiled kind, configuration) of the coarser planners that start the planner of ``cfg``, coarsest
    first: none for ``plan.start = "cold"``, the coarse grid, and with ``plan.mid_factor`` > 1 the
    intermediate grid (itself started from the coarse one)."""
    if cfg.plan.start != "coarse":
        return []
    return [("plan_coarse", coarse_config(cfg)), *([("plan_mid", mid_config(cfg))] if cfg.plan.mid_factor > 1 else [])]


def chain_planner(cfg: Config, libs: dict[str, Path | str | None]) -> DayPlanner:
    """The planner of ``cfg`` started by its ``coarse_levels``, each grid's planner starting the next finer
    one, each from its library in ``libs`` (a kind missing or None: built in-process)."""
    lib = {k: None if v is None else str(v) for k, v in libs.items()}
    coarse = None
    for kind, level in coarse_levels(cfg):
        coarse = DayPlanner(level, library=lib.get(kind), coarse=coarse)
    return DayPlanner(cfg, library=lib.get("plan"), coarse=coarse)


def planner_library(cfg: Config, store: Store, notice: Callable[[str], None] | None = None) -> Path | None:
    """The planner of ``cfg`` compiled to a shared library in ``store`` (compiled now if missing), or None."""
    return compile_solvers(cfg, store, ("plan",), notice)["plan"]


def planner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The day planner for the model/economics/bounds/plan settings, built once per process.

    With a ``store``, the planner's NLP is compiled to C once (``ghcli.compiled``, kept in the
    store) and loaded from there in milliseconds; without one (or without a compiler) it is built
    in-process (~7 s).
    """
    sub = Config(model=cfg.model, economics=cfg.economics, bounds=cfg.bounds, plan=cfg.plan)
    return _cached(_PLANNERS, (cfg.model, cfg.economics, cfg.bounds, cfg.plan), store, lambda: build_planner(sub, store, notice))


def build_planner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The planner of ``cfg`` and, with ``plan.start = "coarse"``, the coarser planners that start it
    (``chain_planner``), built now (``planner`` keeps one per process): compiled in ``store`` if given,
    else in-process."""
    return chain_planner(cfg, compile_solvers(cfg, store, ("plan",), notice) if store is not None else {})


def replanner_library(cfg: Config, store: Store, notice: Callable[[str], None] | None = None) -> Path | None:
    """The shrinking-horizon planner of ``cfg`` compiled in ``store`` (compiled now if missing), or None."""
    return compile_solvers(cfg, store, ("replan",), notice)["replan"]


_REPLANNERS: dict[tuple, DayPlanner] = {}


def replanner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The re-planning variant of the day planner (``DayPlanner(shrinking=True)``), built once per process."""
    sub = Config(model=cfg.model, economics=cfg.economics, bounds=cfg.bounds, plan=cfg.plan)
    return _cached(_REPLANNERS, (cfg.model, cfg.economics, cfg.bounds, cfg.plan), store,
                   lambda: DayPlanner(sub, library=None if store is None else replanner_library(sub, store, notice),
                                      shrinking=True))


_CONTROLLERS: dict[tuple, TrackingNmpc] = {}


def controller_library(cfg: Config, store: Store, notice: Callable[[str], None] | None = None) -> Path | None:
    """The NMPC of ``cfg`` compiled to a shared library in ``store`` (compiled now if missing), or None."""
    return compile_solvers(cfg, store, ("nmpc",), notice)["nmpc"]


def controller(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> TrackingNmpc:
    """The tracking NMPC for the model/bounds/nmpc settings, built once per process.

    With a ``store``, the sqpmethod solver is compiled to C once (kept in the store) and loaded.
    """
    sub = Config(model=cfg.model, bounds=cfg.bounds, nmpc=cfg.nmpc)
    return _cached(_CONTROLLERS, (cfg.model, cfg.bounds, cfg.nmpc), store,
                   lambda: TrackingNmpc(sub, library=None if store is None else controller_library(sub, store, notice)))


def _cached(cache: dict, key: tuple, store: Store | None, build: Callable[[], Any]) -> Any:
    """One solver per configuration and store in this process (at most two kept)."""
    key = (*key, None if store is None else str(store.root.resolve()))
    if key not in cache:
        while len(cache) >= 2:
            cache.pop(next(iter(cache)))
        cache[key] = build()
    return cache[key]


def plant(cfg: Config) -> Plant:
    """The CVODES plant over one control step, built once per process."""
    return _plant(cfg.model, cfg.nmpc.dt)


@functools.lru_cache(maxsize=2)
def _plant(model, dt_s: float) -> Plant:
    return Plant(model, dt_s)


def evaluation_plant(cfg: Config, store: Store | None, date: dt.date, draw: int) -> Any:
    """The plant ``evaluate`` and ``plant-sim`` run the controllers on (``plant.model``) on ``date`` and noise
    ``draw``: ghcli's own model on CVODES with the ``[plant]`` overrides and, with ``plant.error``, the day's
    and draw's random plant (``ghcli.plant.plant_params``), or GreenLight's greenhouse (``ghcli.greenlight``;
    its export is cached in the store, built once)."""
    if cfg.plant.model == "ghcli":
        return _plant(plant_params(cfg, date, draw), cfg.nmpc.dt)
    root = None if store is None else str(store.root.resolve())
    return _greenlight_plant(cfg.model, cfg.economics, cfg.nmpc.dt, cfg.plant.greenlight_python, root)


def greenlight_export(cfg: Config, store: Store | None) -> dict:
    """GreenLight's model with ghcli's actuators (``ghcli.greenlight.plant_mods``), exported once per store."""
    from ghcli import greenlight

    cache = (store.root if store is not None else Path.home() / ".cache" / "ghcli") / "greenlight"
    python = str(Path(cfg.plant.greenlight_python).expanduser()) if cfg.plant.greenlight_python else ""
    return greenlight.export(python, greenlight.plant_mods(cfg.model, cfg.economics), cache)


@functools.lru_cache(maxsize=2)
def _greenlight_plant(model, economics, dt_s: float, python: str, root: str | None) -> Any:
    from ghcli.greenlight import GreenLightPlant

    cfg = Config(model=model, economics=economics)
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, model="greenlight", greenlight_python=python))
    return GreenLightPlant(greenlight_export(cfg, None if root is None else Store(root)), dt_s, model)


@functools.lru_cache(maxsize=4)
def record(source: str, co2_ppm: float, max_gap_s: float) -> WeatherRecord:
    """A weather record, read once per process (workers label many days of one record)."""
    return load_weather(source, co2_ppm, max_gap_s)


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
                 replanner: DayPlanner | None = None, plant_: Any = None) -> DayRun:
    """``n`` control steps of ``date`` under ``ctrl`` on the CVODES plant.

    The plan (x (N+1, 4), u (N, 4)) gives the references; the plant sees the forecast plus the
    seeded error of (seed, date, ``draw``) at ``level``; the loop starts from ``x_start`` (default
    the plan's x0) and ``kicks`` {step: dx} perturb the plant state (clipped to the hard box).
    With ``replanner`` (``replanner(cfg, store)``) the rest of the day is re-planned every
    ``replan.every_s`` from the measured state (``ghcli.replan``); ``DayRun.replan`` has its facts.
    ``plant_`` (default ghcli's CVODES plant of ``plant_params``: the model with the ``[plant]`` overrides and
    the random plant of (date, draw)) may be ``evaluation_plant``'s GreenLight plant, which starts the day
    from its own spun-up state (``GreenLightPlant.start``) and takes no kicks.
    """
    refs, d_fc, d_act = day_inputs(cfg, rec, date, plan_x, plan_u, level, draw, n)
    kick = None
    if kicks:
        lo, hi = np.array(cfg.bounds.x_hard_min), np.array(cfg.bounds.x_hard_max)

        def kick(k: int, x: np.ndarray) -> np.ndarray:
            return np.clip(x + kicks[k], lo, hi) if k in kicks else x

    x0 = plan_x[0] if x_start is None else x_start
    sim = _plant(plant_params(cfg, date, draw), cfg.nmpc.dt) if plant_ is None else plant_
    if hasattr(sim, "start"):
        if kicks:
            raise ValueError("simulate_day: the GreenLight plant takes no kicks")
        x0 = sim.start(cfg, rec, date, x0)
    rp = None
    if replanner is not None and cfg.replan.every_s > 0:
        from ghcli.replan import Replanner
        from ghcli.weather import day_weather

        _, d_plan = day_weather(rec, date, cfg.plan.dt, cfg.plan.n_steps)
        rp = Replanner(cfg, replanner, date, np.asarray(plan_x), np.asarray(plan_u), d_plan, n,
                       disturbance=disturbance_source(ctrl))
    res = run_loop(cfg, sim, ctrl, refs, d_fc, d_act, x0, n, kick=kick, on_step=on_step, replan=rp)
    if rp is not None:  # the references the loop tracked
        refs = References(x_ref=res.x_ref, u_ref=res.u_ref, d_forecast=refs.d_forecast)
    return DayRun(res, refs, d_fc, d_act, rp.summary() if rp is not None else {})
