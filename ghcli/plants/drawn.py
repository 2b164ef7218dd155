"""Random plants (``plant.error``; docs/model.md, Plant uncertainty): the uncertain parameters of the simulated
greenhouse drawn around the controllers' model, one plant per day and noise draw."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np

from ghcli.config import Config, GreenhouseParams

# The plant's uncertain parameters and their relative spreads: at ``plant.error`` = e each deviates by
# e x weight x z, z ~ N(0, 1) clipped to +-2; the weights have mean 1.
UNCERTAIN = {
    "k_C_gh": 1.0,  # effective heat capacity: how much of floor, pipes and canopy couples within the hour
    "k_U": 1.0,  # cover heat transfer: wind, condensation on the glass, the sky
    "k_u_vent": 1.25,  # ventilation capacity: discharge and wind coefficients of the vents
    "k_leak": 1.5,  # leakage: the least known, it changes with wind and maintenance
    "k_LAI": 0.75,  # leaf area over a season (photosynthesis and transpiration scale with it)
    "P_h_max": 0.5,  # heating capacity: pipe temperature, boiler or heat-pump output
    "P_c_max": 0.75,  # cooling capacity: chiller output against coil conditions
    "C_max_area": 0.25,  # CO2 supply: dosing valve and distribution
}


def plant_params(cfg: Config, date: dt.date, draw: int) -> GreenhouseParams:
    """The simulated plant's parameters on ``date`` and noise ``draw``: ``cfg.model`` with ``[plant]``
    overrides, then, with ``plant.error`` > 0, a random plant drawn from (seed, date, draw) alone: the
    same for every controller and forecast-error level, independent of the weather draw."""
    p = dataclasses.replace(cfg.model, **dict(cfg.plant.overrides)) if cfg.plant.overrides else cfg.model
    e = cfg.plant.error
    if e <= 0:
        return p
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, date.toordinal(), draw, 0x706C616E]))
    z = np.clip(rng.standard_normal(len(UNCERTAIN)), -2.0, 2.0)
    factors = {name: max(0.1, 1.0 + e * w * zi) for (name, w), zi in zip(UNCERTAIN.items(), z, strict=True)}
    return dataclasses.replace(p, **{name: getattr(p, name) * f for name, f in factors.items()})


def plant_factors(cfg: Config, params: GreenhouseParams) -> dict[str, float]:
    """Each uncertain parameter of ``params`` relative to the controllers' model ``cfg.model`` [-]."""
    return {f"plant_{name}": float(getattr(params, name) / getattr(cfg.model, name)) for name in UNCERTAIN}
