"""Stage ``weather``: the canonical disturbance table of a record at a chosen step."""

from __future__ import annotations

import pyarrow as pa

from ghcli.errors import GhcliError
from ghcli.store.context import RunContext, StageResult
from ghcli.store.keys import stage_key
from ghcli.weather.records import WeatherRecord, load_weather, table
from stages import STAGE_VERSIONS

STAGE = "weather"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("weather.source", "weather.co2_out_ppm", "weather.max_gap_s")  # source through the content digest
UPSTREAM: tuple[str, ...] = ()


def record(ctx: RunContext) -> WeatherRecord:
    """The validated record named by the configuration (``weather.source``, set by ``--weather``)."""
    w = ctx.config.weather
    return load_weather(w.source, co2_ppm=w.co2_out_ppm, max_gap_s=w.max_gap_s)


def key(ctx: RunContext, rec: WeatherRecord, step: float) -> str:
    """Covers the record's content digest (not its path), how it was read and the step.

    ``weather.co2_out_ppm`` enters only for a record without measured CO2 (where it fills C_out).
    """
    reads = tuple(r for r in READS if r != "weather.source" and (r != "weather.co2_out_ppm" or not rec.co2_measured))
    return stage_key(STAGE, VERSION, ctx.config, reads,
                     {"digest": rec.digest, "step": step, "typical_year": rec.typical_year})


def check_step(step: int) -> None:
    if step != int(step) or step < 60 or 86400 % step:
        raise GhcliError(f"--step {step:g}: expected whole seconds, at least 60, dividing a day (60, 300, 3600)")


def run(ctx: RunContext, step: int = 300) -> StageResult:
    """Load, validate and resample the record; store it as Parquet under its key."""
    check_step(step)
    rec = record(ctx)
    k = key(ctx, rec, step)
    art = ctx.store.get(STAGE, k)
    cached = art is not None
    if art is None:
        df = table(rec, step)
        metrics = {"source": rec.name, "typical_year": rec.typical_year, "step_s": step, "rows": len(df),
                   "start": str(df["time"].iloc[0]), "end": str(df["time"].iloc[-1]),
                   "days": round(len(df) * step / 86400, 3), "months": round(len(df) * step / 86400 / 30.44, 2),
                   "T_out_min": round(float(df["T_out"].min()), 2), "T_out_max": round(float(df["T_out"].max()), 2),
                   "Q_rad_max": round(float(df["Q_rad"].max()), 1), "digest": rec.digest}
        payload = {"version": VERSION, "source": rec.name, "step": step}
        art = ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                            metrics=metrics)
    return StageResult(STAGE, k, cached, [str(art.file("data.parquet"))], art.meta["metrics"])
