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


def evaluation_plant(cfg: Config, store: Store | None, date: dt.date, draw: int) -> Any:
    """The plant ``evaluate`` and ``plant-sim`` run the controllers on (``plant.model``) on ``date`` and noise
    ``draw``: ``cvodes_plant``, or GreenLight's greenhouse (``ghcli.plants.greenlight``; its export is cached in
    the store, built once)."""
    if cfg.plant.model == "ghcli":
        return cvodes_plant(cfg, date, draw)
    root = None if store is None else str(store.root.resolve())
    return _greenlight_plant(cfg.model, cfg.economics, cfg.nmpc.dt, cfg.plant.greenlight_python, root)


def greenlight_export(cfg: Config, store: Store | None) -> dict:
    """GreenLight's model with ghcli's actuators (``greenlight.plant_mods``), exported once per store."""
    from ghcli.plants import greenlight

    cache = (store.root if store is not None else Path.home() / ".cache" / "ghcli") / "greenlight"
    python = str(Path(cfg.plant.greenlight_python).expanduser()) if cfg.plant.greenlight_python else ""
    return greenlight.export(python, greenlight.plant_mods(cfg.model, cfg.economics), cache)


@functools.lru_cache(maxsize=2)
def _greenlight_plant(model: GreenhouseParams, economics: Any, dt_s: float, python: str, root: str | None) -> Any:
    from ghcli.plants.greenlight import GreenLightPlant

    cfg = Config(model=model, economics=economics)
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, model="greenlight", greenlight_python=python))
    return GreenLightPlant(greenlight_export(cfg, None if root is None else Store(root)), dt_s, model)
