"""Weather records: reading, validation, canonical units and day slices.

Canonical columns (one name and unit each, used everywhere):

=========  ==========  ===============================================
time       -           timestamp, local standard time (naive)
T_out      degC        outdoor air temperature
C_out      ppm         outdoor CO2 concentration
H_out      g m-3       outdoor absolute humidity
Q_rad      W m-2       outdoor global horizontal radiation
RH_out     %           outdoor relative humidity (derived, <= 100)
=========  ==========  ===============================================

Sources: the bundled records (``greensboro``: NREL TMY3, a typical year, hourly;
``bleiswijk``: measured, 5 min, 2009-10-20 to 2010-02-07), a user's EnergyPlus ``.epw`` or
TMY3 ``.csv`` (read with ``pvlib.iotools``), or a CSV in the documented schema (README.md, "Your own climate").
Typical-year records are indexed by month and day; dated records by the full date.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ghcli.config import Config
from ghcli.datafiles import data_file
from ghcli.errors import GhcliError
from ghcli.model.greenhouse import h_sat_exact, p_sat

CANONICAL = ("T_out", "C_out", "H_out", "Q_rad")
NOMINAL_YEAR = 2001  # typical-year records are placed in this (non-leap) year
BUNDLED = {"greensboro": "greensboro_tmy3.parquet", "bleiswijk": "bleiswijk_2009.parquet"}
CO2_MEASURED = {"greensboro": False, "bleiswijk": True}  # TMY3 has no CO2: weather.co2_out_ppm fills it
RANGES = {"T_out": (-60.0, 60.0), "C_out": (150.0, 5000.0), "H_out": (0.0, 100.0), "Q_rad": (-10.0, 1500.0)}
MAX_FILE_BYTES = 256 * 1024 * 1024  # a year of 1-minute rows is ~40 MB as CSV; larger files are refused, not read whole


@dataclass(frozen=True)
class WeatherRecord:
    """A validated weather record at its native step, in canonical units."""

    name: str
    data: pd.DataFrame
    typical_year: bool
    digest: str
    co2_measured: bool = True  # False: C_out is the configured constant weather.co2_out_ppm

    @property
    def first_day(self) -> dt.date:
        return self.data["time"].iloc[0].date()

    @property
    def last_day(self) -> dt.date:
        return (self.data["time"].iloc[-1] - pd.Timedelta(seconds=1)).date()

    def covered(self) -> str:
        return f"{self.first_day.isoformat()} to {self.last_day.isoformat()}"


def rh_from_h(H: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Relative humidity [%] from absolute humidity [g m-3] and temperature [degC]."""
    return 100 * np.asarray(H) / np.asarray(h_sat_exact(np.asarray(T)))


def h_from_rh(RH: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Absolute humidity [g m-3] from relative humidity [%] and temperature [degC]."""
    return np.asarray(RH) / 100 * np.asarray(h_sat_exact(np.asarray(T)))


def h_from_vp(vp: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Absolute humidity [g m-3] from vapour pressure [Pa]."""
    return 2.1668 * np.asarray(vp) / (np.asarray(T) + 273.15)


def ppm_from_mgm3(C: np.ndarray, T: np.ndarray) -> np.ndarray:
    """CO2 ppm from mg m-3 at temperature T [degC]."""
    return np.asarray(C) * 1e-3 * (np.asarray(T) + 273.15) / 0.53637


def check_rh(rh: np.ndarray, name: str, times: pd.Series | None = None) -> np.ndarray:
    """Relative humidity [%] must lie in [0, 100]; an error names the row and value (never clipped silently)."""
    rh = np.asarray(rh, dtype=np.float64)
    bad = np.flatnonzero(np.isfinite(rh) & ((rh < 0) | (rh > 100)))
    if bad.size:
        i = int(bad[0])
        when = f" ({times.iloc[i]})" if times is not None else ""
        raise GhcliError(f"weather {name}: RH_out = {rh[i]:g} % in row {i + 1}{when} is outside [0, 100] %")
    return rh


def _digest(df: pd.DataFrame) -> str:
    h = hashlib.sha256()
    h.update(df["time"].to_numpy().astype("datetime64[s]").astype(np.int64).tobytes())
    for col in CANONICAL:
        h.update(np.ascontiguousarray(df[col].to_numpy(np.float64)).tobytes())
    return h.hexdigest()


def canonicalise(df: pd.DataFrame, name: str, typical_year: bool, max_gap_s: float,
                 co2_measured: bool = True) -> WeatherRecord:
    """Validate ``df`` (time + canonical columns), fill short gaps, clip, derive RH_out."""
    missing = [c for c in ("time", *CANONICAL) if c not in df.columns]
    if missing:
        raise GhcliError(f"weather {name}: missing column(s) {', '.join(missing)}")
    df = df[["time", *CANONICAL]].copy()
    df["time"] = pd.to_datetime(df["time"])
    if getattr(df["time"].dt, "tz", None) is not None:
        df["time"] = df["time"].dt.tz_localize(None)
    df = df.sort_values("time", kind="stable").reset_index(drop=True)
    if len(df) < 2:
        raise GhcliError(f"weather {name}: fewer than two rows")
    secs = df["time"].to_numpy().astype("datetime64[s]").astype(np.int64)
    steps = np.diff(secs)
    if np.any(steps <= 0):
        raise GhcliError(f"weather {name}: duplicate timestamp at {df['time'].iloc[int(np.argmin(steps)) + 1]}")
    worst = int(np.argmax(steps))
    if steps[worst] > max_gap_s + np.median(steps):
        raise GhcliError(f"weather {name}: gap of {steps[worst] / 3600:.1f} h after {df['time'].iloc[worst]} "
                         f"(longest fillable gap {max_gap_s / 3600:.1f} h)")
    for col in CANONICAL:
        values = np.array(pd.to_numeric(df[col], errors="coerce"), dtype=np.float64, copy=True)  # writable
        bad = ~np.isfinite(values)
        if bad.all():
            raise GhcliError(f"weather {name}: column {col} has no numeric values")
        if bad.any():
            run = _longest_run(bad, secs)
            if run > max_gap_s:
                first = df["time"].iloc[int(np.argmax(bad))]
                raise GhcliError(f"weather {name}: {col} is missing for {run / 3600:.1f} h near {first} "
                                 f"(longest fillable gap {max_gap_s / 3600:.1f} h)")
            values[bad] = np.interp(secs[bad], secs[~bad], values[~bad])
        lo, hi = RANGES[col]
        if values.min() < lo or values.max() > hi:
            i = int(np.argmin(values)) if values.min() < lo else int(np.argmax(values))
            raise GhcliError(f"weather {name}: {col} = {values[i]:g} at {df['time'].iloc[i]} is outside "
                             f"the physical range [{lo:g}, {hi:g}]")
        df[col] = values
    if typical_year:
        first, last = df["time"].iloc[0], df["time"].iloc[-1]
        if (first > pd.Timestamp(NOMINAL_YEAR, 1, 1, 1) or last < pd.Timestamp(NOMINAL_YEAR, 12, 31, 23)
                or first.year != last.year):
            raise GhcliError(f"weather {name}: a typical-year file must cover 1 January to 31 December; "
                             f"this one covers {first:%m-%d %H:%M} to {last:%m-%d %H:%M}")
    df["Q_rad"] = df["Q_rad"].clip(lower=0.0)  # the small negative night readings of pyranometers
    df["H_out"] = np.minimum(df["H_out"], h_sat_exact(df["T_out"].to_numpy()))
    df["RH_out"] = rh_from_h(df["H_out"].to_numpy(), df["T_out"].to_numpy())
    return WeatherRecord(name=name, data=df, typical_year=typical_year, digest=_digest(df), co2_measured=co2_measured)


def _longest_run(mask: np.ndarray, secs: np.ndarray) -> float:
    """Longest duration [s] of consecutive True entries, measured between valid neighbours."""
    longest, start = 0.0, None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if (not m or i == len(mask) - 1) and start is not None:
            end = i if not m else i + 1
            left = secs[start - 1] if start > 0 else secs[start]
            right = secs[end] if end < len(secs) else secs[-1]
            longest = max(longest, float(right - left))
            start = None
    return longest


def _typical(df: pd.DataFrame, shift_min: float) -> pd.DataFrame:
    """Place a typical-year table in NOMINAL_YEAR, its stamps moved by ``shift_min`` to mid-interval."""
    t = pd.to_datetime(df["time"]).dt.tz_localize(None) + pd.Timedelta(minutes=shift_min)
    df = df.copy()
    df["time"] = [x.replace(year=NOMINAL_YEAR) for x in t]
    return df


def read_tmy3(path: Path, co2_ppm: float) -> pd.DataFrame:
    """A TMY3 file through ``pvlib.iotools.read_tmy3`` as a canonical (unvalidated) table."""
    import pvlib

    try:
        data, _meta = pvlib.iotools.read_tmy3(str(path), coerce_year=NOMINAL_YEAR)
    except Exception as exc:  # pvlib raises many kinds on malformed files
        raise GhcliError(f"weather {path}: not a readable TMY3 file ({_why(exc)})") from None
    return _from_pvlib(data, co2_ppm, path, shift_min=-30)  # pvlib stamps TMY3 hours at their end


def _why(exc: Exception) -> str:
    """What pvlib's exception says about a malformed file, in words (a KeyError is a missing field)."""
    return f"no field {exc} in its header or data" if isinstance(exc, KeyError) else str(exc) or type(exc).__name__


def read_epw(path: Path, co2_ppm: float) -> pd.DataFrame:
    """An EnergyPlus EPW file through ``pvlib.iotools.read_epw``."""
    import pvlib

    try:
        data, _meta = pvlib.iotools.read_epw(str(path), coerce_year=NOMINAL_YEAR)
    except Exception as exc:
        raise GhcliError(f"weather {path}: not a readable EPW file ({_why(exc)})") from None
    return _from_pvlib(data, co2_ppm, path, shift_min=30)  # pvlib stamps EPW hours at their start


def _from_pvlib(data: pd.DataFrame, co2_ppm: float, path: Path, shift_min: float) -> pd.DataFrame:
    need = {"temp_air": "dry-bulb temperature", "relative_humidity": "relative humidity", "ghi": "GHI"}
    missing = [v for k, v in need.items() if k not in data.columns]
    if missing:
        raise GhcliError(f"weather {path}: missing {', '.join(missing)}")
    T = data["temp_air"].to_numpy(np.float64)
    rh = check_rh(data["relative_humidity"].to_numpy(np.float64), str(Path(path).name))
    df = pd.DataFrame({"time": data.index.tz_localize(None) if data.index.tz is not None else data.index, "T_out": T,
                       "C_out": co2_ppm, "H_out": h_from_rh(rh, T), "Q_rad": data["ghi"].to_numpy(np.float64)})
    return _typical(df, shift_min)


def read_schema_csv(path: Path, co2_ppm: float) -> pd.DataFrame:
    """A CSV in the documented schema: time, T_out [degC], RH_out [%] or H_out [g m-3],
    Q_rad [W m-2], optional C_out [ppm]."""
    try:
        df = pd.read_csv(path)
    except Exception as exc:
        raise GhcliError(f"weather {path}: not a readable CSV ({type(exc).__name__})") from None
    if "time" not in df.columns:
        raise GhcliError(f"weather {path}: missing column time (schema: time,T_out,RH_out|H_out,Q_rad[,C_out])")
    df["time"] = parse_times(df["time"], path)
    if "H_out" not in df.columns:
        if "RH_out" not in df.columns:
            raise GhcliError(f"weather {path}: missing column RH_out or H_out")
        rh = check_rh(pd.to_numeric(df["RH_out"], errors="coerce").to_numpy(np.float64), path.name, df["time"])
        df["H_out"] = h_from_rh(rh, pd.to_numeric(df["T_out"], errors="coerce") if "T_out" in df else np.nan)
    df.attrs["co2_measured"] = "C_out" in df.columns
    if "C_out" not in df.columns:
        df["C_out"] = co2_ppm
    return df


_OFFSET = re.compile(r"(?:Z|[+-]\d{2}:?\d{2})$")


def parse_times(col: pd.Series, path: Path) -> pd.Series:
    """ISO 8601 stamps as naive local standard time.

    Stamps without an offset are taken as they are.  Stamps with UTC offsets (``+01:00``, ``Z``)
    are converted to the file's *standard* time, its smallest offset: a CET/CEST file becomes CET
    throughout, so a daylight-saving change neither repeats nor skips an hour.
    """
    text = col.astype(str).str.strip()
    has = text.str.contains(_OFFSET)
    try:
        if not has.any():
            return pd.to_datetime(text, format="ISO8601")
        if not has.all():
            raise GhcliError(f"weather {path}: column time mixes stamps with and without a UTC offset")
        utc = pd.to_datetime(text, format="ISO8601", utc=True)
    except GhcliError:
        raise
    except (ValueError, TypeError):
        raise GhcliError(f"weather {path}: column time is not ISO 8601 timestamps (e.g. 2020-06-01T00:00)") from None
    off = text.str.extract(r"(Z|[+-]\d{2}:?\d{2})$")[0].str.replace("Z", "+00:00").str.replace(":", "")
    minutes = off.str[0].map({"+": 1, "-": -1}) * (off.str[1:3].astype(int) * 60 + off.str[3:5].astype(int))
    return (utc + pd.Timedelta(minutes=int(minutes.min()))).dt.tz_localize(None)


def _is_tmy3(path: Path) -> bool:
    with open(path, errors="replace") as fh:
        fh.readline()
        return "Date (MM/DD/YYYY)" in fh.readline()


def load_weather(source: str, co2_ppm: float = 415.0, max_gap_s: float = 3600.0) -> WeatherRecord:
    """A validated record from a bundled name or a file path (.epw, TMY3 .csv, schema .csv).

    Where a record has no outdoor CO2 (TMY3, EPW, a schema CSV without C_out), C_out is the
    constant ``co2_ppm`` [ppm]; a record that measures it (Bleiswijk) keeps its own values.
    """
    if source in BUNDLED:
        df = pd.read_parquet(data_file(f"weather/{BUNDLED[source]}"))
        if not CO2_MEASURED[source]:
            df["C_out"] = float(co2_ppm)
        return WeatherRecord(source, df, typical_year=source == "greensboro", digest=_digest(df),
                             co2_measured=CO2_MEASURED[source])
    path = Path(source)
    if path.is_dir():
        raise GhcliError(f"weather: {source!r} is a folder, not a weather file")
    if not path.is_file():
        raise GhcliError(f"weather: no bundled record or file named {source!r} "
                         f"(bundled: {', '.join(BUNDLED)})")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise GhcliError(f"weather {path}: {size / 1e6:.0f} MB is larger than the {MAX_FILE_BYTES / 1e6:.0f} MB "
                         "ghcli reads; cut the file to the months you need")
    with open(path, "rb") as fh:
        if b"\0" in fh.read(65536):
            raise GhcliError(f"weather {path}: a binary file, not a text weather file")
    suffix = path.suffix.lower()
    if suffix == ".epw":
        return canonicalise(read_epw(path, co2_ppm), path.name, True, max_gap_s, co2_measured=False)
    if suffix == ".csv" and _is_tmy3(path):
        return canonicalise(read_tmy3(path, co2_ppm), path.name, True, max_gap_s, co2_measured=False)
    if suffix == ".csv":
        raw = read_schema_csv(path, co2_ppm)
        return canonicalise(raw, path.name, False, max_gap_s, co2_measured=bool(raw.attrs.get("co2_measured", True)))
    raise GhcliError(f"weather {path}: unknown format {suffix!r} (use .epw, TMY3 .csv or schema .csv)")


@functools.lru_cache(maxsize=4)
def cached_record(source: str, co2_ppm: float, max_gap_s: float) -> WeatherRecord:
    """``load_weather``, once per process for the same arguments (workers label many days of one record)."""
    return load_weather(source, co2_ppm, max_gap_s)


def with_absolute_source(cfg: Config) -> Config:
    """``cfg`` for worker processes: a weather file given by a relative path made absolute (workers may run in
    another folder or on another host); bundled names stay names."""
    src = cfg.weather.source
    src = src if src in BUNDLED else str(Path(src).resolve())
    return dataclasses.replace(cfg, weather=dataclasses.replace(cfg.weather, source=src))


def _seconds(times: pd.Series | np.ndarray) -> np.ndarray:
    return np.asarray(times).astype("datetime64[s]").astype(np.int64).astype(np.float64)


def sample(record: WeatherRecord, times: np.ndarray) -> np.ndarray:
    """Weather (n, 4) [T_out, C_out, H_out, Q_rad] at ``times`` (datetime64), linear in time.

    Typical-year records wrap around the year end; dated records hold their end values.
    """
    t_rec = _seconds(record.data["time"])
    t = _seconds(times)
    out = np.empty((len(t), len(CANONICAL)))
    if record.typical_year:
        period = 365 * 86400.0
        origin = _seconds(np.array([np.datetime64(f"{NOMINAL_YEAR}-01-01T00:00:00")]))[0]
        t = origin + np.mod(t - origin, period)
        t_rec = np.concatenate([t_rec[-1:] - period, t_rec, t_rec[:1] + period])
    for j, col in enumerate(CANONICAL):
        v = record.data[col].to_numpy(np.float64)
        if record.typical_year:
            v = np.concatenate([v[-1:], v, v[:1]])
        out[:, j] = np.interp(t, t_rec, v)
    out[:, 2] = np.minimum(out[:, 2], h_sat_exact(out[:, 0]))
    return out


def resolve_day(record: WeatherRecord, date: dt.date) -> np.datetime64:
    """Midnight of ``date`` on the record's time axis; an error names the covered range."""
    if record.typical_year:
        if (date.month, date.day) == (2, 29):
            raise GhcliError(f"weather {record.name}: a typical year has no 29 February")
        return np.datetime64(dt.datetime(NOMINAL_YEAR, date.month, date.day), "s")
    if not record.first_day <= date <= record.last_day:
        raise GhcliError(f"weather {record.name}: {date.isoformat()} is outside the record, "
                         f"which covers {record.covered()}")
    return np.datetime64(dt.datetime(date.year, date.month, date.day), "s")


def day_weather(record: WeatherRecord, date: dt.date, step: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples from midnight of ``date`` every ``step`` [s]: (times, d (n, 4))."""
    t0 = resolve_day(record, date)
    times = t0 + (np.arange(n) * step).astype("timedelta64[s]")
    return times, sample(record, times)


def table(record: WeatherRecord, step: float) -> pd.DataFrame:
    """The whole record resampled every ``step`` [s], canonical columns plus RH_out."""
    t0 = np.datetime64(dt.datetime.combine(record.first_day, dt.time()), "s")
    t1 = np.datetime64(dt.datetime.combine(record.last_day, dt.time()), "s") + np.timedelta64(86400, "s")
    times = np.arange(t0, t1, np.timedelta64(int(step), "s"))
    d = sample(record, times)
    df = pd.DataFrame(d, columns=list(CANONICAL))
    df.insert(0, "time", times)
    df["RH_out"] = np.minimum(rh_from_h(df["H_out"].to_numpy(), df["T_out"].to_numpy()), 100.0)
    return df


def parse_date(text: str) -> dt.date:
    """A date from YYYY-MM-DD (or MM-DD, placed in the nominal year)."""
    try:
        if len(text) == 5:
            return dt.date.fromisoformat(f"{NOMINAL_YEAR}-{text}")
        return dt.date.fromisoformat(text)
    except ValueError:
        raise GhcliError(f"date {text!r} is not a calendar date YYYY-MM-DD") from None


__all__ = ["WeatherRecord", "day_weather", "load_weather", "p_sat", "parse_date", "sample", "table"]
