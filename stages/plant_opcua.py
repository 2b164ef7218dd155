"""``ghcli plant-sim --opcua HOST:PORT``: the simulated greenhouse as a climate computer on OPC UA.

asyncua's server publishes the measurement of each step (nodes of ``NODES``, the time last, every value with a
fresh source timestamp, refreshed while it waits as a climate computer's sensors are), then waits for a
command on all four command nodes (in %, 0-100) written after it; the plant steps with that command, which
also becomes the actuators' positions.  A command that does not come within ``answer_timeout_s`` is the last
one held, as a climate computer keeps its last value.  With ``[control] command_decimals`` set, a command
is read back at that resolution, so that the % on the wire (x 100, / 100) adds no rounding of its own and
the plant steps on exactly what the controller sent.  ``map_text`` is the bridge's map for these nodes.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import time
from typing import Any

import numpy as np
import pandas as pd

from ghcli.errors import GhcliError
from ghcli.model.signals import DIST_NAMES, INPUT_NAMES, STATE_NAMES
from ghcli.store.context import RunContext

NAMESPACE = "urn:ghcli:plant-sim"
TIME = "Sim.Time"
MEASURE = {"x.T": "Sim.Air.T", "x.C": "Sim.Air.CO2", "x.RH": "Sim.Air.RH", "d.T_out": "Sim.Meteo.T",
           "d.C_out": "Sim.Meteo.CO2", "d.H_out": "Sim.Meteo.AbsHum", "d.Q_rad": "Sim.Meteo.Radiation"}
COMMAND = {n: f"Sim.Command.{n}" for n in INPUT_NAMES}  # [%]
ACTUATORS = {n: f"Sim.Actuator.{n}" for n in INPUT_NAMES}  # [%], the command applied
REFRESH_S = 0.2  # the sensors' values are re-stamped this often while a command is awaited


def map_text(endpoint: str, period_s: float = 1.0, max_age_s: float | None = None, command: bool = True,
             ns: int = 2) -> str:
    """The ``ghcli bridge opcua`` map of these nodes (``command=False``: a read-only dry run)."""
    lines = [f'endpoint = "{endpoint}"', f"period_s = {period_s!r}"]
    if max_age_s is not None:
        lines.append(f"max_age_s = {max_age_s!r}")
    lines += [f'time = "ns={ns};s={TIME}"', "time_offset_h = 0.0", "", "[measure]"]
    lines += [f'"{k}" = "ns={ns};s={v}"' for k, v in MEASURE.items()]
    lines += ["", "[actuators]"] + [f'{k} = {{node = "ns={ns};s={v}", scale = 100.0}}' for k, v in ACTUATORS.items()]
    if command:
        lines += ["", "[command]"] + [f'{k} = {{node = "ns={ns};s={v}", scale = 100.0}}' for k, v in COMMAND.items()]
    return "\n".join(lines) + "\n"


def opcua_address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise GhcliError(f"--opcua {text!r}: expected HOST:PORT, e.g. 127.0.0.1:4840")
    return host, int(port)


class SimServer:
    """The OPC UA address space of one simulated compartment."""

    def __init__(self, host: str, port: int, any_type: bool = False) -> None:
        self.endpoint = f"opc.tcp://{host}:{port}/"
        self.any_type = any_type  # any value type may be written (a test's string where a number belongs)
        self.written: dict[str, tuple[float, float]] = {}  # command node -> (value, perf_counter of the write)

    async def start(self) -> None:
        from asyncua import Server, ua
        from asyncua.common.callback import CallbackType

        srv = self.server = Server()
        await srv.init()
        srv.set_endpoint(self.endpoint)
        srv.set_server_name("ghcli plant-sim")
        idx = self.ns = await srv.register_namespace(NAMESPACE)
        obj = await srv.nodes.objects.add_object(ua.NodeId("Sim", idx), "Sim")
        self.nodes: dict[str, Any] = {}
        self.nodes[TIME] = await obj.add_variable(ua.NodeId(TIME, idx), "Time",
                                                  ua.Variant(dt.datetime(2000, 1, 1), ua.VariantType.DateTime))
        number = ua.NodeId(ua.ObjectIds.Number) if self.any_type else None  # abstract: any value type is taken
        for ident in [*MEASURE.values(), *ACTUATORS.values(), *COMMAND.values()]:
            self.nodes[ident] = await obj.add_variable(ua.NodeId(ident, idx), ident.rsplit(".", 1)[1],
                                                       ua.Variant(0.0, ua.VariantType.Double),
                                                       datatype=number if ident in MEASURE.values() else None)
        for ident in COMMAND.values():
            await self.nodes[ident].set_writable()
        ids = {ua.NodeId(ident, idx).to_string(): ident for ident in COMMAND.values()}

        def post_write(event: Any, _dispatcher: Any) -> None:
            for wv, status in zip(event.request_params.NodesToWrite, event.response_params, strict=False):
                ident = ids.get(wv.NodeId.to_string())
                if ident is not None and status.is_good():
                    self.written[ident] = (float(wv.Value.Value.Value), time.perf_counter())

        srv.subscribe_server_callback(CallbackType.PostWrite, post_write)
        await srv.start()

    async def stop(self) -> None:
        await self.server.stop()

    async def set(self, values: dict[str, float], at: dt.datetime | None = None,
                  stamp: dt.datetime | None = None) -> None:
        """Write measurement or actuator values (stamped ``stamp``, default now), then the time node (last: a
        reader that sees the new time sees the new values)."""
        from asyncua import ua

        now = stamp or dt.datetime.now(dt.UTC)
        for ident, v in values.items():
            variant = v if isinstance(v, ua.Variant) else ua.Variant(float(v), ua.VariantType.Double)
            if self.any_type:  # the address space keeps a node's first type; a bad status resets it to null
                await self.server.write_attribute_value(self.nodes[ident].nodeid, ua.DataValue(
                    StatusCode=ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData)))
            await self.server.write_attribute_value(self.nodes[ident].nodeid, ua.DataValue(
                variant, SourceTimestamp=now, ServerTimestamp=now))
        if at is not None:
            await self.server.write_attribute_value(self.nodes[TIME].nodeid, ua.DataValue(
                ua.Variant(at, ua.VariantType.DateTime), SourceTimestamp=now, ServerTimestamp=now))

    async def command(self, since: float, timeout_s: float, refresh: dict[str, float]) -> tuple[np.ndarray, bool]:
        """The command [-] written on all four nodes after ``since`` (perf_counter), or the last one held after
        ``timeout_s``; re-stamps ``refresh`` (the measurement) every ``REFRESH_S`` meanwhile."""
        deadline, next_refresh = since + timeout_s, since + REFRESH_S
        while True:
            got = [self.written.get(ident) for ident in COMMAND.values()]
            if all(g is not None and g[1] > since for g in got):
                return np.array([g[0] for g in got]) / 100.0, True
            now = time.perf_counter()
            if now > deadline:
                last = [g[0] if g is not None else 0.0 for g in got]
                return np.array(last) / 100.0, False
            if now > next_refresh:
                await self.set(refresh)
                next_refresh = now + REFRESH_S
            await asyncio.sleep(0.0005)


async def serve(ctx: RunContext, date: dt.date, level: float, draw: int, steps: int, host: str, port: int,
                answer_timeout_s: float = 120.0, on_step: Any = None) -> pd.DataFrame:
    """Play ``steps`` steps of ``date`` as an OPC UA server; the trajectory with each command's latency [ms]
    (from the measurement's publication to the last command node's write) and whether it came in time."""
    from ghcli.control.day import day_inputs
    from ghcli.control.rules import spin_up_rules
    from ghcli.plants.factory import evaluation_plant
    from ghcli.weather.records import with_absolute_source
    from stages import pipeline

    cfg = with_absolute_source(ctx.config)
    rec = pipeline.record(ctx)
    n = cfg.dataset.steps_per_day
    if not 1 <= steps <= n:
        raise GhcliError(f"--steps {steps}: expected 1 to {n} (dataset.steps_per_day)")
    p, _ = pipeline.plan(ctx, rec, date)
    _refs, _d_fc, d_act = day_inputs(cfg, rec, date, p.x, p.u, level, draw, n)
    sim = evaluation_plant(cfg, ctx.store, date, draw)
    x = np.asarray(p.x[0], float).copy()
    if hasattr(sim, "start"):
        x = sim.start(rec, date, x, spin_up_rules(cfg))
    server = SimServer(host, port)
    try:
        await server.start()
    except OSError as exc:
        raise GhcliError(f"--opcua {host}:{port}: cannot serve there ({exc.strerror or exc})") from None
    midnight = dt.datetime.combine(date, dt.time())
    rows = []
    try:
        for k in range(steps):
            at = midnight + dt.timedelta(seconds=k * cfg.nmpc.dt)
            meas = _measurement(x, d_act[k])
            await server.set(meas, at)
            t0 = time.perf_counter()
            u, answered = await server.command(t0, answer_timeout_s, meas)
            latency = (time.perf_counter() - t0) * 1e3
            if cfg.control.command_decimals:  # undo the % scaling's rounding: the command at its sent resolution
                u = np.round(u, cfg.control.command_decimals)
            u = np.clip(u, 0.0, 1.0)
            x_next = sim.step(x, u, d_act[k])
            await server.set({ACTUATORS[n_]: 100.0 * u[j] for j, n_ in enumerate(INPUT_NAMES)})
            rows.append({"step": k, "time": at.isoformat(), **{n_: x[j] for j, n_ in enumerate(STATE_NAMES)},
                         **{n_: d_act[k, j] for j, n_ in enumerate(DIST_NAMES)},
                         **{n_: u[j] for j, n_ in enumerate(INPUT_NAMES)},
                         **{f"{n_}_next": x_next[j] for j, n_ in enumerate(STATE_NAMES)},
                         "source": "opcua" if answered else "held", "plan": None, "warnings": "",
                         "latency_ms": latency})
            x = x_next
            if on_step is not None:
                on_step(k)
    finally:
        await server.stop()
    return pd.DataFrame(rows)


def _measurement(x: np.ndarray, d: np.ndarray) -> dict[str, float]:
    return {MEASURE["x.T"]: x[0], MEASURE["x.C"]: x[1], MEASURE["x.RH"]: x[2], MEASURE["d.T_out"]: d[0],
            MEASURE["d.C_out"]: d[1], MEASURE["d.H_out"]: d[2], MEASURE["d.Q_rad"]: d[3]}
