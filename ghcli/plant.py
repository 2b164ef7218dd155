"""The "real" greenhouse: the model integrated accurately with CVODES (SUNDIALS).

This is kept apart from the controllers' discretisations (the planner's collocation, the NMPC's RK4), so
that the closed loop has a plant/model mismatch of the size a real controller would see.
"""

from __future__ import annotations

import dataclasses
import datetime as dt

import casadi as ca
import numpy as np

from ghcli.config import Config, GreenhouseParams
from ghcli.model import ND, NU, NX, greenhouse_rhs


class Plant:
    """One CVODES integrator over ``dt`` [s] with u and d held, built once."""

    def __init__(self, p: GreenhouseParams, dt: float, rtol: float = 1e-8, atol: float = 1e-8) -> None:
        x = ca.SX.sym("x", NX)
        ud = ca.SX.sym("ud", NU + ND)
        ode = greenhouse_rhs(x, ud[:NU], ud[NU:], p)
        opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 20000}
        self.dt, self.params = dt, p
        self._int = ca.integrator("plant", "cvodes", {"x": x, "p": ud, "ode": ode}, 0.0, dt, opts)
        # called through preallocated buffers: the dict call costs 0.25 ms of which 0.07 ms is CVODES
        f = self._int
        self._args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._buf, self._eval = f.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._x0, self._p = self._args[f.index_in("x0")], self._args[f.index_in("p")]
        self._xf = self._res[f.index_out("xf")]

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """State after ``dt`` from ``x`` [T degC, C ppm, RH %, B kg m-2] under u [-] and d."""
        self._x0[:] = x
        self._p[:NU] = u
        self._p[NU:] = d
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError("plant: CVODES failed")
        return self._xf.copy()

    def simulate(self, x0: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Trajectory (n+1, 4) under inputs ``u`` (n, 4) and weather ``d`` (n, 4)."""
        xs = np.empty((len(u) + 1, NX))
        xs[0] = x0
        for k in range(len(u)):
            xs[k + 1] = self.step(xs[k], u[k], d[k])
        return xs


# The plant's uncertain parameters and their relative spreads (docs/model.md, Plant uncertainty): at
# ``plant.error`` = e each deviates by e x weight x z, z ~ N(0, 1) clipped to +-2; the weights have mean 1.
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
