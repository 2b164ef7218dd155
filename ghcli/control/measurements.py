"""Measured trajectories of a compartment, as ``ghcli identify`` reads them: time, climate x = [T, C, RH], the
commands u applied and the outdoor weather d, split into segments at gaps and time jumps.

Sources (``read``): a ``ghcli control`` or ``ghcli bridge`` run (its folder, or ``run:NAME`` in the store; a
bridge's dry run gives the climate computer's actuator positions as the commands), a ``ghcli plant-sim --out``
file (with ``--sensor-noise``, its ``*_measured`` columns), ``evaluate``'s ``trajectories.parquet``, or a
climate computer's export (CSV or Parquet) with the columns of ``EXPORT_COLUMNS``, at any regular step; outdoor
weather a file lacks is taken from a weather record.  Nothing is interpolated: a command holds from its sample
to the next, and a gap or a step that is not the file's regular step ends a segment.  Every problem is a
one-line error naming the file and the column.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ghcli.control.protocol import STATE_RANGE
from ghcli.errors import GhcliError
from ghcli.model.signals import INPUT_NAMES
from ghcli.solvers.identify import Segment
from ghcli.weather.records import RANGES, WeatherRecord, h_from_rh, parse_times, sample

CLIMATE = ("T", "C", "RH")
EXPORT_COLUMNS = ("time", *CLIMATE, *INPUT_NAMES)  # and T_out, RH_out or H_out, Q_rad, optional C_out
CLIMATE_RANGE = {c: STATE_RANGE[c] for c in CLIMATE}  # what the controller takes (RH above 100: supersaturated)


def _frame(path: Path, store_root: Path | None) -> tuple[str, pd.DataFrame]:
    """(kind, rows) of a source: run, plant-sim, evaluate or export."""
    from ghcli.control.runlog import read_log, run_dir

    text = str(path)
    if text.startswith("run:"):
        if store_root is None:
            raise GhcliError(f"--data {text}: a run name needs the store (--cache-dir)")
        from ghcli.store.artifacts import Store

        path = run_dir(Store(store_root), text[4:])
    if path.is_dir():
        if not (path / "run.json").is_file():
            raise GhcliError(f"--data {path}: a folder but not a ghcli control run (no run.json)")
        df = read_log(path)
        if not len(df):
            raise GhcliError(f"--data {path}: the run has no logged steps yet")
        return "run", df[df["step"] >= 0].reset_index(drop=True)
    if not path.is_file():
        raise GhcliError(f"--data {path}: no such file or run")
    try:
        df = pd.read_parquet(path) if path.suffix.lower() == ".parquet" else pd.read_csv(path)
    except Exception as exc:  # pyarrow and pandas raise many kinds on unreadable files
        raise GhcliError(f"--data {path}: not a readable CSV or Parquet file ({type(exc).__name__})") from None
    if "latency_ms" in df.columns:
        return "plant-sim", df
    if {"controller", "draw", "uncertainty"} <= set(df.columns):
        return "evaluate", df
    return "export", df


def _require(df: pd.DataFrame, cols: tuple[str, ...], where: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise GhcliError(f"--data {where}: missing column(s) {', '.join(missing)} (needs {', '.join(cols)})")


def _numbers(df: pd.DataFrame, col: str, where: str, lo: float, hi: float) -> np.ndarray:
    """Column ``col`` as floats, every value finite and inside [lo, hi]; an error names the first bad row."""
    v = pd.to_numeric(df[col], errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise GhcliError(f"--data {where}: column {col} has a missing or non-numeric value in row {bad[0] + 1}")
    out = np.flatnonzero((v < lo) | (v > hi))
    if out.size:
        i = out[0]
        raise GhcliError(f"--data {where}: column {col} = {v[i]:g} in row {i + 1} is outside [{lo:g}, {hi:g}]")
    return v


def _weather(df: pd.DataFrame, times: np.ndarray, where: str, rec: WeatherRecord | None, co2_ppm: float) -> np.ndarray:
    """d (n, 4) from the rows' T_out, RH_out or H_out, Q_rad and C_out, or from the record ``rec``."""
    if "T_out" not in df.columns or ("RH_out" not in df.columns and "H_out" not in df.columns) \
            or "Q_rad" not in df.columns:
        if rec is None:
            raise GhcliError(f"--data {where}: no outdoor columns T_out, RH_out or H_out, Q_rad; give them or "
                             "--weather FILE for the outdoor weather")
        return sample(rec, times)
    T = _numbers(df, "T_out", where, *RANGES["T_out"])
    if "H_out" in df.columns:
        H = _numbers(df, "H_out", where, *RANGES["H_out"])
    else:
        H = h_from_rh(_numbers(df, "RH_out", where, 0.0, 100.0), T)
    C = _numbers(df, "C_out", where, *RANGES["C_out"]) if "C_out" in df.columns else np.full(len(df), co2_ppm)
    Q = np.maximum(_numbers(df, "Q_rad", where, *RANGES["Q_rad"]), 0.0)
    return np.column_stack([T, C, H, Q])


def _times(df: pd.DataFrame, kind: str, where: str, step_s: float) -> np.ndarray:
    """The rows' times as datetime64[s]: the ``time`` column, or (plant-sim, evaluate) date and step."""
    if "time" in df.columns:
        try:
            t = parse_times(df["time"], Path(where))
        except GhcliError as exc:
            raise GhcliError(f"--data {where}: column time: {str(exc).split(': ', 1)[-1]}") from None
        return t.to_numpy().astype("datetime64[s]")
    if kind == "evaluate":
        day = pd.to_datetime(df["date"]).to_numpy().astype("datetime64[s]")
        return day + (df["step"].to_numpy() * step_s).astype("timedelta64[s]")
    raise GhcliError(f"--data {where}: missing column time")


def _runs(kind: str, df: pd.DataFrame) -> list[pd.DataFrame]:
    """The independent trajectories of a file: evaluate's runs one by one, everything else as one."""
    if kind != "evaluate":
        return [df]
    return [g.sort_values("step") for _, g in df.groupby(["controller", "uncertainty", "date", "draw"], sort=True)]


def measured(df: pd.DataFrame, channel: str) -> str:
    """The column of what the sensors reported for ``channel``: ``T_measured`` etc. where a plant-sim run added
    sensor noise (its ``T`` is the plant's true state), else ``T``."""
    return f"{channel}_measured" if f"{channel}_measured" in df.columns else channel


def applied(df: pd.DataFrame, command: str) -> str:
    """The column of the command that acted on the greenhouse: in a bridge's read-only dry run (nothing written),
    the climate computer's own actuator positions ``applied_u_V`` etc., else the controller's ``u_V``."""
    col = f"applied_{command}"
    if col in df.columns and "written" in df.columns and not df["written"].astype(bool).any():
        return col
    return command


def read(path: Path | str, store_root: Path | None = None, rec: WeatherRecord | None = None, co2_ppm: float = 415.0,
         step_s: float = 60.0) -> list[Segment]:
    """The segments of one source (see the module); ``rec`` gives outdoor weather a file lacks, ``step_s`` the
    step of evaluate's trajectories."""
    kind, df = _frame(Path(path), store_root)
    where = str(path)
    out = []
    for run in _runs(kind, df):
        _require(run, (*CLIMATE, *INPUT_NAMES), where)
        t = _times(run, kind, where, step_s)
        steps = np.diff(t.astype(np.int64))
        if np.any(steps <= 0):
            i = int(np.flatnonzero(steps <= 0)[0]) + 1
            raise GhcliError(f"--data {where}: column time is not increasing at row {i + 1} ({t[i]} after {t[i - 1]})")
        x = np.column_stack([_numbers(run, measured(run, c), where, *CLIMATE_RANGE[c]) for c in CLIMATE])
        u = np.column_stack([_numbers(run, applied(run, c), where, 0.0, 1.0) for c in INPUT_NAMES])
        d = _weather(run, t, where, rec, co2_ppm)
        out += split(where, t, x, u, d)
    return out


def split(source: str, t: np.ndarray, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> list[Segment]:
    """Segments of rows at the most common step: a gap or a step that differs ends one."""
    secs = t.astype("datetime64[s]").astype(np.int64)
    steps = np.diff(secs)
    if not len(steps):
        return []
    vals, counts = np.unique(steps, return_counts=True)
    step = int(vals[np.argmax(counts)])
    cuts = [0, *(np.flatnonzero(steps != step) + 1).tolist(), len(t)]
    segs = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        if b - a >= 2:  # x at a..b-1, the steps between them
            segs.append(Segment(source, t[a:b], x[a:b], u[a:b - 1], d[a:b - 1], float(step)))
    return segs


def describe(segments: list[Segment]) -> dict[str, float]:
    """Segments, steps and measured hours of a set of segments."""
    return {"segments": len(segments), "steps": int(sum(len(s.u) for s in segments)),
            "hours": float(sum(s.duration_s for s in segments) / 3600)}


def digest(segments: list[Segment]) -> str:
    """SHA-256 of the measured values and times of ``segments`` (what an identification is keyed by)."""
    import hashlib

    h = hashlib.sha256()
    for s in segments:
        h.update(s.time.astype("datetime64[s]").astype(np.int64).tobytes())
        for a in (s.x, s.u, s.d):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        h.update(repr(s.dt).encode())
    return h.hexdigest()
