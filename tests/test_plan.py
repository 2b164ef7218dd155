"""The day-ahead economic OCP."""

from __future__ import annotations

import dataclasses
import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.model.economics import score
from ghcli.solvers.factories import planner
from tests.conftest import invoke_json

pytestmark = pytest.mark.slow  # solves NLPs or runs closed loops

CFG = Config()
COLD = dataclasses.replace(CFG, plan=dataclasses.replace(CFG.plan, start="cold"))  # the start before plan.start
N = CFG.plan.n_steps
HOURS = np.arange(N) * CFG.plan.dt / 3600


def _forecast(T_out: float, Q_peak: float, H_out: float = 5.0) -> np.ndarray:
    sun = np.clip(np.sin(np.pi * (HOURS - 6) / 12), 0, None) * Q_peak
    return np.column_stack([np.full(N, T_out), np.full(N, 415.0), np.full(N, H_out), sun])


@pytest.fixture(scope="module")
def solve():
    p = planner(CFG)
    return lambda d: p.solve(np.asarray(CFG.plan.x0, float), d)


@pytest.fixture(scope="module")
def solve_cold():
    p = planner(COLD)
    return lambda d: p.solve(np.asarray(CFG.plan.x0, float), d)


@pytest.mark.parametrize(("source", "dates"), [
    ("greensboro", ["2001-01-10", "2001-04-05", "2001-06-21", "2001-08-08", "2001-11-28"]),
    ("bleiswijk", ["2009-10-20", "2009-12-24", "2010-02-07"]),
])
def test_plans_succeed_on_sample_days(solve, source, dates):
    """A sample of days of both records (benchmarks/bench_plan.py plans every day)."""
    from ghcli.weather.records import day_weather, load_weather

    rec = load_weather(source)
    for d in dates:
        _, w = day_weather(rec, dt.date.fromisoformat(d), CFG.plan.dt, N)
        sol = solve(w)
        assert sol.success, (d, sol.status)
        lo, hi = np.array(CFG.bounds.x_hard_min), np.array(CFG.bounds.x_hard_max)
        assert np.all(sol.x >= lo - 0.5) and np.all(sol.x <= hi + 0.5), d


def test_dark_cold_day_heats_rather_than_vents(solve):
    sol = solve(_forecast(T_out=2.0, Q_peak=0.0, H_out=4.0))
    assert sol.success, sol.status
    assert sol.u[:, 2].mean() > 0.2  # heating carries the day
    assert sol.u[:, 0].mean() < 0.1 * sol.u[:, 2].mean()  # hardly any venting
    assert sol.x[1:, 0].min() > CFG.bounds.x_soft_min[0] - 0.3  # held at the soft minimum
    assert sol.x[-1, 3] < sol.x[0, 3]  # no light: respiration only, the crop loses weight


def test_bright_day_doses_co2_with_closed_vents(solve):
    sol = solve(_forecast(T_out=2.0, Q_peak=450.0, H_out=4.0))  # cold and bright: no need to vent for heat
    assert sol.success, sol.status
    bright = (HOURS > 9) & (HOURS < 15)
    closed = bright & (sol.u[:, 0] < 0.05)
    assert closed.sum() >= 12
    assert sol.u[closed, 1].mean() > 0.2  # CO2 valve open while the vents are shut
    assert sol.x[1:][bright, 1].mean() > 700  # CO2 raised towards the soft maximum
    assert sol.x[-1, 3] > sol.x[0, 3]  # the crop grew


def test_s_equals_v_minus_l_and_cache(runner, tmp_path):
    cache = str(tmp_path / "c")
    out = invoke_json(runner, ["plan", "--date", "2001-04-20", "--cache-dir", cache])
    m = out["metrics"]
    # S, L and V recomputed here from the stored plan, independently of ghcli.economics
    import json

    import pandas as pd

    df = pd.read_parquet(out["artifacts"][0])
    x_end = json.loads((Path(out["artifacts"][0]).parent / "meta.json").read_text())["metrics"]["x_end"]
    p, e, b = CFG.model, CFG.economics, CFG.bounds
    A, h = p.k_A_gh, CFG.plan.dt / 3600
    u = df[["u_V_ref", "u_C_ref", "u_Qh_ref", "u_Qc_ref"]].to_numpy()
    power_kw = A / 1000 * (p.P_v_max * u[:, 0] + p.P_h_max / e.COP_h * u[:, 2] + p.P_c_max / e.COP_c * u[:, 3])
    co2_kg = u[:, 1] * p.C_max_area * A * CFG.plan.dt / 1000
    x_next = np.vstack([df[["T_ref", "C_ref", "RH_ref"]].to_numpy()[1:], [x_end[:3]]])  # penalty of step k on x_k+1
    outside = np.maximum(np.array(b.x_soft_min) - x_next, 0) + np.maximum(x_next - np.array(b.x_soft_max), 0)
    L = (e.p_E * power_kw * h).sum() + (e.p_C * co2_kg).sum() + (h * A * outside @ [e.c_T, e.c_C, e.c_RH]).sum()
    V = e.p_y * e.k_B_fruit * A * p.k_A_s_frac * (x_end[3] - df["B_ref"].iloc[0])
    assert m["L_eur"] == pytest.approx(L, rel=1e-9) and m["V_eur"] == pytest.approx(V, rel=1e-9)
    assert m["S_eur"] == pytest.approx(V - L, rel=1e-9, abs=1e-9)
    assert m["co2_kg"] == pytest.approx(co2_kg.sum(), rel=1e-9)
    assert m["steps"] == 288 and m["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert m["hard_violation_min"] == 0 and m["B_end"] > m["B_start"]
    assert {"solve_s", "status", "L_eur", "V_eur", "S_eur", "soft_violation_min", "hard_violation_min"} <= set(m)
    again = invoke_json(runner, ["plan", "--date", "2001-04-20", "--cache-dir", cache])
    assert again["cached"] and again["key"] == out["key"] and again["metrics"] == m
    price = tmp_path / "price.toml"
    price.write_text("[economics]\np_E = 0.30\n")
    dear = invoke_json(runner, ["plan", "--date", "2001-04-20", "--cache-dir", cache, "--config", str(price)])
    assert not dear["cached"] and dear["key"] != out["key"]
    assert dear["metrics"]["heat_kWh"] <= m["heat_kWh"] + 1e-6  # dearer power: no more heating


@pytest.mark.parametrize("mode", ["slack", "smooth"])
def test_score_matches_planner_objective(solve, mode):
    """The planner minimises -S plus the move regularisation and hard slack; its soft-band penalty is exact
    (epigraph slacks, the default) or the paper's smoothed max (``plan.soft_penalty = "smooth"``)."""
    import dataclasses

    from ghcli.model.economics import cost_parts, terminal_value

    d = _forecast(T_out=10.0, Q_peak=400.0)
    cfg = dataclasses.replace(CFG, plan=dataclasses.replace(CFG.plan, soft_penalty=mode))
    sol = solve(d) if mode == CFG.plan.soft_penalty else planner(cfg).solve(np.asarray(cfg.plan.x0, float), d)
    assert sol.success, sol.status
    gamma = None if mode == "slack" else CFG.model.gamma
    L = sum(np.sum(v) for v in cost_parts(sol.x[1:], sol.u, CFG.plan.dt, CFG, gamma=gamma).values())
    extra = CFG.plan.du_weight * np.sum(np.diff(sol.u, axis=0) ** 2)
    extra += CFG.economics.c_hard * CFG.model.k_A_gh * CFG.plan.dt / 3600 * sol.slack.sum()
    V = terminal_value(sol.x[-1, 3], sol.x[0, 3], CFG)
    # the interior point leaves each of the 864 epigraph slacks ~5e-7 above its distance: cents in total
    assert L - V + extra == pytest.approx(sol.objective, rel=1e-5, abs=0.05 if mode == "slack" else 1e-4)
    s = score(sol.x, sol.u, CFG.plan.dt, CFG)  # exact penalties: no smoothing offset, so never above
    assert s["L_penalty"] <= np.sum(cost_parts(sol.x[1:], sol.u, CFG.plan.dt, CFG, gamma=CFG.model.gamma)["L_penalty"])


def _solved_with(p, d: np.ndarray, **ipopt):
    """The plan of forecast ``d`` by the in-process cold-start planner ``p`` with IPOPT options ``ipopt``
    changed, ``p`` left as it was."""
    import casadi as ca

    assert p.coarse is None  # a cold start solves with p.solver (a coarse start with coarse_start_solver)
    ours = p.solver
    p.solver = ca.nlpsol("plan", "ipopt", p._nlp_sx, {**p._opts, "ipopt": {**p._opts["ipopt"], **ipopt}})
    try:
        return p.solve(np.asarray(CFG.plan.x0, float), d)
    finally:
        p.solver = ours


def test_mumps_workspace_margin_is_memory_only():
    """The planner's MUMPS workspace margin (ocp.MUMPS_MEM_PERCENT, chosen against fresh memory at every
    factorisation) changes no number: IPOPT's default margin gives the same plan, iterate for iterate."""
    from ghcli.solvers.planner import MUMPS_MEM_PERCENT

    p = planner(COLD)
    assert p._opts["ipopt"]["mumps_mem_percent"] == MUMPS_MEM_PERCENT < 1000  # two different settings compared
    d = _forecast(T_out=12.0, Q_peak=500.0, H_out=8.0)
    a = p.solve(np.asarray(CFG.plan.x0, float), d)
    b = _solved_with(p, d, mumps_mem_percent=1000)
    assert a.success and b.success and a.iterations == b.iterations > 10
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u) and a.objective == b.objective


def test_mumps_ordering_changes_the_speed_not_the_plan(solve_cold):
    """plan.ordering (MUMPS's pivot order, default qamd) reaches IPOPT; MUMPS's own choice (auto, the order
    before the field) reaches the same optimum from the same start (its pivots, and so its path, may differ)."""
    from ghcli.solvers.planner import MUMPS_ORDERING

    p = planner(COLD)
    assert p._opts["ipopt"]["mumps_pivot_order"] == MUMPS_ORDERING[CFG.plan.ordering] != MUMPS_ORDERING["auto"]
    d = _forecast(T_out=12.0, Q_peak=500.0, H_out=8.0)
    a = solve_cold(d)
    b = _solved_with(p, d, mumps_pivot_order=MUMPS_ORDERING["auto"])
    assert a.status == b.status == "Solve_Succeeded"
    assert b.objective == pytest.approx(a.objective, rel=1e-6)
    assert np.abs(b.u - a.u).max() < 1e-3


def test_compiled_planner_is_stored_once_and_agrees_with_the_in_process_one(solve_cold, tmp_path):
    """The NLP compiled to C with the system compiler gives the in-process (SX) plan; the library is an
    artifact of the store, so a second planner (a new process) loads it instead of compiling."""
    from ghcli.solvers import compiled
    from ghcli.solvers.factories import compile_solvers
    from ghcli.solvers.planner import DayPlanner
    from ghcli.store.artifacts import Store

    store = Store(tmp_path / "cache")
    lib = compile_solvers(COLD, store, ("plan",))["plan"]
    assert lib is not None and lib.stat().st_size > 100_000
    assert [e["stage"] for e in store.entries()] == [compiled.STAGE]
    assert compile_solvers(COLD, store, ("plan",))["plan"] == lib  # found, not compiled again
    d = _forecast(T_out=8.0, Q_peak=350.0)
    a, b = solve_cold(d), DayPlanner(COLD, library=lib).solve(np.asarray(CFG.plan.x0, float), d)
    assert a.success and b.success and b.iterations > 0
    assert b.objective == pytest.approx(a.objective, rel=1e-6)
    assert np.abs(b.x - a.x).max() / np.abs(a.x).max() < 1e-4 and np.abs(b.u - a.u).max() < 1e-3


def test_coarse_start_depends_on_the_day_alone_and_is_no_worse_than_cold(solve_cold):
    """plan.start = "coarse": each day starts from its own solution on 48 steps of 30 min, refined onto 144
    steps of 10 min (plan.mid_factor) and that solution onto the full grid, so its plan is the same whatever
    was solved before; it ends Solve_Succeeded at an optimum no worse than the cold start's (0.01 EUR); if the
    coarse route fails, the day is solved cold and says so."""
    from ghcli.solvers.coarse import coarse_config
    from ghcli.solvers.planner import DayPlanner
    from ghcli.weather.records import day_weather, load_weather

    cfg = CFG
    assert cfg.plan.start == "coarse"  # the default
    p = planner(cfg)
    assert p.coarse is not None and p.coarse.N == N // cfg.plan.mid_factor == 144
    assert p.coarse.coarse is not None and p.coarse.coarse.N == N // cfg.plan.coarse_factor == 48
    rec = load_weather("greensboro")
    x0 = np.asarray(CFG.plan.x0, float)
    w = {d: day_weather(rec, dt.date.fromisoformat(d), CFG.plan.dt, N)[1] for d in ("2001-06-25", "2001-10-30")}
    alone = p.solve(x0, w["2001-10-30"])
    p.solve(x0, w["2001-06-25"])
    after = p.solve(x0, w["2001-10-30"])
    assert np.array_equal(alone.x, after.x) and np.array_equal(alone.u, after.u)
    for d, wd in w.items():
        cold, sol = solve_cold(wd), p.solve(x0, wd)
        assert sol.start == "coarse" and sol.status == "Solve_Succeeded" and sol.coarse_iterations > 0, (d, sol.status)
        assert p.coarse.last is not None and p.coarse.coarse.last is not None  # both coarser grids were solved
        assert sol.objective <= cold.objective + 0.01, (d, sol.objective, cold.objective)
    good = p.coarse
    try:  # a coarse planner that cannot finish: the day falls back to the cold start
        weak = coarse_config(cfg)
        p.coarse = DayPlanner(dataclasses.replace(weak, plan=dataclasses.replace(weak.plan, max_iter=2)))
        sol, cold = p.solve(x0, w["2001-10-30"]), solve_cold(w["2001-10-30"])
    finally:
        p.coarse = good
    assert sol.start == "coarse-failed" and sol.success
    assert sol.objective == pytest.approx(cold.objective, rel=1e-9)


def test_plot(runner, tmp_path):
    from stages.cli import app

    png = tmp_path / "plan.png"
    res = runner.invoke(app, ["plan", "--date", "2001-04-20", "--plot", str(png), "--cache-dir", str(tmp_path)])
    assert res.exit_code == 0 and png.stat().st_size > 20000
    assert dt.date(2001, 4, 20).isoformat() in res.stdout
