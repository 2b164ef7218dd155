"""One way upstream: how a stage gets what it depends on (weather -> plan -> dataset -> network), by key, from
the store or computed now.

The command line calls the functions here; each stage module only computes its own artifact from the inputs
it is given (``stages.plan.solve``, ``stages.generate.run``, ``stages.train.train``, ``stages.evaluate.evaluate``)
and never reaches for another stage.  Workers that need a plan (``generate``'s days, DAgger's) are handed
``plan``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import pandas as pd

from ghcli.errors import GhcliError
from ghcli.evaluation.tuning import NAMES as TUNED_NAMES
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext, StageResult
from ghcli.weather.records import WeatherRecord, parse_date, resolve_day
from stages import evaluate as evaluate_stage
from stages import export as export_stage
from stages import generate as generate_stage
from stages import identify as identify_stage
from stages import nmpc as nmpc_stage
from stages import plan as plan_stage
from stages import train as train_stage
from stages import tune as tune_stage
from stages import weather as weather_stage
from stages.work import check_args


# ---------------------------------------------------------------- weather
def record(ctx: RunContext) -> WeatherRecord:
    """The configured weather record (``weather.source``)."""
    return weather_stage.record(ctx)


def record_key(ctx: RunContext, rec: WeatherRecord) -> str:
    """The record's identity as artifacts name it in their payloads: its weather artifact's key at 300 s."""
    return weather_stage.key(ctx, rec, 300)


def weather_key(ctx: RunContext, rec: WeatherRecord) -> str:
    """The key of the record's weather artifact at ``plan.dt``: what plans, shards and evaluations key on."""
    return weather_stage.key(ctx, rec, ctx.config.plan.dt)


# ---------------------------------------------------------------- plans
def plan(ctx: RunContext, rec: WeatherRecord, date: dt.date,
         x0: tuple[float, ...] | None = None) -> tuple[plan_stage.Plan, bool]:
    """The plan of ``date`` from ``x0`` (default ``plan.x0``), from the store or solved now; (plan, cached)."""
    x0 = tuple(ctx.config.plan.x0) if x0 is None else x0
    k = plan_stage.key(ctx, weather_key(ctx, rec), date, x0)
    art = ctx.store.get(plan_stage.STAGE, k)
    if art is not None:
        return plan_stage.from_artifact(art), True
    return plan_stage.solve(ctx, rec, date, x0, k, record_key(ctx, rec))[0], False


def plan_day(ctx: RunContext, date: dt.date, plot: Path | None = None) -> StageResult:
    """``ghcli plan``: the plan of ``date`` from ``plan.x0`` on the configured weather; optionally its figure."""
    rec = record(ctx)
    resolve_day(rec, date)
    spinner = (
        ctx.console.status(f"planning {date} (288 x 300 s, IPOPT)", spinner="dots") if not ctx.quiet else nullcontext()
    )
    with spinner:
        p, cached = plan(ctx, rec, date)
    artifacts = [str(ctx.store.path(plan_stage.STAGE, p.key) / "data.parquet")]
    if plot is not None:
        artifacts.append(str(plan_stage.figure(ctx, p, f"plan {date} ({rec.name})", plot)))
    return StageResult(plan_stage.STAGE, p.key, cached, artifacts, {k: v for k, v in p.metrics.items() if k != "x_end"})


def nmpc_day(ctx: RunContext, date: dt.date, level: float, plot: Path | None = None) -> StageResult:
    """``ghcli nmpc``: the NMPC's closed loop of ``date`` at forecast-error ``level``; optionally its figure."""
    rec = record(ctx)
    resolve_day(rec, date)
    p, _ = plan(ctx, rec, date)
    k = nmpc_stage.key(ctx, p.key, date, level)
    art = ctx.store.get(nmpc_stage.STAGE, k)
    cached = art is not None
    if art is None:
        art = nmpc_stage.simulate(ctx, rec, date, level, p, k, record_key(ctx, rec))
    artifacts = [str(art.file("data.parquet"))]
    if plot is not None:
        artifacts.append(str(nmpc_stage.figure(ctx, art, p, date, level, plot)))
    return StageResult(nmpc_stage.STAGE, k, cached, artifacts, art.meta["metrics"])


# ---------------------------------------------------------------- the dataset
def season(ctx: RunContext) -> tuple[WeatherRecord, list[dt.date]]:
    """The record and the days ``dataset.start`` + ``dataset.months`` select; an error if it does not cover them."""
    rec = record(ctx)
    return rec, generate_stage.days(rec, ctx.config.dataset.start, ctx.config.dataset.months)


def dataset(ctx: RunContext, jobs: int = 1, backend: str = "loky", address: str | None = None,
            digest: bool = False) -> StageResult:
    """``ghcli generate``: the configured dataset, its missing days labelled now (resumable)."""
    rec, days = season(ctx)
    return generate_stage.run(ctx, rec, days, weather_key(ctx, rec), record_key(ctx, rec), plan, jobs, backend, address,
                              digest)


def rows(ctx: RunContext, dataset_key: str) -> pd.DataFrame:
    """Every labelled row of a dataset, its days in order."""
    return generate_stage.load_rows(ctx.store, dataset_key)


# ---------------------------------------------------------------- the network
def network(ctx: RunContext, dataset_key: str, search: int = 0) -> tuple[Artifact, bool]:
    """The network trained on ``dataset_key``, from the store or trained now; (artifact, cached).

    A stored policy whose weights fail their checks is quarantined (the store reports it) and trained again,
    visibly: the result then says ``cached: false``.
    """
    k = train_stage.key(ctx, dataset_key, search)
    art = ctx.store.get(train_stage.STAGE, k)
    if art is not None:
        try:
            train_stage.load_weights(art)
            return art, True
        except GhcliError as exc:
            ctx.store.quarantine(art.path, str(exc))
    ds = ctx.store.get(generate_stage.STAGE, dataset_key)
    if ds is None:
        raise GhcliError(f"dataset {dataset_key[:12]} is not in the store; run ghcli generate")
    return train_stage.train(ctx, rows(ctx, dataset_key), ds, search, k, plan), False


def default_network(ctx: RunContext, jobs: int = 1) -> tuple[Artifact, bool]:
    """The configured pipeline's network: its dataset generated and the network trained if missing."""
    return network(ctx, dataset(ctx, jobs=jobs).key)


def train(ctx: RunContext, dataset_text: str | None = None, search: int = 0, jobs: int = 1) -> StageResult:
    """``ghcli train``: the network on ``--dataset`` (a key or prefix) or on the configured dataset."""
    train_stage.check_search(search)
    check_args(jobs)
    if dataset_text is None:
        season(ctx)  # the configured days exist in the record, before any work
        dataset_key = dataset(ctx, jobs=jobs).key
    else:
        dataset_key = ctx.store.resolve(generate_stage.STAGE, dataset_text, "--dataset")
        if ctx.store.get(generate_stage.STAGE, dataset_key) is None:
            raise GhcliError(
                f"--dataset {dataset_key[:12]}: the dataset artifact is damaged (quarantined); run ghcli generate again"
            )
    art, cached = network(ctx, dataset_key, search)
    m = {k: v for k, v in art.meta["metrics"].items() if k != "test_days"}
    tables = {"search": art.table("search.parquet").to_pandas()} if search else {}
    return StageResult(train_stage.STAGE, art.key, cached, [str(art.file(train_stage.POLICY_FILE))], m, tables)


def trained(ctx: RunContext, model: str, option: str = "--model") -> Artifact:
    """The train artifact a key or unique prefix names (``--model``)."""
    art = ctx.store.get(train_stage.STAGE, ctx.store.resolve(train_stage.STAGE, model, option))
    if art is None:
        raise GhcliError(f"{option} {model}: the train artifact was damaged and is quarantined; retrain it")
    return art


def export(ctx: RunContext, fmt: str, out: Path, model: str | None = None) -> StageResult:
    """``ghcli export``: the policy of ``--model`` (or the configured pipeline's, trained if missing)."""
    export_stage.check_args(fmt, out)
    art = default_network(ctx)[0] if model is None else trained(ctx, model)
    return export_stage.export(art, train_stage.load_weights(art), fmt, out)


# ---------------------------------------------------------------- the evaluation
def evaluation(ctx: RunContext, levels: list[float], date: str | None = None, plot: Path | None = None, jobs: int = 1,
               model: str | None = None, window: bool = False, policy_override: Any = None, backend: str = "loky",
               address: str | None = None) -> StageResult:
    """``ghcli evaluate``: every controller on ``evaluate.days`` days (or ``date``) x ``evaluate.seeds`` draws.

    Without ``model``: the configured pipeline (dataset and network on ``weather.source``, generated and trained if
    missing), on the network's held-out test days.  With ``model`` (a train key): that network, not retrained, on
    days of the configured weather, which may be another climate: spread over the ``dataset.start`` /
    ``dataset.months`` window if ``window`` (the user gave one), else over the network's held-out test days if
    this is the record it was trained on, else over the whole record.  Every input is checked before any work.
    """
    check_args(jobs, backend, address)
    if ctx.config.plant.model == "greenlight":  # GreenLight's interpreter and its export, before any work
        from ghcli.plants.factory import greenlight_export

        greenlight_export(ctx.config, ctx.store)
    rec, train_art, dates = _evaluation_days(ctx, model, window, date, jobs)
    days, tune_key = rules_tuning(ctx, rec, train_art, dates, model)
    train_key = "none" if train_art is None else train_art.key
    k = evaluate_stage.key(ctx, train_key, weather_key(ctx, rec), levels, dates, policy_override, tune_key)
    art = ctx.store.get(evaluate_stage.STAGE, k) if policy_override is None else None
    cached = art is not None
    tuned = tuned_rules(ctx, rec, days, tune_key, jobs, backend, address) if tune_key is not None else None
    if art is None:
        plans = {d: plan(ctx, rec, d)[0] for d in dates}
        weights = None if train_art is None else train_stage.load_weights(train_art)
        art = evaluate_stage.evaluate(ctx, rec, plans, levels, weights, train_art, k,
                                      record_key(ctx, rec), policy_override, jobs, tuned, backend, address)
    artifacts = [str(art.file(n)) for n in ("runs.parquet", "trajectories.parquet", "results.md", "results.json")]
    if plot is not None:
        artifacts += evaluate_stage.figures(ctx, art, plot)
    p = art.meta["payload"]
    about = {"weather": p.get("weather"), "trained_on": p.get("trained_on"), "dates": p.get("dates"),
             "seeds": p.get("seeds")}
    metrics = {**art.meta["metrics"], "weather": about["weather"], "trained_on": about["trained_on"],
               "dates": about["dates"]}
    if tuned is not None:
        metrics["tuned_rules"] = {str(m): {n: getattr(s, n) for n in TUNED_NAMES} for m, s in sorted(tuned.items())}
        artifacts.append(str(ctx.store.get(tune_stage.STAGE, tune_key).file("settings.parquet")))
    return StageResult(evaluate_stage.STAGE, k, cached, artifacts, metrics, {"about": about})


def tuning(ctx: RunContext, model: str | None = None, window: bool = False, jobs: int = 1, backend: str = "loky",
           address: str | None = None) -> StageResult:
    """``ghcli tune``: the rules tuned for the months ``ghcli evaluate`` with the same options evaluates, from the
    store or tuned now.  Without ``model`` no network is trained: its test days come from the split ``train``
    makes of the configured season."""
    check_args(jobs, backend, address)
    if not ctx.config.tune.rules:
        raise GhcliError("tune.rules is off: there is nothing to tune (set [tune] rules = true)")
    if model is None:
        rec, days = season(ctx)
        val, test = tune_stage.split_of(ctx, days)
        dates = evaluate_stage.spread(sorted(dt.date.fromisoformat(d) for d in test), ctx.config.evaluate.days)
        tdays = tune_stage.tuning_days(ctx, rec, val, test, dates)
        k = tune_stage.key(ctx, record_key(ctx, rec), tdays)
    else:
        rec, train_art, dates = _evaluation_days(ctx, model, window, None, jobs)
        tdays, k = rules_tuning(ctx, rec, train_art, dates, model)
        assert k is not None
    art = ctx.store.get(tune_stage.STAGE, k)
    cached = art is not None
    if art is None:
        art = tune_stage.tune(ctx, tdays, k, record_key(ctx, rec), jobs, backend, address)
    settings = tune_stage.settings_of(ctx.config, art)
    metrics = {**art.meta["metrics"],
               "tuned_rules": {str(m): {n: getattr(v, n) for n in TUNED_NAMES} for m, v in sorted(settings.items())},
               "days": art.meta["payload"]["days"]}
    files = [str(art.file("settings.parquet")), str(art.file("history.parquet"))]
    return StageResult(tune_stage.STAGE, k, cached, files, metrics)


def rules_tuning(ctx: RunContext, rec: WeatherRecord, train_art: Artifact | None, dates: list[dt.date],
                 model: str | None) -> tuple[dict[int, list[dt.date]], str | None]:
    """The tuning days of every evaluated month and the tune artifact's key (None: ``tune.rules`` off or the
    rules not evaluated).  On the record the network was (or would be) trained on, its validation days come
    first and its test days never."""
    if not ctx.config.tune.rules or "rules" not in ctx.config.evaluate.controller_set:
        return {}, None
    val: set[str] = set()
    test = set() if train_art is None else set(train_art.meta["metrics"].get("test_days", []))
    if model is None or train_art is None:
        val, test = tune_stage.split_of(ctx, season(ctx)[1])
    elif train_art.meta["payload"].get("weather_key") != record_key(ctx, rec):
        test = set()  # another record: only the evaluated days are kept out
    else:  # the network's own record: its validation days first, if its split is the configured season's
        season_val, season_test = tune_stage.split_of(ctx, season(ctx)[1])
        if season_test == test:
            val = season_val
    days = tune_stage.tuning_days(ctx, rec, val, test, dates)
    return days, tune_stage.key(ctx, record_key(ctx, rec), days)


def tuned_rules(ctx: RunContext, rec: WeatherRecord, days: dict[int, list[dt.date]], k: str, jobs: int = 1,
                backend: str = "loky", address: str | None = None) -> dict[int, Any]:
    """The tuned rules' set-points of every month of ``days`` (``RuleSettings``), from the store or tuned now."""
    art = ctx.store.get(tune_stage.STAGE, k)
    if art is None:
        art = tune_stage.tune(ctx, days, k, record_key(ctx, rec), jobs, backend, address)
    return tune_stage.settings_of(ctx.config, art)


def _evaluation_days(ctx: RunContext, model: str | None, window: bool, date: str | None,
                     jobs: int) -> tuple[WeatherRecord, Artifact | None, list[dt.date]]:
    """The record, the network (None: not evaluated, not trained) and the days an evaluation runs on
    (``evaluation``'s rules)."""
    cfg = ctx.config
    if model is not None:
        rec = record(ctx)
        train_art = trained(ctx, model)
        days = season(ctx)[1] if window else evaluate_stage.record_days(rec)
        home = train_art.meta["payload"].get("weather_key") == record_key(ctx, rec)
        if home and not window and date is None:  # its own climate: the network's held-out test days
            days = [dt.date.fromisoformat(d) for d in train_art.meta["metrics"]["test_days"]]
    else:
        rec, days = season(ctx)
        train_art = None
    dates = None
    if date is not None:
        dates = [parse_date(date)]
        resolve_day(rec, dates[0])
    if train_art is None and "network" not in cfg.evaluate.controller_set:  # nothing trained: the days it would test on
        _val, test = tune_stage.split_of(ctx, days)
        return rec, None, dates or evaluate_stage.spread(sorted(dt.date.fromisoformat(d) for d in test),
                                                         cfg.evaluate.days)
    if train_art is None:
        nominal = ctx  # random plants are an evaluation's: the network is trained on the configured plant without them
        if cfg.plant.error > 0:
            nominal = dataclasses.replace(
                ctx, config=dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, error=0.0))
            )
        train_art, _ = default_network(nominal, jobs)
        if dates is None:
            dates = evaluate_stage.spread([dt.date.fromisoformat(d) for d in train_art.meta["metrics"]["test_days"]],
                                          cfg.evaluate.days)
    if dates is None:
        dates = evaluate_stage.spread(days, cfg.evaluate.days)
    return rec, train_art, dates


# ---------------------------------------------------------------- identification
def identification(ctx: RunContext, sources: list[str], params: str | None = None,
                   rec: WeatherRecord | None = None) -> tuple[StageResult, Artifact, list]:
    """``ghcli identify``: the model fitted to the measurements of ``sources`` (``rec``: the outdoor weather of
    files that lack it), from the store or fitted now; (result, artifact, segments)."""
    from ghcli.control.measurements import digest
    from ghcli.solvers.identify import parameter_names

    names = parameter_names(ctx.config, params)
    segments = identify_stage.load(ctx, sources, rec)
    k = identify_stage.key(ctx, digest(segments), names)
    art = ctx.store.get(identify_stage.STAGE, k)
    cached = art is not None
    if art is None:
        art = identify_stage.identify(ctx, segments, names, k, [str(s) for s in sources])
    files = [str(art.file(n)) for n in ("params.parquet", "correlation.parquet", "fit_rmse.parquet")]
    return StageResult(identify_stage.STAGE, k, cached, files, dict(art.meta["metrics"])), art, segments
