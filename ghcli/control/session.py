"""The controller a greenhouse runs: one measurement in, one command out.

A ``ControlSession`` holds a day's references (x_ref at the control step, u_ref held over each plan
step), the forecast, and the re-planning schedule, and turns the measurement of control step k (the
plant state x_k and the current actual weather d_k) into the controller's command.  The simulated
closed loop (``ghcli.control.loop.run_loop``, used by ``evaluate``, ``generate`` and DAgger) is a plant
driving a session, and ``ghcli control`` serves one to a real greenhouse, so the two are one
controller by construction.

The horizon the controller sees at step k: references x_ref[k .. k+N], u_ref[k .. k+N-1] (held at their
last value past the end of the day) and the forecast d[k .. k+N-1] with d[k] replaced by the measured
weather.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from ghcli.config import Config
from ghcli.model.signals import W
from ghcli.solvers.nmpc import TrackingNmpc


class Controller(Protocol):
    """What a session needs of a controller (the NMPC, the network with its safety layer, the rules)."""

    def reset(self) -> None: ...

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> Any: ...


# replan(k, x_k, d_k, forecast_k) -> new references (x_ref (n-k+1, 4), u_ref (n-k, 4)) from step k, or None
Replan = Callable[[int, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray] | None]


class ControlSession:
    """A day of references and a controller; ``step`` maps one measurement to one command.

    ``x_ref`` (n+1, 4) and ``u_ref`` (n, 4) are the plan at the control step, ``d_forecast`` (n+N, 4)
    the forecast at the control step (the horizon reaches past the last step), ``n`` the steps in the
    day.  ``replan``, if given, is asked at every step and may return new references from that step on
    (``ghcli.control.replan.Replanner``); ``adopt`` installs references that arrive by another way (a plan
    solved in the background).
    """

    def __init__(self, cfg: Config, controller: Controller, x_ref: np.ndarray, u_ref: np.ndarray,
                 d_forecast: np.ndarray, n: int, replan: Replan | None = None) -> None:
        self.cfg, self.controller, self.n, self.replan = cfg, controller, n, replan
        self.N = cfg.nmpc.n_horizon
        self.d_forecast = np.asarray(d_forecast, float)
        self.controller.reset()
        N = self.N
        self.u_ext = np.vstack([u_ref, np.repeat(u_ref[-1:], N, axis=0)])
        self.xr_ext = np.vstack([x_ref, np.repeat(x_ref[-1:], N, axis=0)])

    def adopt(self, k: int, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Track ``x_ref`` (n-k+1, 4), ``u_ref`` (n-k, 4) from control step ``k`` on."""
        n = self.n
        self.xr_ext[k:n + 1], self.xr_ext[n + 1:] = x_ref, x_ref[-1]
        self.u_ext[k:n], self.u_ext[n:] = u_ref, u_ref[-1]

    def policy_input(self, k: int, x: np.ndarray, d_now: np.ndarray) -> np.ndarray:
        """The paper's w = [x, x_ref, u_ref, d] (``ghcli.model.signals.W``) of step ``k``."""
        return W.pack(x=x, x_ref=self.xr_ext[k], u_ref=self.u_ext[k], d=d_now)

    def step(self, k: int, x: np.ndarray, d_now: np.ndarray) -> tuple[np.ndarray, Any]:
        """The command of control step ``k`` (0 <= k < n) for the measured state ``x`` (4,) and weather
        ``d_now`` (4,): (w, the controller's step result, whose ``u`` is the command)."""
        if self.replan is not None:
            new = self.replan(k, x, d_now, self.d_forecast[k])
            if new is not None:
                self.adopt(k, *new)
        N = self.N
        d_h = self.d_forecast[k:k + N].copy()
        d_h[0] = d_now  # the current weather is measured
        w = self.policy_input(k, x, d_now)
        return w, self.controller.step(x, self.xr_ext[k:k + N + 1], self.u_ext[k:k + N], d_h)

    def references(self) -> tuple[np.ndarray, np.ndarray]:
        """The references tracked so far and planned for the rest of the day: x_ref (n+1, 4), u_ref (n, 4)."""
        return self.xr_ext[:self.n + 1].copy(), self.u_ext[:self.n].copy()


def inner_nmpc(controller: object) -> TrackingNmpc | None:
    """The ``TrackingNmpc`` that ``controller`` is or wraps (through ``inner``, as ``MinimumInput`` does), or None."""
    while controller is not None and not isinstance(controller, TrackingNmpc):
        controller = getattr(controller, "inner", None)
    return controller


def disturbance_source(controller: object) -> Callable[[], np.ndarray] | None:
    """The current disturbance estimate [unit s-1] of ``controller``'s offset-free NMPC (``inner_nmpc``) as a
    callable, or None if it estimates none."""
    nmpc = inner_nmpc(controller)
    if nmpc is None or nmpc.estimator is None:
        return None
    est = nmpc.estimator
    return lambda: est.value.copy()
