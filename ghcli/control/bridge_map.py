"""The map of ``ghcli bridge opcua``: which OPC UA node holds each measured field and takes each command.

A TOML file (docs/control.md, Connecting a climate computer)::

    endpoint = "opc.tcp://127.0.0.1:4840/"   # the climate computer's endpoint
    period_s = 60.0                           # how often the measurement is read [s]
    max_age_s = 120.0                         # older measurements are held [s] (default 2 periods)
    time = "ns=2;s=Comp4.Time"                # optional DateTime node of the measurement's time
    time_offset_h = 0.0                       # record's standard time = node's time (UTC) + this [h]
    security = "Basic256Sha256,SignAndEncrypt,cert.der,key.pem"   # optional, asyncua's security string
    user_file = "opcua_user.txt"              # optional "user:password", readable by its owner only
    [measure]                                 # protocol-1 field = node, or {node, scale, offset}
    "x.T" = {node = "ns=2;s=Comp4.Air.T_K", offset = -273.15}   # value = node * scale + offset
    [actuators]                               # optional: positions applied now, read and logged
    [command]                                 # optional (none: a read-only dry run); node = u * scale + offset

Every problem is a one-line ``GhcliError`` naming the file and the key.
"""

from __future__ import annotations

import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghcli.errors import GhcliError
from ghcli.model.signals import INPUT_NAMES

MEASURE_FIELDS = ("x.T", "x.C", "x.RH", "x.B", "d.T_out", "d.C_out", "d.RH_out", "d.H_out", "d.Q_rad")
REQUIRED = ("x.T", "x.C", "x.RH", "d.T_out", "d.Q_rad")  # and one of d.RH_out, d.H_out
TOP_KEYS = {"endpoint", "period_s", "max_age_s", "time", "time_offset_h", "security", "user_file",
            "measure", "actuators", "command"}


@dataclass(frozen=True)
class Channel:
    """One node and its linear scaling: ghcli's value = node value * scale + offset (a command: node value =
    u * scale + offset)."""

    node: str
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class BridgeMap:
    """A parsed map (see the module)."""

    path: Path
    endpoint: str
    period_s: float
    max_age_s: float
    time_node: str | None
    time_offset_h: float
    security: str | None
    user_file: Path | None
    measure: dict[str, Channel]
    actuators: dict[str, Channel] = field(default_factory=dict)
    command: dict[str, Channel] = field(default_factory=dict)

    @property
    def dry_run(self) -> bool:
        """No [command]: read, ask and log, write nothing."""
        return not self.command

    def credentials(self) -> tuple[str, str] | None:
        """(user, password) from ``user_file``, which must be readable by its owner only."""
        if self.user_file is None:
            return None
        where = f"--map {self.path}: user_file {self.user_file}"
        try:
            mode = self.user_file.stat().st_mode
            text = self.user_file.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise GhcliError(f"{where}: cannot read it ({exc.strerror})") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise GhcliError(f"{where}: readable by others (chmod 600 it)")
        user, sep, password = text.partition(":")
        if not sep or not user:
            raise GhcliError(f"{where}: expected one line user:password")
        return user, password


def _bad(path: Path, key: str, what: str) -> GhcliError:
    return GhcliError(f"--map {path}: {key}: {what}")


def _number(path: Path, key: str, v: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise _bad(path, key, f"expected a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _node_id(path: Path, key: str, v: Any) -> str:
    if not isinstance(v, str) or "=" not in v or len(v) > 512:
        raise _bad(path, key, f"expected an OPC UA node id such as \"ns=2;s=Comp4.Air.T\", got {v!r}")
    return v


def _channel(path: Path, key: str, v: Any) -> Channel:
    if isinstance(v, str):
        return Channel(_node_id(path, key, v))
    if not isinstance(v, dict):
        raise _bad(path, key, "expected a node id or {node, scale, offset}")
    unknown = set(v) - {"node", "scale", "offset"}
    if unknown:
        raise _bad(path, f"{key}.{sorted(unknown)[0]}", "unknown key (a channel has node, scale and offset)")
    if "node" not in v:
        raise _bad(path, f"{key}.node", "missing")
    scale = _number(path, f"{key}.scale", v.get("scale", 1.0))
    if scale == 0:
        raise _bad(path, f"{key}.scale", "must not be 0")
    offset = _number(path, f"{key}.offset", v.get("offset", 0.0))
    return Channel(_node_id(path, f"{key}.node", v["node"]), scale, offset)


def _table(path: Path, data: dict[str, Any], name: str, allowed: tuple[str, ...]) -> dict[str, Channel]:
    part = data.get(name, {})
    if not isinstance(part, dict):
        raise _bad(path, name, "expected a table")
    out = {}
    for key, v in part.items():
        if key not in allowed:
            raise _bad(path, f"{name}.{key}", f"unknown field (one of {', '.join(allowed)})")
        out[key] = _channel(path, f"{name}.{key}", v)
    return out


def load_map(path: str | Path) -> BridgeMap:
    """The map at ``path``, checked."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GhcliError(f"--map {path}: file not found") from None
    except OSError as exc:
        raise GhcliError(f"--map {path}: cannot read it ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise GhcliError(f"--map {path}: not valid TOML ({exc})") from None
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise _bad(path, sorted(unknown)[0], f"unknown key (one of {', '.join(sorted(TOP_KEYS))})")
    endpoint = data.get("endpoint")
    if not isinstance(endpoint, str) or not endpoint.startswith("opc.tcp://"):
        raise _bad(path, "endpoint", f"expected opc.tcp://HOST:PORT/..., got {endpoint!r}")
    period = _number(path, "period_s", data.get("period_s", 60.0), 0.001, 3600.0)
    max_age = _number(path, "max_age_s", data.get("max_age_s", 2 * period), 0.001, 86400.0)
    time_node = _node_id(path, "time", data["time"]) if "time" in data else None
    offset = _number(path, "time_offset_h", data.get("time_offset_h", 0.0), -14.0, 14.0)
    security = data.get("security")
    if security is not None and (not isinstance(security, str) or security.count(",") < 1):
        raise _bad(path, "security", "expected asyncua's security string, e.g. "
                                     "\"Basic256Sha256,SignAndEncrypt,cert.der,key.pem\"")
    user_file = data.get("user_file")
    if user_file is not None and not isinstance(user_file, str):
        raise _bad(path, "user_file", "expected a file name")
    measure = _table(path, data, "measure", MEASURE_FIELDS)
    for key in REQUIRED:
        if key not in measure:
            raise _bad(path, f"measure.\"{key}\"", "missing (needs x.T, x.C, x.RH, d.T_out, d.RH_out or d.H_out, "
                                                  "d.Q_rad)")
    if ("d.RH_out" in measure) == ("d.H_out" in measure):
        raise _bad(path, "measure", "needs exactly one of \"d.RH_out\" and \"d.H_out\"")
    base = path.parent
    return BridgeMap(path, endpoint, period, max_age, time_node, offset, security,
                     None if user_file is None else (base / os.path.expanduser(user_file)),
                     measure, _table(path, data, "actuators", INPUT_NAMES), _table(path, data, "command", INPUT_NAMES))
