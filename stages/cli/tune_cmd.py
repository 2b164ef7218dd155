"""``ghcli tune``: the grower's rules tuned per month on the plant at hand (the ``rules`` row of ``evaluate``)."""

from __future__ import annotations

import os
from typing import Annotated

import typer

from ghcli.evaluation.tuning import lines as tuned_lines
from stages import pipeline
from stages.cli.common import (
    AddressOpt,
    BackendOpt,
    CacheOpt,
    ConfigOpt,
    JsonOpt,
    ModelOpt,
    MonthsOpt,
    SeedOpt,
    StartOpt,
    WeatherOpt,
    context,
    echo,
    from_config,
    one_line_errors,
)
from stages.cli.evaluate_cmd import DaysOpt
from stages.cli.output import emit


def tune(
    days: DaysOpt = None,
    model: ModelOpt = None,
    plant_error: Annotated[float | None, typer.Option("--plant-error", help="Random plants: the plant's uncertain "
                                                      "parameters deviate by about this fraction "
                                                      + from_config("plant.error"))] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", help="Worker processes [default: all cores].")] = None,
    backend: BackendOpt = "loky",
    address: AddressOpt = None,
    months: MonthsOpt = None,
    start: StartOpt = None,
    weather: WeatherOpt = None,
    seed: SeedOpt = None,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Tune the rules' set-points per month by CMA-ES to maximise S [EUR per day] on the plant at hand.

    For the months that ghcli evaluate with the same options evaluates: heating, venting for heat and for
    humidity (set-point and band), CO2 in daylight and cooling (set-point and band), each searched within
    the soft band's neighbourhood on tune.days days a month that the evaluation never uses ([tune] sets
    the days, draws, population and generations). Prints the set-points of every month and the mean S
    before and after on the tuning days. Cached: evaluate reuses it.
    """
    params = dict(locals())

    def go():
        extra = None if plant_error is None else {"plant.error": ("--plant-error", plant_error)}
        ctx = context(tune, params, extra=extra)
        n_jobs = (os.cpu_count() or 1) if jobs is None else jobs
        return pipeline.tuning(ctx, model, start is not None or months is not None, n_jobs, backend, address)

    res = one_line_errors(go)
    if as_json:
        emit(res, True, "tune")
        return
    m = res.metrics
    cached = " (cached)" if res.cached else ""
    echo(f"tune: {m['months']} month(s), {m['closed_loop_days']} closed-loop days; mean S on the tuning days "
         f"{m['S_untuned']:.2f} (as written) -> {m['S_tuned']:.2f} EUR a day (tuned){cached}")
    for line in tuned_lines(m["tuned_rules"]):
        echo(line)
    for a in res.artifacts:
        echo(f"artifact: {a}")
