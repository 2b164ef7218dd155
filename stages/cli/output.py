"""What commands write: output folders made before any work, figures' file names, and the result table."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from ghcli.errors import GhcliError
from ghcli.store.context import StageResult
from stages.cli.common import echo


def plot_path(plot: str | None) -> Path | None:
    """A .png file name (its folder is created when the figure is written)."""
    if plot is None:
        return None
    path = Path(plot)
    if not plot.strip() or path.suffix.lower() != ".png" or path.is_dir():
        raise GhcliError(f"--plot {plot!r}: expected a .png file name")
    return path


def plot_folder(png: Path | None) -> Any:
    """The folder of a ``--plot`` file, made before any work (see ``out_dir``); nothing without a plot."""
    return nullcontext() if png is None else out_dir(str(png.parent), "--plot")


@contextmanager
def out_dir(text: str, option: str) -> Iterator[Path]:
    """A folder for output files, made before any work (an empty name, a file, or a place that cannot
    hold a folder is refused at once) and removed again if the command fails and left it empty."""
    if not text.strip():
        raise GhcliError(f"{option} {text!r}: expected a folder name")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise GhcliError(f"{option} {text}: exists and is not a folder")
    made = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GhcliError(f"{option} {text}: cannot create the folder ({exc.strerror})") from None
    try:
        yield path
    except BaseException:
        for p in made:  # innermost first
            if p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        raise


def emit(result: StageResult, as_json: bool, title: str, keys: list[str] | None = None) -> None:
    """A stage's result: one JSON object on stdout, or its metrics as a table and its artifacts."""
    if as_json:
        sys.stdout.write(json.dumps(result.as_json(), default=float) + "\n")
        return
    table = Table(title=Text(f"{title}  {result.stage}/{result.key[:12]}{' (cached)' if result.cached else ''}"))
    table.add_column("metric", overflow="fold")
    table.add_column("value", justify="right", overflow="fold")
    for k in keys or list(result.metrics):
        if k in result.metrics:
            v = result.metrics[k]
            table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    Console().print(table, markup=False)
    for a in result.artifacts:
        echo(f"artifact: {a}")


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, default=float) + "\n")
