"""Shared fixtures: a small configuration and one small pipeline (plan -> dataset -> network) per test run.

The pipeline's store and the compiled solvers (``GHCLI_SOLVER_CACHE``) are shared by the run's xdist workers: the
first worker to need the small dataset or network computes it while the other waits on a lock, then finds it in
the store.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ghcli.config import Config, load_config
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext

SMALL_TOML = """
[dataset]
steps_per_day = 60
months = 0.1
start = "07-10"
kick_every_s = 1800  # one kick inside the 60-step days, so the kick labelling runs
warmup_s = 600

[train]
max_epochs = 40
patience = 8

[evaluate]
days = 1

[tune]
days = 1
popsize = 4
generations = 2
"""


# A test that needs one of these is slow whatever it asserts: they label days, train, or plan with the
# full planner (tests/test_*.py mark the rest explicitly; ``pytest -m "not slow"`` is the fast tier).
HEAVY_FIXTURES = {"small_dataset", "small_policy", "planned", "solve", "solve_cold", "other_weather", "stdio_nmpc",
                  "replan_toml"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HEAVY_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def small_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("cfg") / "small.toml"
    p.write_text(SMALL_TOML)
    return p


@pytest.fixture(scope="session")
def small_cfg(small_toml: Path) -> Config:
    return load_config(small_toml)


def _run_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of this test run shared by its xdist workers (each worker's base folder sits in it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextmanager
def _one_at_a_time(lock: Path) -> Iterator[None]:
    """Hold ``lock`` (a file) exclusively: one worker computes a shared artifact, the others wait for it."""
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@pytest.fixture(scope="session", autouse=True)
def shared_solver_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Compiled solvers shared by every store of the run (``GHCLI_SOLVER_CACHE``; child processes inherit it)."""
    root = _run_root(tmp_path_factory) / "solvers"
    os.environ["GHCLI_SOLVER_CACHE"] = str(root)
    return root


@pytest.fixture(scope="session")
def shared_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """One store for the run, so plans and the small dataset are computed once."""
    return Store(_run_root(tmp_path_factory) / "store")


@pytest.fixture
def store(tmp_path: Path) -> Store:
    return Store(tmp_path / "cache")


@pytest.fixture(scope="session")
def small_ctx(small_cfg: Config, shared_store: Store) -> RunContext:
    return RunContext(config=small_cfg, store=shared_store, quiet=True)


@pytest.fixture(scope="session")
def small_dataset(small_ctx: RunContext) -> str:
    from stages import pipeline

    with _one_at_a_time(small_ctx.store.root.parent / "dataset.lock"):
        return pipeline.dataset(small_ctx, jobs=2).key


@pytest.fixture(scope="session")
def small_policy(small_ctx: RunContext, small_dataset: str):
    from stages import pipeline

    with _one_at_a_time(small_ctx.store.root.parent / "network.lock"):
        art, _ = pipeline.network(small_ctx, small_dataset)
    return art


@pytest.fixture(scope="session")
def weights(small_policy):
    """The small network's checked weights, with its guard."""
    from stages import train

    return train.load_weights(small_policy)


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def invoke_json(runner: CliRunner, args: list[str]) -> dict:
    from stages.cli import app

    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def replace(cfg: Config, section: str, **changes) -> Config:
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})
