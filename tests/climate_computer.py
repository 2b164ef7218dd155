"""A scripted climate computer for the bridge's fault tests: a real asyncua server in a thread of the test
process, whose measurement nodes the test sets step by step (a NaN, a string, a time that does not advance),
which it can stop and start again on the same port, and which records every command the bridge writes."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
import time
from typing import Any

from stages import plant_opcua


class ClimateComputer:
    """``plant_opcua.SimServer``'s nodes, driven by the test instead of a simulation."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server: plant_opcua.SimServer | None = None
        self.commands: list[tuple[float, dict[str, float]]] = []  # (perf_counter, command [%]) per full write
        self.values: dict[str, float] = {}
        self.at: dt.datetime | None = None

    def _run(self, coro: Any, timeout: float = 20.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def start(self) -> None:
        self.server = plant_opcua.SimServer("127.0.0.1", self.port, any_type=True)
        self._run(self.server.start())
        if self.values:  # a restart: the same values, as a climate computer's come back
            self.publish(self.at, self.values)

    def stop(self) -> None:
        self._run(self.server.stop())
        self.server = None

    def close(self) -> None:
        if self.server is not None:
            self.stop()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)

    def publish(self, at: dt.datetime | None, values: dict[str, float], stamp: dt.datetime | None = None) -> float:
        """Set the measurement (node ident -> value) and its time, stamped ``stamp`` (default now); the
        perf_counter of the publication."""
        self.values, self.at = dict(values), at
        self._run(self.server.set(values, at, stamp))
        return time.perf_counter()

    def command_after(self, since: float, timeout: float) -> dict[str, float] | None:
        """The command written on all four nodes after ``since`` [%], or None within ``timeout`` s."""
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            got = {k: self.server.written.get(v) for k, v in plant_opcua.COMMAND.items()}
            if all(g is not None and g[1] > since for g in got.values()):
                return {k: g[0] for k, g in got.items()}
            time.sleep(0.005)
        return None
