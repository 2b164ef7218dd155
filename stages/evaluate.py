"""Stage ``evaluate``: the rules, the NMPC and the network in closed loop (paper Sec. V, Tables I-II, Figs. 1-2).

For every uncertainty level, day and noise draw, every controller runs from the same initial state on the same
plant under the same actual weather (``ghcli.evaluation.runs``).  Results: per-run rows, per (level, controller)
means with 95 % confidence intervals and the paired differences (``ghcli.evaluation.summary``), and
``results.md`` (``ghcli.evaluation.table``).  Which network and which days: ``stages.pipeline.evaluation``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.control.assembly import offset_free_config, policy_extension
from ghcli.control.rules import RuleSettings
from ghcli.evaluation.runs import eval_date
from ghcli.evaluation.summary import summarise
from ghcli.evaluation.table import markdown
from ghcli.learning.policy import PolicyWeights
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.plants import greenlight
from ghcli.plants.factory import greenlight_params
from ghcli.solvers.factories import compile_solvers
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.interrupt import interruptible
from ghcli.store.keys import stage_key
from ghcli.store.progress import stage_progress
from ghcli.weather.records import WeatherRecord, with_absolute_source
from stages import STAGE_VERSIONS
from stages.plan import Plan
from stages.work import workers

STAGE = "evaluate"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "economics", "bounds", "plan", "nmpc", "weather.error_model", "weather.error_tau_s",
         "weather.error_T_floor", "seed", "dataset.steps_per_day", "evaluate", "replan", "plant.model", "plant.error",
         "plant.overrides", "control.command_decimals", "tune")
UPSTREAM = ("train", "weather")


def key(ctx: RunContext, train_key: str, weather_key: str, levels: list[float], dates: list[dt.date],
        policy_override: Any = None, tune_key: str | None = None) -> str:
    extra = {"levels": levels, "dates": [d.isoformat() for d in dates], "override": repr(policy_override)}
    if tune_key is not None:  # the tuned rules' artifact (``stages.tune``): its days and settings
        extra["tuned_rules"] = tune_key
    if ctx.config.evaluate.offset_free:  # the offset-free NMPC beside the plain one: its estimator's settings
        extra["offset_free"] = offset_free_config(ctx.config).key_dict()["nmpc"]
    if ctx.config.plant.model == "greenlight":  # GreenLight's version, ghcli's actuators on it, the exporter
        extra["greenlight"] = greenlight.model_key(greenlight.plant_mods(greenlight_params(ctx.config),
                                                                         ctx.config.economics))
    return stage_key(STAGE, VERSION, ctx.config, READS, extra, {"train": train_key, "weather": weather_key})


def spread(days: list[dt.date], n: int) -> list[dt.date]:
    """``n`` days spread evenly over ``days`` (all of them if fewer)."""
    pick = np.unique(np.linspace(0, len(days) - 1, min(n, len(days))).round().astype(int))
    return [days[i] for i in pick]


def record_days(rec: WeatherRecord) -> list[dt.date]:
    """Every day of a record (a typical year: its 365 days)."""
    return [rec.first_day + dt.timedelta(days=i) for i in range((rec.last_day - rec.first_day).days + 1)]


def evaluate(ctx: RunContext, rec: WeatherRecord, plans: dict[dt.date, Plan], levels: list[float],
             weights: PolicyWeights | None, train_art: Artifact | None, k: str, record_key: str,
             policy_override: Any = None, jobs: int = 1, tuned: dict[int, RuleSettings] | None = None,
             backend: str = "loky", address: str | None = None) -> Artifact:
    """Every controller on the days of ``plans`` x ``levels`` x ``evaluate.seeds`` draws, stored under ``k``;
    ``tuned``: the tuned rules' set-points by month (the ``rules`` row; the untuned are ``rules_untuned``);
    ``evaluate.controllers`` chooses the rows (``weights`` None: no network)."""
    cfg = with_absolute_source(ctx.config)
    dates, seeds = list(plans), cfg.evaluate.seeds
    compile_solvers(cfg, ctx.store, ("nmpc", "replan") if cfg.replan.every_s > 0 else ("nmpc",),
                    ctx.store.notice)  # once here, side by side, not in every worker
    if cfg.evaluate.offset_free:
        compile_solvers(offset_free_config(cfg), ctx.store, ("nmpc",), ctx.store.notice)
    if weights is None or train_art is None:  # no network evaluated (evaluate.controllers)
        ext, path = None, None
    elif policy_override is not None:
        ext, path = None, "override"
    else:
        ext, path = policy_extension(ctx.store, weights, train_art.key)
    out = _run_days(ctx, cfg, plans, levels, weights, ext, policy_override, jobs, tuned, backend, address)
    order = {d: i for i, d in enumerate(dates)}
    runs = [r for d in dates for r in out[d][0]]
    runs.sort(key=lambda r: (r["uncertainty"], order[dt.date.fromisoformat(r["date"])]))  # stable: draw, controller
    trajs = [t for d in dates for t in out[d][1]]
    trajs.sort(key=lambda t: (float(t["uncertainty"].iloc[0]), order[dt.date.fromisoformat(t["date"].iloc[0])]))
    runs_df = pd.DataFrame(runs)
    summary = summarise(runs_df, cfg.model.k_A_gh)
    summary["policy_path"] = path
    summary["min_input"] = cfg.evaluate.min_input
    trained = {} if train_art is None else train_art.meta["payload"]
    payload = {"version": VERSION, "levels": levels, "dates": [d.isoformat() for d in dates], "seeds": seeds,
               "weather": rec.name, "weather_key": record_key, "trained_on": trained.get("weather"),
               "trained_on_key": trained.get("weather_key"), "replan_every_s": cfg.replan.every_s,
               "tuned_rules": None if tuned is None else {str(m): dataclasses.asdict(r)
                                                          for m, r in sorted(tuned.items())}}
    tables = {"runs.parquet": pa.Table.from_pandas(runs_df, preserve_index=False),
              "trajectories.parquet": pa.Table.from_pandas(pd.concat(trajs, ignore_index=True), preserve_index=False)}
    files = {"results.md": markdown(summary, runs_df).encode(),
             "results.json": json.dumps(summary, indent=1, default=float).encode()}
    return ctx.store.put(STAGE, k, payload, tables=tables, files=files, metrics=summary)


def _run_days(ctx: RunContext, cfg: Any, plans: dict[dt.date, Plan], levels: list[float], weights: PolicyWeights,
              ext: str | None, policy_override: Any, jobs: int, tuned: dict[int, RuleSettings] | None = None,
              backend: str = "loky", address: str | None = None
              ) -> dict[dt.date, tuple[list[dict], list[pd.DataFrame]]]:
    """``eval_date`` of every day: in this process (one job, one day, or a policy that cannot be pickled),
    else one worker per day (``stages.work.workers``: joblib's processes or a Dask cluster)."""
    from joblib import delayed

    root = str(ctx.store.root.resolve())
    seeds = cfg.evaluate.seeds
    out: dict[dt.date, tuple[list[dict], list[pd.DataFrame]]] = {}

    def rules_of(d: dt.date) -> RuleSettings | None:
        return None if tuned is None else tuned[d.month]

    with stage_progress(ctx.console, "evaluate", disable=ctx.quiet) as prog, interruptible() as flag:
        task = prog.add_task(f"closed loops ({len(plans)} days x {len(levels)} levels x {seeds} draws)",
                             total=len(plans), unit="days")
        if backend == "loky" and (jobs <= 1 or len(plans) == 1 or policy_override is not None):
            for d, p in plans.items():
                out[d] = eval_date(cfg, root, d, p.x, p.u, levels, seeds, weights, ext, policy_override,
                                   on_step=lambda _k: flag.check(), tuned_rules=rules_of(d))
                prog.advance(task)
        else:
            with workers(min(jobs, len(plans)), backend, address) as par:
                for d, res in par(delayed(_eval_date_job)(cfg, root, d, p.x, p.u, levels, seeds, weights, ext,
                                                          rules_of(d))
                                  for d, p in plans.items()):
                    out[d] = res
                    prog.advance(task)
    return out


def _eval_date_job(cfg: Any, root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, levels: list[float],
                   seeds: int, weights: PolicyWeights, ext: str | None,
                   tuned_rules: RuleSettings | None) -> tuple[dt.date, Any]:
    return date, eval_date(cfg, root, date, plan_x, plan_u, levels, seeds, weights, ext, None,
                           tuned_rules=tuned_rules)


def figures(ctx: RunContext, art: Artifact, out_dir: Path) -> list[str]:
    """One PNG per level and day (draw 0, at most 8): every controller's states and inputs with the reference."""
    from ghcli.plots import plot_day

    cfg = ctx.config
    tr = art.table("trajectories.parquet").to_pandas()
    paths = []
    for (level, date), g in tr[tr["draw"] == 0].groupby(["uncertainty", "date"]):
        runs = {}
        for name, sub in g.groupby("controller"):
            runs[name] = (sub[list(STATE_NAMES)].to_numpy(), sub[list(INPUT_NAMES)].to_numpy())
        first = next(iter(runs))  # every run of a day follows the same plan
        xr = g[g["controller"] == first][[f"{s}_ref" for s in STATE_NAMES]].to_numpy()
        hours = np.arange(len(xr)) * cfg.nmpc.dt / 3600
        p = Path(out_dir) / f"evaluate_{date}_u{float(level) * 100:g}.png"
        plot_day(p, cfg, hours, runs, xr, hours, f"{' vs '.join(runs)}, {date}, uncertainty {float(level) * 100:g} %")
        paths.append(str(p))
        if len(paths) >= 8:
            break
    return paths
