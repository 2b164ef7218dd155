"""Shared fixtures: a small configuration and one small pipeline (plan -> dataset -> network) per session."""

from __future__ import annotations

import dataclasses
import json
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


@pytest.fixture(scope="session")
def shared_store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """One store for the session, so plans and the small dataset are computed once."""
    return Store(tmp_path_factory.mktemp("store"))


@pytest.fixture
def store(tmp_path: Path) -> Store:
    return Store(tmp_path / "cache")


@pytest.fixture(scope="session")
def small_ctx(small_cfg: Config, shared_store: Store) -> RunContext:
    return RunContext(config=small_cfg, store=shared_store, quiet=True)


@pytest.fixture(scope="session")
def small_dataset(small_ctx: RunContext) -> str:
    from stages import pipeline

    return pipeline.dataset(small_ctx, jobs=2).key


@pytest.fixture(scope="session")
def small_policy(small_ctx: RunContext, small_dataset: str):
    from stages import pipeline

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
