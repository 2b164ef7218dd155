"""Protocol 1 of ``ghcli control``: one JSON request (a measurement) -> one JSON answer (a command).

Request (one JSON object; units as everywhere in ghcli)::

    {"time": "2001-06-01T00:01:00",                        local standard time of the weather record
     "x": {"T": 18.2, "C": 610.0, "RH": 71.0, "B": 1.0},  degC, ppm, %, kg m-2 (B optional)
     "d": {"T_out": 12.1, "C_out": 415.0,                  degC, ppm (C_out optional)
           "RH_out": 80.0, "Q_rad": 0.0}}                  % (or "H_out" [g m-3]), W m-2

Answer::

    {"time": ..., "step": k, "u": {"u_V": ..., "u_C": ..., "u_Qh": ..., "u_Qc": ...},
     "source": "network" | "nmpc" | "rules" | "fallback" | "guard" | "band" | "hold", "plan": "<plan key>",
     "estimated": [...], "warnings": [...], "error": "<one line>" (only for a refused request)}

The schema is ``ghcli/data/control_protocol_v1.schema.json``; the first line a controller prints is
``{"hello": "ghcli control", "protocol": 1, ...}``.  Every check here is a ``ProtocolError`` with one
line that names the field; the runtime answers it with the last safe command and keeps running.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.datafiles import data_file
from ghcli.model.greenhouse import h_sat_exact
from ghcli.model.signals import INPUT_NAMES

PROTOCOL = 1
SCHEMA = data_file("control_protocol_v1.schema.json")
MAX_REQUEST_BYTES = 64 * 1024
# Physically possible ranges of each measured value (a wider box than any climate's, narrower than nonsense).
# Indoor RH up to 150 %: the model has no condensation, so its air and the simulated plants' (ghcli's and
# GreenLight's) can be supersaturated, and a hygrometer near saturation reads a little above 100.
STATE_RANGE = {"T": (-30.0, 70.0), "C": (0.0, 10000.0), "RH": (0.0, 150.0), "B": (0.0, 100.0)}
WEATHER_RANGE = {"T_out": (-60.0, 60.0), "C_out": (0.0, 10000.0), "RH_out": (0.0, 100.0), "H_out": (0.0, 100.0),
                 "Q_rad": (-50.0, 1500.0)}


def as_sent(u: np.ndarray, decimals: int = 0) -> np.ndarray:
    """A command as an answer carries it: within [0, 1], rounded to ``decimals`` (``control.command_decimals``;
    0: as computed)."""
    u = np.clip(np.asarray(u, float), 0.0, 1.0)
    return np.round(u, decimals) if decimals > 0 else u


class ProtocolError(ValueError):
    """A request the controller refuses (one line naming the problem)."""


@dataclass
class Measurement:
    """One parsed request: time, state x (4,) [degC, ppm, %, kg m-2] with B possibly NaN (to be estimated),
    weather d (4,) [degC, ppm, g m-3, W m-2], and what was not measured."""

    time: dt.datetime
    x: np.ndarray
    d: np.ndarray
    estimated: list[str] = field(default_factory=list)


def _number(obj: dict[str, Any], where: str, name: str, lo: float, hi: float, required: bool = True) -> float | None:
    if name not in obj:
        if required:
            raise ProtocolError(f"{where}.{name} is missing")
        return None
    v = obj[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProtocolError(f"{where}.{name} must be a number, got {json.dumps(v)[:40]}")
    v = float(v)
    if not math.isfinite(v):
        raise ProtocolError(f"{where}.{name} must be finite, got {v}")
    if not lo <= v <= hi:
        raise ProtocolError(f"{where}.{name} = {v:g} is outside the possible range [{lo:g}, {hi:g}]")
    return v


def parse_time(text: Any) -> dt.datetime:
    """An ISO 8601 time without a UTC offset: the weather record's local standard time (an offset is refused,
    since the runtime cannot know which offset the record's standard time has)."""
    if not isinstance(text, str):
        raise ProtocolError(f"time must be an ISO 8601 string, got {json.dumps(text)[:40]}")
    try:
        t = dt.datetime.fromisoformat(text)
    except ValueError:
        raise ProtocolError(f"time {text[:40]!r} is not an ISO 8601 time") from None
    if t.tzinfo is not None:
        raise ProtocolError(f"time {text[:40]!r} has a UTC offset: send the weather record's local standard time")
    return t


def parse_request(raw: str | bytes | dict[str, Any], co2_out_ppm: float,
                  previous: dt.datetime | None = None) -> Measurement:
    """A request line (or its decoded object) as a ``Measurement``; ``previous``: the last request's time,
    which this one must follow.  A missing ``x.B`` is NaN (the runtime estimates it), a missing ``d.C_out``
    is ``co2_out_ppm``."""
    if isinstance(raw, (str, bytes)):
        if len(raw) > MAX_REQUEST_BYTES:
            raise ProtocolError(f"request of {len(raw)} bytes is over the limit of {MAX_REQUEST_BYTES}")
        try:
            obj = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ProtocolError(f"not valid JSON ({str(exc).splitlines()[0][:80]})") from None
    else:
        obj = raw
    if not isinstance(obj, dict):
        raise ProtocolError("a request must be a JSON object with time, x and d")
    unknown = set(obj) - {"time", "x", "d"}
    if unknown:
        raise ProtocolError(f"unknown field(s) {sorted(unknown)} (a request has time, x and d)")
    if "time" not in obj:
        raise ProtocolError("time is missing")
    t = parse_time(obj["time"])
    if previous is not None and t <= previous:
        raise ProtocolError(f"time {t.isoformat()} is not after the previous request's {previous.isoformat()}")
    xs, ds = obj.get("x"), obj.get("d")
    for name, part in (("x", xs), ("d", ds)):
        if not isinstance(part, dict):
            raise ProtocolError(f"{name} is missing or not an object")
    extra = set(xs) - set(STATE_RANGE)
    if extra:
        raise ProtocolError(f"x has unknown field(s) {sorted(extra)} (T, C, RH, B)")
    extra = set(ds) - set(WEATHER_RANGE)
    if extra:
        raise ProtocolError(f"d has unknown field(s) {sorted(extra)} (T_out, C_out, RH_out or H_out, Q_rad)")
    estimated = []
    x = [_number(xs, "x", n, *STATE_RANGE[n]) for n in ("T", "C", "RH")]
    B = _number(xs, "x", "B", *STATE_RANGE["B"], required=False)
    if B is None:
        estimated.append("B")
    T_out = _number(ds, "d", "T_out", *WEATHER_RANGE["T_out"])
    C_out = _number(ds, "d", "C_out", *WEATHER_RANGE["C_out"], required=False)
    if C_out is None:
        C_out = co2_out_ppm
        estimated.append("C_out")
    if ("RH_out" in ds) == ("H_out" in ds):
        raise ProtocolError("d needs exactly one of RH_out [%] and H_out [g m-3]")
    if "RH_out" in ds:
        H_out = _number(ds, "d", "RH_out", *WEATHER_RANGE["RH_out"]) / 100 * float(h_sat_exact(T_out))
    else:
        H_out = _number(ds, "d", "H_out", *WEATHER_RANGE["H_out"])
        if H_out > 1.05 * float(h_sat_exact(T_out)) + 0.5:
            raise ProtocolError(f"d.H_out = {H_out:g} g m-3 is above saturation at T_out = {T_out:g} degC")
    Q_rad = max(0.0, _number(ds, "d", "Q_rad", *WEATHER_RANGE["Q_rad"]))  # small negative night values: 0
    return Measurement(t, np.array([*x, np.nan if B is None else B]), np.array([T_out, C_out, H_out, Q_rad]),
                       estimated)


# who gave the command: the network, the NMPC, the rules, the NMPC for the network (safety layer: "fallback";
# input outside the trained region: "guard"; predicted to leave the soft band: "band"), or nobody (the last
# command held)
SOURCES = ("network", "nmpc", "rules", "fallback", "guard", "band", "hold")


def answer(time: dt.datetime | str | None, step: int | None, u: np.ndarray, source: str, plan: str | None,
           estimated: list[str] | None = None, warnings: list[str] | None = None, error: str | None = None,
           decimals: int = 0, **facts: Any) -> dict[str, Any]:
    """The answer object; ``u`` is clipped to [0, 1], rounded to ``decimals`` (0: not) and any non-finite entry
    replaced by 0; ``source`` is one of ``SOURCES``."""
    if source not in SOURCES:
        raise ValueError(f"answer: unknown source {source!r}")
    u = np.asarray(u, float)
    u = as_sent(np.where(np.isfinite(u), u, 0.0), decimals)
    out: dict[str, Any] = {"time": time.isoformat() if isinstance(time, dt.datetime) else time, "step": step,
                           "u": {n: float(v) for n, v in zip(INPUT_NAMES, u, strict=True)}, "source": source,
                           "plan": plan, "estimated": list(estimated or []), "warnings": list(warnings or [])}
    if error is not None:
        out["error"] = " ".join(str(error).split())
    out.update(facts)
    return out


def hello(version: str, **facts: Any) -> dict[str, Any]:
    """The first line a controller prints."""
    return {"hello": "ghcli control", "protocol": PROTOCOL, "version": version, "schema": SCHEMA.name, **facts}
