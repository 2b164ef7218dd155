"""What every stage receives (configuration, store, console) and what it returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rich.console import Console

from ghcli.config import Config
from ghcli.store.artifacts import Store


@dataclass(frozen=True)
class RunContext:
    """The effective configuration, the artifact store, and the stderr console for progress."""

    config: Config
    store: Store
    console: Console = field(default_factory=lambda: Console(stderr=True))
    quiet: bool = False

    def log(self, message: str) -> None:
        """A plain progress line on stderr where no live display runs (a pipe or a log file)."""
        if not self.quiet and not self.console.is_terminal:
            self.console.print(message, markup=False, highlight=False, soft_wrap=True)


@dataclass
class StageResult:
    """One stage run: its key, whether it was a cache hit, artifact paths and metrics."""

    stage: str
    key: str
    cached: bool
    artifacts: list[str]
    metrics: dict[str, Any]
    tables: dict[str, Any] = field(default_factory=dict)  # extra tables for the CLI to print (not in --json)

    def as_json(self) -> dict[str, Any]:
        return {"stage": self.stage, "key": self.key, "cached": self.cached,
                "artifacts": self.artifacts, "metrics": self.metrics}
