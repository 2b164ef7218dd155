"""Stage ``tune``: the grower's rules tuned per month on the plant at hand (``ghcli.evaluation.tuning``).

Keyed by what a rules day depends on (model, prices, bounds, plant, weather error, actuators' minimum, the
``[tune]`` settings), the weather record and the tuning days of every month.  The tuning days of a month are
``tune.days`` days spread over it: the network's validation days first (``ghcli.learning.fit.split_days`` of
the dataset's season, as ``train`` splits it), then its other training days, never a test day or a day the
evaluation runs on.  The artifact holds each month's set-points with the untuned and the tuned score on
its tuning days, and every generation's best and mean.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.control.rules import RuleSettings
from ghcli.evaluation import tuning
from ghcli.learning.fit import split_days
from ghcli.plants import greenlight
from ghcli.plants.factory import greenlight_params
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.keys import stage_key
from ghcli.store.progress import stage_progress
from ghcli.weather.records import WeatherRecord, with_absolute_source
from stages import STAGE_VERSIONS
from stages.work import check_args, workers

STAGE = "tune"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "economics", "bounds", "plan.x0", "nmpc.dt", "nmpc.n_horizon", "weather.error_model",
         "weather.error_tau_s", "weather.error_T_floor", "seed", "dataset.steps_per_day", "evaluate.min_input",
         "plant.model", "plant.error", "plant.overrides", "control.command_decimals", "tune")
UPSTREAM = ("weather",)


def tuning_days(ctx: RunContext, rec: WeatherRecord, val: set[str], test: set[str],
                evaluated: list[dt.date]) -> dict[int, list[dt.date]]:
    """Each month of ``evaluated``: its ``tune.days`` tuning days, spread over the month: the network's
    validation days ``val`` first, then the record's other days; never a test day or an evaluated day."""
    exclude = set(evaluated) | {dt.date.fromisoformat(d) for d in test}
    days = [rec.first_day + dt.timedelta(days=i) for i in range((rec.last_day - rec.first_day).days)]
    out: dict[int, list[dt.date]] = {}
    k = ctx.config.tune.days
    for month in sorted({d.month for d in evaluated}):
        pool = [d for d in days if d.month == month and d not in exclude]
        first = [d for d in pool if d.isoformat() in val]
        rest = [d for d in pool if d.isoformat() not in val]
        chosen = _spread(first, k) if len(first) >= k else first + _spread(rest, k - len(first))
        out[month] = sorted(chosen)
    return out


def split_of(ctx: RunContext, season: list[dt.date]) -> tuple[set[str], set[str]]:
    """The validation and test days ``train`` makes of a dataset over ``season`` (``split_days``)."""
    _train, val, test = split_days(np.array([d.isoformat() for d in season]), ctx.config.seed,
                                   ctx.config.train.val_fraction)
    return set(val), set(test)


def _spread(days: list[dt.date], n: int) -> list[dt.date]:
    if n <= 0 or not days:
        return []
    pick = np.unique(np.linspace(0, len(days) - 1, min(n, len(days))).round().astype(int))
    return [days[i] for i in pick]


def key(ctx: RunContext, weather_key: str, days: dict[int, list[dt.date]]) -> str:
    """The tuning's key; ``weather_key``: the record's weather artifact at 300 s (``pipeline.record_key``)."""
    extra: dict[str, Any] = {"days": {str(m): [d.isoformat() for d in ds] for m, ds in sorted(days.items())}}
    if ctx.config.plant.model == "greenlight":  # priced on GreenLight's own figures, as evaluate prices it
        extra["pricing"] = "greenlight-figures"
        extra["greenlight"] = greenlight.model_key(greenlight.plant_mods(greenlight_params(ctx.config),
                                                                         ctx.config.economics))
    return stage_key(STAGE, VERSION, ctx.config, READS, extra, {"weather": weather_key})


def tune(ctx: RunContext, days: dict[int, list[dt.date]], k: str, record_key: str, jobs: int = 1,
         backend: str = "loky", address: str | None = None) -> Artifact:
    """Tune the rules of every month of ``days`` and store them under ``k``."""
    from joblib import delayed

    check_args(jobs, backend, address)
    cfg = with_absolute_source(ctx.config)
    t = cfg.tune
    n_days = sum(len(v) for v in days.values()) * t.draws * t.popsize * t.generations
    ctx.log(f"ghcli: tune: the rules of {len(days)} month(s), {t.generations} generations of {t.popsize} set-point "
            f"candidates, {n_days} closed-loop days")
    ctx.store.ensure_store()
    root = str(ctx.store.root.resolve())
    with (stage_progress(ctx.console, "tune", disable=ctx.quiet) as prog, workers(jobs, backend, address) as par):
        task = prog.add_task(f"tuning the rules ({len(days)} month(s))", total=t.generations, unit="generations")
        result = tuning.run(cfg, root, days, par, delayed, on_generation=lambda g: prog.update(task, completed=g))
    rows, hist = [], []
    for m, tm in sorted(result.items()):
        assert tm.best is not None
        rows.append({"month": m, **{n: getattr(tm.best, n) for n in tuning.NAMES}, "S_untuned": tm.untuned_s,
                     "S_tuned": tm.best_s, "evaluations": tm.evaluations,
                     "days": ",".join(d.isoformat() for d in tm.dates)})
        hist += [{"month": m, **h} for h in tm.history]
    table = pd.DataFrame(rows)
    payload = {"version": VERSION, "weather_key": record_key,
               "days": {str(m): [d.isoformat() for d in ds] for m, ds in sorted(days.items())}}
    metrics = {"months": len(rows), "closed_loop_days": n_days,
               "S_untuned": float(table["S_untuned"].mean()), "S_tuned": float(table["S_tuned"].mean())}
    return ctx.store.put(STAGE, k, payload, metrics=metrics,
                         tables={"settings.parquet": pa.Table.from_pandas(table, preserve_index=False),
                                 "history.parquet": pa.Table.from_pandas(pd.DataFrame(hist), preserve_index=False)})


def settings_of(cfg: Any, art: Artifact) -> dict[int, RuleSettings]:
    """The tuned set-points of every month of a tune artifact (cooling as the configured rules have it)."""
    base = RuleSettings.inside_band(cfg)
    df = art.table("settings.parquet").to_pandas()
    return {int(r["month"]): dataclasses.replace(base, **{n: float(r[n]) for n in tuning.NAMES})
            for _, r in df.iterrows()}
