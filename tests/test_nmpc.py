"""The tracking NMPC and the closed loop."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from ghcli.config import Config
from ghcli.control.day import day_inputs
from ghcli.control.loop import run_loop
from ghcli.plants.cvodes import CvodesPlant
from ghcli.solvers.factories import planner
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.weather.records import load_weather
from tests.regen_golden import DATE, GOLDEN, golden_loop

pytestmark = pytest.mark.slow  # solves NLPs or runs closed loops


def test_golden_closed_loop():
    """40 steps against tests/data/nmpc_golden.parquet (regenerate: python -m tests.regen_golden)."""
    got, want = golden_loop(), pd.read_parquet(GOLDEN)
    assert_allclose(got[["T", "C", "RH", "B"]].to_numpy(), want[["T", "C", "RH", "B"]].to_numpy(), rtol=0, atol=1e-5)
    assert_allclose(got[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy(), want[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy(),
                    rtol=0, atol=1e-5)


@pytest.fixture(scope="module")
def day():
    cfg = Config()
    rec = load_weather("greensboro")
    from ghcli.weather.records import day_weather

    _, d = day_weather(rec, DATE, cfg.plan.dt, cfg.plan.n_steps)
    sol = planner(cfg).solve(np.asarray(cfg.plan.x0, float), d)
    return cfg, rec, sol


def test_forced_failure_takes_fallback(day):
    cfg, rec, sol = day
    refs, d_fc, d_act = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.0, 0, 20)
    d_fc = d_fc.copy()
    d_fc[8] = np.nan  # a broken forecast sample inside the horizon of steps 4..7 (step 8 measures d)
    res = run_loop(cfg, CvodesPlant(cfg.model, 60), TrackingNmpc(cfg), refs, d_fc, d_act, sol.x[0], 20)
    failed = ~res.info["success"]
    assert failed[4:8].all() and not failed[:4].any() and not failed[8:].any()
    assert res.info["fallback"][4:8].all() and not res.info["fallback"][8:].any()
    assert np.all((res.u >= 0) & (res.u <= 1)) and np.all(np.isfinite(res.x))


@pytest.fixture(scope="module")
def compiled_nmpc(tmp_path_factory):
    from ghcli.solvers.factories import nmpc_library
    from ghcli.store.artifacts import Store

    return nmpc_library(Config(), Store(tmp_path_factory.mktemp("store")))


@pytest.mark.parametrize("max_iter", [50, 2])
def test_compiled_nmpc_applies_the_interpreted_inputs(day, compiled_nmpc, max_iter):
    """The sqpmethod compiled to C (ghcli.solvers.compiled) takes the interpreted solver's iterates: the same inputs
    and the same success flags, also when solves fail (an iteration limit of 2 makes many fail)."""
    cfg, rec, sol = day
    cfg = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_iter=max_iter))
    from ghcli.solvers.factories import nmpc_library
    from ghcli.store.artifacts import Store

    lib = compiled_nmpc if max_iter == 50 else nmpc_library(cfg, Store(compiled_nmpc.parents[2]))
    assert lib is not None
    refs, d_fc, d_act = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.2, 0, 60)
    a = run_loop(cfg, CvodesPlant(cfg.model, 60), TrackingNmpc(cfg), refs, d_fc, d_act, sol.x[0], 60)
    b = run_loop(cfg, CvodesPlant(cfg.model, 60), TrackingNmpc(cfg, library=lib), refs, d_fc, d_act, sol.x[0], 60)
    assert_allclose(b.u, a.u, rtol=0, atol=1e-8)
    assert np.array_equal(a.info["success"], b.info["success"])
    assert (~a.info["success"]).any() == (max_iter == 2)  # the iteration limit does make solves fail


def test_nmpc_without_a_compiler_runs_in_process_with_a_notice(monkeypatch, tmp_path):
    from ghcli.solvers import compiled
    from ghcli.solvers.factories import tracking_nmpc
    from ghcli.store.artifacts import Store

    monkeypatch.setattr(compiled, "c_compiler", lambda: None)
    notes: list[str] = []
    cfg = dataclasses.replace(Config(), nmpc=dataclasses.replace(Config().nmpc, q=99.0))  # a fresh cache entry
    ctrl = tracking_nmpc(cfg, Store(tmp_path / "s"), notes.append)
    assert not ctrl.compiled and len(notes) == 1 and "no C compiler" in notes[0]
    assert not (tmp_path / "s" / "solver").exists()


def test_ipopt_and_sqp_agree(day):
    cfg, rec, sol = day
    refs, d_fc, d_act = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.1, 0, 15)
    runs = {}
    for solver in ("sqp", "ipopt"):
        c = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, solver=solver))
        runs[solver] = run_loop(c, CvodesPlant(c.model, 60), TrackingNmpc(c), refs, d_fc, d_act, sol.x[0], 15)
    assert_allclose(runs["sqp"].u, runs["ipopt"].u, atol=2e-3)


def test_nmpc_stage_tracks_and_is_reproducible(runner, tmp_path):
    from tests.conftest import invoke_json

    toml = tmp_path / "c.toml"
    toml.write_text("[dataset]\nsteps_per_day = 180\n")
    args = ["nmpc", "--date", "2001-07-15", "--uncertainty", "0", "--config", str(toml)]
    a = invoke_json(runner, [*args, "--cache-dir", str(tmp_path / "a")])
    # a second store with only the compiled solvers of the first (compiling them again costs 30 s):
    # weather, plan and closed loop computed afresh
    shutil.copytree(tmp_path / "a", tmp_path / "b", ignore=lambda d,
                    names: [n for n in names if n in ("weather", "plan", "nmpc")])
    assert not (tmp_path / "b" / "plan").exists() and (tmp_path / "b" / "solver").is_dir()
    b = invoke_json(runner, [*args, "--cache-dir", str(tmp_path / "b")])
    assert not b["cached"]
    m = a["metrics"]
    assert m["steps"] == 180 and m["failures"] == 0
    assert m["rmse_T"] < 0.5 and m["rmse_C"] < 30 and m["rmse_RH"] < 3
    assert {"solve_ms_mean", "solve_ms_sd", "solve_ms_median", "solve_ms_p95", "S_eur", "L_eur", "V_eur",
            "hard_violation_min"} <= set(m)
    assert a["key"] == b["key"]
    ta, tb = pd.read_parquet(a["artifacts"][0]), pd.read_parquet(b["artifacts"][0])
    cols = [c for c in ta.columns if c not in ("solver_ms", "wall_ms")]
    pd.testing.assert_frame_equal(ta[cols], tb[cols])
    c = invoke_json(
        runner,
        ["nmpc", "--date", "2001-07-15", "--uncertainty", "0.2", "--seed", "3", "--config", str(toml), "--cache-dir",
         str(tmp_path / "a")],
    )
    assert c["key"] != a["key"]


def test_soft_band_weight_drives_a_state_back_into_the_band(day):
    """``nmpc.c_soft`` (the band check's fallback NMPC): handed a state 1.5 K above the soft band, a heavier
    weight predicts less time above it over the horizon; at 0 (the paper's NMPC) no soft slacks are built."""
    from ghcli.control.day import day_inputs

    cfg, rec, sol = day
    refs, d_fc, _ = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.0, 0, 700)
    N, k, hi = cfg.nmpc.n_horizon, 600, cfg.bounds.x_soft_max[0]
    x = refs.x_ref[k].copy()
    x[0] = hi + 1.5
    excess, sizes = [], []
    for c_soft in ((0.0,) * 3, (100.0,) * 3, (1e3,) * 3):
        n = TrackingNmpc(dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, c_soft=c_soft)))
        step = n.step(x, refs.x_ref[k : k + N + 1], refs.u_ref[k : k + N], d_fc[k : k + N])
        assert step.success
        T = n.w_layout.view(n._w, "X")[1:, 0] * cfg.nmpc.x_scale[0]
        excess.append(float(np.sum(np.maximum(T - hi, 0.0))))
        sizes.append(("Ss" in n.w_layout, "soft" in n.g_layout))
    assert sizes == [(False, False), (True, True), (True, True)]
    assert excess[0] > excess[1] > excess[2], excess


def test_per_state_and_per_input_weights(day):
    """``nmpc.q_states`` 0 on RH: the RH reference no longer moves the inputs (RH is left to the soft band),
    while with Q = q I it does; ``nmpc.r_inputs`` large on u_Qc: the cooler stays nearer its reference."""
    cfg, rec, sol = day
    refs, d_fc, _ = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.0, 0, 700)
    N, k = cfg.nmpc.n_horizon, 600
    xref, uref, d = refs.x_ref[k : k + N + 1], refs.u_ref[k : k + N], d_fc[k : k + N]

    def first_u(x: np.ndarray, xr: np.ndarray, **weights: tuple[float, ...]) -> np.ndarray:
        n = TrackingNmpc(dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, **weights)))
        step = n.step(x, xr, uref, d)
        assert step.success
        return step.u

    x = xref[0].copy()
    moved = xref.copy()
    moved[:, 2] -= 8.0  # an RH reference 8 % lower, still inside the band
    plain = [first_u(x, r) for r in (xref, moved)]
    zone = [first_u(x, r, q_states=(1.0, 1.0, 0.0, 1.0), c_soft=(1e3, 0.0, 150.0)) for r in (xref, moved)]
    assert np.abs(plain[0] - plain[1]).max() > 1e-3
    assert np.abs(zone[0] - zone[1]).max() < 1e-6
    hot = x.copy()
    hot[0] += 0.5  # 0.5 K above the reference, inside the band: cooling more than planned helps
    dev = [abs(first_u(hot, xref, r_inputs=r)[3] - uref[0, 3]) for r in ((1.0,) * 4, (1.0, 1.0, 1.0, 100.0))]
    assert dev[0] > 1e-3 and dev[1] < dev[0] / 5, dev


def test_soft_margin_backs_off_from_the_band_edge(day):
    """``nmpc.soft_margin``: a state and reference 0.2 K inside the band's upper edge are left alone by the
    soft slacks without a margin and pulled down with one of 0.5 K."""
    cfg, rec, sol = day
    refs, d_fc, _ = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.0, 0, 700)
    N, k, hi = cfg.nmpc.n_horizon, 600, cfg.bounds.x_soft_max[0]
    xref = refs.x_ref[k : k + N + 1].copy()
    xref[:, 0] = hi - 0.2
    x = xref[0].copy()
    ends = []
    for margin in ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0)):
        n = TrackingNmpc(dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, c_soft=(1e3, 0.0, 0.0),
                                                                          soft_margin=margin)))
        assert n.step(x, xref, refs.u_ref[k : k + N], d_fc[k : k + N]).success
        ends.append(float(n.w_layout.view(n._w, "X")[-1, 0] * cfg.nmpc.x_scale[0]))
    assert ends[1] < ends[0] - 0.05, ends


def test_a_vanishing_step_at_a_feasible_point_is_taken_with_accept_small_step(day, compiled_nmpc):
    """Zone-tracking NMPC on a plant with a cover 30 % more conductive and 50 % leakier, at 30 % forecast error:
    a solve stops on a vanishing SQP step.  Without ``nmpc.accept_small_step`` it is a failure and the shifted
    solution is applied; with it the solve counts and no fallback is taken there.  The compiled solver reports
    the same steps (its return value 2) as the in-process one."""
    from ghcli.solvers.factories import nmpc_library
    from ghcli.solvers.nmpc import SMALL_STEP_STATUS
    from ghcli.store.artifacts import Store

    cfg, rec, sol = day
    zone = dataclasses.replace(cfg.nmpc, c_soft=(1e3, 0.0, 150.0), q_states=(1.0, 1.0, 0.0, 1.0),
                               r_inputs=(1.0, 1.0, 1.0, 100.0))
    plant = dataclasses.replace(cfg.model, k_U=cfg.model.k_U * 1.3, k_leak=cfg.model.k_leak * 1.5)
    n = 440
    refs, d_fc, d_act = day_inputs(cfg, rec, DATE, sol.x, sol.u, 0.3, 0, n)
    runs = {}
    for accept in (False, True):
        c = dataclasses.replace(cfg, nmpc=dataclasses.replace(zone, accept_small_step=accept))
        runs[accept] = run_loop(c, CvodesPlant(plant, 60), TrackingNmpc(c), refs, d_fc, d_act, sol.x[0], n)
    small = np.flatnonzero(runs[False].info["status"] == SMALL_STEP_STATUS)
    assert small.size > 0
    first = small[0]
    assert runs[False].info["fallback"][small].all() and not runs[False].info["success"][small].any()
    assert runs[True].info["status"][first] == SMALL_STEP_STATUS
    assert runs[True].info["success"][first] and not runs[True].info["fallback"][first]
    assert_allclose(runs[True].u[:first], runs[False].u[:first], rtol=0, atol=0)  # the same loop up to there
    c = dataclasses.replace(cfg, nmpc=dataclasses.replace(zone, accept_small_step=True))
    lib = nmpc_library(c, Store(compiled_nmpc.parents[2]))
    assert lib is not None
    comp = run_loop(c, CvodesPlant(plant, 60), TrackingNmpc(c, library=lib), refs, d_fc, d_act, sol.x[0], first + 1)
    assert comp.info["status"][first] == SMALL_STEP_STATUS and comp.info["success"][first]
    assert_allclose(comp.u, runs[True].u[: first + 1], rtol=0, atol=1e-8)
