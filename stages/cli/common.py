"""What every command shares: one-line errors, the option types (each setting declared once, with the
configuration field it overrides), the effective configuration, output folders and the result table."""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import fields as dc_fields
from pathlib import Path
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import typer
from rich.console import Console
from typer.core import TyperGroup

from ghcli.config import Config, _num, load_config
from ghcli.errors import GhcliError
from ghcli.store.artifacts import ENV_VAR, Store
from ghcli.store.context import RunContext

try:  # typer >= 0.17 runs on its own copy of click
    from typer._click import exceptions as _cx
    from typer._click.utils import echo
except ImportError:  # pragma: no cover - older typer on the real click
    from click import exceptions as _cx
    from click.utils import echo

err_console = Console(stderr=True)


def say_error(message: str) -> None:
    """The one line every refusal prints (no markup: '[economics]' stays as typed)."""
    echo(f"ghcli: error: {' '.join(str(message).split())}", err=True)


def warn(message: str) -> None:
    echo(f"ghcli: warning: {' '.join(message.split())}", err=True)


class Group(TyperGroup):
    """Typer's group with its usage errors (bad option, missing value) as one line and exit 2."""

    def main(self, args: Any = None, prog_name: Any = None, complete_var: Any = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
            code = rv if isinstance(rv, int) else 0
        except _cx.NoArgsIsHelpError as exc:
            echo(exc.ctx.get_help() if exc.ctx else str(exc), err=True)
            code = 2
        except _cx.ClickException as exc:
            say_error(exc.format_message())
            code = exc.exit_code
        except (KeyboardInterrupt, EOFError):
            echo("ghcli: interrupted", err=True)
            code = 130
        if standalone_mode:
            sys.exit(code)
        return code


def one_line_errors(fn: Callable[[], Any]) -> Any:
    """Run ``fn``; user errors become one line on stderr and exit code 2, Ctrl-C exit 130."""
    try:
        return fn()
    except GhcliError as exc:
        say_error(str(exc))
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        echo("ghcli: interrupted; finished artifacts are kept, rerun the same command to resume", err=True)
        raise typer.Exit(130) from None
    except OSError as exc:  # a file the user named cannot be written or read (the store writes atomically)
        where = exc.filename if exc.filename is not None else "file"
        say_error(f"cannot use {where} ({exc.strerror or exc})")
        raise typer.Exit(2) from None


# ---------------------------------------------------------------- settings: options that override configuration
def from_config(dotted: str) -> str:
    """'[default: VALUE UNIT, config KEY, range ...]' for an option that overrides configuration field KEY,
    read from the configuration's own defaults and ranges so that the help never restates (and drifts from)
    a number."""
    section, _, name = dotted.rpartition(".")
    owner = getattr(Config(), section) if section else Config()
    value = getattr(owner, name)
    meta = next(f.metadata for f in dc_fields(owner) if f.name == name)
    if isinstance(value, bool):
        shown = "on" if value else "off"
    elif isinstance(value, tuple):
        shown = ",".join(_num(v) for v in value)
    elif isinstance(value, (int, float)):
        shown = _num(value)
    else:
        shown = str(value)
    unit = "" if meta.get("unit") in (None, "-") or isinstance(value, (tuple, str)) else " " + meta["unit"]
    lo, hi = meta.get("lo"), meta.get("hi")
    span = ""
    if lo is not None and hi is not None and not isinstance(value, (tuple, bool)):
        left, right = "(" if meta.get("lo_open") else "[", ")" if meta.get("hi_open") else "]"
        span = f", range {left}{_num(lo)}, {_num(hi)}{right}"
    return f"[default: {shown}{unit}, config {dotted}{span}]"


@dataclass(frozen=True)
class Setting:
    """An option's configuration field (``key``) and its name (``flag``), attached to the option's annotation:
    the option reaches the configuration through this declaration, not through its parameter's name."""

    key: str
    flag: str
    parse: Callable[[Any], Any] | None = None  # text -> the field's value (``--x0``)


def setting(kind: Any, flag: str, key: str, help_: str, parse: Callable[[Any], Any] | None = None,
            **options: Any) -> Any:
    """The annotated type of an option ``flag`` that overrides the configuration field ``key`` (help with the
    field's default, unit and range)."""
    return Annotated[kind, typer.Option(flag, help=f"{help_} {from_config(key)}", **options),
                     Setting(key, flag.split("/")[0], parse)]


def settings_of(command: Callable[..., Any]) -> dict[str, Setting]:
    """The command's parameters that are settings, by parameter name."""
    out = {}
    for name, hint in get_type_hints(command, include_extras=True).items():
        if get_origin(hint) is Annotated:
            found = [a for a in get_args(hint)[1:] if isinstance(a, Setting)]
            if found:
                out[name] = found[0]
    return out


def context(command: Callable[..., Any], params: dict[str, Any], quiet: bool = False,
            extra: dict[str, tuple[str, Any]] | None = None) -> RunContext:
    """The one effective configuration: defaults < TOML (``--config``) < the command's settings (its parameters
    annotated with a ``Setting``) and ``extra`` {key: (option, value)}, all validated alike; a ``None`` value
    leaves the configuration as it is."""
    options = {}
    for name, s in settings_of(command).items():
        value = params.get(name)
        if value is not None:
            options[s.key] = (s.flag, s.parse(value) if s.parse else value)
    options.update(extra or {})
    cfg = load_config(params.get("config"), options)
    # progress and notices go to stderr with --json too: stdout holds only the JSON
    return RunContext(config=cfg, store=Store(params.get("cache_dir"), notice=warn), console=err_console,
                      quiet=quiet)


# ---------------------------------------------------------------- option types every command shares
ConfigOpt = Annotated[list[Path] | None, typer.Option(
    "--config", metavar="FILE.toml", help="TOML file overriding any parameter, price, bound or solver setting; "
                                          "repeatable, a later file overriding an earlier one.")]
CacheOpt = Annotated[str | None, typer.Option("--cache-dir", envvar=ENV_VAR,
                                              help="Artifact store folder [default: ./cache].")]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print one JSON object {stage, key, cached, artifacts, metrics} on stdout.")
]
DateOpt = Annotated[str,
                    typer.Option("--date", help="Day to plan, YYYY-MM-DD (typical-year records use month and day).")]
UncOpt = Annotated[
    str, typer.Option("--uncertainty", help="Forecast error level(s) as fractions, e.g. 0.1 or 0.01,0.1,0.2,0.3.")
]
PlotOpt = Annotated[str | None, typer.Option("--plot", help="Write a PNG figure to this .png file.")]
ModelOpt = Annotated[
    str | None,
    typer.Option("--model",
                 help="A trained network: train key or unique prefix (6+ hex digits), from ghcli cache ls or "
                 "ghcli train --json."),
]
WeatherOpt = setting(str | None, "--weather", "weather.source",
                     "Bundled record (greensboro, bleiswijk) or a .epw / TMY3 .csv / schema .csv file")
SeedOpt = setting(int | None, "--seed", "seed", "Root seed")
ReplanOpt = setting(float | None, "--replan-every", "replan.every_s",
                    "Re-plan the rest of the day from the measured state every this many seconds (a multiple of "
                    "plan.dt, e.g. 3600); 0 = off")
GuardOpt = setting(bool | None, "--guard/--no-guard", "evaluate.guard",
                   "Hand a network step whose input lies outside its trained region to the NMPC")
BandOpt = setting(bool | None, "--band/--no-band", "evaluate.band",
                  "Hand a network step the model predicts would leave the soft band (penalty above "
                  "evaluate.band_eur_h, EUR h-1) to the NMPC")
SafetyOpt = setting(bool | None, "--safety/--no-safety", "evaluate.safety",
                    "One-step model check of the network's u, falling back to the NMPC")
MonthsOpt = setting(float | None, "--months", "dataset.months",
                    "Months of days to label (30.44 d each, at most the record's length)")
StartOpt = setting(str | None, "--start", "dataset.start", "First day, MM-DD or YYYY-MM-DD")
BackendOpt = Annotated[str, typer.Option("--backend",
                                         help="loky (local processes) or dask (a cluster, with --address).")]
AddressOpt = Annotated[str | None, typer.Option("--address", help="Dask scheduler, tcp://host:port.")]


def parse_levels(text: str) -> list[float]:
    """'0.01,0.1' -> [0.01, 0.1]; each a finite fraction in [0, 1], no empty items, no repeats."""
    items = [v.strip() for v in text.split(",")]
    if any(not v for v in items):
        raise GhcliError(f"--uncertainty {text!r}: an empty item; expected fractions like 0.1 or 0.01,0.1")
    try:
        vals = [float(v) for v in items]
    except ValueError:
        raise GhcliError(f"--uncertainty {text!r}: expected fractions like 0.1 or 0.01,0.1") from None
    if len(set(vals)) != len(vals):
        raise GhcliError(f"--uncertainty {text!r}: a level is repeated")
    if not vals or any(not 0 <= v <= 1 for v in vals):  # also refuses nan
        raise GhcliError(f"--uncertainty {text!r}: each level must be a fraction in [0, 1] (0.1 = 10 %)")
    return vals


def one_level(text: str, command: str, note: str = "") -> float:
    """The one level of ``--uncertainty`` a single-day command runs."""
    levels = parse_levels(text)
    if len(levels) != 1:
        raise GhcliError(f"--uncertainty {text!r}: {command} runs one level{note}")
    return levels[0]
