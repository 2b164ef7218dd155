"""``ghcli evaluate``: the rules, the NMPC and the network in closed loop, one evaluation per plant error."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from ghcli.errors import GhcliError
from ghcli.evaluation.table import terminal
from ghcli.evaluation.tuning import lines as tuned_lines
from stages import pipeline
from stages.cli.common import (
    AddressOpt,
    BackendOpt,
    BandOpt,
    CacheOpt,
    ConfigOpt,
    GuardOpt,
    JsonOpt,
    ModelOpt,
    MonthsOpt,
    ReplanOpt,
    SafetyOpt,
    SeedOpt,
    StartOpt,
    UncOpt,
    WeatherOpt,
    context,
    echo,
    from_config,
    one_line_errors,
    parse_levels,
    setting,
)
from stages.cli.output import emit, out_dir

DaysOpt = setting(int | None, "--days", "evaluate.days", "Held-out days to evaluate")
SeedsOpt = setting(int | None, "--seeds", "evaluate.seeds", "Noise draws per day")
MinInputOpt = setting(float | None, "--min-input", "evaluate.min_input",
                      "Actuator minimum for both controllers, a fraction of full scale: commands below it are applied "
                      "as 0; 0 = the raw commands")
ControllersOpt = setting(str | None, "--controllers", "evaluate.controllers",
                         "Controllers to run, any subset of rules,nmpc,network: without network nothing is labelled "
                         "or trained, without rules nothing is tuned")
OffsetFreeOpt = setting(bool | None, "--offset-free/--no-offset-free", "evaluate.offset_free",
                        "Also run the offset-free NMPC (disturbance estimated)")


def plant_errors(text: str | None) -> list[float | None]:
    """``--plant-error`` as the plant errors to evaluate (None: the configured one)."""
    if text is None:
        return [None]
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise GhcliError(f"--plant-error {text!r}: expected a fraction or a comma-separated list") from None
    if not values:
        raise GhcliError("--plant-error: expected at least one value")
    return values


def evaluate(
    uncertainty: UncOpt = "0.1",
    days: DaysOpt = None,
    date: Annotated[str | None, typer.Option("--date", help="Evaluate this one day instead (YYYY-MM-DD).")] = None,
    seeds: SeedsOpt = None,
    safety: SafetyOpt = None,
    guard: GuardOpt = None,
    band: BandOpt = None,
    min_input: MinInputOpt = None,
    model: ModelOpt = None,
    plot: Annotated[str | None,
                    typer.Option("--plot", help="Folder for PNG figures (NMPC and network side by side).")] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", help="Worker processes for the closed loops (one day each) "
                                                       "and, if it must be generated, the dataset [default: all "
                                                       "cores].")] = None,
    backend: BackendOpt = "loky",
    address: AddressOpt = None,
    replan_every: ReplanOpt = None,
    plant_error: Annotated[
        str | None,
        typer.Option("--plant-error",
                     help="Random plants: the plant's uncertain parameters deviate by about this fraction, e.g. "
                     "0.1 or a list 0,0.1,0.2,0.3 (one evaluation each) " + from_config("plant.error")),
    ] = None,
    offset_free: OffsetFreeOpt = None,
    controllers: ControllersOpt = None,
    months: MonthsOpt = None,
    start: StartOpt = None,
    weather: WeatherOpt = None,
    seed: SeedOpt = None,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Compare the rules, the NMPC and the network in closed loop (the paper's Tables I and II).

    Finds or computes plan, dataset, network and the tuned rules through the store (on --weather, the
    whole pipeline runs on that climate). The rules row is the grower's rules tuned per month on days the
    evaluation does not use (ghcli tune; the rules as written: rules_untuned). Reports per level and
    controller S, L, V [EUR], minutes outside the soft/hard bounds, time per control step [ms] and
    fallbacks, with 95 % confidence intervals and the paired difference network - NMPC; --json has every
    figure.
    """
    params = dict(locals())

    def ctx_of(error: float | None):
        return context(evaluate, params, extra=None if error is None else {"plant.error": ("--plant-error", error)})

    def checked() -> list[float | None]:
        errors = plant_errors(plant_error)
        for e in errors:  # every value checked before any work
            ctx_of(e)
        return errors

    def go(error: float | None):
        levels = parse_levels(uncertainty)
        if plot is not None and Path(plot).exists() and not Path(plot).is_dir():
            raise GhcliError(f"--plot {plot}: expected a folder for the figures, not a file")
        ctx = ctx_of(error)
        n_jobs = (os.cpu_count() or 1) if jobs is None else jobs
        window = start is not None or months is not None
        if plot is None:
            return pipeline.evaluation(ctx, levels, date, None, n_jobs, model=model, window=window, backend=backend,
                                       address=address)
        with out_dir(plot, "--plot") as figures:
            return pipeline.evaluation(ctx, levels, date, figures, n_jobs, model=model, window=window,
                                       backend=backend, address=address)

    for error in one_line_errors(checked):
        res = one_line_errors(lambda e=error: go(e))
        if as_json:
            emit(res, True, "evaluate")
            continue
        Console().print(terminal(res.metrics, res.tables.get("about", {}), res.key, res.cached), markup=False)
        if res.metrics.get("tuned_rules"):
            for line in tuned_lines(res.metrics["tuned_rules"]):
                echo(line)
        for a in res.artifacts:
            echo(f"artifact: {a}")
