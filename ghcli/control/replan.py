"""Re-planning in the closed loop: the day's economic OCP re-solved from the measured state.

Every ``replan.every_s`` [s] (a multiple of the plan step) the controller re-solves the rest of
the day (a shrinking horizon: the intervals up to midnight, ``DayPlanner.solve_rest``) from the
plant state it measures, under the forecast corrected by the forecast error it measures now.
Both the NMPC and the network then track the newest plan.

Why a shrinking horizon and not a rolling 24 h one: it is the day's problem re-solved with what
is known now, so with a perfect forecast and perfect tracking it returns the static plan's own
tail (Bellman's principle; ``tests/test_replan.py`` checks it), and re-planning changes the
outcome only through what the static plan could not know.  A rolling horizon would change the
problem (tomorrow's weather, no end of day) even when nothing went wrong.

Forecast correction (``replan.forecast = "persist"``): the controller measures the current
weather d_k, hence the current normalised error e_k = (d_k - f_k) / s_k (the error model's
scale s, ``ghcli.weather.forecast_error``), and expects it to decay as the error model says:
E[e(t_k + tau)] = rho(tau) e_k with rho = exp(-tau / error_tau_s) for the correlated model and
rho = 0 (after the current step) for independent noise.  The corrected forecast is
f(t) + rho(t - t_k) e_k s(t), clipped to the physical ranges.  ``"none"`` re-plans under the
original forecast (only the state is new).

Each re-plan is warm-started (primal and dual) from the previous plan, shifted by the plan steps
elapsed.  The first one starts from the static plan's own solution, computed once per day and
process by the same shrinking-horizon NLP over the whole day (it reproduces the stored plan).
A re-plan that fails keeps the current plan (recorded in ``records``, never fatal).  Tracked by the
offset-free NMPC (``nmpc.disturbance = "estimated"``), the re-plan's model carries the NMPC's current
estimate of the additive disturbance on dx/dt, held constant over the rest of the day: the plan is made
for the greenhouse the controller measures, not the nominal one.  With
``replan.min_error`` > 0 a due re-plan is skipped while the forecast error measured now is below
that (largest channel of |d - f| / s): the plan is kept where the forecast holds.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ghcli.config import Config
from ghcli.control.loop import references
from ghcli.solvers.planner import DayPlanner
from ghcli.weather.forecast_error import corrected_forecast, measured_error

_BASE: dict[tuple, dict[str, np.ndarray]] = {}  # (date, x0, planner id): primal-dual point of the full day


@dataclass
class ReplanRecord:
    """One re-plan: control step, plan steps left, IPOPT status and iterations, solve time [s]."""

    step: int
    remaining: int
    status: str
    success: bool
    iterations: int
    solve_s: float


@dataclass
class Replanner:
    """Re-plans one closed-loop day; call it at every control step (``run_loop``'s ``replan``).

    ``plan_x`` (N+1, 4), ``plan_u`` (N, 4): the static plan; ``d_plan`` (N, 4): the day's forecast
    at the plan step; ``n``: control steps in the day.  ``disturbance``, if given, returns the tracking
    controller's current disturbance estimate (4,) [unit s-1] (``ghcli.control.assembly.disturbance_source``), which
    each re-plan's model adds to dx/dt.
    """

    cfg: Config
    planner: DayPlanner
    date: dt.date
    plan_x: np.ndarray
    plan_u: np.ndarray
    d_plan: np.ndarray
    n: int
    records: list[ReplanRecord] = field(default_factory=list)
    disturbance: Callable[[], np.ndarray] | None = None

    def __post_init__(self) -> None:
        c, p = self.cfg, self.cfg.plan
        self.every = round(c.replan.every_s / c.nmpc.dt)  # control steps between re-plans
        self.ratio = round(p.dt / c.nmpc.dt)  # control steps per plan step
        self.warm: dict[str, np.ndarray] | None = None
        self.warm_at = 0  # plan step at which ``warm`` starts
        self.skipped = 0  # due re-plans skipped because the measured error was below replan.min_error
        self.triggered = 0  # re-plans made by the tracking-error trigger alone (replan.max_deviation)
        self.x_ref: np.ndarray | None = None  # the reference tracked now, from control step x_ref_at
        self.x_ref_at = 0

    def base(self) -> dict[str, np.ndarray]:
        """The primal-dual solution of the whole day from the plan's x0 (the static plan), once per process."""
        k = (self.date, tuple(np.round(self.plan_x[0], 9)), id(self.planner), self.d_plan.tobytes())
        if k not in _BASE:
            while len(_BASE) >= 16:
                _BASE.pop(next(iter(_BASE)))
            self.planner.solve(self.plan_x[0], self.d_plan)
            _BASE[k] = self.planner.last
        return _BASE[k]

    def __call__(self, k: int, x: np.ndarray, d_now: np.ndarray, f_now: np.ndarray,
                 dist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """At control step ``k`` with measured state ``x`` (4,), weather ``d_now`` and its forecast
        ``f_now``: the new references (x_ref (n-k+1, 4), u_ref (n-k, 4)) from step k on, or None.
        ``dist`` (4,) [unit s-1]: the disturbance the re-plan's model adds to dx/dt (default: the
        ``disturbance`` source's, else none)."""
        if k == 0 or self.every <= 0 or k % self.every:
            return None
        j = k // self.ratio  # plan steps elapsed
        N = self.planner.N
        if j >= N:
            return None
        w = self.cfg.weather
        holds = np.max(np.abs(measured_error(d_now, f_now, w.error_T_floor))) < self.cfg.replan.min_error
        strayed = holds and self.strayed(k, x)  # only the tracking-error trigger makes this re-plan
        if holds and not strayed:
            self.skipped += 1  # the forecast holds and the state follows the plan: keep it
            return None
        if self.warm is None:
            self.warm, self.warm_at = self.base(), 0
        lead = (np.arange(j, N) - j) * self.cfg.plan.dt
        d = self.d_plan[j:].copy() if self.cfg.replan.forecast == "none" else corrected_forecast(
            self.d_plan[j:], d_now, f_now, lead, w.error_T_floor, w.error_model, w.error_tau_s)
        if dist is None and self.disturbance is not None:
            dist = self.disturbance()
        sol = self.planner.solve_rest(np.asarray(x, float), d, warm=self.planner.shifted(self.warm, j - self.warm_at),
                                      dist=dist)
        self.records.append(ReplanRecord(k, N - j, sol.status, sol.success, sol.iterations, sol.solve_s))
        if not sol.success:
            return None
        self.warm, self.warm_at = self.planner.last, j
        refs = references(sol.x, sol.u, d, self.cfg.plan.dt, self.cfg.nmpc.dt, self.n - k)
        self.x_ref, self.x_ref_at = refs.x_ref, k
        self.triggered += strayed
        return refs.x_ref, refs.u_ref

    def strayed(self, k: int, x: np.ndarray) -> bool:
        """The tracking-error trigger: is the measured T, C or RH at step ``k`` at least ``replan.max_deviation``
        ``nmpc.x_scale`` widths from the reference tracked now (the newest plan's)?  Always False at 0 (off)."""
        lim = self.cfg.replan.max_deviation
        if lim <= 0:
            return False
        if self.x_ref is None:
            self.x_ref = references(self.plan_x, self.plan_u, self.d_plan, self.cfg.plan.dt, self.cfg.nmpc.dt,
                                    self.n).x_ref
        ref = self.x_ref[min(k - self.x_ref_at, len(self.x_ref) - 1)]
        dev = np.abs(np.asarray(x, float)[:3] - ref[:3]) / np.asarray(self.cfg.nmpc.x_scale[:3])
        return bool(np.max(dev) >= lim)

    def summary(self) -> dict[str, float]:
        """Re-plans made, failed, IPOPT iterations and solve time [s] over the day."""
        r = self.records
        return {"replans": len(r), "replans_skipped": self.skipped, "replans_tracking": self.triggered,
                "replan_failures": sum(not x.success for x in r),
                "replan_iterations": float(sum(x.iterations for x in r)),
                "replan_s": float(sum(x.solve_s for x in r)),
                "replan_s_max": float(max((x.solve_s for x in r), default=0.0))}
