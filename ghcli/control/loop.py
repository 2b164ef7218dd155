"""The closed loop: a controller every 60 s on the CVODES plant under the actual weather.

Information pattern (docs/model.md, "What the controller knows"): at step k the controller
measures the plant state x_k and the current actual weather d_k; predictions beyond the
current step use the forecast.  The policy input is w_k = [x_k, x_ref,k, u_ref,k, d_k].
References: u_ref is the plan's input held over each 300 s plan step (it is piecewise
constant in the plan); x_ref is the plan's state trajectory interpolated linearly to 60 s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.control.protocol import as_sent
from ghcli.control.session import Controller, ControlSession, Replan
from ghcli.model.signals import INPUT_NAMES, N_W, NU, NX, STATE_NAMES, W_NAMES


@dataclass
class References:
    """The plan resampled to the control step: x_ref (n+1, 4), u_ref (n, 4), forecast d (n, 4)."""

    x_ref: np.ndarray
    u_ref: np.ndarray
    d_forecast: np.ndarray


def references(plan_x: np.ndarray, plan_u: np.ndarray, d_forecast: np.ndarray, plan_dt: float, dt_c: float,
               n: int) -> References:
    """Resample the plan (x (No+1, 4), u (No, 4) every ``plan_dt``) to ``n`` steps of ``dt_c`` [s]."""
    t_plan = np.arange(len(plan_x)) * plan_dt
    t = np.minimum(np.arange(n + 1) * dt_c, t_plan[-1])
    x_ref = np.column_stack([np.interp(t, t_plan, plan_x[:, j]) for j in range(NX)])
    idx = np.minimum((np.arange(n) * dt_c // plan_dt).astype(int), len(plan_u) - 1)
    return References(x_ref=x_ref, u_ref=plan_u[idx], d_forecast=d_forecast[:n])


@dataclass
class LoopResult:
    """Trajectory and per-step facts of one closed loop."""

    x: np.ndarray  # (n+1, 4) the plant state at each step (after any kick)
    u: np.ndarray  # (n, 4)
    w: np.ndarray  # (n, N_W) policy inputs w = [x, x_ref, u_ref, d]
    d_actual: np.ndarray  # (n, 4)
    info: dict[str, np.ndarray] = field(default_factory=dict)
    x_next: np.ndarray | None = None  # (n, 4) the plant's state after each step, before the next step's kick
    x_ref: np.ndarray | None = None  # (n+1, 4) the reference each step tracked (the newest plan's, re-planning)
    u_ref: np.ndarray | None = None  # (n, 4)


def run_loop(cfg: Config, plant: Any, controller: Controller, refs: References, d_forecast_ext: np.ndarray,
             d_actual_ext: np.ndarray, x0: np.ndarray, n: int,
             kick: Callable[[int, np.ndarray], np.ndarray] | None = None,
             on_step: Callable[[int], None] | None = None,
             replan: Replan | None = None, as_answered: bool = False) -> LoopResult:
    """Simulate ``n`` control steps from ``x0``: the plant drives a ``ControlSession``.

    ``d_forecast_ext`` and ``d_actual_ext`` hold n + N rows (the horizon reaches past the
    last step).  ``kick(k, x)`` may return a perturbed plant state (dataset coverage).
    ``replan(k, x_k, d_k, forecast_k)`` may return new references (x_ref (n-k+1, 4), u_ref (n-k, 4))
    from step k on (``ghcli.replan``), which the controller tracks from this step.  ``as_answered``: the plant
    gets each command as ``ghcli control`` answers it (``ghcli.control.protocol.as_sent``, rounded to
    ``control.command_decimals``), which is how ``evaluate`` scores the deployed controller; labelling keeps the
    controller's own.
    """
    x = np.empty((n + 1, NX))
    x_next = np.empty((n, NX))
    u = np.empty((n, NU))
    w = np.empty((n, N_W))
    x[0] = x0
    info: dict[str, list[Any]] = {}
    session = ControlSession(cfg, controller, refs.x_ref, refs.u_ref, d_forecast_ext, n, replan=replan)
    decimals = cfg.control.command_decimals if as_answered else 0
    for k in range(n):
        if kick is not None:
            x[k] = kick(k, x[k])
        w[k], res = session.step(k, x[k], d_actual_ext[k])
        u[k] = as_sent(res.u, decimals) if decimals else res.u
        for name, value in vars(res).items():
            if name != "u":
                info.setdefault(name, []).append(value)
        x_next[k] = plant.step(x[k], u[k], d_actual_ext[k])
        x[k + 1] = x_next[k]
        if on_step is not None:
            on_step(k)
    x_ref, u_ref = session.references()
    return LoopResult(x=x, u=u, w=w, d_actual=d_actual_ext[:n], info={k: np.asarray(v) for k, v in info.items()},
                      x_next=x_next, x_ref=x_ref, u_ref=u_ref)


def tracking_rmse(x: np.ndarray, x_ref: np.ndarray) -> dict[str, float]:
    """RMSE per state of x (n+1, 4) against x_ref (n+1, 4) [degC, ppm, %, kg m-2]."""
    e = x - x_ref
    return {f"rmse_{name}": float(np.sqrt(np.mean(e[1:, j] ** 2))) for j, name in enumerate(STATE_NAMES)}


def timing_stats(ms: np.ndarray, prefix: str) -> dict[str, float]:
    """mean, SD, median, p95, max [ms] of per-step times."""
    ms = np.asarray(ms, float)
    return {f"{prefix}_mean": float(ms.mean()), f"{prefix}_sd": float(ms.std(ddof=1)) if len(ms) > 1 else 0.0,
            f"{prefix}_median": float(np.median(ms)), f"{prefix}_p95": float(np.percentile(ms, 95)),
            f"{prefix}_max": float(ms.max())}





def loop_table(res: LoopResult, refs: References, times: np.ndarray) -> dict[str, np.ndarray]:
    """Columns of a closed-loop trajectory: time, w (``W_NAMES``), applied u, next state, step facts."""
    n = len(res.u)
    cols: dict[str, np.ndarray] = {"time": times[:n]}
    for j, name in enumerate(W_NAMES):
        cols[name] = res.w[:, j]
    for j, name in enumerate(INPUT_NAMES):
        cols[name] = res.u[:, j]
    x_next = res.x[1:] if res.x_next is None else res.x_next
    for j, name in enumerate(STATE_NAMES):
        cols[f"{name}_next"] = x_next[:, j]  # what the plant produced, not the kicked state
    for name, v in res.info.items():
        cols[name] = v
    return cols
