"""The ``ghcli`` command line: one thin command per pipeline stage (it lives beside the stages, so the
library ``ghcli/`` never imports them).

Every stage command accepts ``--config`` (TOML overrides), ``--cache-dir`` (or the
GHCLI_CACHE_DIR environment variable) and ``--json`` (one JSON object on stdout, nothing
else there).  Bad input prints one line ``ghcli: error: ...`` on stderr and exits with 2.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text
from typer.core import TyperGroup

from ghcli.config import describe, load_config
from ghcli.context import RunContext, StageResult
from ghcli.errors import GhcliError
from ghcli.store import ENV_VAR, Store

try:  # typer >= 0.17 runs on its own copy of click
    from typer._click import exceptions as _cx
    from typer._click.utils import echo
except ImportError:  # pragma: no cover - older typer on the real click
    from click import exceptions as _cx
    from click.utils import echo


def _say_error(message: str) -> None:
    """The one line every refusal prints (no markup: '[economics]' stays as typed)."""
    echo(f"ghcli: error: {' '.join(str(message).split())}", err=True)


class _Group(TyperGroup):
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
            _say_error(exc.format_message())
            code = exc.exit_code
        except (KeyboardInterrupt, EOFError):
            echo("ghcli: interrupted", err=True)
            code = 130
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  pretty_exceptions_enable=False,
                  help="Two-level optimal greenhouse control (economic day plan -> tracking NMPC -> imitating network).")
cache_app = typer.Typer(cls=_Group, no_args_is_help=True, rich_markup_mode=None, help="Inspect and tidy the artifact store.")
config_app = typer.Typer(cls=_Group, no_args_is_help=True, rich_markup_mode=None, help="The effective configuration.")
app.add_typer(cache_app, name="cache")


def _print_version(value: bool) -> None:
    if value:
        from ghcli import __version__

        echo(f"ghcli {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", is_eager=True, callback=_print_version,
                                                help="Print the version and exit.")] = False) -> None:
    """Two-level optimal greenhouse control (economic day plan -> tracking NMPC -> imitating network)."""

app.add_typer(config_app, name="config")

def _from_config(dotted: str) -> str:
    """'[default: VALUE UNIT, config KEY, range ...]' for an option that overrides configuration field KEY,
    read from the configuration's own defaults and ranges so that the help never restates (and drifts from)
    a number."""
    from dataclasses import fields as _fields

    from ghcli.config import Config, _num

    section, _, name = dotted.rpartition(".")
    owner = getattr(Config(), section) if section else Config()
    value = getattr(owner, name)
    meta = next(f.metadata for f in _fields(owner) if f.name == name)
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
        span = f", range {'(' if meta.get('lo_open') else '['}{_num(lo)}, {_num(hi)}{')' if meta.get('hi_open') else ']'}"
    return f"[default: {shown}{unit}, config {dotted}{span}]"


ConfigOpt = Annotated[Path | None, typer.Option("--config", help="TOML file overriding any parameter, price, bound or solver setting.")]
CacheOpt = Annotated[str | None, typer.Option("--cache-dir", envvar=ENV_VAR, help="Artifact store folder [default: ./cache].")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object {stage, key, cached, artifacts, metrics} on stdout.")]
WeatherOpt = Annotated[str | None, typer.Option("--weather", help="Bundled record (greensboro, bleiswijk) or a .epw / TMY3 .csv / schema .csv file " + _from_config("weather.source"))]
DateOpt = Annotated[str, typer.Option("--date", help="Day to plan, YYYY-MM-DD (typical-year records use month and day).")]
UncOpt = Annotated[str, typer.Option("--uncertainty", help="Forecast error level(s) as fractions, e.g. 0.1 or 0.01,0.1,0.2,0.3.")]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Root seed " + _from_config("seed"))]
PlotOpt = Annotated[str | None, typer.Option("--plot", help="Write a PNG figure to this .png file.")]
# options evaluate and control share (declared once; their configuration keys are in OVERRIDES)
ModelOpt = Annotated[str | None, typer.Option("--model", help="A trained network: train key or unique prefix (6+ hex digits), from ghcli cache ls or ghcli train --json.")]
ReplanOpt = Annotated[float | None, typer.Option("--replan-every", help="Re-plan the rest of the day from the measured state every this many seconds (a multiple of plan.dt, e.g. 3600); 0 = off " + _from_config("replan.every_s"))]
GuardOpt = Annotated[bool | None, typer.Option("--guard/--no-guard", help="Hand a network step whose input lies outside its trained region to the NMPC " + _from_config("evaluate.guard"))]
BandOpt = Annotated[bool | None, typer.Option("--band/--no-band", help="Hand a network step the model predicts would leave the soft band (penalty above evaluate.band_eur_h, EUR h-1) to the NMPC " + _from_config("evaluate.band"))]
SafetyOpt = Annotated[bool | None, typer.Option("--safety/--no-safety", help="One-step model check of the network's u, falling back to the NMPC " + _from_config("evaluate.safety"))]

err_console = Console(stderr=True)


def _warn(message: str) -> None:
    echo(f"ghcli: warning: {' '.join(message.split())}", err=True)


# Every option that is a setting, declared once: option parameter -> (configuration key, option name).  Each
# command's options reach the configuration through this table alone (``_context``), checked like TOML values.
OVERRIDES: dict[str, tuple[str, str]] = {
    "weather": ("weather.source", "--weather"), "forecast": ("weather.source", "--forecast"), "seed": ("seed", "--seed"),
    "months": ("dataset.months", "--months"), "start": ("dataset.start", "--start"), "x0": ("plan.x0", "--x0"),
    "days": ("evaluate.days", "--days"), "seeds": ("evaluate.seeds", "--seeds"),
    "safety": ("evaluate.safety", "--safety"), "guard": ("evaluate.guard", "--guard"), "band": ("evaluate.band", "--band"), "min_input": ("evaluate.min_input", "--min-input"),
    "replan_every": ("replan.every_s", "--replan-every"), "offset_free": ("evaluate.offset_free", "--offset-free"),
    "plant_error_value": ("plant.error", "--plant-error"),  # one value of evaluate's --plant-error list
}


def _context(params: dict[str, Any], quiet: bool | None = None) -> RunContext:
    """The one effective configuration: defaults < TOML (``--config``) < the command's options, all validated
    alike; ``params`` are the command's parameters (``locals()``), of which those in ``OVERRIDES`` are settings
    (a ``None`` value leaves the configuration as it is)."""
    from stages.plan import parse_x0

    values = {p: (parse_x0(v) if p == "x0" else v) for p, v in params.items() if p in OVERRIDES}
    options = {OVERRIDES[p][0]: (OVERRIDES[p][1], v) for p, v in values.items() if v is not None}
    cfg = load_config(params.get("config"), options)
    return RunContext(config=cfg, store=Store(params.get("cache_dir"), notice=_warn), console=err_console,
                      quiet=bool(params.get("as_json")) if quiet is None else quiet)


def _guard(fn: Callable[[], Any]) -> Any:
    """Run ``fn``; user errors become one line on stderr and exit code 2, Ctrl-C exit 130."""
    try:
        return fn()
    except GhcliError as exc:
        _say_error(str(exc))
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        echo("ghcli: interrupted; finished artifacts are kept, rerun the same command to resume", err=True)
        raise typer.Exit(130) from None
    except OSError as exc:  # a file the user named cannot be written or read (the store writes atomically)
        where = exc.filename if exc.filename is not None else "file"
        _say_error(f"cannot use {where} ({exc.strerror or exc})")
        raise typer.Exit(2) from None


def _plot_path(plot: str | None) -> Path | None:
    """A .png file name (its folder is created when the figure is written)."""
    if plot is None:
        return None
    path = Path(plot)
    if not plot.strip() or path.suffix.lower() != ".png" or path.is_dir():
        raise GhcliError(f"--plot {plot!r}: expected a .png file name")
    return path


def _plot_folder(png: Path | None) -> Any:
    """The folder of a ``--plot`` file, made before any work (see ``_out_dir``); nothing without a plot."""
    return nullcontext() if png is None else _out_dir(str(png.parent), "--plot")


@contextmanager
def _out_dir(text: str, option: str) -> Iterator[Path]:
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


def _emit(result: StageResult, as_json: bool, title: str, keys: list[str] | None = None) -> None:
    if as_json:
        sys.stdout.write(json.dumps(result.as_json(), default=float) + "\n")
        return
    out = Console()
    table = Table(title=Text(f"{title}  {result.stage}/{result.key[:12]}{' (cached)' if result.cached else ''}"))
    table.add_column("metric", overflow="fold")
    table.add_column("value", justify="right", overflow="fold")
    for k in keys or list(result.metrics):
        if k in result.metrics:
            v = result.metrics[k]
            table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    out.print(table, markup=False)
    for a in result.artifacts:
        echo(f"artifact: {a}")


@app.command()
def weather(
    weather: WeatherOpt = None,
    step: Annotated[int, typer.Option("--step", help="Sampling step of the table [s]: whole seconds, at least 60, dividing a day (60, 300, 3600).")] = 300,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Load, validate and normalise a weather record into the canonical table.

    Columns: time, T_out [degC], C_out [ppm], H_out [g m-3], Q_rad [W m-2], RH_out [%].
    """
    from stages import weather as stage

    params = dict(locals())
    res = _guard(lambda: stage.run(_context(params), step))
    _emit(res, as_json, "weather")


@config_app.command("show")
def config_show(config: ConfigOpt = None,
                as_json: Annotated[bool, typer.Option("--json", help="Print the configuration as JSON.")] = False) -> None:
    """Print the effective configuration with units and sources."""
    cfg = _guard(lambda: load_config(config))
    if as_json:
        sys.stdout.write(json.dumps(cfg.to_dict()) + "\n")
        return
    table = Table(title="effective configuration")
    for col in ("key", "value", "unit", "source [confidence]"):
        table.add_column(col, overflow="fold")
    for row in describe(cfg):
        table.add_row(*row)
    Console().print(table, markup=False)


def _stage_versions() -> dict[str, int]:
    from stages import STAGE_VERSIONS

    return dict(STAGE_VERSIONS)


def _store(cache_dir: str | None) -> Store:
    return Store(cache_dir, notice=_warn)


@cache_app.command("ls")
def cache_ls(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """List artifacts with stage, key, size and age."""
    store = _guard(lambda: _store(cache_dir))
    rows = _guard(store.entries)
    if as_json:
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    table = Table(title=Text(f"artifacts in {store.root}"))
    for col in ("stage", "key", "size", "age", "status"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["stage"], r["key"][:16], _size(r["bytes"]), _age(r["age_s"]), "ok" if r["ok"] else r["problem"])
    Console().print(table, markup=False)


@cache_app.command("verify")
def cache_verify(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Check every artifact's files and metadata against the hashes in its meta.json; exit 1 if any fails."""
    rows = _guard(lambda: _store(cache_dir).entries())
    bad = [r for r in rows if not r["ok"] and not r["live"]]
    if as_json:
        sys.stdout.write(json.dumps({"checked": len(rows), "bad": bad}) + "\n")
    else:
        for r in bad:
            echo(f"bad {r['stage']}/{r['key'][:16]}: {r['problem']}", err=True)
        echo(f"{len(rows)} artifacts checked, {len(bad)} bad")
    if bad:
        raise typer.Exit(1)


@cache_app.command("gc")
def cache_gc(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Remove damaged artifacts, the quarantine (.trash), dead writers' leftovers and outdated stage versions.

    Refuses a folder that is not a ghcli store; never touches a live writer's temporary folder.
    """
    removed = _guard(lambda: _store(cache_dir).gc(_stage_versions()))
    if as_json:
        sys.stdout.write(json.dumps({"removed": removed}) + "\n")
        return
    for r in removed:
        echo(f"removed {r['stage']}/{r['key'][:16]} ({r['reason']}, {_size(r['bytes'])})")
    echo(f"{len(removed)} removed")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _age(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h" if s < 172800 else f"{s / 86400:.0f} d"


def main() -> None:
    """Console-script entry point."""
    app()


@app.command()
def plan(
    date: DateOpt,
    weather: WeatherOpt = None,
    x0: Annotated[str | None, typer.Option("--x0", help="Initial state T,C,RH,B [degC, ppm, %, kg m-2] inside the hard box " + _from_config("plan.x0"))] = None,
    plot: PlotOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Solve the day-ahead economic OCP (288 steps of 300 s): references x_ref, u_ref.

    Reports L (operating cost incl. soft-bound penalties), V (fruit value of the day's biomass)
    and S = V - L in EUR, energy [kWh], CO2 [kg], minutes outside soft/hard bounds, solver facts.
    """
    from ghcli.weather import parse_date
    from stages import plan as stage

    params = dict(locals())

    def go() -> StageResult:
        day, png = parse_date(date), _plot_path(plot)
        ctx = _context(params)
        with _plot_folder(png):
            return stage.run(ctx, day, png)

    res = _guard(go)
    _emit(res, as_json, "plan", ["date", "status", "iterations", "solve_s", "S_eur", "L_eur", "V_eur", "L_heat",
                                 "L_cool", "L_co2", "L_vent", "L_penalty", "heat_kWh", "cool_kWh", "co2_kg",
                                 "B_start", "B_end", "soft_violation_min", "hard_violation_min", "steps"])


@app.command()
def nmpc(
    date: DateOpt,
    uncertainty: Annotated[str, typer.Option("--uncertainty", help="Forecast error level as a fraction in [0, 1] (0.1 = 10 %).")] = "0",
    seed: SeedOpt = None, weather: WeatherOpt = None, plot: PlotOpt = None,
    replan_every: ReplanOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Run one day of the closed loop: tracking NMPC every 60 s (N = 5) on the CVODES plant.

    Prints tracking RMSE per state [degC, ppm, %, kg m-2], L, V, S [EUR], violation minutes and
    solve-time statistics [ms] (wall time around each solver call).
    """
    from ghcli.weather import parse_date
    from stages import nmpc as stage
    from stages.nmpc import parse_levels

    params = dict(locals())

    def go() -> StageResult:
        levels = parse_levels(uncertainty)
        if len(levels) != 1:
            raise GhcliError(f"--uncertainty {uncertainty!r}: nmpc runs one level (evaluate compares several)")
        day, png = parse_date(date), _plot_path(plot)
        ctx = _context(params)
        with _plot_folder(png):
            return stage.run(ctx, day, levels[0], png)

    res = _guard(go)
    _emit(res, as_json, "nmpc", ["date", "uncertainty", "steps", "failures", "fallbacks", "rmse_T", "rmse_C", "rmse_RH",
                                 "S_eur", "L_eur", "V_eur", "soft_violation_min", "hard_violation_min",
                                 "solve_ms_mean", "solve_ms_sd", "solve_ms_median", "solve_ms_p95", "solve_ms_max",
                                 "solver_ms_median", "replans", "replans_skipped", "replan_failures", "replan_s"])


MonthsOpt = Annotated[float | None, typer.Option("--months", help="Months of days to label (30.44 d each, at most the record's length) " + _from_config("dataset.months"))]
StartOpt = Annotated[str | None, typer.Option("--start", help="First day, MM-DD or YYYY-MM-DD " + _from_config("dataset.start"))]


@app.command()
def generate(
    months: MonthsOpt = None,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes (one solver each), at least 1.")] = 1,
    start: StartOpt = None,
    backend: Annotated[str, typer.Option("--backend", help="loky (local processes) or dask (a cluster, with --address).")] = "loky",
    address: Annotated[str | None, typer.Option("--address", help="Dask scheduler, tcp://host:port.")] = None,
    weather: WeatherOpt = None, seed: SeedOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Label months of NMPC closed loops as pairs w = [x, x_ref, u_ref, d] -> u (one row per 60 s).

    Resumable: finished days are kept as shards; the same command again computes only what is missing.
    Reports days, rows, failed NMPC solves and rows_sha256 (a digest of the labelled values, for comparing
    datasets across machines).
    """
    from stages import generate as stage

    params = dict(locals())
    _emit(_guard(lambda: stage.run(_context(params), jobs, backend, address, digest=True)), as_json, "generate")


@app.command()
def train(
    dataset: Annotated[str | None, typer.Option("--dataset", help="Dataset key (or a unique prefix of 6+ hex digits) [default: the configured dataset, generated if missing].")] = None,
    search: Annotated[int, typer.Option("--search", help="Random-search candidates (depth, width, activation) under train.max_bytes, 0 to 100.")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes if the dataset must be generated.")] = 1,
    months: MonthsOpt = None, start: StartOpt = None, weather: WeatherOpt = None,
    seed: SeedOpt = None, config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Train the policy network u = pi_NN(w) (16 -> 5 x 26 -> 4 by default, 3,358 params, 13.4 kB fp32).

    Reports parameters, bytes (fp32), validation and test MSE (per output, inputs in [0,1]), epochs, wall time [s].
    """
    from stages import train as stage

    params = dict(locals())
    res = _guard(lambda: stage.run(_context(params), dataset, search, jobs))
    if not as_json and res.tables.get("search") is not None:
        df = res.tables["search"]
        t = Table(title="random search")
        for col in df.columns:
            t.add_column(col)
        for _, r in df.iterrows():
            t.add_row(*[f"{v:.3e}" if isinstance(v, float) else str(v) for v in r])
        Console().print(t, markup=False)
    _emit(res, as_json, "train")


@app.command()
def export(
    fmt: Annotated[str, typer.Option("--format", help="onnx or c.")] = "onnx",
    out: Annotated[str, typer.Option("--out", help="Output folder (created if missing; not a file).")] = "export",
    model: Annotated[str | None, typer.Option("--model", help="Train artifact key or unique prefix [default: the configured pipeline's, trained if missing].")] = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Export the trained policy: ONNX file, or a dependency-free C source and header (no allocation)."""
    from stages import export as stage

    params = dict(locals())

    def go() -> StageResult:
        stage.check_args(fmt, Path(out) if out.strip() else Path())
        ctx = _context(params)
        with _out_dir(out, "--out") as folder:
            return stage.run(ctx, fmt, folder, model)

    res = _guard(go)
    _emit(res, as_json, "export")


@app.command()
def evaluate(
    uncertainty: UncOpt = "0.1",
    days: Annotated[int | None, typer.Option("--days", help="Held-out days to evaluate " + _from_config("evaluate.days"))] = None,
    date: Annotated[str | None, typer.Option("--date", help="Evaluate this one day instead (YYYY-MM-DD).")] = None,
    seeds: Annotated[int | None, typer.Option("--seeds", help="Noise draws per day " + _from_config("evaluate.seeds"))] = None,
    safety: SafetyOpt = None, guard: GuardOpt = None, band: BandOpt = None,
    min_input: Annotated[float | None, typer.Option("--min-input", help="Actuator minimum for both controllers, a fraction of full scale: commands below it are applied as 0; 0 = the raw commands " + _from_config("evaluate.min_input"))] = None,
    model: ModelOpt = None,
    plot: Annotated[str | None, typer.Option("--plot", help="Folder for PNG figures (NMPC and network side by side).")] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", help="Worker processes for the closed loops (one day each) and, if it must be generated, the dataset [default: all cores].")] = None,
    replan_every: ReplanOpt = None,
    plant_error: Annotated[str | None, typer.Option("--plant-error", help="Random plants: the plant's uncertain parameters deviate by about this fraction, e.g. 0.1 or a list 0,0.1,0.2,0.3 (one evaluation each) " + _from_config("plant.error"))] = None,
    offset_free: Annotated[bool | None, typer.Option("--offset-free/--no-offset-free", help="Also run the offset-free NMPC (disturbance estimated) " + _from_config("evaluate.offset_free"))] = None,
    months: MonthsOpt = None, start: StartOpt = None,
    weather: WeatherOpt = None, seed: SeedOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Compare the rules, the NMPC and the network in closed loop (the paper's Tables I and II).

    Finds or computes plan, dataset and network through the store (on --weather, the whole pipeline
    runs on that climate). Reports per level and controller S, L, V [EUR], minutes outside the
    soft/hard bounds, time per control step [ms] and fallbacks, with 95 % confidence intervals and
    the paired difference network - NMPC; --json has every figure.
    """
    from stages import evaluate as stage
    from stages.nmpc import parse_levels

    params = dict(locals())

    def plant_errors() -> list[float | None]:
        if plant_error is None:
            return [None]
        try:
            values = [float(v) for v in plant_error.split(",") if v.strip()]
        except ValueError:
            raise GhcliError(f"--plant-error {plant_error!r}: expected a fraction or a comma-separated list") from None
        if not values:
            raise GhcliError("--plant-error: expected at least one value")
        for v in values:  # every value checked before any work
            _context({**params, "plant_error_value": v})
        return values

    def go(error: float | None) -> StageResult:
        levels = parse_levels(uncertainty)
        if plot is not None and Path(plot).exists() and not Path(plot).is_dir():
            raise GhcliError(f"--plot {plot}: expected a folder for the figures, not a file")
        ctx = _context({**params, "plant_error_value": error})
        window = start is not None or months is not None
        if plot is None:
            return stage.run(ctx, levels, date, None, jobs, model=model, window=window)
        with _out_dir(plot, "--plot") as figures:
            return stage.run(ctx, levels, date, figures, jobs, model=model, window=window)

    for error in _guard(plant_errors):
        res = _guard(lambda e=error: go(e))
        if as_json:
            _emit(res, True, "evaluate")
            continue
        Console().print(evaluate_table(res), markup=False)
        for a in res.artifacts:
            echo(f"artifact: {a}")


def evaluate_table(res: StageResult) -> Table:
    """The evaluation as a table that fits an 80-column terminal (units in the caption)."""
    from rich import box

    from stages.evaluate import CONTROLLERS

    about = res.tables.get("about", {})
    where = f"on {about.get('weather')}"
    if about.get("trained_on") and about.get("trained_on") != about.get("weather"):
        where += f", network trained on {about.get('trained_on')}"
    n_days = len(about.get("dates") or [])
    t = Table(title=Text(f"Rules, NMPC and network {where}, {n_days} day(s) x {about.get('seeds')} draw(s)  "
                         f"evaluate/{res.key[:12]}{' (cached)' if res.cached else ''}"), box=box.SIMPLE_HEAD, padding=(0, 1, 0, 0),
              caption=Text("S = V - L, L, V [EUR/day, mean ± 95 % CI]; soft, hard: minutes/day outside the bounds; "
                           "step: time per control step [ms]; fb: fallbacks/day (network: safety/guard[/band]); net-NMPC: paired difference "
                           "of S and the speed-up of the step; NMPC-rules, net-rules: paired S against the rules'; re: re-planning every replan.every_s; re-st: paired "
                           "re-planned - static (step column: re-planning solve time per day [s])"), caption_justify="left")
    for col in ("unc.", "ctrl", "S ± CI", "L", "V", "soft", "hard", "step", "fb"):
        t.add_column(col, justify="right", no_wrap=True)
    label = {"rules": "rules", "nmpc": "NMPC", "nmpc_of": "NMPC of", "network": "net", "nmpc_replan": "NMPC re",
             "nmpc_of_replan": "NMPC of re", "network_replan": "net re"}
    for level, entry in res.metrics.items():
        if not isinstance(entry, dict):
            continue
        for name in CONTROLLERS:
            if name not in entry:
                continue
            s = entry[name]
            t.add_row(f"{float(level) * 100:g}%", label[name],
                      f"{s['S_eur']:.1f}±{s['S_eur_ci95']:.1f}", f"{s['L_eur']:.1f}", f"{s['V_eur']:.1f}",
                      f"{s['soft_violation_min']:.0f}", f"{s['hard_violation_min']:.1f}",
                      f"{s['step_ms_mean']:.3g}", f"{s['fallbacks']:.1f}" + "".join(
                          f"/{s[c]:.1f}" for c in ("guard_fallbacks", "band_fallbacks")
                          if name.startswith("network") and c in s and (c == "guard_fallbacks" or s[c] > 0)))
        for name in ("nmpc", "network"):
            vs = entry.get("paired_vs_rules", {}).get(name)
            if vs is not None:
                t.add_row("", f"{label[name]}-rules", f"{vs['mean']:.1f}±{vs['ci95']:.1f}", "", "", "", "", "", "")
        t.add_row("", "net-NMPC", f"{entry['paired_S_diff_eur']:.1f}±{entry['paired_S_diff_ci95']:.1f}",
                  "", "", "", "", f"/{entry['speedup']:.0f}", "", end_section="replan_gain" not in entry)
        for name, gain in entry.get("replan_gain", {}).items():
            g = {c: gain[c] for c in ("S_eur", "soft_violation_min", "hard_violation_min")}
            t.add_row("", f"{label[name]} re-st", f"{g['S_eur']['mean']:+.1f}±{g['S_eur']['ci95']:.1f}", "", "",
                      f"{g['soft_violation_min']['mean']:+.0f}", f"{g['hard_violation_min']['mean']:+.1f}",
                      f"{entry[name + '_replan']['replan_s']:.0f}s", "", end_section=name == "network")
    return t

@app.command()
def control(
    model: ModelOpt = None,
    controller_kind: Annotated[str | None, typer.Option("--controller", help="network (needs --model), nmpc, or rules (the grower's rule-based controller, as in evaluate: no model) [default: network with --model, else an error].")] = None,
    forecast: Annotated[str | None, typer.Option("--forecast", help="Weather forecast the plans use: a file in any format ghcli reads (read again at every planning time) or a bundled record " + _from_config("weather.source"))] = None,
    date: Annotated[str | None, typer.Option("--date", help="First day, YYYY-MM-DD (typical-year records use month and day) [default: today].")] = None,
    start_time: Annotated[str | None, typer.Option("--start-time", help="Time of the first request, HH:MM (local standard time); earlier requests are refused [default: 00:00].")] = None,
    replan_every: ReplanOpt = None, safety: SafetyOpt = None, guard: GuardOpt = None, band: BandOpt = None,
    seed: SeedOpt = None,
    b_start: Annotated[float | None, typer.Option("--b-start", help="Crop fresh weight B [kg m-2] to start from when requests omit x.B [default: plan.x0's B].")] = None,
    http: Annotated[str | None, typer.Option("--http", help="Serve HTTP on HOST:PORT instead of stdio (127.0.0.1 unless --token-file).")] = None,
    token_file: Annotated[str | None, typer.Option("--token-file", help="File holding the bearer token every HTTP request must carry (required off 127.0.0.1).")] = None,
    run: Annotated[str | None, typer.Option("--run", help="Name of the run's log in the store (runs/NAME) [default: DATE-CONTROLLER-random].")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run --run NAME (default: the latest) after a crash: same plans, same log.")] = False,
    report_run: Annotated[str | None, typer.Option("--report", help="Print S, L, V [EUR], violation minutes and sources of run NAME, as evaluate scores them, and exit.")] = None,
    wait_for_plans: Annotated[bool, typer.Option("--wait-for-plans", help="An answer that is due a plan waits for it (the evaluated controller, for simulation); default: plans are solved in the background and adopted when ready.")] = False,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Run the controller for a greenhouse: one JSON measurement in, one JSON command out (protocol 1).

    Over stdio (default) one request per line on stdin, one answer per line on stdout, logs on stderr;
    with --http, POST /v1/step, GET /v1/plan, GET /v1/health. Every step is logged to the store.
    See docs/control.md.
    """
    params = dict(locals())
    code = _guard(lambda: _control(params))
    raise typer.Exit(code)


def _control(p: dict[str, Any]) -> int:
    import datetime as dt

    from ghcli.runlog import RunLog
    from ghcli.weather import parse_date
    from stages import control as stage
    from stages import train as train_stage
    from stages.control_serve import read_token, serve_http, serve_stdio

    ctx = _context(p, quiet=True)
    store = ctx.store
    if p["report_run"] is not None:
        out = stage.report(store, p["report_run"], ctx.config)
        if p["as_json"]:
            sys.stdout.write(json.dumps(out, default=float) + "\n")
        else:
            _print_report(out)
        return 0
    kind = p["controller_kind"] or ("network" if p["model"] else None)
    if kind not in ("network", "nmpc", "rules"):
        raise GhcliError("--controller: give --model KEY (the network), --controller nmpc or --controller rules"
                         if kind is None else f"--controller {kind!r}: expected network, nmpc or rules")
    if kind == "network" and not p["model"]:
        raise GhcliError("--controller network needs --model KEY (a trained network)")
    host, port, token = None, None, None
    if p["http"] is not None:
        host, _, port_s = p["http"].rpartition(":")
        if not host or not port_s.isdigit() or not 0 < int(port_s) < 65536:
            raise GhcliError(f"--http {p['http']!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
        port = int(port_s)
        if p["token_file"] is not None:
            token = read_token(p["token_file"])
        elif host not in ("127.0.0.1", "localhost", "::1"):
            raise GhcliError(f"--http {p['http']}: serving off 127.0.0.1 needs --token-file")
    start = stage.parse_start_time(p["start_time"])
    weights, train_key = None, None
    if kind == "network":
        art = store.get(train_stage.STAGE, store.resolve(train_stage.STAGE, p["model"], "--model"))
        if art is None:
            raise GhcliError(f"--model {p['model']}: the train artifact was damaged and is quarantined; retrain it")
        weights, train_key = train_stage.load_weights(art), art.key
    if p["resume"]:
        name = p["run"] or RunLog.latest(store)
        log = RunLog.open(store, name)
        state = stage.resume_state(log)
        log.about["resumed"] = True
        first = state.get("day") or dt.date.fromisoformat(log.about["first_day"])
        if log.about.get("controller") != kind or log.about.get("model") != train_key:
            raise GhcliError(f"--resume {name}: the run was made with --controller {log.about.get('controller')} "
                             f"--model {log.about.get('model')}; resume it with the same")
    else:
        first = parse_date(p["date"]) if p["date"] else dt.date.today()
        name = p["run"] or stage.default_run_name(first, kind)
        from ghcli import __version__

        log = RunLog.create(store, name, {"controller": kind, "model": train_key, "first_day": first.isoformat(),
                                          "start_time": start.isoformat(), "version": __version__,
                                          "config": ctx.config.to_dict()})
        state = None
    echo(f"ghcli: control: loading the solvers (compiled once per store) and planning {first}", err=True)
    rt = stage.Runtime(ctx, kind, weights, train_key, first, log, b_start=p["b_start"],
                       wait_for_plans=p["wait_for_plans"], notice=_warn)
    if not p["resume"]:
        rt.not_before = dt.datetime.combine(first, start)
    if state is not None:
        rt.resume_from(state)
    facts = {"run": name, "controller": kind, "plan": rt.session_plan, "resumed": bool(p["resume"])}
    if host is None:
        return serve_stdio(rt, facts=facts)
    return serve_http(rt, host, port, token)


def _print_report(out: dict[str, Any]) -> None:
    t = Table(title=Text(f"control run {out['run']} ({out['controller']}): {out['first']} to {out['last']}"),
              caption=Text("S = V - L, L, V [EUR/day]; soft, hard: minutes outside the bounds; refused: "
                           "requests answered with an error"), caption_justify="left")
    for col in ("day", "steps", "S", "L", "V", "soft", "hard", "sources", "p99 [ms]"):
        t.add_column(col, justify="right")
    for day, m in out["days"].items():
        t.add_row(day, str(m["steps"]), f"{m['S_eur']:.2f}", f"{m['L_eur']:.2f}", f"{m['V_eur']:.2f}",
                  f"{m['soft_violation_min']:.0f}", f"{m['hard_violation_min']:.1f}",
                  " ".join(f"{k} {v}" for k, v in m["sources"].items()), f"{m['answer_ms_p99']:.2f}")
    Console().print(t, markup=False)
    echo(f"refused requests: {out['refused']}")


@app.command("plant-sim")
def plant_sim(
    date: DateOpt,
    uncertainty: Annotated[str, typer.Option("--uncertainty", help="Forecast error level of the simulated weather, a fraction (0.1 = 10 %).")] = "0",
    draw: Annotated[int, typer.Option("--draw", help="Noise draw of the day, as evaluate's draws (0 = the first).")] = 0,
    steps: Annotated[int | None, typer.Option("--steps", help="Control steps to simulate [default: a day, dataset.steps_per_day].")] = None,
    connect: Annotated[str, typer.Option("--connect", help="stdio (start ghcli control here, with these settings) or http://HOST:PORT of a running one.")] = "stdio",
    token_file: Annotated[str | None, typer.Option("--token-file", help="Bearer token file for --connect http://...")] = None,
    out: Annotated[str | None, typer.Option("--out", help="Write the trajectory (state, command, source, latency per step) to this .parquet file.")] = None,
    pace: Annotated[float, typer.Option("--pace", help="Seconds of wall time between requests, at least (60 = real time; 0 = as fast as the controller answers).")] = 0.0,
    background_planning: Annotated[bool, typer.Option("--background-planning", help="With --connect stdio: let ghcli control plan in the background as on a greenhouse (default: answers wait for due plans, the evaluated controller).")] = False,
    model: ModelOpt = None,
    controller_kind: Annotated[str | None, typer.Option("--controller", help="network (with --model), nmpc or rules, for --connect stdio.")] = None,
    replan_every: ReplanOpt = None, safety: SafetyOpt = None, seed: SeedOpt = None, weather: WeatherOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Play evaluate's simulated greenhouse (CVODES plant, seeded actual weather) to ghcli control.

    The template of a bridge to a climate computer; prints the answers' latency [ms] as the client sees it.
    """
    params = dict(locals())

    def go() -> dict[str, Any]:
        import os as _os

        from ghcli.weather import parse_date
        from stages import plant_sim as stage
        from stages.control_serve import read_token
        from stages.nmpc import parse_levels

        levels = parse_levels(params["uncertainty"])
        if len(levels) != 1:
            raise GhcliError(f"--uncertainty {uncertainty!r}: plant-sim runs one level")
        day = parse_date(date)
        target = Path(out) if out else None
        if target is not None and target.suffix != ".parquet":
            raise GhcliError(f"--out {out!r}: expected a .parquet file name")
        ctx = _context(params)
        n = steps if steps is not None else ctx.config.dataset.steps_per_day
        if connect == "stdio":
            args = ["--date", day.isoformat(), "--run", f"plant-sim-{_os.getpid()}-{_os.urandom(3).hex()}"]
            if not background_planning:
                args.append("--wait-for-plans")
            for flag, value in (("--model", model), ("--controller", controller_kind), ("--config", config),
                                ("--replan-every", replan_every), ("--seed", seed), ("--forecast", weather)):
                if value is not None:
                    args += [flag, str(value)]
            if safety is not None:
                args.append("--safety" if safety else "--no-safety")
            if cache_dir is not None:
                args += ["--cache-dir", cache_dir]
            client = stage.StdioClient(args)
        else:
            client = stage.HttpClient(connect, read_token(token_file) if token_file else None)
        try:
            if not 0 <= pace <= 3600:
                raise GhcliError(f"--pace {pace}: expected 0 to 3600 s")
            df = stage.drive(ctx, day, levels[0], draw, n, client, pace_s=pace)
        finally:
            client.close()
        if target is not None:
            stage.write(df, target)
        return {"date": day.isoformat(), "uncertainty": levels[0], "draw": draw, **stage.latency(df),
                "sources": {str(k): int(v) for k, v in df["source"].value_counts().items()},
                "out": str(target) if target else None}

    res = _guard(go)
    if as_json:
        sys.stdout.write(json.dumps(res) + "\n")
        return
    t = Table(title="plant-sim")
    t.add_column("measure")
    t.add_column("value", justify="right")
    for k, v in res.items():
        t.add_row(k, f"{v:.3f} ms" if k.startswith("latency") else str(v))
    Console().print(t, markup=False)


@app.command()
def bench(
    steps: Annotated[int, typer.Option("--steps", help="Closed-loop NMPC steps per solver, 1 to 1440 (1440 = one day).")] = 300,
    config: ConfigOpt = None, as_json: JsonOpt = False,
) -> None:
    """Time the planner [s], the NMPC solvers [ms per solve] and the policy [us per call] on this machine."""
    from ghcli import bench as b

    def go() -> dict[str, Any]:
        if not 1 <= steps <= 1440:
            raise GhcliError(f"--steps {steps}: expected 1 to 1440 closed-loop steps")
        cfg = load_config(config)
        with err_console.status("benchmarking the planner (3 days)"):
            plan = b.bench_planner(cfg)
        with err_console.status(f"benchmarking the NMPC ({steps} steps per solver)"):
            nmpc_ = b.bench_nmpc(cfg, plan["sols"][-1], b.DATES[-1], steps)
        pol = b.bench_policy(cfg)
        plan.pop("sols")
        return {"machine": b.machine(), "planner": plan, "nmpc": nmpc_, "policy": pol}

    out = _guard(go)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
        return
    t = Table(title=f"ghcli bench on {out['machine']['cpu']}, {out['machine']['cores']} cores")
    for col in ("component", "measure", "value"):
        t.add_column(col)
    p = out["planner"]
    t.add_row("planner (IPOPT)", "build", f"{p['build_s']:.2f} s")
    t.add_row("", "solve per day, median / max", f"{p['solve_s_median']:.2f} s / {p['solve_s_max']:.2f} s")
    for solver, s in out["nmpc"].items():
        t.add_row(f"NMPC ({solver})", "solve median / p95 / max",
                  f"{s['ms_median']:.2f} ms / {s['ms_p95']:.2f} ms / {s['ms_max']:.2f} ms")
    for name, s in out["policy"].items():
        t.add_row(f"policy ({name})", "call median / p95", f"{s['us_median']:.2f} us / {s['us_p95']:.2f} us")
    fastest = min(s["us_median"] for s in out["policy"].values())
    t.add_row("speed-up", "NMPC (sqp) / fastest policy, medians",
              f"{out['nmpc']['sqp']['ms_median'] * 1e3 / fastest:.0f}x")
    Console().print(t, markup=False)


if __name__ == "__main__":
    main()
