"""The "real" greenhouse: the model integrated accurately with CVODES (SUNDIALS).

This is kept apart from the controllers' discretisations (the planner's collocation, the NMPC's RK4), so
that the closed loop has a plant/model mismatch of the size a real controller would see.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ghcli.config import GreenhouseParams
from ghcli.model.fastcall import BufferedCall
from ghcli.model.greenhouse import greenhouse_rhs
from ghcli.model.signals import ND, NU, NX


class CvodesPlant:
    """One CVODES integrator over ``dt`` [s] with u and d held, built once; ``params`` is the plant's model."""

    def __init__(self, p: GreenhouseParams, dt: float, rtol: float = 1e-8, atol: float = 1e-8) -> None:
        x = ca.SX.sym("x", NX)
        ud = ca.SX.sym("ud", NU + ND)
        ode = greenhouse_rhs(x, ud[:NU], ud[NU:], p)
        opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 20000}
        self.dt, self.params = dt, p
        # called through preallocated buffers: the dict call costs 0.25 ms of which 0.07 ms is CVODES
        self._int = BufferedCall(ca.integrator("plant", "cvodes", {"x": x, "p": ud, "ode": ode}, 0.0, dt, opts))
        self._x0, self._p, self._xf = self._int.arg["x0"], self._int.arg["p"], self._int.res["xf"]

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """State after ``dt`` from ``x`` [T degC, C ppm, RH %, B kg m-2] under u [-] and d."""
        self._x0[:] = x
        self._p[:NU] = u
        self._p[NU:] = d
        self._int.eval()
        if self._int.ret() != 0:
            raise RuntimeError("plant: CVODES failed")
        return self._xf.copy()

    def simulate(self, x0: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Trajectory (n+1, 4) under inputs ``u`` (n, 4) and weather ``d`` (n, 4)."""
        xs = np.empty((len(u) + 1, NX))
        xs[0] = x0
        for k in range(len(u)):
            xs[k + 1] = self.step(xs[k], u[k], d[k])
        return xs
