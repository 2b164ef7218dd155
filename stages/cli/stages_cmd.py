"""The pipeline's commands, one per stage: weather, plan, nmpc, generate, train, export."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from ghcli.weather.records import parse_date
from stages import pipeline
from stages import weather as weather_stage
from stages.cli.common import (
    AddressOpt,
    BackendOpt,
    CacheOpt,
    ConfigOpt,
    DateOpt,
    JsonOpt,
    MonthsOpt,
    PlotOpt,
    ReplanOpt,
    SeedOpt,
    StartOpt,
    WeatherOpt,
    context,
    one_level,
    one_line_errors,
    setting,
)
from stages.cli.output import emit, out_dir, plot_folder, plot_path
from stages.plan import parse_x0
from stages.work import check_args

X0Opt = setting(str | None, "--x0", "plan.x0", "Initial state T,C,RH,B [degC, ppm, %, kg m-2] inside the hard box",
                parse=parse_x0)
JobsOpt = Annotated[int, typer.Option("--jobs", help="Worker processes (one solver each), at least 1.")]


def weather_command(
    weather: WeatherOpt = None,
    step: Annotated[int, typer.Option("--step", help="Sampling step of the table [s]: whole seconds, at least 60, "
                                                     "dividing a day (60, 300, 3600).")] = 300,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Load, validate and normalise a weather record into the canonical table.

    Columns: time, T_out [degC], C_out [ppm], H_out [g m-3], Q_rad [W m-2], RH_out [%].
    """
    params = dict(locals())
    emit(one_line_errors(lambda: weather_stage.run(context(weather_command, params), step)), as_json, "weather")


def plan(date: DateOpt, weather: WeatherOpt = None, x0: X0Opt = None, plot: PlotOpt = None, config: ConfigOpt = None,
         cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Solve the day-ahead economic OCP (288 steps of 300 s): references x_ref, u_ref.

    Reports L (operating cost incl. soft-bound penalties), V (fruit value of the day's biomass)
    and S = V - L in EUR, energy [kWh], CO2 [kg], minutes outside soft/hard bounds, solver facts.
    """
    params = dict(locals())

    def go():
        day, png = parse_date(date), plot_path(plot)
        ctx = context(plan, params)
        with plot_folder(png):
            return pipeline.plan_day(ctx, day, png)

    emit(one_line_errors(go), as_json, "plan",
         ["date", "status", "iterations", "solve_s", "S_eur", "L_eur", "V_eur", "L_heat", "L_cool", "L_co2", "L_vent",
          "L_penalty", "heat_kWh", "cool_kWh", "co2_kg", "B_start", "B_end", "soft_violation_min", "hard_violation_min",
          "steps"])


def nmpc(date: DateOpt,
         uncertainty: Annotated[
             str, typer.Option("--uncertainty", help="Forecast error level as a fraction in [0, 1] (0.1 = 10 %).")
         ] = "0", seed: SeedOpt = None, weather: WeatherOpt = None, plot: PlotOpt = None,
         replan_every: ReplanOpt = None, config: ConfigOpt = None, cache_dir: CacheOpt = None,
         as_json: JsonOpt = False) -> None:
    """Run one day of the closed loop: tracking NMPC every 60 s (N = 5) on the CVODES plant.

    Prints tracking RMSE per state [degC, ppm, %, kg m-2], L, V, S [EUR], violation minutes and
    solve-time statistics [ms] (wall time around each solver call).
    """
    params = dict(locals())

    def go():
        level = one_level(uncertainty, "nmpc", " (evaluate compares several)")
        day, png = parse_date(date), plot_path(plot)
        ctx = context(nmpc, params)
        with plot_folder(png):
            return pipeline.nmpc_day(ctx, day, level, png)

    emit(one_line_errors(go), as_json, "nmpc",
         ["date", "uncertainty", "steps", "failures", "fallbacks", "rmse_T", "rmse_C", "rmse_RH", "S_eur", "L_eur",
          "V_eur", "soft_violation_min", "hard_violation_min", "solve_ms_mean", "solve_ms_sd", "solve_ms_median",
          "solve_ms_p95", "solve_ms_max", "solver_ms_median", "replans", "replans_skipped", "replan_failures",
          "replan_s"])


def generate(months: MonthsOpt = None, jobs: JobsOpt = 1, start: StartOpt = None, backend: BackendOpt = "loky",
             address: AddressOpt = None,
             weather: WeatherOpt = None, seed: SeedOpt = None, config: ConfigOpt = None, cache_dir: CacheOpt = None,
             as_json: JsonOpt = False) -> None:
    """Label months of NMPC closed loops as pairs w = [x, x_ref, u_ref, d] -> u (one row per 60 s).

    Resumable: finished days are kept as shards; the same command again computes only what is missing.
    Reports days, rows, failed NMPC solves and rows_sha256 (a digest of the labelled values, for comparing
    datasets across machines).
    """
    params = dict(locals())

    def go():
        check_args(jobs, backend, address)
        return pipeline.dataset(context(generate, params), jobs, backend, address, digest=True)

    emit(one_line_errors(go), as_json, "generate")


def train(
    dataset: Annotated[str | None, typer.Option("--dataset", help="Dataset key (or a unique prefix of 6+ hex digits) "
                                                             "[default: the configured dataset, generated if "
                                                             "missing].")] = None,
    search: Annotated[
        int,
        typer.Option("--search",
                     help="Random-search candidates (depth, width, activation) under train.max_bytes, 0 to 100."),
    ] = 0,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes if the dataset must be generated.")] = 1,
    months: MonthsOpt = None,
    start: StartOpt = None,
    weather: WeatherOpt = None,
    seed: SeedOpt = None,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Train the policy network u = pi_NN(w) (16 -> 5 x 26 -> 4 by default, 3,358 params, 13.4 kB fp32).

    Reports parameters, bytes (fp32), validation and test MSE (per output, inputs in [0,1]), epochs, wall time [s].
    """
    params = dict(locals())
    res = one_line_errors(lambda: pipeline.train(context(train, params), dataset, search, jobs))
    if not as_json and res.tables.get("search") is not None:
        df = res.tables["search"]
        t = Table(title="random search")
        for col in df.columns:
            t.add_column(col)
        for _, r in df.iterrows():
            t.add_row(*[f"{v:.3e}" if isinstance(v, float) else str(v) for v in r])
        Console().print(t, markup=False)
    emit(res, as_json, "train")


def export(
    fmt: Annotated[str, typer.Option("--format", help="onnx or c.")] = "onnx",
    out: Annotated[str, typer.Option("--out", help="Output folder (created if missing; not a file).")] = "export",
    model: Annotated[
        str | None,
        typer.Option(
            "--model",
            help="Train artifact key or unique prefix [default: the configured pipeline's, trained if missing].",
        ),
    ] = None,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Export the trained policy: ONNX file, or a dependency-free C source and header (no allocation)."""
    from stages.export import check_args as check_export

    params = dict(locals())

    def go():
        check_export(fmt, Path(out) if out.strip() else Path())
        ctx = context(export, params)
        with out_dir(out, "--out") as folder:
            return pipeline.export(ctx, fmt, folder, model)

    emit(one_line_errors(go), as_json, "export")
