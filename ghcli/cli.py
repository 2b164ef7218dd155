"""The ``ghcli`` command line: one thin command per pipeline stage.

Every stage command accepts ``--config`` (TOML overrides), ``--cache-dir`` (or the
GHCLI_CACHE_DIR environment variable) and ``--json`` (one JSON object on stdout, nothing
else there).  Bad input prints one line ``ghcli: error: ...`` on stderr and exits with 2.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from ghcli.config import describe, load_config
from ghcli.context import RunContext, StageResult
from ghcli.errors import GhcliError
from ghcli.store import ENV_VAR, Store

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode="rich",
                  help="Two-level optimal greenhouse control (economic day plan -> tracking NMPC -> imitating network).")
cache_app = typer.Typer(no_args_is_help=True, help="Inspect and tidy the artifact store.")
config_app = typer.Typer(no_args_is_help=True, help="The effective configuration.")
app.add_typer(cache_app, name="cache")
app.add_typer(config_app, name="config")

ConfigOpt = Annotated[Path | None, typer.Option("--config", help="TOML file overriding any parameter, price, bound or solver setting.")]
CacheOpt = Annotated[Path | None, typer.Option("--cache-dir", envvar=ENV_VAR, help="Artifact store [default: ./cache].")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object {stage, key, cached, artifacts, metrics} on stdout.")]
WeatherOpt = Annotated[str | None, typer.Option("--weather", help="Bundled record (greensboro, bleiswijk) or a .epw / TMY3 .csv / schema .csv file [default: config weather.source].")]
DateOpt = Annotated[str, typer.Option("--date", help="Day to plan, YYYY-MM-DD (typical-year records use month and day).")]
UncOpt = Annotated[str, typer.Option("--uncertainty", help="Forecast error level(s) as fractions, e.g. 0.1 or 0.01,0.1,0.2,0.3.")]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Root seed [default: config seed].")]
PlotOpt = Annotated[Path | None, typer.Option("--plot", help="Write a PNG figure here.")]

err_console = Console(stderr=True)


def _context(config: Path | None, cache_dir: Path | None, seed: int | None = None, quiet: bool = False) -> RunContext:
    cfg = load_config(config)
    if seed is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, seed=seed)
    return RunContext(config=cfg, store=Store(cache_dir), console=err_console, quiet=quiet)


def _guard(fn: Callable[[], Any]) -> Any:
    """Run ``fn``; user errors become one line on stderr and exit code 2."""
    try:
        return fn()
    except GhcliError as exc:
        err_console.print(f"[bold red]ghcli: error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err_console.print("ghcli: interrupted; finished artifacts are kept, rerun to resume")
        raise typer.Exit(130) from None


def _emit(result: StageResult, as_json: bool, title: str, keys: list[str] | None = None) -> None:
    if as_json:
        sys.stdout.write(json.dumps(result.as_json(), default=float) + "\n")
        return
    out = Console()
    table = Table(title=f"{title}  [dim]{result.stage}/{result.key[:12]}{' (cached)' if result.cached else ''}[/]")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in keys or list(result.metrics):
        if k in result.metrics:
            v = result.metrics[k]
            table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    out.print(table)
    for a in result.artifacts:
        out.print(f"[dim]artifact:[/] {a}")


@app.command()
def weather(
    weather: WeatherOpt = None,
    step: Annotated[float, typer.Option("--step", help="Sampling step of the table [s], e.g. 300 or 60.")] = 300.0,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Load, validate and normalise a weather record into the canonical table.

    Columns: time, T_out [degC], C_out [ppm], H_out [g m-3], Q_rad [W m-2], RH_out [%].
    """
    from stages import weather as stage

    res = _guard(lambda: stage.run(_context(config, cache_dir), weather, step))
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
    Console().print(table)


def _stage_versions() -> dict[str, int]:
    import importlib

    out = {}
    for name in ("weather", "plan", "nmpc", "generate", "shard", "train", "evaluate"):
        try:
            mod = importlib.import_module(f"stages.{name}")
        except ImportError:
            continue
        out[mod.STAGE] = mod.VERSION
    return out


@cache_app.command("ls")
def cache_ls(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """List artifacts with stage, key, size and age."""
    rows = Store(cache_dir).entries()
    if as_json:
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    table = Table(title=f"artifacts in {Store(cache_dir).root}")
    for col in ("stage", "key", "size", "age", "status"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["stage"], r["key"][:16], _size(r["bytes"]), _age(r["age_s"]), "ok" if r["ok"] else r["problem"])
    Console().print(table)


@cache_app.command("verify")
def cache_verify(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Check every artifact's files against the hashes in its meta.json; exit 1 if any fails."""
    rows = Store(cache_dir).entries()
    bad = [r for r in rows if not r["ok"]]
    if as_json:
        sys.stdout.write(json.dumps({"checked": len(rows), "bad": bad}) + "\n")
    else:
        for r in bad:
            err_console.print(f"[red]bad[/] {r['stage']}/{r['key'][:16]}: {r['problem']}")
        Console().print(f"{len(rows)} artifacts checked, {len(bad)} bad")
    if bad:
        raise typer.Exit(1)


@cache_app.command("gc")
def cache_gc(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Remove corrupt artifacts, temporary leftovers and artifacts of outdated stage versions."""
    removed = Store(cache_dir).gc(_stage_versions())
    if as_json:
        sys.stdout.write(json.dumps({"removed": removed}) + "\n")
        return
    for r in removed:
        Console().print(f"removed {r['stage']}/{r['key'][:16]} ({r['reason']}, {_size(r['bytes'])})")
    Console().print(f"{len(removed)} removed")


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
    x0: Annotated[str | None, typer.Option("--x0", help="Initial state T,C,RH,B [degC, ppm, %, kg m-2] [default: config plan.x0].")] = None,
    plot: PlotOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Solve the day-ahead economic OCP (288 steps of 300 s): references x_ref, u_ref.

    Reports L (operating cost incl. soft-bound penalties), V (fruit value of the day's biomass)
    and S = V - L in EUR, energy [kWh], CO2 [kg], minutes outside soft/hard bounds, solver facts.
    """
    from stages import plan as stage
    from ghcli.weather import parse_date

    res = _guard(lambda: stage.run(_context(config, cache_dir, quiet=as_json), parse_date(date), weather, x0, plot))
    _emit(res, as_json, "plan", ["date", "status", "iterations", "solve_s", "S_eur", "L_eur", "V_eur", "L_heat",
                                 "L_cool", "L_co2", "L_vent", "L_penalty", "heat_kWh", "cool_kWh", "co2_kg",
                                 "B_start", "B_end", "soft_violation_min", "hard_violation_min", "steps"])


@app.command()
def nmpc(
    date: DateOpt,
    uncertainty: Annotated[float, typer.Option("--uncertainty", help="Forecast error level as a fraction (0.1 = 10 %).")] = 0.0,
    seed: SeedOpt = None, weather: WeatherOpt = None, plot: PlotOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Run one day of the closed loop: tracking NMPC every 60 s (N = 5) on the CVODES plant.

    Prints tracking RMSE per state [degC, ppm, %, kg m-2], L, V, S [EUR], violation minutes and
    solve-time statistics [ms] (wall time around each solver call).
    """
    from stages import nmpc as stage
    from stages.nmpc import parse_levels
    from ghcli.weather import parse_date

    def go() -> StageResult:
        level = parse_levels(str(uncertainty))[0]
        return stage.run(_context(config, cache_dir, seed, quiet=as_json), parse_date(date), level, weather, plot)

    res = _guard(go)
    _emit(res, as_json, "nmpc", ["date", "uncertainty", "steps", "failures", "fallbacks", "rmse_T", "rmse_C", "rmse_RH",
                                 "S_eur", "L_eur", "V_eur", "soft_violation_min", "hard_violation_min",
                                 "solve_ms_mean", "solve_ms_sd", "solve_ms_median", "solve_ms_p95", "solve_ms_max",
                                 "solver_ms_median"])


@app.command()
def generate(
    months: Annotated[float | None, typer.Option("--months", help="Months of days to label (30.44 d each) [default: config dataset.months = 8].")] = None,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes (one solver each).")] = 1,
    start: Annotated[str | None, typer.Option("--start", help="First day, YYYY-MM-DD or MM-DD [default: config dataset.start].")] = None,
    backend: Annotated[str, typer.Option("--backend", help="loky (local processes) or dask (a cluster, with --address).")] = "loky",
    address: Annotated[str | None, typer.Option("--address", help="Dask scheduler, tcp://host:port.")] = None,
    weather: WeatherOpt = None, seed: SeedOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Label months of NMPC closed loops as pairs w = [x, x_ref, u_ref, d] -> u (one row per 60 s).

    Resumable: finished days are kept as shards; the same command again computes only what is missing.
    """
    from stages import generate as stage

    res = _guard(lambda: stage.run(_context(config, cache_dir, seed, quiet=as_json), months, jobs, start, weather,
                                   backend, address))
    _emit(res, as_json, "generate")


@app.command()
def train(
    dataset: Annotated[str | None, typer.Option("--dataset", help="Dataset key (or a unique prefix) [default: the configured dataset, generated if missing].")] = None,
    search: Annotated[int, typer.Option("--search", help="Random-search candidates (depth, width, activation) under train.max_bytes.")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes if the dataset must be generated.")] = 1,
    seed: SeedOpt = None, config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Train the policy network u = pi_NN(w) (16 -> 5 x 26 -> 4 by default, 3,358 params, 13.4 kB fp32).

    Reports parameters, bytes (fp32), validation and test MSE (per output, inputs in [0,1]), epochs, wall time [s].
    """
    from stages import train as stage

    res = _guard(lambda: stage.run(_context(config, cache_dir, seed, quiet=as_json), dataset, search, jobs))
    if not as_json and search:
        from ghcli.store import Store as _S

        art = _S(cache_dir).get("train", res.key)
        if art is not None:
            t = Table(title="random search")
            df = art.table("search.parquet").to_pandas()
            for col in df.columns:
                t.add_column(col)
            for _, r in df.iterrows():
                t.add_row(*[f"{v:.3e}" if isinstance(v, float) else str(v) for v in r])
            Console().print(t)
    _emit(res, as_json, "train")


@app.command()
def export(
    fmt: Annotated[str, typer.Option("--format", help="onnx or c.")] = "onnx",
    out: Annotated[Path, typer.Option("--out", help="Output directory.")] = Path("export"),
    model: Annotated[str | None, typer.Option("--model", help="Train artifact key [default: the configured pipeline's, trained if missing].")] = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Export the trained policy: ONNX file, or a dependency-free C source and header (no allocation)."""
    from stages import train as stage
    from ghcli import export as ex

    def go() -> StageResult:
        if fmt not in ("onnx", "c"):
            raise GhcliError(f"--format {fmt!r}: use onnx or c")
        ctx = _context(config, cache_dir, quiet=as_json)
        if model is None:
            art, _ = stage.get(ctx, stage.default_dataset(ctx))
        else:
            art = ctx.store.get("train", model)
            if art is None:
                raise GhcliError(f"--model {model}: no train artifact with that key in {ctx.store.root}")
        weights = stage.load_weights(art)
        out.mkdir(parents=True, exist_ok=True)
        paths = [ex.to_onnx(weights, out / "ghcli_policy.onnx")] if fmt == "onnx" else list(ex.to_c(weights, out))
        metrics = {"params": art.meta["metrics"]["params"], "bytes_fp32": art.meta["metrics"]["bytes"],
                   "files": {p.name: p.stat().st_size for p in paths}}
        return StageResult("export", art.key, True, [str(p) for p in paths], metrics)

    _emit(_guard(go), as_json, "export")


@app.command()
def evaluate(
    uncertainty: UncOpt = "0.1",
    days: Annotated[int | None, typer.Option("--days", help="Held-out test days to evaluate [default: config evaluate.days = 10].")] = None,
    date: Annotated[str | None, typer.Option("--date", help="Evaluate this one day instead (YYYY-MM-DD).")] = None,
    seeds: Annotated[int | None, typer.Option("--seeds", help="Noise draws per day [default: config evaluate.seeds].")] = None,
    safety: Annotated[bool | None, typer.Option("--safety/--no-safety", help="One-step model check of the network's u, falling back to the NMPC [default: on].")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Directory for PNG figures (NMPC and network side by side).")] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", help="Worker processes if the dataset must be generated [default: all cores].")] = None,
    weather: WeatherOpt = None, seed: SeedOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Compare NMPC and the network in closed loop (the paper's Tables I and II).

    Finds or computes plan, dataset and network through the store. Reports per level and controller
    S, L, V [EUR], violation minutes, tracking RMSE, time per control step [ms], fallbacks, clipped outputs,
    with 95 % confidence intervals and the paired difference network - NMPC.
    """
    from stages import evaluate as stage
    from stages.nmpc import parse_levels

    def go() -> StageResult:
        ctx = _context(config, cache_dir, seed, quiet=as_json)
        return stage.run(ctx, parse_levels(uncertainty), days, date, seeds, plot, weather, jobs, safety)

    res = _guard(go)
    if as_json:
        _emit(res, True, "evaluate")
        return
    from stages.evaluate import CONTROLLERS

    t = Table(title=f"NMPC vs network  [dim]evaluate/{res.key[:12]}{' (cached)' if res.cached else ''}[/]",
              caption="S, L, V [EUR]; minutes outside soft/hard bounds; time per step [us]")
    for col in ("unc.", "ctrl", "S ± CI95", "L", "V", "soft", "hard", "step", "fallb.", "clip"):
        t.add_column(col, justify="right", no_wrap=True)
    for level, entry in res.metrics.items():
        if not isinstance(entry, dict):
            continue
        for name in CONTROLLERS:
            s = entry[name]
            t.add_row(f"{float(level) * 100:g}%", "NMPC" if name == "nmpc" else "net",
                      f"{s['S_eur']:.1f}±{s['S_eur_ci95']:.1f}", f"{s['L_eur']:.1f}", f"{s['V_eur']:.1f}",
                      f"{s['soft_violation_min']:.0f}", f"{s['hard_violation_min']:.1f}",
                      f"{s['step_ms_mean'] * 1e3:.2f}", f"{s['fallbacks']:.1f}", f"{s['clipped_steps']:.0f}")
        t.add_row("", "net-NMPC", f"{entry['paired_S_diff_eur']:.1f}±{entry['paired_S_diff_ci95']:.1f}",
                  "", "", "", "", f"{entry['speedup']:.0f}x", "", "", end_section=True)
    Console().print(t)
    for a in res.artifacts:
        Console().print(f"[dim]artifact:[/] {a}")


@app.command()
def bench(
    steps: Annotated[int, typer.Option("--steps", help="Closed-loop NMPC steps per solver (1440 = one day).")] = 300,
    config: ConfigOpt = None, as_json: JsonOpt = False,
) -> None:
    """Time the planner [s], the NMPC solvers [ms per solve] and the policy [us per call] on this machine."""
    from ghcli import bench as b

    def go() -> dict[str, Any]:
        cfg = _context(config, None).config
        with err_console.status("benchmarking the planner (3 days)"):
            plan = b.bench_planner(cfg)
        with err_console.status(f"benchmarking the NMPC ({steps} steps per solver)"):
            nmpc_ = b.bench_nmpc(cfg, plan["sols"][-1], b.DATES[-1], steps)
        pol = b.bench_policy(cfg)
        plan.pop("sols")
        return {"planner": plan, "nmpc": nmpc_, "policy": pol}

    out = _guard(go)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
        return
    t = Table(title="ghcli bench")
    for col in ("component", "measure", "value"):
        t.add_column(col)
    p = out["planner"]
    t.add_row("planner (IPOPT)", "build [s]", f"{p['build_s']:.2f}")
    t.add_row("", "solve per day, median / max [s]", f"{p['solve_s_median']:.2f} / {p['solve_s_max']:.2f}")
    for solver, s in out["nmpc"].items():
        t.add_row(f"NMPC ({solver})", "solve median / p95 / max [ms]", f"{s['ms_median']:.2f} / {s['ms_p95']:.2f} / {s['ms_max']:.2f}")
    for name, s in out["policy"].items():
        t.add_row(f"policy ({name})", "call median / p95 [us]", f"{s['us_median']:.2f} / {s['us_p95']:.2f}")
    Console().print(t)


if __name__ == "__main__":
    main()
