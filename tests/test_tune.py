"""The tuned rules (``ghcli tune``): CMA-ES over each month's set-points on days the evaluation never uses."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json

import numpy as np
import pandas as pd
import pytest

from ghcli.control.rules import RuleSettings
from ghcli.evaluation import tuning
from ghcli.store.artifacts import Store
from stages import pipeline
from stages import tune as tune_stage
from stages.cli import app


def test_set_points_round_trip_and_stay_in_their_box(small_cfg):
    base = RuleSettings.inside_band(small_cfg)
    lo, hi = tuning.box(small_cfg)
    assert np.all(lo < hi)
    z = tuning.to_unit(small_cfg, base)
    assert np.all((z >= 0) & (z <= 1))
    back = tuning.to_settings(small_cfg, z, base)
    for n in tuning.NAMES:  # the rules as written are inside the box, so they come back unchanged
        assert getattr(back, n) == pytest.approx(getattr(base, n), abs=1e-9), n
    far = tuning.to_settings(small_cfg, np.full(len(tuning.NAMES), 7.0), base)  # clipped to the box's top
    assert [getattr(far, n) for n in tuning.NAMES] == pytest.approx(list(hi))


def test_tuning_days_avoid_test_and_evaluated_days(small_ctx):
    from ghcli.weather.records import cached_record

    w = small_ctx.config.weather
    rec = cached_record(w.source, w.co2_out_ppm, w.max_gap_s)
    evaluated = [dt.date(2001, 7, 15), dt.date(2001, 8, 10)]
    july = [dt.date(2001, 7, d) for d in range(1, 32)]
    test = {d.isoformat() for d in july[::2]}  # every other July day is a test day
    val = {"2001-07-04", "2001-07-20"}
    ctx = dataclasses.replace(small_ctx, config=dataclasses.replace(
        small_ctx.config, tune=dataclasses.replace(small_ctx.config.tune, days=3)))
    days = tune_stage.tuning_days(ctx, rec, val, test, evaluated)
    assert sorted(days) == [7, 8]
    for month, ds in days.items():
        assert len(ds) == 3 and all(d.month == month for d in ds)
        assert not ({d.isoformat() for d in ds} & test) and not (set(ds) & set(evaluated))
    assert {"2001-07-04", "2001-07-20"} <= {d.isoformat() for d in days[7]}  # validation days first


@pytest.mark.slow  # closed-loop days of the rules
def test_tuned_rules_never_lose_to_the_rules_as_written_and_reproduce(runner, small_ctx, small_policy, small_toml,
                                                                      tmp_path):
    args = ["tune", "--config", str(small_toml), "--json"]
    first = runner.invoke(app, [*args, "--cache-dir", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    a = json.loads(first.stdout)
    assert a["stage"] == "tune" and not a["cached"] and a["metrics"]["months"] >= 1
    table = pd.read_parquet(a["artifacts"][0])
    # the rules as written are the search's first candidate, so the best is at least as good on the tuning days
    assert np.all(table["S_tuned"] >= table["S_untuned"])
    assert set(tuning.NAMES) <= set(table.columns)
    lo, hi = tuning.box(small_ctx.config)
    assert np.all(table[list(tuning.NAMES)].to_numpy() >= lo - 1e-9)
    assert np.all(table[list(tuning.NAMES)].to_numpy() <= hi + 1e-9)
    history = pd.read_parquet(a["artifacts"][1])
    assert len(history) == len(table) * small_ctx.config.tune.generations
    # the evaluation of the configured network tunes on the same days (so finds this tuning's key), and
    # those are never a day it evaluates
    ev = pipeline.evaluation(small_ctx, [0.01])
    evaluated = set(ev.metrics["dates"])
    tuned_on = {d for ds in a["metrics"]["days"].values() for d in ds}
    assert evaluated and not (tuned_on & evaluated)
    assert ev.metrics["tuned_rules"] == a["metrics"]["tuned_rules"]
    assert any(a["key"] in f for f in ev.artifacts)  # evaluate used this tuning, not another
    again = runner.invoke(app, [*args, "--cache-dir", str(tmp_path / "a")])
    assert json.loads(again.stdout)["cached"] and json.loads(again.stdout)["key"] == a["key"]
    # another store, two worker processes: the same key and the same set-points to the bit
    other = runner.invoke(app, [*args, "--cache-dir", str(tmp_path / "b"), "--jobs", "2"])
    b = json.loads(other.stdout)
    assert b["key"] == a["key"] and not b["cached"]
    pd.testing.assert_frame_equal(table, pd.read_parquet(b["artifacts"][0]))


@pytest.mark.slow
def test_tuning_on_a_dask_cluster_on_loopback(small_ctx, tmp_path):
    from dask.distributed import LocalCluster

    ctx = dataclasses.replace(small_ctx, store=Store(tmp_path / "local"))
    local = pipeline.tuning(ctx)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        ctx = dataclasses.replace(small_ctx, store=Store(tmp_path / "dask"))
        remote = pipeline.tuning(ctx, backend="dask", address=cluster.scheduler_address)
    assert remote.key == local.key and remote.metrics["tuned_rules"] == local.metrics["tuned_rules"]


@pytest.mark.parametrize(("extra", "message"), [(["--jobs", "0"], "--jobs"), (["--backend", "ray"], "--backend"),
                                                 (["--backend", "dask"], "--address")])
def test_bad_options_exit_2(runner, small_toml, tmp_path, extra, message):
    res = runner.invoke(app, ["tune", "--config", str(small_toml), "--cache-dir", str(tmp_path), *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "tune").exists()


def test_tuning_off_is_refused(runner, tmp_path):
    cfg = tmp_path / "off.toml"
    cfg.write_text("[tune]\nrules = false\n")
    res = runner.invoke(app, ["tune", "--config", str(cfg), "--cache-dir", str(tmp_path / "s")])
    assert res.exit_code == 2 and "tune.rules is off" in res.output


@pytest.mark.parametrize(("value", "message"), [("rules,foo", "unknown controller foo"),
                                                (",", "must name at least one"), ("", "must name at least one")])
def test_bad_controller_subsets_exit_2(runner, tmp_path, value, message):
    res = runner.invoke(app, ["evaluate", "--controllers", value, "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


@pytest.mark.slow
def test_a_tuning_day_scores_as_evaluate_reports_it(small_ctx, small_policy):
    """The rules as written, scored by the tuning on an evaluated day, give that day's rules_untuned S to the
    bit: the search maximises the S the tables report."""
    from ghcli.weather.records import with_absolute_source

    ev = pipeline.evaluation(small_ctx, [0.01])
    runs = pd.read_parquet(ev.artifacts[0])
    row = runs[runs["controller"] == "rules_untuned"].iloc[0]
    cfg = with_absolute_source(small_ctx.config)
    s = tuning.rules_day_s(cfg, str(small_ctx.store.root.resolve()), dt.date.fromisoformat(row["date"]),
                           RuleSettings.inside_band(cfg), 0.01, int(row["draw"]))
    assert s == row["S_eur"]


@pytest.mark.slow
def test_naming_the_network_tunes_on_the_same_validation_days(small_ctx, small_policy):
    """evaluate --model KEY on the network's own record tunes on its validation days, as evaluate without it."""
    plain = pipeline.tuning(small_ctx)
    named = pipeline.tuning(small_ctx, model=small_policy.key)
    assert named.key == plain.key and named.metrics["days"] == plain.metrics["days"]
    val, test = tune_stage.split_of(small_ctx, pipeline.season(small_ctx)[1])
    tuned_on = {d for ds in named.metrics["days"].values() for d in ds}
    assert tuned_on & val and not tuned_on & test


@pytest.mark.parametrize("who,message", [
    (["--controller", "nmpc"], "only with --controller rules"),
    (["--controller", "rules"], "no tune artifacts with that key"),
])
def test_control_refuses_a_bad_tuned_key(runner, tmp_path, who, message):
    res = runner.invoke(app, ["control", *who, "--tuned", "abcdef12", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
