"""The "real" greenhouse: the model integrated accurately with CVODES (SUNDIALS).

This is kept apart from the controllers' discretisations (the planner's collocation, the NMPC's RK4), so
that the closed loop has a plant/model mismatch of the size a real controller would see.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ghcli.config import GreenhouseParams
from ghcli.model import ND, NU, NX, greenhouse_rhs


class Plant:
    """One CVODES integrator over ``dt`` [s] with u and d held, built once."""

    def __init__(self, p: GreenhouseParams, dt: float, rtol: float = 1e-8, atol: float = 1e-8) -> None:
        x = ca.SX.sym("x", NX)
        ud = ca.SX.sym("ud", NU + ND)
        ode = greenhouse_rhs(x, ud[:NU], ud[NU:], p)
        opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 20000}
        self.dt = dt
        self._int = ca.integrator("plant", "cvodes", {"x": x, "p": ud, "ode": ode}, 0.0, dt, opts)

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """State after ``dt`` from ``x`` [T degC, C ppm, RH %, B kg m-2] under u [-] and d."""
        out = self._int(x0=x, p=np.concatenate([u, d]))
        return np.asarray(out["xf"]).ravel()

    def simulate(self, x0: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Trajectory (n+1, 4) under inputs ``u`` (n, 4) and weather ``d`` (n, 4)."""
        xs = np.empty((len(u) + 1, NX))
        xs[0] = x0
        for k in range(len(u)):
            xs[k + 1] = self.step(xs[k], u[k], d[k])
        return xs
