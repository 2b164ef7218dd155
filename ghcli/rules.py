"""The controller a grower has today: climate rules without a model (``--controller rules``, the ``rules`` row).

GreenLight's own climate controller (Katzin 2021 / Vanthoor 2011), with its set-points on ghcli's soft band
(``bounds.x_soft_min``/``x_soft_max``), as ``benchmarks/compare_greenlight.py`` runs it on both models:

  heating   proportional over 1 K below the soft minimum T (18 degC)
  venting   from the soft maximum T (26 degC) over 4 K, or from the soft maximum RH (90 %) over GreenLight's
            50 % band; shut 1 K below the heating set-point (GreenLight's ventCold)
  CO2       dosed to 800 ppm in daylight over a 100 ppm band
  cooling   (``cooling=True``) from the soft maximum + 2 K over 2 K, full at the hard maximum (30 degC);
            GreenLight's comparison runs without it (mechAllowed = 0)

Every ramp is GreenLight's ``proportionalControl``: a logistic from 1 % to 99 % over the band.
"""

from __future__ import annotations

import math
import time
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
    """Set-points of the rules [degC, degC, %, ppm, degC] and whether the cooler is used."""

    T_heat: float = 18.0
    T_vent: float = 26.0
    RH_vent: float = 90.0
    CO2_day: float = CO2_SETPOINT
    T_cool: float = 28.0
    cooling: bool = True

    @classmethod
    def from_config(cls, cfg: Config, cooling: bool = True) -> RuleSettings:
        b = cfg.bounds
        return cls(T_heat=b.x_soft_min[0], T_vent=b.x_soft_max[0], RH_vent=b.x_soft_max[2], CO2_day=CO2_SETPOINT,
                   T_cool=min(b.x_soft_max[0] + 2.0, b.x_hard_max[0] - 2.0), cooling=cooling)


def rules(x: np.ndarray, q_rad: float, s: RuleSettings, heating: bool = True) -> np.ndarray:
    """u = [u_V, u_C, u_Qh, u_Qc] [-] from the measured x = [T, C, RH, B] and radiation q_rad [W m-2]."""
    T, C, RH = float(x[0]), float(x[1]), float(x[2])
    vent_cold = prop(T, s.T_heat - 1, -1, 1, 0)
    vent = min(vent_cold, max(prop(T, s.T_vent, 4), prop(RH, s.RH_vent, 50)))
    co2 = prop(C, s.CO2_day if q_rad > 0 else 0.0, -100)
    heat = prop(T, s.T_heat, -1) if heating else 0.0
    cool = prop(T, s.T_cool, 2) if s.cooling else 0.0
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

    def __init__(self, cfg: Config, cooling: bool = True) -> None:
        self.settings = RuleSettings.from_config(cfg, cooling)

    def reset(self) -> None:
        pass

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> RulesStep:
        t0 = time.perf_counter()
        u = rules(x, float(d[0][3]), self.settings)
        return RulesStep(u=u, wall_ms=(time.perf_counter() - t0) * 1e3)
