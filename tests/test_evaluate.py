"""Closed-loop comparison NMPC vs network."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from stages import pipeline

pytestmark = pytest.mark.slow  # solves NLPs or runs closed loops


@pytest.fixture(scope="module")
def result(small_ctx, small_policy):
    return pipeline.evaluation(small_ctx, [0.01, 0.1])


def test_table_and_s_equals_v_minus_l(result):
    runs = pd.read_parquet(result.artifacts[0])
    assert len(runs) == 2 * 4  # 2 levels x 1 day x 4 controllers (the rules tuned and as written, NMPC, network)
    assert set(runs["controller"]) == {"rules", "rules_untuned", "nmpc", "network"}
    # every run's S, L and V recomputed from its trajectory, independently of ghcli.economics
    from ghcli.config import Config

    cfg = Config()  # the small test configuration changes no model or price
    p, e, b = cfg.model, cfg.economics, cfg.bounds
    A, h = p.k_A_gh, cfg.nmpc.dt / 3600
    tr = pd.read_parquet(result.artifacts[1])
    for (level, name), g in tr.groupby(["uncertainty", "controller"]):
        u = g[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy()
        xn = g[["T_next", "C_next", "RH_next"]].to_numpy()
        out = np.maximum(np.array(b.x_soft_min) - xn, 0) + np.maximum(xn - np.array(b.x_soft_max), 0)
        L = (
            e.p_E * h * A / 1000 * (p.P_v_max * u[:, 0] + p.P_h_max / e.COP_h * u[:, 2] + p.P_c_max / e.COP_c * u[:, 3])
            + e.p_C * u[:, 1] * p.C_max_area * A * cfg.nmpc.dt / 1000
            + h * A * out @ [e.c_T, e.c_C, e.c_RH]
        ).sum()
        V = e.p_y * e.k_B_fruit * A * (g["B_next"].iloc[-1] - g["B"].iloc[0])
        row = runs[(runs["uncertainty"] == level) & (runs["controller"] == name)].iloc[0]
        assert row["L_eur"] == pytest.approx(L, rel=1e-9) and row["V_eur"] == pytest.approx(V, rel=1e-9, abs=1e-9)
        assert row["S_eur"] == pytest.approx(V - L, rel=1e-9, abs=1e-9)
    for level in ("0.01", "0.1"):
        for name in ("rules", "rules_untuned", "nmpc", "network"):
            s = result.metrics[level][name]
            assert {"S_eur", "L_eur", "V_eur", "step_ms_mean", "step_ms_sd", "hard_violation_min", "soft_violation_min",
                    "fallbacks"} <= set(s)
    md = open(result.artifacts[2]).read()
    assert "| 1 % | nmpc |" in md and "| 10 % | network |" in md and "| 1 % | rules |" in md
    assert "| 1 % | rules_untuned |" in md
    assert set(result.metrics["0.01"]["paired_vs_rules"]) == {"nmpc", "network", "rules_untuned"}


def test_same_seed_same_table(small_ctx, small_policy, result):
    shutil.rmtree(small_ctx.store.path("evaluate", result.key))
    again = pipeline.evaluation(small_ctx, [0.01, 0.1])
    assert not again.cached and again.key == result.key
    a, b = pd.read_parquet(result.artifacts[0]), pd.read_parquet(again.artifacts[0])
    cols = [c for c in a.columns if "ms" not in c]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def test_actuator_minimum_for_both_controllers(small_ctx, small_policy, result):
    import dataclasses

    cols = ["u_V", "u_C", "u_Qh", "u_Qc"]
    assert small_ctx.config.evaluate.min_input == 0  # the default: raw commands
    u_min = 0.05
    on_ctx = dataclasses.replace(
        small_ctx,
        config=dataclasses.replace(small_ctx.config,
                                   evaluate=dataclasses.replace(small_ctx.config.evaluate, min_input=u_min)),
    )
    on = pipeline.evaluation(on_ctx, [0.01, 0.1])
    assert on.key != result.key
    tr = pd.read_parquet(on.artifacts[1])
    for name in ("rules", "nmpc", "network"):
        u = tr[tr["controller"] == name][cols].to_numpy()
        assert np.all((u == 0) | (u >= u_min)), name  # nothing below the actuator minimum is applied
    u0 = pd.read_parquet(result.artifacts[1])[cols].to_numpy()
    assert np.any((u0 > 0) & (u0 < u_min))  # the raw commands do go below it, so the check above could fail
    assert "Actuator minimum (both controllers): commands below 0.05" in open(on.artifacts[2]).read()


def test_safety_layer_catches_a_nonsense_network(small_ctx, small_policy):
    def all_heat(w):
        return np.array([0.0, 0.0, 1.0, 0.0])

    import dataclasses

    def ctx_with(**ev):
        return dataclasses.replace(
            small_ctx,
            config=dataclasses.replace(small_ctx.config, evaluate=dataclasses.replace(small_ctx.config.evaluate, **ev)),
        )

    on = pipeline.evaluation(ctx_with(guard=False, band=False), [0.01], date="2001-07-20", policy_override=all_heat)
    off = pipeline.evaluation(ctx_with(guard=False, safety=False, band=False), [0.01], date="2001-07-20",
                              policy_override=all_heat)
    net_on, net_off = on.metrics["0.01"]["network"], off.metrics["0.01"]["network"]
    assert net_on["fallbacks"] > 0 and net_off["fallbacks"] == 0
    assert net_off["hard_violation_min"] > 0 and net_on["hard_violation_min"] < net_off["hard_violation_min"]
    # the guard (on by default) hands the states the heating drives into, which training never saw, to the
    # NMPC before the safety layer has to
    guarded = pipeline.evaluation(ctx_with(safety=False, band=False), [0.01], date="2001-07-20",
                                  policy_override=all_heat)
    net_g = guarded.metrics["0.01"]["network"]
    assert net_g["guard_fallbacks"] > 0 and net_g["fallbacks"] == 0
    assert net_g["hard_violation_min"] < net_off["hard_violation_min"]
    # the band check hands the steps that would leave the soft band to the NMPC, counted apart
    band = pipeline.evaluation(ctx_with(guard=False, safety=False, band=True), [0.01], date="2001-07-20",
                               policy_override=all_heat)
    net_b = band.metrics["0.01"]["network"]
    assert net_b["band_fallbacks"] > 0 and net_b["fallbacks"] == 0 and net_b["guard_fallbacks"] == 0
    assert net_b["soft_violation_min"] < net_off["soft_violation_min"]


def test_cli_json(runner, small_ctx, small_policy, small_toml):
    from tests.conftest import invoke_json

    out = invoke_json(
        runner,
        ["evaluate", "--uncertainty", "0.1", "--config", str(small_toml), "--cache-dir", str(small_ctx.store.root)],
    )
    assert out["stage"] == "evaluate" and len(out["artifacts"]) == 5  # runs, trajectories, results, tuned rules
    assert set(out["metrics"]["0.1"]) >= {"nmpc", "network", "paired_S_diff_eur"}


def test_whole_pipeline_on_a_users_epw(runner, small_toml, tmp_path):
    """--weather FILE reaches every stage: dataset, DAgger, training and evaluation all record that file's key."""
    import json

    from ghcli.weather.records import load_weather
    from stages import weather as weather_stage
    from stages.cli import app
    from tests.conftest import invoke_json
    from tests.epw import write_epw

    rec = load_weather("greensboro")
    data = rec.data.copy()
    data["T_out"] = data["T_out"] - 8.0  # a colder climate than the default
    epw = write_epw(data, tmp_path / "cold.epw")
    cache = tmp_path / "c"
    out = invoke_json(
        runner,
        ["evaluate", "--weather", str(epw), "--start", "12-01", "--months", "0.1", "--days", "1", "--uncertainty",
         "0.1", "--config", str(small_toml), "--cache-dir", str(cache)],
    )
    from ghcli.config import load_config
    from ghcli.store.artifacts import Store
    from ghcli.store.context import RunContext

    ctx = RunContext(config=load_config(small_toml), store=Store(cache), quiet=True)
    user = load_weather(str(epw))
    want = weather_stage.key(ctx, user, 300)
    assert want != weather_stage.key(ctx, rec, 300)
    metas = [json.loads(p.read_text()) for p in cache.glob("*/*/meta.json")]
    stages_seen = {m["stage"] for m in metas}
    assert {"plan", "shard", "generate", "train", "evaluate"} <= stages_seen
    assert "solver" in stages_seen  # the planner, compiled once into the store (it reads no weather)
    for m in metas:
        if m["stage"] not in ("weather", "solver"):
            assert m["payload"]["weather_key"] == want, m["stage"]
    assert all(m["payload"]["date"].startswith("2001-12") for m in metas if m["stage"] in ("plan", "shard"))
    assert out["metrics"]["0.1"]["network"]["runs"] == 1
    res = runner.invoke(
        app,
        ["evaluate", "--weather", str(epw), "--start", "12-01", "--months", "0.1", "--days", "1", "--uncertainty",
         "0.1", "--config", str(small_toml), "--cache-dir", str(cache)],
    )
    assert res.exit_code == 0 and "(cached)" in res.stdout and "on cold.epw" in res.stdout


def test_network_in_another_climate(runner, small_ctx, small_policy, small_toml):
    """--model KEY --weather OTHER: the Greensboro network, not retrained, on Bleiswijk days; the table says so."""
    from stages.cli import app
    from tests.conftest import invoke_json

    args = ["evaluate", "--model", small_policy.key[:10], "--weather", "bleiswijk", "--days", "2", "--uncertainty",
            "0.01", "--config", str(small_toml), "--cache-dir", str(small_ctx.store.root)]
    out = invoke_json(runner, args)
    runs = pd.read_parquet(out["artifacts"][0])
    assert sorted(runs["date"].unique()) == ["2009-10-20", "2010-02-07"]  # spread over the whole record
    import json

    meta = json.loads((small_ctx.store.root / "evaluate" / out["key"] / "meta.json").read_text())
    assert meta["payload"]["trained_on"] == "greensboro" and meta["payload"]["weather"] == "bleiswijk"
    assert out["metrics"]["trained_on"] == "greensboro" and out["metrics"]["weather"] == "bleiswijk"
    res = runner.invoke(app, args, env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    assert "on bleiswijk, network trained on greensboro" in res.stdout
    table = res.stdout.split("artifact:")[0]
    assert "…" not in table and max(len(line) for line in table.splitlines()) <= 80, table
    assert "[ms]" in table and "[EUR/day" in table  # units are not eaten as markup


def test_model_at_home_uses_its_held_out_days(runner, small_ctx, small_policy, small_toml):
    from tests.conftest import invoke_json

    out = invoke_json(
        runner,
        ["evaluate", "--model", small_policy.key, "--uncertainty", "0.01", "--config", str(small_toml), "--cache-dir",
         str(small_ctx.store.root)],
    )
    assert out["metrics"]["dates"] == small_policy.meta["metrics"]["test_days"][:1]
    assert out["metrics"]["trained_on"] == out["metrics"]["weather"] == "greensboro"


def test_a_subset_of_controllers_trains_nothing(runner, small_toml, tmp_path):
    """--controllers rules,nmpc on an empty store: no dataset, no network, only those rows (the rules tuned)."""
    from tests.conftest import invoke_json

    store = tmp_path / "store"
    out = invoke_json(runner, ["evaluate", "--controllers", "rules,nmpc", "--uncertainty", "0.01", "--config",
                               str(small_toml), "--cache-dir", str(store), "--jobs", "1"])
    assert not (store / "generate").exists() and not (store / "train").exists()
    runs = pd.read_parquet(out["artifacts"][0])
    assert set(runs["controller"]) == {"rules", "rules_untuned", "nmpc"}
    assert "network" not in out["metrics"]["0.01"] and "paired_S_diff_eur" not in out["metrics"]["0.01"]
    assert set(out["metrics"]["0.01"]["paired_vs_rules"]) == {"rules_untuned", "nmpc"}
    # the NMPC alone: the rules are not tuned either, and the key differs
    alone = invoke_json(runner, ["evaluate", "--controllers", "nmpc", "--uncertainty", "0.01", "--config",
                                 str(small_toml), "--cache-dir", str(tmp_path / "alone"), "--jobs", "1"])
    assert not (tmp_path / "alone" / "tune").exists() and alone["key"] != out["key"]
    assert set(pd.read_parquet(alone["artifacts"][0])["controller"]) == {"nmpc"}
    nmpc = runs[runs["controller"] == "nmpc"]["S_eur"].to_numpy()
    assert pd.read_parquet(alone["artifacts"][0])["S_eur"].to_numpy() == pytest.approx(nmpc, abs=0)  # same run

