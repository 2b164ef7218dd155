"""Stage cost L and terminal value V (paper eq. 5-7), with the time step in L (flag F5).

Per step of length dt [s] (dt_h = dt / 3600), for the whole greenhouse of area A [m2]:

  L_k = dt_h * p_E * A / 1000 * (P_v u_V + P_h/COP_h u_Qh + P_c/COP_c u_Qc)     [EUR]
        (heater = gas: the heating term is dt_h * p_gas * A / 1000 * P_h / eta_gas u_Qh.  The cooler
         is paid for its setting u_Qc P_c,max, which bounds its total, sensible + latent, heat removal
         (model.cooler_heat): condensation is paid for; the air gives up less only where the coil's
         contact potential limits, capacity an optimiser has no reason to buy)
      + dt_h * p_C * 3.6 * C_max_area * A * u_C                                 [EUR]
      + dt_h * A * (P_T + P_C + P_RH)                                           [EUR]
  V   = p_y * k_B_fruit * k_A,s * (B_N - B_0)                                   [EUR]

The penalties P_x = c_x * (distance outside the soft band) are smoothed as in the paper
(eq. 8) for the optimiser, and exact (piecewise linear) when scoring a closed loop.  V
values the day's production: B is a running total and V prices its gain over the day.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ghcli.config import Config

PART_NAMES = ("L_vent", "L_co2", "L_heat", "L_cool", "L_penalty")


def _sqrt(v: Any) -> Any:
    return ca.sqrt(v) if isinstance(v, (ca.SX, ca.MX, ca.DM)) else np.sqrt(v)


def soft_penalty(x: Any, lo: float, hi: float, c: float, gamma: float | None) -> Any:
    """c * distance of x outside [lo, hi]; smoothed on the band-scaled variable if gamma is given."""
    w = hi - lo
    if gamma is None:
        return c * (np.maximum(lo - x, 0) + np.maximum(x - hi, 0))
    z, zl, zh = x / w, lo / w, hi / w
    return c * w / 2 * (_sqrt((zl - z) ** 2 + gamma) + _sqrt((zh - z) ** 2 + gamma) - (zh - zl))


def cost_parts(x: Any, u: Any, dt: float, cfg: Config, prices: Any = None,
               gamma: float | None = None) -> dict[str, Any]:
    """The parts of L_k [EUR] for one step: x, u are 4-vectors (casadi) or (n, 4) arrays.

    ``prices`` = (p_E, p_C) overrides the configured prices (symbols in the planner).
    """
    p, e, b = cfg.model, cfg.economics, cfg.bounds
    p_E, p_C = (e.p_E, e.p_C) if prices is None else (prices[0], prices[1])
    A, dt_h = p.k_A_gh, dt / 3600
    col = (lambda a, j: a[j]) if not isinstance(x, np.ndarray) else (lambda a, j: a[..., j])
    pen = 0
    for j, c in enumerate((e.c_T, e.c_C, e.c_RH)):
        pen = pen + soft_penalty(col(x, j), b.x_soft_min[j], b.x_soft_max[j], c, gamma)
    return {"L_vent": dt_h * p_E * A / 1000 * p.P_v_max * col(u, 0),
            "L_co2": dt_h * p_C * 3.6 * p.C_max_area * A * col(u, 1),
            "L_heat": dt_h
            * A
            / 1000
            * p.P_h_max
            * col(u, 2)
            * (e.p_gas / p.eta_gas if p.heater == "gas" else p_E / e.COP_h),
            "L_cool": dt_h * p_E * A / 1000 * p.P_c_max / e.COP_c * col(u, 3), "L_penalty": dt_h * A * pen}


def terminal_value(B_end: Any, B_start: Any, cfg: Config, p_y: Any = None) -> Any:
    """V [EUR]: the fruit value of the biomass gained, B_end - B_start [kg m-2]."""
    price = cfg.economics.p_y if p_y is None else p_y
    return price * cfg.economics.k_B_fruit * cfg.model.k_A_gh * cfg.model.k_A_s_frac * (B_end - B_start)


def violation_minutes(x: np.ndarray, dt: float, lo: tuple[float, ...], hi: tuple[float, ...],
                      tol: float = 1e-6) -> float:
    """Minutes [min] in which any of T, C, RH lies outside [lo, hi] (x is (n, 4), one row per step)."""
    xs = x[:, :3]
    out = np.any((xs < np.asarray(lo[:3]) - tol) | (xs > np.asarray(hi[:3]) + tol), axis=1)
    return float(out.sum() * dt / 60)


def score(x: np.ndarray, u: np.ndarray, dt: float, cfg: Config) -> dict[str, float]:
    """Closed-loop economics of a trajectory: x (n+1, 4) states, u (n, 4) inputs, step dt [s].

    The penalty of step k is charged on the state it leads to, x[k+1].  Returns S = V - L
    and its parts [EUR], energy [kWh] and CO2 [kg] used, and violation minutes.
    """
    parts = cost_parts(x[1:], u, dt, cfg)
    out = {k: float(np.sum(v)) for k, v in parts.items()}
    out["L_eur"] = float(sum(out[k] for k in PART_NAMES))
    out["V_eur"] = float(terminal_value(x[-1, 3], x[0, 3], cfg))
    out["S_eur"] = out["V_eur"] - out["L_eur"]
    p, A, h = cfg.model, cfg.model.k_A_gh, dt / 3600
    out["heat_kWh"] = float(np.sum(u[:, 2]) * p.P_h_max * A / 1000 * h)
    out["cool_kWh"] = float(np.sum(u[:, 3]) * p.P_c_max * A / 1000 * h)  # the cooler's setting: sensible + latent
    out["co2_kg"] = float(np.sum(u[:, 1]) * p.C_max_area * A * dt / 1000)
    out["biomass_kg_m2"] = float(x[-1, 3] - x[0, 3])
    b = cfg.bounds
    out["soft_violation_min"] = violation_minutes(x[1:], dt, b.x_soft_min, b.x_soft_max)
    out["hard_violation_min"] = violation_minutes(x[1:], dt, b.x_hard_min, b.x_hard_max)
    return out
