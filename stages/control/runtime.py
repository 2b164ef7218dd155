"""Stage ``control``: the controller as a running service (``ghcli control``).

A ``Runtime`` holds the day's plan and a ``ghcli.session.ControlSession`` (the same object the
evaluation's simulated loop drives) and answers one measurement with one command.  The day is planned
at start (the plan ``ghcli plan`` makes) and the next day an hour before midnight from the plan's state
at midnight; with ``replan.every_s`` the rest of the day is re-planned from the measured state and
forecast error (``ghcli.replan``).  Planning runs in a worker process, so no answer waits for IPOPT:
while a plan is being solved, or if it fails, the controller keeps tracking the previous plan (its tail,
held at its end) and says so in its answers.  With ``control.wait_for_plans`` an answer that is due a
plan waits for it instead: the evaluated controller exactly (``ghcli plant-sim`` uses it).

The weather the plans use is ``--forecast`` (or ``weather.source``), read again at every planning time,
so that a job that replaces the file with the newest forecast is seen at the next plan.  Every step is
appended to the run's log (``ghcli.runlog``); ``--resume`` continues a run after a crash.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import time
from concurrent.futures import Future
from typing import Any

import numpy as np
from joblib.externals.loky.process_executor import ProcessPoolExecutor

from ghcli import __version__
from ghcli.control.assembly import evaluated_controllers, policy_extension
from ghcli.control.protocol import Measurement, ProtocolError, answer, as_sent, parse_request
from ghcli.control.runlog import RunLog
from ghcli.control.session import ControlSession, disturbance_source
from ghcli.errors import GhcliError
from ghcli.model.greenhouse import build_rhs
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.store.context import RunContext
from stages.control import planning

STAGE = "control"
PREPLAN_S = 3600.0  # the next day is planned this long before midnight


# ---------------------------------------------------------------- the runtime


@dataclasses.dataclass
class DayPlan:
    """A day's plan as the runtime uses it."""

    date: dt.date
    key: str
    x: np.ndarray
    u: np.ndarray
    d_plan: np.ndarray
    d_forecast: np.ndarray
    raw: dict[str, Any]


class Runtime:
    """One controller for one greenhouse: ``step`` turns a request into an answer, never raises on bad input.

    ``kind`` is "network" (``weights``, with its guard, safety layer and NMPC fallback), "nmpc" or "rules".
    """

    def __init__(self, ctx: RunContext, kind: str, weights: Any, train_key: str | None, first_date: dt.date,
                 log: RunLog, b_start: float | None = None, wait_for_plans: bool = False,
                 notice: Any = None, tuned: dict[int, Any] | None = None) -> None:
        self.ctx, self.cfg, self.kind, self.log = ctx, ctx.config, kind, log
        self.notice = notice or (lambda _m: None)
        self.wait = wait_for_plans
        self.not_before: dt.datetime | None = None  # requests before the run's start are refused
        cfg = self.cfg
        self.dt_c = cfg.nmpc.dt
        self.n = cfg.dataset.steps_per_day
        ext = None
        if kind == "network":
            ext, _ = policy_extension(ctx.store, weights, train_key or "policy")
        from ghcli.solvers.factories import compile_solvers

        compile_solvers(cfg, ctx.store, ("plan", "nmpc", "replan") if cfg.replan.every_s > 0 else ("plan", "nmpc"),
                        ctx.store.notice)
        nmpc, net = evaluated_controllers(cfg, ctx.store, weights if kind == "network" else None, ext)
        if kind == "rules":  # the grower's rules (ghcli.rules, as evaluate runs them): the plan is the reference shown
            from ghcli.control.rules import RulesController

            self.controller = RulesController(cfg, by_month=tuned)  # tuned: ghcli tune's set-points per month
        else:
            self.controller = net if kind == "network" else nmpc
        self.f = build_rhs(cfg.model)
        self.B = float(cfg.plan.x0[3] if b_start is None else b_start)
        self.last_u = np.zeros(4)  # the last safe command: everything off until the first answer
        self._crop_step: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._last_d: np.ndarray | None = None
        self._x_used: np.ndarray | None = None
        self.last_time: dt.datetime | None = None
        self._plausible: tuple[dt.datetime, np.ndarray] | None = None  # the last measurement taken as true
        self.extra: dict[str, Any] = {}  # columns a caller adds to every row (the bridge's), with their defaults
        self._extra_now: dict[str, Any] = {}
        self.recent: list[dict[str, Any]] = []  # the current day's rows, for the live page
        self.steps = 0  # requests answered (the log's row index)
        self.plans: dict[dt.date, DayPlan] = {}
        self.day: dt.date | None = None
        self.session: ControlSession | None = None
        self.session_plan: str | None = None
        self.holding: str | None = None  # why the session tracks a held reference, if it does
        self.pending_plan: dict[dt.date, Future] = {}
        self.pending_replan: Future | None = None
        self.failed_plans: dict[dt.date, str] = {}
        root = str(ctx.store.root.resolve())
        self.root = root
        ctx.store.ensure_store()
        # loky's executor (joblib's): a fresh interpreter that does not re-import the caller's __main__
        self.pool = ProcessPoolExecutor(max_workers=1)
        self.pool.submit(planning.warm, cfg, root).result()
        self.log.start_writer()
        self.request_plan(first_date, None)
        self.install(first_date, wait=True)

    # ---- plans
    def request_plan(self, date: dt.date, x0: tuple[float, ...] | None) -> None:
        if date in self.plans or date in self.pending_plan:
            return
        known = self.log.about.get("plans", {}).get(date.isoformat()) if self.log.about.get("resumed") else None
        self.pending_plan[date] = self.pool.submit(planning.plan, self.cfg, self.root, date.isoformat(), x0, known)

    def collect(self, date: dt.date, wait: bool) -> DayPlan | None:
        """The plan of ``date`` if it is ready (waiting for it with ``wait``), else None."""
        if date in self.plans:
            return self.plans[date]
        fut = self.pending_plan.get(date)
        if fut is None or (not wait and not fut.done()):
            return None
        del self.pending_plan[date]
        try:
            raw = fut.result()
        except Exception as exc:  # the worker died: keep running, plan again later
            raw = {"ok": False, "status": f"planning worker failed ({type(exc).__name__}: {exc})"}
        if not raw.get("ok"):
            self.failed_plans[date] = str(raw.get("status"))
            self.notice(f"plan of {date} failed ({raw.get('status')}); tracking the previous plan")
            return None
        plan = DayPlan(date, raw["key"], raw["x"], raw["u"], raw["d_plan"], raw["d_forecast"], raw)
        self.plans[date] = plan
        return plan

    def refs_of(self, plan: DayPlan) -> tuple[np.ndarray, np.ndarray]:
        from ghcli.control.loop import references

        refs = references(plan.x, plan.u, plan.d_forecast, self.cfg.plan.dt, self.dt_c, self.n)
        return refs.x_ref, refs.u_ref

    def install(self, date: dt.date, wait: bool) -> None:
        """Make ``date`` the session's day: its plan if ready, else a held reference on its forecast."""
        plan = self.collect(date, wait)
        if self.kind == "rules" and self.day != date and self.controller.by_month:
            if not self.controller.for_day(date):
                self.notice(f"no tuned set-points for {date:%B}: the rules as written")
        self.day = date
        self.pending_replan = None
        self.log.about.setdefault("plans", {})
        if plan is not None:
            x_ref, u_ref = self.refs_of(plan)
            saved = self.log.latest_plan(date.isoformat()) if self.log.about.get("resumed") else None
            self.session = ControlSession(self.cfg, self.controller, x_ref, u_ref, plan.d_forecast, self.n,
                                          replan=self._replan_inline if self.wait else None)
            self.session_plan, self.holding = plan.key, None
            if saved is not None:  # a resumed run continues on the references it last adopted
                step, xs, us, key = saved
                self.session.adopt(step, xs, us)
                self.session_plan = key
            self.log.about["plans"][date.isoformat()] = plan.key
            self.log.save_about()
            return
        # no plan yet (being solved, or failed): hold the previous session's end, on this day's forecast
        d_fc = self._forecast_of(date)
        if self.session is not None:
            x_end, u_end = self.session.xr_ext[self.n], self.session.u_ext[self.n - 1]
        else:
            x_end, u_end = np.asarray(self.cfg.plan.x0, float), np.zeros(4)
        x_ref = np.repeat(x_end[None, :], self.n + 1, axis=0)
        u_ref = np.repeat(u_end[None, :], self.n, axis=0)
        self.session = ControlSession(self.cfg, self.controller, x_ref, u_ref, d_fc, self.n)
        why = self.failed_plans.get(date)
        self.holding = f"plan of {date} failed ({why}): tracking the previous plan's end" if why else \
            f"plan of {date} is being solved: tracking the previous plan's end"

    def _forecast_of(self, date: dt.date) -> np.ndarray:
        from ghcli.weather.records import day_weather
        from stages import pipeline

        try:
            rec = pipeline.record(self.ctx)
            _, d = day_weather(rec, date, self.dt_c, self.n + self.cfg.nmpc.n_horizon)
            return d
        except GhcliError:  # no forecast for that day: persistence of the last measurement
            last = self._last_d
            if last is None:
                last = np.array([15.0, self.cfg.weather.co2_out_ppm, 8.0, 0.0])
            return np.repeat(last[None, :], self.n + self.cfg.nmpc.n_horizon, axis=0)

    # ---- re-planning
    def _disturbance(self) -> np.ndarray | None:
        """The offset-free NMPC's current disturbance estimate (for the re-plan's model), or None."""
        source = disturbance_source(self.controller)
        return None if source is None else source()

    def _due(self, k: int) -> bool:
        every = round(self.cfg.replan.every_s / self.dt_c)
        ratio = round(self.cfg.plan.dt / self.dt_c)
        return every > 0 and k > 0 and k % every == 0 and k // ratio < self.cfg.plan.n_steps

    def _replan_inline(self, k: int, x: np.ndarray, d_now: np.ndarray, f_now: np.ndarray) -> Any:
        """The session's ``replan`` in wait mode: the worker solves, the answer waits."""
        if not self._due(k) or self.day not in self.plans:
            return None
        out = self.pool.submit(planning.replan, self.cfg, self.root, self.plans[self.day].raw, k, x, d_now, f_now,
                               self._disturbance()).result()
        self._replan_done(out)
        return out["refs"]

    def _replan_done(self, out: dict[str, Any]) -> None:
        if out.get("success") is False:
            self.warnings.append(f"re-plan at step {out['step']} failed ({out['status']}): keeping the current plan")
        if out.get("refs") is not None:
            self.session_plan = f"{self.plans[self.day].key}+replan@{out['step']}"
            self.log.save_plan(self.day.isoformat(), out["step"], *out["refs"], self.session_plan)

    def _replan_background(self, k: int, x: np.ndarray, d_now: np.ndarray) -> None:
        """Adopt a finished re-plan; start a due one (background mode)."""
        fut = self.pending_replan
        if fut is not None and fut.done():
            self.pending_replan = None
            try:
                out = fut.result()
            except Exception as exc:
                out = {"step": k, "refs": None, "success": False, "status": f"worker failed ({exc})"}
            self._replan_done(out)
            if out.get("refs") is not None:
                j = k - out["step"]
                xs, us = out["refs"]
                if j < len(us):
                    self.session.adopt(k, xs[j:], us[j:])
        elif fut is not None:
            self.warnings.append("re-plan being solved: tracking the current plan")
        if self.pending_replan is None and self._due(k) and self.day in self.plans and self.holding is None:
            f_now = self.session.d_forecast[k]
            self.pending_replan = self.pool.submit(planning.replan, self.cfg, self.root, self.plans[self.day].raw, k, x,
                                                   d_now, f_now, self._disturbance())

    # ---- one step
    def step(self, raw: str | bytes | dict[str, Any]) -> dict[str, Any]:
        """The answer to one request (a refused request: an error and the last safe command).  The step is
        logged by ``after`` (called once the answer is on its way) or at the latest by the next step."""
        self.after()
        t0 = time.perf_counter()
        self.warnings: list[str] = []
        self._x_used = None
        try:
            m = parse_request(raw, self.cfg.weather.co2_out_ppm, self.last_time)
        except ProtocolError as exc:
            out = answer(None, None, self.last_u, "hold", self.session_plan, error=str(exc))
            self._log(None, None, out, t0, error=str(exc))
            return out
        try:
            out = self._control(m)
        except ProtocolError as exc:
            out = answer(None, None, self.last_u, "hold", self.session_plan, error=str(exc))
        except Exception as exc:  # never leave the greenhouse without a command
            out = answer(m.time, None, self.last_u, "hold", self.session_plan,
                         error=f"controller failed ({type(exc).__name__}: {str(exc)[:120]}); holding the last command")
        self._log(m, out.get("step"), out, t0, error=out.get("error"))
        return out

    def _control(self, m: Measurement) -> dict[str, Any]:
        if self.not_before is not None and m.time < self.not_before:
            raise ProtocolError(f"time {m.time.isoformat()} is before the run's start "
                                f"{self.not_before.isoformat()} (--date, --start-time)")
        self.last_time = m.time
        self._last_d = m.d
        date = m.time.date()
        k = int(round((m.time - dt.datetime.combine(date, dt.time())).total_seconds(), 6) // self.dt_c)
        if k >= self.n:  # past the steps a day has here (dataset.steps_per_day < a day): the day's last step
            self.warnings.append(f"step {k} is past the day's {self.n} planned steps: tracking its last step")
            k = self.n - 1
        if date != self.day:
            self.request_plan(date, self._midnight_state(date))
            self.install(date, wait=self.wait)
        elif self.holding is not None:  # the day's plan may have arrived
            if date in self.pending_plan and (self.wait or self.pending_plan[date].done()):
                self.install(date, wait=self.wait)
            elif date not in self.pending_plan and date not in self.plans:
                self.request_plan(date, self._midnight_state(date))
        if self.holding is not None:
            self.warnings.append(self.holding)
        seconds_left = 86400 - (m.time - dt.datetime.combine(date, dt.time())).total_seconds()
        if seconds_left <= PREPLAN_S and self.session is not None:  # tomorrow's plan, from tonight's reference
            self.request_plan(date + dt.timedelta(days=1), self._midnight_state(date + dt.timedelta(days=1)))
        fault = self._implausible(m)
        if fault is not None:  # a sensor fault, not the greenhouse: hold the last command, leave the controller be
            self.warnings.append(fault)
            self._x_used = m.x.copy()
            return answer(m.time, k, self.last_u, "hold", self.session_plan, m.estimated, self.warnings)
        x = m.x.copy()
        if np.isnan(x[3]):  # carry the crop forward from the last step with the model's crop equation
            if self._crop_step is not None:
                xp, up, dp = self._crop_step
                dB = float(np.asarray(self.f(xp, up, dp)).ravel()[3]) * self.dt_c  # one Euler step: B is slow
                b = self.cfg.bounds
                self.B = float(np.clip(xp[3] + dB, b.x_hard_min[3], b.x_hard_max[3]))
            x[3] = self.B
        else:
            self.B = float(x[3])
        self._x_used = x
        if self.cfg.replan.every_s > 0 and not self.wait:
            self._replan_background(k, x, m.d)
        _w, res = self.session.step(k, x, m.d)
        u = np.asarray(res.u, float)
        if not np.all(np.isfinite(u)):
            self.warnings.append("the controller's command was not finite: holding the last command")
            u, source = self.last_u, "hold"
        elif self.kind == "network":
            source = ("guard" if getattr(res, "guarded", False)  # w outside the trained region: the NMPC's u
                      else "band" if getattr(res, "banded", False)  # predicted to leave the soft band: the NMPC's u
                      else "fallback" if getattr(res, "fallback", False) else "network")
        else:
            source = self.kind  # "nmpc" or "rules"
        if not getattr(res, "success", True):
            self.warnings.append(
                f"NMPC solve failed ({getattr(res, 'status', '?')}): the shifted previous solution is applied"
            )
        u = as_sent(u, self.cfg.control.command_decimals)  # the answer's resolution, as evaluate applies it
        self.last_u = u
        self._crop_step = (x, u, m.d)  # B of the next step, if it is not measured
        return answer(m.time, k, u, source, self.session_plan, m.estimated, self.warnings,
                      solve_ms=float(getattr(res, "wall_ms", float("nan"))))

    def _implausible(self, m: Measurement) -> str | None:
        """Why ``m`` cannot be the greenhouse (T, C or RH moved further than ``control.max_jump`` per minute
        allows since the last plausible measurement), or None; a plausible one becomes the reference."""
        limits = np.asarray(self.cfg.control.max_jump, float)
        if self._plausible is not None:
            t0, x0 = self._plausible
            minutes = max(1.0, (m.time - t0).total_seconds() / 60.0)
            jump = np.abs(m.x[:3] - x0)
            bad = np.flatnonzero(jump > limits * minutes)
            if bad.size:
                j = int(bad[0])
                n, un = ("T", "C", "RH")[j], ("K", "ppm", "%")[j]
                return (f"implausible measurement: x.{n} moved {x0[j]:g} -> {m.x[j]:g} {un} in {minutes:g} min "
                        f"(more than control.max_jump {limits[j]:g} {un} per minute): a sensor fault? holding the "
                        "last command")
        self._plausible = (m.time, m.x[:3].copy())
        return None

    def _midnight_state(self, date: dt.date) -> tuple[float, ...] | None:
        """The state a plan of ``date`` starts from: the current plan's reference at midnight, in the hard box
        (None for the first day: plan.x0, the plan ``ghcli plan`` makes)."""
        if self.session is None:
            return None
        b = self.cfg.bounds
        x = np.clip(self.session.xr_ext[self.n], b.x_hard_min, b.x_hard_max)
        if not np.isnan(self.B):
            x[3] = self.B
        return tuple(float(v) for v in x)

    def after(self) -> None:
        """Log the last step (after its answer was sent, so that writing never delays an answer)."""
        row, self._row = getattr(self, "_row", None), None
        if row is not None:
            self.log.append(row["index"], row)

    def _log(self, m: Measurement | None, k: int | None, out: dict[str, Any], t0: float, error: str | None) -> None:
        row: dict[str, Any] = {"index": self.steps, "time": None if m is None else m.time.isoformat(),
                               "day": None if m is None else m.time.date().isoformat(),
                               "step": -1 if k is None else int(k)}
        x = getattr(self, "_x_used", None) if m is not None else None
        for j, name in enumerate(STATE_NAMES):
            row[name] = float("nan") if x is None else float(x[j])
        for j, name in enumerate(("T_out", "C_out", "H_out", "Q_rad")):
            row[name] = float("nan") if m is None else float(m.d[j])
        for name in INPUT_NAMES:
            row[name] = float(out["u"][name])
        row.update(
            {"source": out["source"], "plan": out.get("plan") or "", "error": error or "",
             "warnings": "; ".join(out.get("warnings", [])), "estimated": ",".join(out.get("estimated", [])),
             "solve_ms": float(out.get("solve_ms", float("nan"))), "answer_ms": (time.perf_counter() - t0) * 1e3}
        )
        row.update(self.extra)
        self._row = row
        self.steps += 1
        days = [r["day"] for r in self.recent if r["day"] is not None]
        if row["day"] is not None and days and days[-1] != row["day"]:
            self.recent = []  # a new day: the page shows today
        self.recent.append(row)

    def annotate(self, **columns: Any) -> None:
        """Set columns of the step just answered (before it is logged); each must be one of ``extra``."""
        unknown = set(columns) - set(self.extra)
        if unknown:
            raise KeyError(f"annotate: {sorted(unknown)} are not declared in Runtime.extra")
        if getattr(self, "_row", None) is not None:
            self._row.update(columns)

    def refuse(self, reason: str) -> dict[str, Any]:
        """Log a step that could not be asked (a failed read, say): the last command held, ``reason`` as its
        error; the answer a request would have had."""
        self.after()
        t0 = time.perf_counter()
        out = answer(None, None, self.last_u, "hold", self.session_plan, error=reason)
        self._log(None, None, out, t0, error=reason)
        return out

    def plan_json(self) -> dict[str, Any]:
        """Today's references as JSON (``GET /v1/plan``)."""
        if self.session is None:
            return {"date": None, "plan": None}
        x_ref, u_ref = self.session.references()
        t = [(dt.datetime.combine(self.day, dt.time()) + dt.timedelta(seconds=i * self.dt_c)).isoformat()
             for i in range(self.n)]
        return {"date": self.day.isoformat(), "plan": self.session_plan, "holding": self.holding, "time": t,
                **{f"{n}_ref": x_ref[:-1, j].tolist() for j, n in enumerate(STATE_NAMES)},
                **{f"{n}_ref": u_ref[:, j].tolist() for j, n in enumerate(INPUT_NAMES)}}

    def page_view(self) -> Any:
        """The grower's page of today (``ghcli.control.page``): plan, climate, commands, sources, S, L, V."""
        from ghcli.control.page import view_of_rows

        x_ref = None if self.session is None else self.session.references()[0]
        facts = {"controller": self.kind, "run": self.log.path.name, "plan": self.session_plan}
        return view_of_rows(self.recent, self.cfg, "ghcli control", facts, x_ref, self.dt_c, steps=self.steps)

    def health(self) -> dict[str, Any]:
        return {"status": "ok", "version": __version__, "controller": self.kind, "day": str(self.day),
                "plan": self.session_plan, "holding": self.holding, "steps": self.steps,
                "planning": sorted(str(d) for d in self.pending_plan), "replanning": self.pending_replan is not None}

    def resume_from(self, state: dict[str, Any]) -> None:
        """Continue after the last logged step of a crashed run (``resume_state``)."""
        if state["last_time"] is not None:
            self.last_time, self.steps, self.B, self.last_u = state["last_time"], state["steps"], state["B"], state["u"]

    def close(self) -> None:
        self.after()
        self.log.close()
        self.pool.shutdown(wait=False, kill_workers=True)
