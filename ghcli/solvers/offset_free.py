"""The offset-free NMPC's parts (``nmpc.disturbance = "estimated"``; docs/model.md, Offset-free NMPC): the
estimate of an additive disturbance on dx/dt and the target calculation that moves the reference input."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.model.fastcall import BufferedCall
from ghcli.model.greenhouse import build_rhs
from ghcli.model.signals import ND, NU, NX


class DisturbanceEstimator:
    """The offset-free NMPC's estimate of an additive disturbance on dT/dt, dC/dt and dRH/dt.

    Each step it compares the measured state with the model's one-step prediction from the previous
    measurement, command and weather (including the current estimate) and moves the estimate towards the
    error per second by the gain 1 - exp(-dt / tau): a first-order filter, the steady-state Kalman filter of
    a random-walk disturbance, with time constant tau [s] (``nmpc.disturbance_tau_s``).  A constant
    disturbance is matched to 5 % within 3 tau.  B's entry stays 0: the crop is not tracked.
    """

    def __init__(self, F: ca.Function, dt: float, tau_s: float) -> None:
        self.dt = float(dt)
        self.gain = 1.0 - float(np.exp(-dt / tau_s))
        self._F = BufferedCall(F)  # F(x, u, d) -> x_next
        self._x, self._u, self._d = self._F.arg["x"], self._F.arg["u"], self._F.arg["d"]
        self._xn = self._F.res["x_next"]
        self.reset()

    def reset(self) -> None:
        self.value = np.zeros(NX)
        self._have_prev = False

    def update(self, x: np.ndarray) -> np.ndarray:
        """The estimate [unit s-1] after measuring ``x``; zero before the first applied command."""
        if self._have_prev:
            self._F.eval()  # F(x_(k-1), u_(k-1), d_(k-1)) from the buffers filled by ``applied``
            pred = self._xn + self.dt * self.value
            self.value[:3] += self.gain * (np.asarray(x, float)[:3] - pred[:3]) / self.dt
        return self.value

    def applied(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> None:
        """The measurement, command and current weather of the step just taken."""
        self._x[:], self._u[:], self._d[:] = x, u, d
        self._have_prev = True


class InputTarget:
    """The offset-free NMPC's target calculation: the reference input moved so that, at the reference
    state, the model with the estimated disturbance has the nominal model's derivative.

    With B = df/du (3 x 4, rows T, C, RH) at (x_ref, u_ref, d), the correction du solves
    min ||(B du + delta) / s||^2 + lam ||du||^2 (s: ``nmpc.x_scale`` per hour, lam = ``LAMBDA``: damped
    least squares, as B is rank-deficient where an input does nothing, e.g. venting at T = T_out), and
    u_ref + du is clipped to [0, 1].  Without it the tracking cost's R term holds the input at the plan's
    and leaves the part of the offset that needs another input (Pannocchia and Rawlings 2003, target
    calculation of offset-free MPC).
    """

    LAMBDA = 1e-2  # [scaled derivative^2 per unit input^2]: du of full scale costs as an error of 0.1 x_scale/h

    def __init__(self, cfg: Config) -> None:
        x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
        dist, lam = ca.SX.sym("dist", NX), ca.SX.sym("lam")
        w = ca.DM(3600.0 / np.asarray(cfg.nmpc.x_scale[:3], float))  # per hour, in band widths
        B = ca.diag(w) @ ca.jacobian(build_rhs(cfg.model)(x, u, d)[:3], u)  # (3, NU), scaled
        r = -w * dist[:3]
        # one SX function (Jacobian, normal equations and the 4 x 4 solve): a single buffer call a step
        du = ca.solve(B.T @ B + lam * ca.DM.eye(NU), B.T @ r)
        self._f = BufferedCall(ca.Function("input_target", [x, u, d, dist, lam], [ca.densify(du)],
                                           ["x", "u", "d", "dist", "lam"], ["du"]))

    def du(self, xref: np.ndarray, uref: np.ndarray, d: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """The input correction (4,) for the disturbance ``dist`` (4,) [unit s-1] at the reference."""
        a = self._f.arg
        a["x"][:], a["u"][:], a["d"][:], a["dist"][:], a["lam"][0] = xref, uref, d, dist, self.LAMBDA
        self._f.eval()
        return self._f.res["du"].copy()
