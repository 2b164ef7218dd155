"""Closed-loop comparison NMPC vs network."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from stages import evaluate


@pytest.fixture(scope="module")
def result(small_ctx, small_policy):
    return evaluate.run(small_ctx, [0.01, 0.1])


def test_table_and_s_equals_v_minus_l(result):
    runs = pd.read_parquet(result.artifacts[0])
    assert len(runs) == 2 * 2  # 2 levels x 1 day x 2 controllers
    np.testing.assert_array_equal(runs["S_eur"], runs["V_eur"] - runs["L_eur"])
    for level in ("0.01", "0.1"):
        for name in ("nmpc", "network"):
            s = result.metrics[level][name]
            assert {"S_eur", "L_eur", "V_eur", "step_ms_mean", "step_ms_sd", "hard_violation_min",
                    "soft_violation_min", "fallbacks"} <= set(s)
        assert result.metrics[level]["speedup"] > 1
    md = open(result.artifacts[2]).read()
    assert "| 1 % | nmpc |" in md and "| 10 % | network |" in md


def test_same_seed_same_table(small_ctx, small_policy, result):
    shutil.rmtree(small_ctx.store.path("evaluate", result.key))
    again = evaluate.run(small_ctx, [0.01, 0.1])
    assert not again.cached and again.key == result.key
    a, b = pd.read_parquet(result.artifacts[0]), pd.read_parquet(again.artifacts[0])
    cols = [c for c in a.columns if "ms" not in c]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def test_safety_layer_catches_a_nonsense_network(small_ctx, small_policy):
    def all_heat(w):
        return np.array([0.0, 0.0, 1.0, 0.0])

    import dataclasses

    no_safety = dataclasses.replace(small_ctx, config=dataclasses.replace(
        small_ctx.config, evaluate=dataclasses.replace(small_ctx.config.evaluate, safety=False)))
    on = evaluate.run(small_ctx, [0.01], date="2001-07-20", policy_override=all_heat)
    off = evaluate.run(no_safety, [0.01], date="2001-07-20", policy_override=all_heat)
    net_on, net_off = on.metrics["0.01"]["network"], off.metrics["0.01"]["network"]
    assert net_on["fallbacks"] > 0 and net_off["fallbacks"] == 0
    assert net_off["hard_violation_min"] > 0 and net_on["hard_violation_min"] < net_off["hard_violation_min"]


def test_cli_json(runner, small_ctx, small_policy, small_toml):
    from tests.conftest import invoke_json

    out = invoke_json(runner, ["evaluate", "--uncertainty", "0.1", "--config", str(small_toml),
                               "--cache-dir", str(small_ctx.store.root)])
    assert out["stage"] == "evaluate" and len(out["artifacts"]) == 4
    assert set(out["metrics"]["0.1"]) >= {"nmpc", "network", "paired_S_diff_eur"}
