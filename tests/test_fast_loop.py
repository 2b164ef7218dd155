"""The fast tier's closed loop: a one-hour plan, the NMPC and an untrained network in the real loop on the
CVODES plant, built in-process in seconds, and the pieces around them (re-planning's forecast, figures,
exports, the runtime's report and the plant-sim's requests).  The full-size versions are the slow tests."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import pytest
import torch

from ghcli.config import Config
from ghcli.control.day import day_inputs
from ghcli.control.loop import run_loop, tracking_rmse
from ghcli.control.network import NetworkController
from ghcli.learning.fit import PolicyNet, weights_of
from ghcli.learning.policy import NumpyPolicy
from ghcli.model.economics import score
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.plants.factory import cvodes_plant
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.solvers.planner import DayPlanner
from ghcli.weather.records import day_weather, load_weather

DATE = dt.date(2001, 6, 15)
N_PLAN, N_LOOP = 12, 60  # one hour: 12 plan steps of 300 s, 60 control steps of 60 s


@pytest.fixture(scope="module")
def hour():
    cfg = Config()
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, n_steps=N_PLAN, start="cold"))
    rec = load_weather("greensboro")
    _, d = day_weather(rec, DATE, cfg.plan.dt, N_PLAN)
    sol = DayPlanner(cfg).solve(np.asarray(cfg.plan.x0, float), d)
    return cfg, rec, sol


def test_one_hour_plan_converges_inside_the_box(hour):
    cfg, _, sol = hour
    b = cfg.bounds
    assert sol.success and sol.x.shape == (N_PLAN + 1, 4) and sol.u.shape == (N_PLAN, 4)
    assert np.all(sol.x[:, :3] >= np.array(b.x_hard_min[:3]) - 1e-6)
    assert np.all(sol.x[:, :3] <= np.array(b.x_hard_max[:3]) + 1e-6)
    assert np.all((sol.u >= -1e-9) & (sol.u <= 1 + 1e-9))


def _loop(cfg, rec, sol, ctrl, level=0.1):
    refs, d_fc, d_act = day_inputs(cfg, rec, DATE, sol.x, sol.u, level, 0, N_LOOP)
    return run_loop(cfg, cvodes_plant(cfg, DATE, 0), ctrl, refs, d_fc, d_act, sol.x[0], N_LOOP), refs


def test_nmpc_tracks_the_hour_and_the_loop_is_reproducible(hour):
    cfg, rec, sol = hour
    res, refs = _loop(cfg, rec, sol, TrackingNmpc(cfg))
    again, _ = _loop(cfg, rec, sol, TrackingNmpc(cfg))
    assert np.array_equal(res.x, again.x) and np.array_equal(res.u, again.u)
    assert np.all((res.u >= 0) & (res.u <= 1))
    rmse = tracking_rmse(res.x, refs.x_ref)
    assert rmse["rmse_T"] < 1.0 and rmse["rmse_C"] < 80.0 and rmse["rmse_RH"] < 5.0
    assert res.info["success"].mean() > 0.9


def test_untrained_network_is_kept_in_the_box_by_its_safety_layer(hour):
    cfg, rec, sol = hour
    torch.manual_seed(0)
    w = weights_of(PolicyNet((8, 8)))
    net = NetworkController(cfg, NumpyPolicy(w), NumpyPolicy(w), True, TrackingNmpc(cfg))
    res, _ = _loop(cfg, rec, sol, net)
    b = cfg.bounds
    assert np.all(np.isfinite(res.x)) and np.all((res.u >= 0) & (res.u <= 1))
    assert np.all(res.x[:, 0] >= b.x_hard_min[0] - 0.5) and np.all(res.x[:, 0] <= b.x_hard_max[0] + 0.5)
    assert res.info["fallback"].dtype == bool and len(res.info["fallback"]) == N_LOOP


def test_a_figure_of_the_hour(hour, tmp_path):
    from ghcli.plots import plot_day

    cfg, rec, sol = hour
    res, _ = _loop(cfg, rec, sol, TrackingNmpc(cfg))
    png = tmp_path / "hour.png"
    plot_day(png, cfg, np.arange(N_LOOP + 1) / 60, {"NMPC": (res.x, res.u)}, None, None, "one hour")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_c_export_of_an_untrained_network_matches_numpy(tmp_path):
    from ghcli.learning.export import compile_c
    from ghcli.toolchain import c_compiler

    torch.manual_seed(1)
    w = weights_of(PolicyNet((6, 6)))
    from ghcli.errors import GhcliError
    from ghcli.learning.export import CPolicy

    if c_compiler() is None:  # without one the C export says so (CI installs gcc, so the numbers are checked)
        with pytest.raises(GhcliError, match="no C compiler"):
            compile_c(w, tmp_path)
        return
    lib = compile_c(w, tmp_path)

    c, ref = CPolicy(lib), NumpyPolicy(w)
    x = np.random.default_rng(0).normal(size=(20, 16)) * 10 + 50
    assert np.allclose([c(v) for v in x], [ref(v) for v in x], atol=1e-5)


def test_plant_sim_requests_are_what_the_runtime_reads():
    from ghcli.control.protocol import parse_request
    from stages.plant_sim import measurement

    x, d = np.array([19.123456789, 612.5, 71.25, 1.0123]), np.array([11.5, 421.0, 7.25, 123.4])
    m = parse_request(measurement(dt.datetime(2001, 6, 15, 1, 2), x, d), 415.0)
    assert np.array_equal(m.x, x) and np.array_equal(m.d, d) and m.time == dt.datetime(2001, 6, 15, 1, 2)


def test_a_runs_report_scores_its_log_as_evaluate_does(hour, tmp_path):
    from ghcli.control.runlog import RunLog, report
    from ghcli.store.artifacts import Store

    cfg, rec, sol = hour
    res, _ = _loop(cfg, rec, sol, TrackingNmpc(cfg))
    store = Store(tmp_path / "cache")
    log = RunLog.create(store, "hour", {"controller": "nmpc"})
    for k in range(N_LOOP):
        row = {"index": k, "time": f"{DATE}T00:{k:02d}:00", "day": DATE.isoformat(), "step": k,
               **{n: float(res.x[k, j]) for j, n in enumerate(STATE_NAMES)},
               **{n: float(res.u[k, j]) for j, n in enumerate(INPUT_NAMES)},
               "source": "nmpc", "error": "", "answer_ms": 1.0}
        log.append(k, row)
    log.close()
    rep = report(store, "hour", cfg)["days"][DATE.isoformat()]
    want = score(res.x[:N_LOOP], res.u[:N_LOOP - 1], cfg.nmpc.dt, cfg)
    assert rep["S_eur"] == pytest.approx(want["S_eur"]) and rep["steps"] == N_LOOP
    assert rep["sources"] == {"nmpc": N_LOOP}


def test_control_refuses_a_short_token(tmp_path):
    from ghcli.errors import GhcliError
    from stages.control.serve import read_token

    f = tmp_path / "t"
    f.write_text("short")
    with pytest.raises(GhcliError, match="at least 16"):
        read_token(str(f))
    import stages.dagger  # noqa: F401  (DAgger's labeller runs in the slow tests; here it must import)
