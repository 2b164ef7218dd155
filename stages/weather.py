"""Stage ``weather``: the canonical disturbance table of a record at a chosen step."""

from __future__ import annotations

import pyarrow as pa

from ghcli.context import RunContext, StageResult
from ghcli.errors import GhcliError
from ghcli.store import make_key
from ghcli.weather import WeatherRecord, load_weather, table

STAGE = "weather"
VERSION = 1


def record(ctx: RunContext, source: str | None = None) -> WeatherRecord:
    """The validated record named by ``source`` or by the configuration."""
    w = ctx.config.weather
    return load_weather(source or w.source, co2_ppm=w.co2_out_ppm, max_gap_s=w.max_gap_s)


def key(ctx: RunContext, rec: WeatherRecord, step: float) -> str:
    cfg = ctx.config.weather
    conf = {"digest": rec.digest, "step": step, "typical_year": rec.typical_year,
            "co2_out_ppm": cfg.co2_out_ppm, "max_gap_s": cfg.max_gap_s}
    return make_key(STAGE, VERSION, conf, {})


def run(ctx: RunContext, source: str | None = None, step: float = 300.0) -> StageResult:
    """Load, validate and resample the record; store it as Parquet under its key."""
    if step <= 0 or 86400 % step:
        raise GhcliError(f"--step {step:g} s must be positive and divide a day (e.g. 60, 300, 3600)")
    rec = record(ctx, source)
    k = key(ctx, rec, step)
    art = ctx.store.get(STAGE, k)
    cached = art is not None
    if art is None:
        df = table(rec, step)
        metrics = {
            "source": rec.name, "typical_year": rec.typical_year, "step_s": step, "rows": len(df),
            "start": str(df["time"].iloc[0]), "end": str(df["time"].iloc[-1]),
            "days": round(len(df) * step / 86400, 3), "months": round(len(df) * step / 86400 / 30.44, 2),
            "T_out_min": round(float(df["T_out"].min()), 2), "T_out_max": round(float(df["T_out"].max()), 2),
            "Q_rad_max": round(float(df["Q_rad"].max()), 1), "digest": rec.digest,
        }
        payload = {"version": VERSION, "source": rec.name, "step": step}
        art = ctx.store.put(STAGE, k, payload, tables={"data.parquet": pa.Table.from_pandas(df, preserve_index=False)},
                            metrics=metrics)
    return StageResult(STAGE, k, cached, [str(art.file("data.parquet"))], art.meta["metrics"])
