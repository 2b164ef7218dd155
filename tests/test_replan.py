"""Re-planning: the shrinking-horizon planner, the forecast correction and the closed loop with re-plans."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import pytest

from ghcli.config import Config, apply_overrides
from ghcli.control import replan as rp_mod
from ghcli.control.day import simulate_day
from ghcli.errors import GhcliError
from ghcli.model.signals import INPUT_NAMES
from ghcli.solvers.factories import planner, replanner, tracking_nmpc
from ghcli.store.context import RunContext
from ghcli.weather.forecast_error import corrected_forecast, error_scale, measured_error
from ghcli.weather.records import cached_record, day_weather
from tests.conftest import replace

pytestmark = pytest.mark.slow  # solves NLPs or runs closed loops

DAY = dt.date(2001, 7, 10)


@pytest.fixture(scope="module")
def setup(small_cfg, shared_store):
    # the static plan started cold, as the shrinking planner's own first solve is: the two must then agree
    cfg = replace(replace(small_cfg, "replan", every_s=600.0), "plan", start="cold")
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    _, d = day_weather(rec, DAY, cfg.plan.dt, cfg.plan.n_steps)
    sol = planner(cfg, shared_store).solve(np.array(cfg.plan.x0), d)
    assert sol.success
    return cfg, rec, d, sol, replanner(cfg, shared_store), tracking_nmpc(cfg, shared_store)


def test_shrinking_planner_over_the_whole_day_is_the_static_plan(setup):
    cfg, _, d, sol, R, _ = setup
    full = R.solve(np.array(cfg.plan.x0), d)
    assert full.success
    assert np.max(np.abs(full.x - sol.x)) < 1e-6
    assert abs(full.objective - sol.objective) < 1e-6


def test_replan_from_the_plans_own_state_returns_its_tail(setup):
    """Bellman: with the same forecast and the plan's own state at step j, the rest of the day is the plan's tail."""
    cfg, _, d, sol, R, _ = setup
    R.solve(np.array(cfg.plan.x0), d)
    for j in (12, 150):
        rest = R.solve_rest(sol.x[j], d[j:], warm=R.shifted(R.last, j))
        assert rest.success and rest.x.shape == (289 - j, 4) and rest.u.shape == (288 - j, 4)
        err = np.max(np.abs(rest.x - sol.x[j:]), axis=0)
        # CO2 is the flat direction (dosing against venting at near-equal cost): converged to tol 1e-6, the
        # re-plan lies 1.1 ppm from the tail with MUMPS's automatic order and 2.9 ppm with QAMD (plan.ordering)
        assert np.all(err[:3] < [0.05, 5.0, 0.2]), err
        assert np.abs(rest.u - sol.u[j:]).max() < 0.01


def test_a_disturbance_in_the_replans_model_changes_the_plan_it_makes(setup):
    """A re-plan whose model gains heat (the offset-free NMPC's estimate of dT/dt > 0, a summer afternoon)
    vents and cools more than the nominal one from the same state; the plan it returns is the model's with that
    disturbance, and a zero disturbance is the nominal re-plan exactly."""
    cfg, _, d, sol, R, _ = setup
    j = 150
    R.solve(np.array(cfg.plan.x0), d)
    base = R.last
    nominal = R.solve_rest(sol.x[j], d[j:], warm=R.shifted(base, j))
    zero = R.solve_rest(sol.x[j], d[j:], warm=R.shifted(base, j), dist=np.zeros(4))
    assert np.array_equal(nominal.x, zero.x) and np.array_equal(nominal.u, zero.u)
    warm = np.array([3e-4, 0.0, 0.0, 0.0])  # [K s-1]: the plant gains 1.1 K an hour more than the model says
    lossy = R.solve_rest(sol.x[j], d[j:], warm=R.shifted(base, j), dist=warm)
    assert nominal.success and lossy.success
    cool = [INPUT_NAMES.index("u_V"), INPUT_NAMES.index("u_Qc")]
    assert lossy.u[:, cool].sum() > nominal.u[:, cool].sum() + 1.0
    from ghcli.model.greenhouse import build_collocation_step

    Phi = build_collocation_step(cfg.model, cfg.plan.dt, cfg.plan.collocation_degree)
    k = 10  # over one interval the disturbed model drifts from the nominal by about dt * dist (less by the
    drift = lossy.x[k + 1] - np.asarray(Phi(lossy.x[k], lossy.u[k], d[j + k])).ravel()  # air's own relaxation)
    assert 0.6 < drift[0] / (cfg.plan.dt * warm[0]) < 1.1, drift


def test_solve_rest_needs_the_shrinking_planner(setup, shared_store):
    cfg, _, d, sol, _, _ = setup
    with pytest.raises(ValueError):
        planner(cfg, shared_store).solve_rest(sol.x[10], d[10:])


def test_corrected_forecast_persists_the_measured_error():
    w = Config().weather
    f = np.tile([10.0, 400.0, 8.0, 300.0], (13, 1))
    d_now = np.array([12.0, 420.0, 7.0, 240.0])
    lead = np.arange(13) * 300.0
    c = corrected_forecast(f, d_now, f[0], lead, w.error_T_floor, w.error_model, w.error_tau_s)
    assert np.allclose(c[0], d_now)  # now: what is measured
    rho = np.exp(-lead / w.error_tau_s)
    assert np.allclose(c[:, 3] - f[:, 3], rho * (240.0 - 300.0))  # then the error decays with the correlation time
    e = measured_error(d_now, f[0], w.error_T_floor)
    assert np.allclose(c - f, rho[:, None] * e[None, :] * error_scale(f, w.error_T_floor))
    ind = corrected_forecast(f, d_now, f[0], lead, w.error_T_floor, "independent", w.error_tau_s)
    assert np.allclose(ind[0], d_now) and np.allclose(ind[1:], f[1:])  # white noise: nothing persists
    night = corrected_forecast(np.zeros((3, 4)) + [5, 400, 5, 0], np.array([5, 400, 5, 0.0]),
                               np.array([5, 400, 5, 0.0]), lead[:3], w.error_T_floor, w.error_model, w.error_tau_s)
    assert np.all(np.isfinite(night)) and np.all(night[:, 3] == 0)


def test_loop_starts_each_replan_from_the_measured_state_and_is_reproducible(setup):
    cfg, rec, _, sol, R, C = setup
    n = 60
    kicks = {20: np.array([1.5, 60.0, -5.0, 0.0])}  # the plant leaves the plan: the re-plan at 20 must start there
    a = simulate_day(cfg, rec, DAY, sol.x, sol.u, C, 0.3, 0, n, kicks=kicks, replanner=R)
    assert a.replan["replans"] == 5 and a.replan["replan_failures"] == 0
    x, xr = a.result.x, a.result.x_ref
    for k in (10, 20, 30, 40, 50):
        assert np.allclose(xr[k], x[k], atol=1e-6), k  # the new plan's first state is the measured one
    static = simulate_day(cfg, rec, DAY, sol.x, sol.u, C, 0.3, 0, n, kicks=kicks)
    assert np.abs(static.refs.x_ref[20] - x[20]).max() > 1.0  # the old plan's is not
    rp_mod._BASE.clear()  # the warm start of the first re-plan recomputed: the same trajectory
    b = simulate_day(cfg, rec, DAY, sol.x, sol.u, C, 0.3, 0, n, kicks=kicks, replanner=R)
    assert np.array_equal(a.result.x, b.result.x) and np.array_equal(a.result.u, b.result.u)


def test_replanning_off_is_the_static_loop(setup):
    cfg, rec, _, sol, R, C = setup
    off = replace(cfg, "replan", every_s=0.0)
    a = simulate_day(off, rec, DAY, sol.x, sol.u, C, 0.2, 1, 40, replanner=R)
    b = simulate_day(off, rec, DAY, sol.x, sol.u, C, 0.2, 1, 40)
    assert a.replan == {} and np.array_equal(a.result.x, b.result.x) and np.array_equal(a.result.u, b.result.u)


def test_evaluate_runs_static_and_replanned_side_by_side(small_ctx, small_policy):
    from stages import pipeline

    on = RunContext(config=replace(small_ctx.config, "replan", every_s=900.0), store=small_ctx.store, quiet=True)
    a = pipeline.evaluation(small_ctx, [0.3], date="2001-07-10", jobs=1)
    b = pipeline.evaluation(on, [0.3], date="2001-07-10", jobs=1)
    assert a.key != b.key
    ra = evaluate_rows(a)
    rb = evaluate_rows(b)
    assert set(rb["controller"]) == {"rules", "rules_untuned", "nmpc", "network", "nmpc_replan", "network_replan"}
    static = rb[rb["controller"].isin(["rules", "rules_untuned", "nmpc", "network"])].reset_index(drop=True)
    cols = ["controller", "S_eur", "L_eur", "V_eur", "soft_violation_min"]
    assert static[cols].equals(ra[cols].reset_index(drop=True))  # re-planning off: today's results
    assert (rb[rb["controller"] == "nmpc_replan"]["replans"] == 3).all()  # 60 steps, every 15 min
    gain = b.metrics["0.3"]["replan_gain"]["nmpc"]["S_eur"]["mean"]
    row = rb.set_index("controller")
    assert gain == pytest.approx(row.loc["nmpc_replan", "S_eur"] - row.loc["nmpc", "S_eur"])


def evaluate_rows(res):
    import pandas as pd

    return pd.read_parquet(res.artifacts[0])


def test_replan_period_must_be_a_multiple_of_the_plan_step():
    with pytest.raises(GhcliError, match="replan.every_s"):
        apply_overrides(Config(), {"replan": {"every_s": 1000.0}})
    assert dataclasses.replace(Config()).replan.every_s == 0.0


def test_a_due_replan_is_skipped_while_the_forecast_holds(setup):
    cfg, rec, _, sol, R, C = setup
    held = replace(cfg, "replan", every_s=600.0, min_error=1.0)  # no error reaches 100 %: every re-plan skipped
    a = simulate_day(held, rec, DAY, sol.x, sol.u, C, 0.1, 0, 40, replanner=R)
    b = simulate_day(held, rec, DAY, sol.x, sol.u, C, 0.1, 0, 40)
    assert a.replan["replans"] == 0 and a.replan["replans_skipped"] == 3
    assert np.array_equal(a.result.x, b.result.x) and np.array_equal(a.result.u, b.result.u)


def test_the_tracking_error_trigger_replans_where_the_state_leaves_the_plan(setup):
    cfg, rec, _, sol, R, C = setup
    kept = replace(cfg, "replan", every_s=600.0, min_error=1.0, max_deviation=10.0)  # never 10 band widths off
    a = simulate_day(kept, rec, DAY, sol.x, sol.u, C, 0.1, 0, 40, replanner=R)
    assert a.replan["replans"] == 0 and a.replan["replans_tracking"] == 0 and a.replan["replans_skipped"] == 3
    off = 0.5  # K, half a degree off the plan's temperature at each due step
    kicks = {k: np.array([off, 0.0, 0.0, 0.0]) for k in (10, 20, 30)}  # at each due re-plan
    tight = replace(cfg, "replan", every_s=600.0, min_error=1.0, max_deviation=0.2 / cfg.nmpc.x_scale[0])
    b = simulate_day(tight, rec, DAY, sol.x, sol.u, C, 0.1, 0, 40, replanner=R, kicks=kicks)
    assert b.replan["replans"] == 3 and b.replan["replans_tracking"] == 3 and b.replan["replans_skipped"] == 0
    assert not np.array_equal(b.refs.x_ref, a.refs.x_ref)  # the re-plans start from the kicked states


def test_nmpc_stage_replans_and_plots(runner, small_toml, shared_store, tmp_path):
    from tests.conftest import invoke_json

    cache = str(shared_store.root)  # its compiled solvers are reused
    args = ["nmpc", "--date", "2001-07-10", "--uncertainty", "0.3", "--config", str(small_toml), "--cache-dir", cache]
    static = invoke_json(runner, args)
    png = tmp_path / "day.png"
    re = invoke_json(runner, [*args, "--replan-every", "900", "--plot", str(png)])
    assert static["key"] != re["key"] and "replans" not in static["metrics"]
    assert re["metrics"]["replans"] == 3 and re["metrics"]["replan_failures"] == 0  # 60 steps, every 15 min
    assert png.stat().st_size > 10_000
