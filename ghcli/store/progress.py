"""Progress of long stages: a live bar on a terminal, plain timed lines anywhere else.

On a terminal, rich's ``Progress`` draws the bar.  When stderr is a log file, a pipe, CI or a job
scheduler, a live display would print nothing for minutes, so ``PlainProgress`` prints one line
``ghcli: <stage>: <task> <done>/<total> <unit>, elapsed m:ss, ETA m:ss`` when a task starts, at most
every ``GHCLI_PROGRESS_EVERY_S`` seconds (default 30) while it runs, and when it finishes.
Both offer the subset of rich's API that the stages use: ``add_task``, ``update``, ``advance``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console

EVERY_ENV = "GHCLI_PROGRESS_EVERY_S"
DEFAULT_EVERY_S = 30.0


def _clock(seconds: float) -> str:
    """h:mm:ss or m:ss."""
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


@dataclass
class _Task:
    description: str
    total: float | None
    unit: str
    completed: float = 0.0
    started: float = field(default_factory=time.monotonic)
    printed: float = field(default_factory=time.monotonic)
    finished: bool = False


class PlainProgress:
    """Timed progress lines on a non-terminal console (the stage name, done/total, elapsed, ETA)."""

    def __init__(self, console: Console, stage: str, every_s: float | None = None, disable: bool = False) -> None:
        self.console, self.stage, self.disable = console, stage, disable
        if every_s is None:
            try:
                every_s = float(os.environ.get(EVERY_ENV, DEFAULT_EVERY_S))
            except ValueError:
                every_s = DEFAULT_EVERY_S
        self.every_s = max(0.0, every_s)
        self.tasks: list[_Task] = []

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        if exc[0] is None:
            for i, t in enumerate(self.tasks):
                if not t.finished and t.total is not None and t.completed >= t.total:
                    self._line(i)

    def add_task(self, description: str, total: float | None = None, unit: str = "", **_fields: Any) -> int:
        self.tasks.append(_Task(description, total, unit))
        self._line(len(self.tasks) - 1)
        return len(self.tasks) - 1

    def advance(self, task: int, advance: float = 1.0) -> None:
        self.update(task, advance=advance)

    def update(self, task: int, *, advance: float | None = None, completed: float | None = None,
               total: float | None = None, description: str | None = None, **_fields: Any) -> None:
        t = self.tasks[task]
        if total is not None:
            t.total = total
        if description is not None:
            t.description = description
        if completed is not None:
            t.completed = completed
        if advance is not None:
            t.completed += advance
        done = t.total is not None and t.completed >= t.total
        if (done and not t.finished) or time.monotonic() - t.printed >= self.every_s:
            self._line(task)

    def _line(self, task: int) -> None:
        t = self.tasks[task]
        now = time.monotonic()
        t.printed = now
        elapsed = now - t.started
        done = t.total is not None and t.completed >= t.total
        t.finished = t.finished or done
        if self.disable:
            return
        count = f"{t.completed:g}" + (f"/{t.total:g}" if t.total is not None else "") + (f" {t.unit}" if t.unit else "")
        eta = ""
        if t.total is not None and not done:
            rate = t.completed / elapsed if elapsed > 0 else 0.0
            eta = f", ETA {_clock((t.total - t.completed) / rate)}" if rate > 0 else ", ETA -"
        state = ", done" if done else ""
        self.console.print(f"ghcli: {self.stage}: {t.description} {count}, elapsed {_clock(elapsed)}{eta}{state}",
                           markup=False, highlight=False, soft_wrap=True)


def stage_progress(console: Console, stage: str, *columns: Any, transient: bool = True,
                   disable: bool = False) -> Any:
    """A rich ``Progress`` on a terminal, a ``PlainProgress`` anywhere else (use it as a context manager)."""
    if console.is_terminal:
        from rich.progress import Progress

        return Progress(*columns, console=console, transient=transient, disable=disable)
    return PlainProgress(console, stage, disable=disable)
