"""The solvers a process uses, built once: the day planner (with its coarser planners), the re-planner and the
tracking NMPC, each from its compiled library in the store when there is one.

Building a planner or an NMPC costs seconds, so each process keeps one per configuration and store
(``_cached``).  ``compile_solvers`` is what a stage calls once before its workers load them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ghcli.config import Config
from ghcli.solvers import compiled
from ghcli.solvers.coarse import coarse_levels, nlp_config
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.solvers.planner import DayPlanner
from ghcli.store.artifacts import Store

_PLANNERS: dict[tuple, DayPlanner] = {}
_REPLANNERS: dict[tuple, DayPlanner] = {}
_NMPCS: dict[tuple, TrackingNmpc] = {}


def compile_solvers(cfg: Config, store: Store, kinds: tuple[str, ...] = ("plan", "nmpc"),
                    notice: Callable[[str], None] | None = None) -> dict[str, Path | None]:
    """The solvers ``kinds`` ("plan", "replan", "nmpc") of ``cfg`` compiled in ``store``, the missing ones
    now and side by side (``compiled.libraries``): a stage calls this once before its workers load them.
    With ``plan.start = "coarse"`` the coarser planners that start it ("plan_coarse", "plan_mid") come with
    "plan".  The NMPC is compiled only for ``nmpc.solver = "sqp"`` (None otherwise)."""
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


def chain_planner(cfg: Config, libs: dict[str, Path | str | None]) -> DayPlanner:
    """The planner of ``cfg`` started by its ``coarse_levels``, each grid's planner starting the next finer
    one, each from its library in ``libs`` (a kind missing or None: built in-process)."""
    lib = {k: None if v is None else str(v) for k, v in libs.items()}
    coarse = None
    for kind, level in coarse_levels(cfg):
        coarse = DayPlanner(level, library=lib.get(kind), coarse=coarse)
    return DayPlanner(cfg, library=lib.get("plan"), coarse=coarse)


def build_planner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The planner of ``cfg`` and, with ``plan.start = "coarse"``, the coarser planners that start it
    (``chain_planner``), built now (``planner`` keeps one per process): compiled in ``store`` if given,
    else in-process."""
    return chain_planner(cfg, compile_solvers(cfg, store, ("plan",), notice) if store is not None else {})


def _planner_config(cfg: Config) -> Config:
    """What a planner is built from: the model, economics, bounds and plan settings."""
    return Config(model=cfg.model, economics=cfg.economics, bounds=cfg.bounds, plan=cfg.plan)


def planner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The day planner for the model/economics/bounds/plan settings, built once per process.

    With a ``store``, the planner's NLP is compiled to C once (``ghcli.solvers.compiled``, kept in the
    store) and loaded from there in milliseconds; without one (or without a compiler) it is built
    in-process (~7 s).
    """
    sub = _planner_config(cfg)
    return _cached(_PLANNERS, (cfg.model, cfg.economics, cfg.bounds, cfg.plan), store,
                   lambda: build_planner(sub, store, notice))


def replanner(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> DayPlanner:
    """The re-planning variant of the day planner (``DayPlanner(shrinking=True)``), built once per process."""
    sub = _planner_config(cfg)

    def build() -> DayPlanner:
        library = None if store is None else compile_solvers(sub, store, ("replan",), notice)["replan"]
        return DayPlanner(sub, library=library, shrinking=True)

    return _cached(_REPLANNERS, (cfg.model, cfg.economics, cfg.bounds, cfg.plan), store, build)


def nmpc_library(cfg: Config, store: Store, notice: Callable[[str], None] | None = None) -> Path | None:
    """The NMPC of ``cfg`` compiled to a shared library in ``store`` (compiled now if missing), or None."""
    return compile_solvers(cfg, store, ("nmpc",), notice)["nmpc"]


def tracking_nmpc(cfg: Config, store: Store | None = None, notice: Callable[[str], None] | None = None) -> TrackingNmpc:
    """The tracking NMPC for the model/bounds/nmpc settings, built once per process.

    With a ``store``, the sqpmethod solver is compiled to C once (kept in the store) and loaded.
    """
    sub = Config(model=cfg.model, bounds=cfg.bounds, nmpc=cfg.nmpc)
    return _cached(_NMPCS, (cfg.model, cfg.bounds, cfg.nmpc), store,
                   lambda: TrackingNmpc(sub, library=None if store is None else nmpc_library(sub, store, notice)))


def _cached(cache: dict, key: tuple, store: Store | None, build: Callable[[], Any]) -> Any:
    """One solver per configuration and store in this process (at most two kept)."""
    key = (*key, None if store is None else str(store.root.resolve()))
    if key not in cache:
        while len(cache) >= 2:
            cache.pop(next(iter(cache)))
        cache[key] = build()
    return cache[key]
