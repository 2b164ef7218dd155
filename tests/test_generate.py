"""Dataset generation: contents, resumption after a real kill, corrupt shards, and a Dask cluster."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ghcli.model.signals import W_NAMES
from ghcli.store.artifacts import Store
from stages import generate, pipeline

pytestmark = pytest.mark.slow  # solves NLPs or runs closed loops

TIMING = list(generate.TIMING_COLUMNS)


def _rows(store: Store, key: str) -> pd.DataFrame:
    return generate.load_rows(store, key).drop(columns=TIMING)


def test_dataset_contents(small_ctx, small_dataset):
    df = generate.load_rows(small_ctx.store, small_dataset)
    assert list(df.columns[2:18]) == list(W_NAMES)
    assert len(df) == 3 * 60 and df["day"].nunique() == 3
    assert set(df["origin"]) == {"warmup", "nominal", "kick"}  # 60 steps: 10 min warm-up, a kick at step 30
    kicked = df[df["time"].dt.minute == 30]  # step 30 of each day: the plant state was moved before the solve
    before = df[df["time"].dt.minute == 29]
    jump = np.abs(kicked[["T", "C", "RH"]].to_numpy() - before[["T_next", "C_next", "RH_next"]].to_numpy())
    assert np.all(jump.max(axis=1) > 1e-3)
    assert (df.groupby("day")["origin"].apply(lambda o: (o == "kick").sum()) == 30).all()
    steady = df[(df["time"].dt.minute != 30) & (df["time"].dt.minute > 0)]
    prev = df.shift(1)[(df["time"].dt.minute != 30) & (df["time"].dt.minute > 0)]
    np.testing.assert_allclose(steady[["T", "C", "RH"]].to_numpy(), prev[["T_next", "C_next", "RH_next"]].to_numpy())
    assert {"u_V", "u_C", "u_Qh", "u_Qc", "success", "status", "iterations", "solver_ms", "wall_ms", "uncertainty",
            "seed"} <= set(df.columns)
    assert set(df["uncertainty"]) <= set(small_ctx.config.dataset.uncertainty_levels)
    assert df[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy().min() >= 0
    assert df[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy().max() <= 1
    # each day's start is perturbed away from the plan's x0
    first = df.groupby("day").first()
    assert np.all(np.abs(first["T"] - first["T_ref"]) > 1e-3)


def _cli(cache: Path, toml: Path) -> list[str]:
    return [sys.executable, "-m", "stages.cli", "generate", "--jobs", "1", "--config", str(toml),
            "--cache-dir", str(cache), "--json"]


def test_killed_run_resumes_to_identical_dataset(tmp_path, small_toml, small_ctx, small_dataset):
    cache = tmp_path / "cache"
    proc = subprocess.Popen(_cli(cache, small_toml), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    shards = cache / "shard"
    while time.time() < deadline and not (shards.exists() and list(shards.glob("[0-9a-f]*/meta.json"))):
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)  # a real kill, mid-run
    proc.wait()
    done = len(list((cache / "shard").glob("[0-9a-f]*/meta.json")))  # not a writer's temporary
    assert 1 <= done < 3, done
    out = subprocess.run(_cli(cache, small_toml), capture_output=True, text=True, check=True)
    import json

    m = json.loads(out.stdout)
    assert m["metrics"]["shards_cached"] == done and m["metrics"]["shards_computed"] == 3 - done
    assert m["key"] == small_dataset
    pd.testing.assert_frame_equal(_rows(Store(cache), m["key"]), _rows(small_ctx.store, small_dataset))
    # the recorded digest of the resumed dataset is the uninterrupted one's, and it is the digest of its rows
    assert m["metrics"]["rows_sha256"] == generate.rows_digest(small_ctx.store, small_dataset)
    assert Store(cache).get("generate", m["key"]).meta["metrics"]["rows_sha256"] == m["metrics"]["rows_sha256"]


def test_corrupt_shard_is_detected_and_recomputed(tmp_path, small_ctx, small_dataset):
    import dataclasses

    root = tmp_path / "copy"
    shutil.copytree(small_ctx.store.root, root)
    store = Store(root)
    victim = sorted((root / "shard").glob("*/data.parquet"))[1]
    victim.write_bytes(victim.read_bytes()[:-200])
    ctx = dataclasses.replace(small_ctx, store=store)
    res = pipeline.dataset(ctx, jobs=1)
    assert res.metrics["shards_computed"] == 1 and res.key == small_dataset
    assert res.metrics["rows_sha256"] == generate.rows_digest(small_ctx.store, small_dataset)
    pd.testing.assert_frame_equal(_rows(store, res.key), _rows(small_ctx.store, small_dataset))


def test_dask_cluster_on_loopback(tmp_path, small_ctx, small_dataset):
    import dataclasses

    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        ctx = dataclasses.replace(small_ctx, store=Store(tmp_path / "dask"))
        res = pipeline.dataset(ctx, backend="dask", address=cluster.scheduler_address)
    assert res.metrics["shards_computed"] == 3 and res.key == small_dataset
    pd.testing.assert_frame_equal(_rows(ctx.store, res.key), _rows(small_ctx.store, small_dataset))


def test_bad_generate_arguments(runner, tmp_path):
    from stages.cli import app

    for args, words in ((["--jobs", "0"], "--jobs"), (["--months", "-1"], "--months"),
                        (["--backend", "dask"], "--address"), (["--weather", "bleiswijk", "--start", "2011-01-01"],
                                                              "covers 2009-10-20")):
        res = runner.invoke(app, ["generate", *args, "--cache-dir", str(tmp_path)])
        assert res.exit_code == 2 and words in res.stderr, res.output
    assert not (tmp_path / "shard").exists()
