"""``ghcli bridge opcua``: the controller on a climate computer's OPC UA bus (asyncua's client).

Every ``period_s`` the bridge reads the map's measurement nodes (and the actuators' positions) in one read,
asks the controller (in-process, the ``ghcli control`` runtime; or a ``ghcli control --http`` service) and
writes the command nodes.  It holds (writes nothing new, so the climate computer keeps its last value; says
so on stderr and in the run log) when a read fails, a value is NaN or not a number, or the measurement is
older than ``max_age_s``; a measurement whose time is not after the last one answered is nothing new and
is skipped and counted.  A lost connection is retried with backoff; a step is answered at most once, since
only a measurement time after the last one answered is ever asked.  A map without ``[command]`` is a
read-only dry run: the log holds the measurements, the actuators' positions and what would have been
written, the data ``ghcli identify --data run:NAME`` fits a greenhouse to.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import math
import signal
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.control.bridge_map import BridgeMap, Channel
from ghcli.model.signals import INPUT_NAMES

BACKOFF_S = (0.5, 30.0)  # first retry after a lost connection, and the longest wait between retries
BRIDGE_COLUMNS = {**{f"applied_{n}": float("nan") for n in INPUT_NAMES}, "written": False, "bridge_ms": float("nan")}


@dataclass
class Stats:
    """What the bridge did: steps answered, written, held (by reason), skipped, reconnections; the step times."""

    answered: int = 0
    written: int = 0
    held: dict[str, int] = field(default_factory=dict)
    skipped: int = 0
    connections: int = 0
    step_ms: list[float] = field(default_factory=list)

    def hold(self, reason: str) -> None:
        self.held[reason] = self.held.get(reason, 0) + 1

    def summary(self) -> dict[str, Any]:
        ms = np.asarray(self.step_ms) if self.step_ms else np.full(1, np.nan)
        return {"answered": self.answered, "written": self.written, "held": sum(self.held.values()),
                "held_by_reason": dict(self.held), "skipped": self.skipped, "connections": self.connections,
                "step_ms_median": float(np.median(ms)), "step_ms_p99": float(np.percentile(ms, 99)),
                "step_ms_max": float(ms.max())}


class LocalController:
    """The ``ghcli control`` runtime in this process; its run log gets the bridge's columns."""

    def __init__(self, runtime: Any) -> None:
        self.rt = runtime
        runtime.extra = dict(BRIDGE_COLUMNS)

    def ask(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.rt.step(request)

    def held(self, reason: str) -> None:
        self.rt.refuse(reason)
        self.rt.after()

    def annotate(self, **columns: Any) -> None:
        self.rt.annotate(**columns)
        self.rt.after()

    def close(self) -> None:
        self.rt.close()


class RemoteController:
    """A ``ghcli control --http`` service (its log is the service's; holds are on this stderr)."""

    def __init__(self, client: Any) -> None:
        self.client = client

    def ask(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.client.send(request)

    def held(self, reason: str) -> None:
        pass

    def annotate(self, **columns: Any) -> None:
        pass

    def close(self) -> None:
        self.client.close()


class Hold(Exception):
    """This measurement is not answered: its kind ("bad value", "stale", ...) and the reason, one line."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind


def _utc_naive(t: dt.datetime) -> dt.datetime:
    return t.astimezone(dt.UTC).replace(tzinfo=None) if t.tzinfo is not None else t


class Bridge:
    """One climate computer, one controller (``LocalController`` or ``RemoteController``)."""

    def __init__(self, bmap: BridgeMap, controller: Any, notice: Any, max_steps: int | None = None,
                 on_step: Any = None) -> None:
        self.map, self.controller, self.notice = bmap, controller, notice
        self.max_steps, self.on_step = max_steps, on_step
        self.stats = Stats()
        self.last_time: dt.datetime | None = None  # the last measurement time that got an outcome
        self.stop = asyncio.Event()

    # ---- the loop
    async def run(self) -> dict[str, Any]:
        """Connect, step every period until stopped (SIGINT, SIGTERM, ``max_steps``); reconnect with backoff."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop.set)
        wait = BACKOFF_S[0]
        try:
            while not self.stop.is_set():
                try:
                    await self._session()
                    wait = BACKOFF_S[0]
                except _LostConnection as exc:
                    self.notice(f"bridge: connection to {self.map.endpoint} lost or refused ({exc}); "
                                f"retrying in {wait:g} s")
                    try:
                        await asyncio.wait_for(self.stop.wait(), wait)
                    except TimeoutError:
                        pass
                    wait = min(2 * wait, BACKOFF_S[1])
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            self.controller.close()
        return self.stats.summary()

    async def _session(self) -> None:
        from asyncua import Client

        m = self.map
        client = Client(m.endpoint, timeout=max(2.0, min(10.0, 2 * m.period_s)))
        if m.security:
            await client.set_security_string(m.security)
        creds = m.credentials()
        if creds is not None:
            client.set_user(creds[0])
            client.set_password(creds[1])
        try:
            await client.connect()
        except Exception as exc:  # refused, timed out, bad certificate: all retried
            raise _LostConnection(f"{type(exc).__name__}: {str(exc)[:100]}") from None
        self.stats.connections += 1
        try:
            await self._resolve(client)
            next_at = time.monotonic()
            while not self.stop.is_set():
                try:
                    await asyncio.wait_for(self.stop.wait(), max(0.0, next_at - time.monotonic()))
                    break
                except TimeoutError:
                    pass
                next_at = max(next_at + m.period_s, time.monotonic())
                await self._step(client)
                if self.max_steps is not None and self.stats.answered >= self.max_steps:
                    self.stop.set()
        finally:
            try:
                await asyncio.wait_for(client.disconnect(), 2.0)
            except Exception:  # the server is gone already
                pass

    async def _resolve(self, client: Any) -> None:
        """The nodes to read and write, and each command node's data type (a write must match it)."""
        m = self.map
        self.read_fields = ([("time", Channel(m.time_node))] if m.time_node else []) + list(m.measure.items()) + \
            [(f"applied_{k}", ch) for k, ch in m.actuators.items()]
        try:
            self.read_nodes = [client.get_node(ch.node) for _, ch in self.read_fields]
            self.cmd_nodes = [(name, ch, client.get_node(ch.node)) for name, ch in m.command.items()]
            self.cmd_types = [await node.read_data_type_as_variant_type() for _, _, node in self.cmd_nodes]
        except (TimeoutError, ConnectionError, OSError) as exc:
            raise _LostConnection(f"{type(exc).__name__}") from None
        except Exception as exc:  # a node the server does not have
            raise _LostConnection(f"a command node cannot be resolved ({type(exc).__name__}: {str(exc)[:80]})") \
                from None

    # ---- one period
    async def _step(self, client: Any) -> None:
        t0 = time.perf_counter()
        try:
            values = await client.read_attributes(self.read_nodes)
        except (TimeoutError, ConnectionError, OSError) as exc:
            self._hold("read failed", f"read failed ({type(exc).__name__})")
            raise _LostConnection(f"read: {type(exc).__name__}") from None
        except Exception as exc:
            if "closed" in str(exc).lower() or "connection" in type(exc).__name__.lower():
                self._hold("read failed", f"read failed ({type(exc).__name__})")
                raise _LostConnection(f"read: {type(exc).__name__}") from None
            self._hold("read failed", f"read failed ({type(exc).__name__}: {str(exc)[:80]})")
            return
        try:
            t, request, applied = self._request(values)
        except Hold as h:
            self._hold(h.kind, str(h))
            return
        if t is None:  # nothing new
            self.stats.skipped += 1
            return
        self.last_time = t
        answer = self.controller.ask(request)
        if "error" in answer:
            self.stats.hold("refused")
            self.notice(f"bridge: {t.isoformat()}: the controller refused the measurement: {answer['error']}; "
                        "holding")
            return
        self.stats.answered += 1
        written = False
        if self.cmd_nodes and answer["source"] != "hold":
            written = await self._write(client, answer["u"], t)
        elif answer["source"] == "hold":
            self.notice(f"bridge: {t.isoformat()}: the controller holds the last command: "
                        f"{'; '.join(answer.get('warnings', []))[:200]}")
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.step_ms.append(ms)
        self.controller.annotate(**applied, written=written, bridge_ms=ms)
        if self.on_step is not None:
            self.on_step(self.stats)

    def _request(self, values: list[Any]) -> tuple[dt.datetime | None, dict[str, Any], dict[str, float]]:
        """(time, protocol-1 request, actuator positions) of one read; time None if it is nothing new."""
        m = self.map
        now = dt.datetime.now(dt.UTC).replace(tzinfo=None)
        raw: dict[str, Any] = {}
        bad: tuple[str, Channel, Any] | None = None
        oldest: dt.datetime | None = None
        for (name, ch), dv in zip(self.read_fields, values, strict=True):
            status = dv.StatusCode
            if status is not None and not status.is_good() and bad is None:
                bad = (name, ch, status)
            raw[name] = (dv.Value.Value if dv.Value is not None else None, ch)
            stamp = dv.SourceTimestamp or dv.ServerTimestamp
            if stamp is not None and name != "time" and not name.startswith("applied_"):
                stamp = _utc_naive(stamp)
                oldest = stamp if oldest is None or stamp < oldest else oldest
        if m.time_node:
            if bad is not None and bad[0] == "time":
                raise Hold("read failed", f"node {bad[1].node} (time): read {bad[2].name}")
            v, ch = raw.pop("time")
            if not isinstance(v, dt.datetime):
                raise Hold("bad value", f"node {ch.node} (time): {type(v).__name__}, not a DateTime")
            t = _utc_naive(v) + dt.timedelta(hours=m.time_offset_h)
        else:
            t = now + dt.timedelta(hours=m.time_offset_h)
        if self.last_time is not None and t <= self.last_time:
            return None, {}, {}  # nothing new (a value being rewritten under an old time included)
        if bad is not None:
            self.last_time = t
            raise Hold("read failed", f"node {bad[1].node} ({bad[0]}): read {bad[2].name}")
        if oldest is not None and (now - oldest).total_seconds() > m.max_age_s:
            self.last_time = t  # this measurement had its outcome
            raise Hold("stale", f"measurement of {t.isoformat()} is {(now - oldest).total_seconds():.0f} s old "
                       f"(max_age_s {m.max_age_s:g})")
        req: dict[str, Any] = {"time": t.isoformat(), "x": {}, "d": {}}
        applied = {}
        for name, (v, ch) in raw.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.last_time = t
                raise Hold("bad value", f"node {ch.node} ({name}): {type(v).__name__} {str(v)[:20]!r}, not a number")
            if not math.isfinite(v):
                self.last_time = t
                raise Hold("bad value", f"node {ch.node} ({name}): {v}, not a finite number")
            if name.startswith("applied_"):  # a position: u = (node - offset) / scale
                applied[name] = float((v - ch.offset) / ch.scale)
            else:
                part, _, key = name.partition(".")
                req[part][key] = float(v) * ch.scale + ch.offset
        return t, req, applied

    async def _write(self, client: Any, u: dict[str, float], t: dt.datetime) -> bool:
        from asyncua import ua

        nodes, vals = [], []
        for (name, ch, node), vt in zip(self.cmd_nodes, self.cmd_types, strict=True):
            value = float(np.clip(u[name], 0.0, 1.0)) * ch.scale + ch.offset
            if vt in (ua.VariantType.Float, ua.VariantType.Double):
                variant = ua.Variant(value, vt)
            else:  # an integer node (a percentage, say): the nearest integer
                variant = ua.Variant(int(round(value)), vt)
            nodes.append(node)
            vals.append(ua.DataValue(variant, SourceTimestamp=dt.datetime.now(dt.UTC)))
        try:
            await client.write_values(nodes, vals)
        except (TimeoutError, ConnectionError, OSError) as exc:
            self.notice(f"bridge: {t.isoformat()}: writing the command failed ({type(exc).__name__})")
            raise _LostConnection(f"write: {type(exc).__name__}") from None
        except Exception as exc:
            self.stats.hold("write failed")
            self.notice(f"bridge: {t.isoformat()}: writing the command failed ({type(exc).__name__}: "
                        f"{str(exc)[:100]})")
            return False
        self.stats.written += 1
        return True

    def _hold(self, kind: str, reason: str) -> None:
        self.stats.hold(kind)
        self.notice(f"bridge: holding ({kind}): {reason}")
        self.controller.held(reason)


class _LostConnection(Exception):
    pass
