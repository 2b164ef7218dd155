"""Stage ``generate``: months of NMPC closed loops as labelled pairs w -> u, parallel and resumable.

Work unit = one day.  Each day is independent: its plan starts from the configured x0, and
its closed loop starts from that x0 plus a seeded perturbation, so results depend neither
on scheduling nor on resumption.  Per day (all seeded by (root seed, day)):

* forecast-error level drawn from ``dataset.uncertainty_levels`` (the paper's 1-30 %);
* initial state perturbed uniformly by ``dataset.x0_spread``;
* every ``dataset.kick_every_s`` the plant state is kicked by up to ``dataset.kick_spread``,
  so that the data show recovery from deviations, not only the nominal trajectory.

Each sample's ``origin`` is ``warmup`` (first ``warmup_s``), ``kick`` (30 min after a kick)
or ``nominal``.  A finished day is one shard ``cache/shard/<key>/`` written atomically by
the worker; the dataset artifact is a manifest of shard keys.  A rerun skips finished shards.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.config import Config, parse_start
from ghcli.control.labelling import dataset_day, origins
from ghcli.control.loop import loop_table
from ghcli.errors import GhcliError
from ghcli.solvers.factories import compile_solvers, tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext, StageResult
from ghcli.store.keys import stage_key
from ghcli.store.progress import stage_progress
from ghcli.weather.records import NOMINAL_YEAR, WeatherRecord, cached_record, resolve_day, with_absolute_source
from stages import STAGE_VERSIONS
from stages import plan as plan_stage
from stages.work import check_args, workers

STAGE = "generate"
VERSION = STAGE_VERSIONS[STAGE]
SHARD_STAGE = "shard"
SHARD_VERSION = STAGE_VERSIONS[SHARD_STAGE]
# a shard plans its day, perturbs it and runs the NMPC on the plant: it reads what plan and nmpc read,
# the dataset's per-day settings (not months or start, which choose the days), and the forecast error
SHARD_READS = ("model", "economics", "bounds", "plan", "nmpc", "weather.error_model", "weather.error_tau_s",
               "weather.error_T_floor", "seed", "dataset.uncertainty_levels", "dataset.x0_spread",
               "dataset.kick_every_s", "dataset.kick_spread", "dataset.warmup_s", "dataset.steps_per_day",
               "plant.error", "plant.overrides")
SHARD_UPSTREAM = ("weather",)
READS = ("seed", "dataset.months", "dataset.start")
UPSTREAM = ("shard",)
TIMING_COLUMNS = ("solver_ms", "wall_ms", "estimator_us")  # measured, so not reproducible run to run
# the plan of a day, from the store or solved: (ctx, record, date) -> (Plan, cached) (``stages.pipeline.plan``)
PlanOf = Callable[[RunContext, WeatherRecord, dt.date], tuple[plan_stage.Plan, bool]]


def days(rec: WeatherRecord, start: str, months: float) -> list[dt.date]:
    """The consecutive days to label (typical years wrap around the year end, never repeating a day)."""
    year, month, day = parse_start(start)
    first = dt.date(year or NOMINAL_YEAR, month, day)
    n = max(1, round(months * 30.44))
    if rec.typical_year and n > 365:
        raise GhcliError(f"--months {months:g}: {n} days, but a typical year has 365; choose at most 11.99 months")
    out = []
    for i in range(n):
        d = first + dt.timedelta(days=i)
        if rec.typical_year:
            d = dt.date(NOMINAL_YEAR, d.month, d.day) if (d.month, d.day) != (2, 29) else None
            if d is None:
                continue
        out.append(d)
    if not rec.typical_year and not (rec.first_day <= out[0] and out[-1] <= rec.last_day):
        raise GhcliError(f"weather {rec.name} covers {rec.covered()}, but dataset.start {start} and "
                         f"dataset.months {months:g} ask for {out[0].isoformat()} to {out[-1].isoformat()}; "
                         "choose --start and --months inside the record")
    return out


def shard_key(ctx: RunContext, weather_key: str, date: dt.date) -> str:
    """``weather_key``: the record's weather artifact at ``plan.dt``."""
    return stage_key(SHARD_STAGE, SHARD_VERSION, ctx.config, SHARD_READS,
                     {"date": date.isoformat(), "plan_version": plan_stage.VERSION}, {"weather": weather_key})


def dataset_key(ctx: RunContext, shard_keys: list[str]) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {}, {"shards": ",".join(shard_keys)})


def label_day(cfg: Config, store_root: str, date_iso: str, key: str, plan_of: PlanOf,
              record_key: str) -> dict[str, Any]:
    """Worker: the day's plan (``plan_of``), its NMPC closed loop, stored as shard ``key``; the shard's summary."""
    ctx = RunContext(config=cfg, store=Store(store_root), quiet=True)
    art = ctx.store.get(SHARD_STAGE, key)
    if art is not None:
        return {**art.meta["metrics"], "cached": True}
    t_start = time.perf_counter()
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    date = dt.date.fromisoformat(date_iso)
    n = cfg.dataset.steps_per_day
    plan, _ = plan_of(ctx, rec, date)
    day, pert = dataset_day(cfg, rec, date, plan.x, plan.u, tracking_nmpc(cfg, ctx.store), 0, kicked=True)
    res, refs = day.result, day.refs
    times = resolve_day(rec, date) + (np.arange(n) * cfg.nmpc.dt).astype("timedelta64[s]")
    df = pd.DataFrame(loop_table(res, refs, times))
    df.insert(1, "day", date.isoformat())
    df["origin"] = origins(cfg, pert.kicks, n)
    df["uncertainty"] = pert.level
    df["seed"] = cfg.seed
    metrics = {"date": date_iso, "rows": n, "failed_solves": int((~res.info["success"]).sum()),
               "uncertainty": pert.level, "plan_status": plan.metrics["status"],
               "wall_s": time.perf_counter() - t_start}
    payload = {"version": SHARD_VERSION, "date": date_iso, "seed": cfg.seed, "weather": rec.name,
               "weather_key": record_key}
    ctx.store.put(SHARD_STAGE, key, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                  metrics=metrics)
    return {**metrics, "cached": False}


def run(ctx: RunContext, rec: WeatherRecord, todo_days: list[dt.date], weather_key: str, record_key: str,
        plan_of: PlanOf, jobs: int = 1, backend: str = "loky", address: str | None = None,
        digest: bool = False) -> StageResult:
    """Label ``todo_days`` of ``rec`` with ``jobs`` worker processes (``backend``: loky or dask at ``address``);
    the dataset artifact, a manifest of the days' shards."""
    check_args(jobs, backend, address)
    cfg = with_absolute_source(ctx.config)
    keys = [shard_key(ctx, weather_key, d) for d in todo_days]
    dkey = dataset_key(ctx, keys)
    t0 = time.perf_counter()
    found = {k: ctx.store.get(SHARD_STAGE, k) for k in keys}  # each shard's files are hashed once per run
    missing = [(d, k) for d, k in zip(todo_days, keys, strict=True) if found[k] is None]
    results = _label(ctx, cfg, missing, plan_of, record_key, jobs, backend, address) if missing else []
    arts = [found[k] if found[k] is not None else ctx.store.get(SHARD_STAGE, k) for k in keys]
    if any(a is None for a in arts):
        raise GhcliError("some shards are missing after the run; rerun to resume")
    manifest = pd.DataFrame(
        {"day": [d.isoformat() for d in todo_days], "shard": keys, "rows": [a.meta["metrics"]["rows"] for a in arts],
         "failed_solves": [a.meta["metrics"]["failed_solves"] for a in arts],
         "uncertainty": [a.meta["metrics"]["uncertainty"] for a in arts]}
    )
    art = ctx.store.get(STAGE, dkey)
    cached = art is not None and not results
    if art is None:
        payload = {"version": VERSION, "weather": rec.name, "weather_source": cfg.weather.source,
                   "weather_digest": rec.digest, "weather_key": record_key, "start": cfg.dataset.start,
                   "months": cfg.dataset.months}
        art = ctx.store.put(
            STAGE,
            dkey,
            payload,
            tables={"manifest.parquet": pa.Table.from_pandas(manifest, preserve_index=False)},
            metrics={"days": len(todo_days), "rows": int(manifest["rows"].sum()),
                     "failed_solves": int(manifest["failed_solves"].sum()), "rows_sha256": _digest(arts)},
        )
    computed = sum(1 for r in results if not r.get("cached"))
    metrics = {
        "days": len(todo_days),
        "rows": int(manifest["rows"].sum()),
        "failed_solves": int(manifest["failed_solves"].sum()),
        # stored with the artifact; one written before the digest existed is hashed here only if asked
        "rows_sha256": art.meta["metrics"].get("rows_sha256") or (rows_digest(ctx.store, dkey) if digest else None),
        "wall_s": time.perf_counter() - t0,
        "shards_computed": computed,
        "shards_cached": len(todo_days) - computed,
        "first_day": todo_days[0].isoformat(),
        "last_day": todo_days[-1].isoformat(),
    }
    return StageResult(STAGE, dkey, cached, [str(art.file("manifest.parquet"))], metrics)


def _label(ctx: RunContext, cfg: Config, missing: list[tuple[dt.date, str]], plan_of: PlanOf, record_key: str,
           jobs: int, backend: str, address: str | None) -> list[dict[str, Any]]:
    """Label the ``missing`` (day, shard key) pairs in parallel, with a progress bar; their summaries."""
    from joblib import delayed
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    ctx.log("ghcli: generate: loading or compiling the planner and the NMPC (compiled once per store)")
    compile_solvers(cfg, ctx.store, ("plan", "nmpc"), ctx.store.notice)  # once here, side by side, not in every worker
    steps = cfg.dataset.steps_per_day
    columns = [TextColumn("[bold]labelling"), BarColumn(), MofNCompleteColumn(), TextColumn("days"),
               TextColumn("{task.fields[steps]:,} steps"), TimeElapsedColumn(), TextColumn("ETA"),
               TimeRemainingColumn()]
    ctx.store.ensure_store()
    root = str(ctx.store.root.resolve())
    results: list[dict[str, Any]] = []
    with (stage_progress(ctx.console, "generate", *columns, transient=False, disable=ctx.quiet) as prog,
          workers(jobs, backend, address) as par):
        task = prog.add_task("labelling", total=len(missing), unit="days", steps=0)
        for out in par(delayed(label_day)(cfg, root, d.isoformat(), k, plan_of, record_key) for d, k in missing):
            results.append(out)
            prog.update(task, advance=1, steps=len(results) * steps)
    return results


def _digest(shards: list) -> str:
    """SHA-256 of the labelled values of these shards in order: every numeric column but the timings as float64
    bytes (w, u, the next state, the solver's success and iterations, the level), independent of the Parquet
    encoding, so two machines can compare their datasets."""
    h = hashlib.sha256()
    for shard in shards:
        df = shard.table().to_pandas().drop(columns=list(TIMING_COLUMNS), errors="ignore")
        num = df.select_dtypes(include=["number", "bool"])
        h.update(",".join(num.columns).encode())
        h.update(np.ascontiguousarray(num.to_numpy(dtype=np.float64)).tobytes())
    return h.hexdigest()


def rows_digest(store: Store, dataset_key_: str) -> str:
    """``_digest`` of a stored dataset's shards (for artifacts written before the digest was recorded)."""
    art = store.get(STAGE, dataset_key_)
    shards = [store.get(SHARD_STAGE, k) for k in art.table("manifest.parquet").column("shard").to_pylist()]
    if any(s is None for s in shards):
        raise GhcliError(f"a shard of dataset {dataset_key_[:12]} is missing or corrupt; rerun ghcli generate")
    return _digest(shards)


def load_rows(store: Store, dataset_key_: str) -> pd.DataFrame:
    """All rows of a dataset, shards in manifest order."""
    art = store.get(STAGE, dataset_key_)
    if art is None:
        raise GhcliError(f"dataset {dataset_key_[:12]} is not in the store; run ghcli generate")
    frames = []
    for k in art.table("manifest.parquet").column("shard").to_pylist():
        shard = store.get(SHARD_STAGE, k)
        if shard is None:
            raise GhcliError(
                f"shard {k[:12]} of dataset {dataset_key_[:12]} is missing or corrupt; rerun ghcli generate"
            )
        frames.append(shard.table().to_pandas())
    return pd.concat(frames, ignore_index=True)
