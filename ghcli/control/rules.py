"""The controller a grower has today: climate rules without a model (the ``rules`` row of every evaluation).

GreenLight's own climate controller (Katzin 2021 / Vanthoor 2011): every ramp is its
``proportionalControl``, a logistic from 1 % to 99 % over a band, and

  heating   off at the heating set-point, full 1 K below it
  venting   from the venting set-point over its band, or from the humidity set-point over its band; shut
            1 K below the heating set-point (GreenLight's ventCold)
  CO2       dosed to 800 ppm in daylight, full 100 ppm below
  cooling   (if used) from its set-point over its band

Two sets of set-points (``RuleSettings``):

* ``inside_band`` (evaluate's ``rules_untuned``, ``ghcli control --controller rules``): a grower's, every
  ramp inside ghcli's soft band (``bounds``): heating full at the soft minimum T (18 degC) and off 1 K above
  it, venting from 4 K below the soft maximum T (22 degC) to full at it (26 degC), for humidity from 10 %
  below the soft maximum RH (80 %) to full at it, cooling from 1 K below the soft maximum T to full 1 K
  above it.
* ``greenlight`` (``benchmarks/compare_greenlight.py``): GreenLight's controller as the comparison runs it
  in GreenLight, its set-points on the band's edges (heating off at 18 degC, venting from 26 degC over 4
  K or from RH 90 % over GreenLight's 50 % band), without a cooler (GreenLight's mechAllowed = 0).

``ghcli tune`` searches the set-points per month (``ghcli.evaluation.tuning``): evaluate's ``rules`` row, and
``ghcli control --controller rules --tuned KEY`` (``RulesController.by_month``).
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ghcli.config import Config

CO2_SETPOINT = 800.0  # [ppm] GreenLight's co2SpDay, inside the soft band 500-900 ppm


def prop(pv: float, sp: float, band: float, lo: float = 0.0, hi: float = 1.0) -> float:
    """GreenLight's proportionalControl: a logistic ramp over ``band`` ending at ``sp`` + band."""
    z = -2 / band * math.log(100) * (pv - sp - band / 2)
    return lo + (hi - lo) / (1 + math.exp(min(max(z, -700.0), 700.0)))


@dataclass(frozen=True)
class RuleSettings:
    """Set-points [degC, degC, K, %, %, ppm, degC, K] of the rules and whether the cooler is used."""

    T_heat: float = 19.0  # heating off here, full 1 K below
    T_vent: float = 22.0  # venting starts here ...
    vent_band: float = 4.0  # ... and is full this much above
    RH_vent: float = 80.0
    rh_band: float = 10.0
    CO2_day: float = CO2_SETPOINT
    T_cool: float = 25.0
    cool_band: float = 2.0
    cooling: bool = True

    @classmethod
    def inside_band(cls, cfg: Config, cooling: bool = True) -> RuleSettings:
        """A grower's set-points, every ramp inside the soft band of ``cfg.bounds``."""
        lo, hi = cfg.bounds.x_soft_min, cfg.bounds.x_soft_max
        return cls(T_heat=lo[0] + 1.0, T_vent=hi[0] - 4.0, vent_band=4.0, RH_vent=hi[2] - 10.0, rh_band=10.0,
                   CO2_day=CO2_SETPOINT, T_cool=hi[0] - 1.0, cool_band=2.0, cooling=cooling)

    @classmethod
    def greenlight(cls, cfg: Config) -> RuleSettings:
        """GreenLight's controller as the comparison sets it: set-points on the band's edges, no cooler."""
        lo, hi = cfg.bounds.x_soft_min, cfg.bounds.x_soft_max
        return cls(T_heat=lo[0], T_vent=hi[0], vent_band=4.0, RH_vent=hi[2], rh_band=50.0, CO2_day=CO2_SETPOINT,
                   T_cool=hi[0] + 2.0, cool_band=2.0, cooling=False)


def rules(x: np.ndarray, q_rad: float, s: RuleSettings, heating: bool = True) -> np.ndarray:
    """u = [u_V, u_C, u_Qh, u_Qc] [-] from the measured x = [T, C, RH, B] and radiation q_rad [W m-2]."""
    T, C, RH = float(x[0]), float(x[1]), float(x[2])
    vent_cold = prop(T, s.T_heat - 1, -1, 1, 0)
    vent = min(vent_cold, max(prop(T, s.T_vent, s.vent_band), prop(RH, s.RH_vent, s.rh_band)))
    co2 = prop(C, s.CO2_day if q_rad > 0 else 0.0, -100)
    heat = prop(T, s.T_heat, -1) if heating else 0.0
    cool = prop(T, s.T_cool, s.cool_band) if s.cooling else 0.0
    return np.array([vent, co2, heat, cool])


@dataclass
class RulesStep:
    """One rules step: the command and its time [ms]; the rules never fail and never fall back."""

    u: np.ndarray
    wall_ms: float
    fallback: bool = False
    success: bool = True


class RulesController:
    """``rules`` as a session controller: it reads the measured state and weather, not the references."""

    def __init__(self, cfg: Config, settings: RuleSettings | None = None,
                 by_month: dict[int, RuleSettings] | None = None) -> None:
        self.base = RuleSettings.inside_band(cfg) if settings is None else settings
        self.settings = self.base
        self.by_month = by_month or {}  # tuned set-points per month (``ghcli tune``); other months: ``base``

    def for_day(self, date: dt.date) -> bool:
        """Use ``date``'s month's set-points; False if that month has none tuned (the base set-points then)."""
        self.settings = self.by_month.get(date.month, self.base)
        return date.month in self.by_month

    def reset(self) -> None:
        pass

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> RulesStep:
        t0 = time.perf_counter()
        u = rules(x, float(d[0][3]), self.settings)
        return RulesStep(u=u, wall_ms=(time.perf_counter() - t0) * 1e3)


def spin_up_rules(cfg: Config) -> Callable[[np.ndarray, float], np.ndarray]:
    """The rules inside the soft band as a function u(x, Q_rad): what a plant with its own state (GreenLight's)
    is run under on its spin-up day."""
    settings = RuleSettings.inside_band(cfg)
    return lambda x, q_rad: rules(x, q_rad, settings)
