"""The plant a closed loop runs on, from the configuration (``plant.model``), built once per process."""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
from pathlib import Path
from typing import Any

from ghcli.config import Config, GreenhouseParams
from ghcli.plants.cvodes import CvodesPlant
from ghcli.plants.drawn import plant_params
from ghcli.store.artifacts import Store


def cvodes_plant(cfg: Config, date: dt.date, draw: int) -> CvodesPlant:
    """ghcli's own model on CVODES over one control step: ``cfg.model`` with the ``[plant]`` overrides and, with
    ``plant.error``, the random plant of (date, draw) (``ghcli.plants.drawn``)."""
    return _cvodes_plant(plant_params(cfg, date, draw), cfg.nmpc.dt)


@functools.lru_cache(maxsize=2)
def _cvodes_plant(params: GreenhouseParams, dt_s: float) -> CvodesPlant:
    return CvodesPlant(params, dt_s)


def greenlight_params(cfg: Config) -> GreenhouseParams:
    """The actuators of GreenLight's greenhouse: ghcli's default capacities with the ``[plant]`` overrides,
    never the controllers' ``[model]``, so that a model fitted to that greenhouse (``ghcli identify``, whose
    capacity factors describe its response, not its boiler) leaves the plant as it was logged."""
    return dataclasses.replace(GreenhouseParams(), **dict(cfg.plant.overrides))


def evaluation_plant(cfg: Config, store: Store | None, date: dt.date, draw: int) -> Any:
    """The plant ``evaluate`` and ``plant-sim`` run the controllers on (``plant.model``) on ``date`` and noise
    ``draw``: ``cvodes_plant``, or GreenLight's greenhouse (``ghcli.plants.greenlight``; its export is cached in
    the store, built once)."""
    if cfg.plant.model == "ghcli":
        return cvodes_plant(cfg, date, draw)
    root = None if store is None else str(store.root.resolve())
    return _greenlight_plant(greenlight_params(cfg), cfg.economics, cfg.nmpc.dt, cfg.plant.greenlight_python, root)


def greenlight_export(cfg: Config, store: Store | None) -> dict:
    """GreenLight's model with its actuators (``greenlight_params``, ``greenlight.plant_mods``), exported once
    per store."""
    from ghcli.plants import greenlight

    cache = (store.root if store is not None else Path.home() / ".cache" / "ghcli") / "greenlight"
    python = str(Path(cfg.plant.greenlight_python).expanduser()) if cfg.plant.greenlight_python else ""
    return greenlight.export(python, greenlight.plant_mods(greenlight_params(cfg), cfg.economics), cache)


@functools.lru_cache(maxsize=2)
def _greenlight_plant(params: GreenhouseParams, economics: Any, dt_s: float, python: str, root: str | None) -> Any:
    from ghcli.plants import greenlight

    cache = (Path(root) if root is not None else Path.home() / ".cache" / "ghcli") / "greenlight"
    export = greenlight.export(str(Path(python).expanduser()) if python else "",
                               greenlight.plant_mods(params, economics), cache)
    return greenlight.GreenLightPlant(export, dt_s, params)
