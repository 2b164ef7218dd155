"""``ghcli plant-sim``: the simulated greenhouse of ``evaluate``, played to a running ``ghcli control``.

It is the template of a bridge to a climate computer: each minute it sends the measurement (the state of
the ``plant.model`` plant, ghcli's own on CVODES or GreenLight's greenhouse, under the seeded actual
weather of (seed, day, draw) at the forecast-error level, exactly the closed loop ``evaluate`` runs) as a
protocol-1 request, applies the answer's command to the plant, and
records the trajectory (time, the measured state and weather, the command) and the latency of every answer as
the client sees it: a complete record, which ``ghcli identify`` reads.  ``connect`` is
``stdio`` (it starts ``ghcli control`` itself, with the same configuration) or ``http://host:port``.
"""

from __future__ import annotations

import datetime as dt
import http.client
import json
import os
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ghcli.errors import GhcliError
from ghcli.model.signals import DIST_NAMES, INPUT_NAMES, STATE_NAMES
from ghcli.store.context import RunContext


class StdioClient:
    """``ghcli control`` as a child process, protocol 1 on its standard streams."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None, stderr: Any = None) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=stderr, text=True, bufsize=1,
                                     env={**os.environ, **(env or {})})
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            raise GhcliError(f"plant-sim: ghcli control ended before its hello line (exit {code})")
        self.hello = json.loads(line)

    def send(self, request: dict[str, Any] | str) -> dict[str, Any]:
        self.proc.stdin.write((request if isinstance(request, str) else json.dumps(request)) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise GhcliError(f"plant-sim: ghcli control stopped answering (exit {self.proc.poll()})")
        return json.loads(line)

    def close(self) -> int:
        if self.proc.stdin and not self.proc.stdin.closed:
            self.proc.stdin.close()
        return self.proc.wait(timeout=120)


class HttpClient:
    """A running ``ghcli control --http``, one keep-alive connection."""

    def __init__(self, url: str, token: str | None = None) -> None:
        u = urllib.parse.urlparse(url)
        if u.scheme != "http" or not u.hostname or not u.port:
            raise GhcliError(f"--connect {url}: expected http://host:port")
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=120)
        self.headers = {"Content-Type": "application/json"}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"

    def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, dict[str, Any]]:
        self.conn.request(method, path, body=body, headers=self.headers)
        res = self.conn.getresponse()
        return res.status, json.loads(res.read() or b"{}")

    def send(self, request: dict[str, Any] | str) -> dict[str, Any]:
        body = (request if isinstance(request, str) else json.dumps(request)).encode()
        status, out = self.request("POST", "/v1/step", body)
        if status != 200:
            raise GhcliError(f"plant-sim: POST /v1/step answered {status}: {out.get('error')}")
        return out

    def close(self) -> int:
        self.conn.close()
        return 0


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now (for a controller started on loopback)."""
    import socket

    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def wait_for_server(port: int, proc: subprocess.Popen | None = None, host: str = "127.0.0.1",
                    timeout_s: float = 180.0) -> None:
    """Wait until ``ghcli control --http`` answers on ``host:port`` (any status, a token may be required);
    an error if ``proc`` (the server, if started here) exits first or ``timeout_s`` passes."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc is not None and proc.poll() is not None:
            raise GhcliError(f"plant-sim: ghcli control --http exited {proc.returncode} before answering")
        try:
            conn = http.client.HTTPConnection(host, port, timeout=2)
            conn.request("GET", "/v1/health")
            conn.getresponse().read()
            conn.close()
            return
        except OSError:
            time.sleep(0.3)
    raise GhcliError(f"plant-sim: nothing answered on http://{host}:{port} within {timeout_s:g} s")


def measurement(time_: dt.datetime, x: np.ndarray, d: np.ndarray, send_b: bool = True,
                send_c_out: bool = True) -> dict[str, Any]:
    """The protocol-1 request of one step (state and weather as the plant has them)."""
    xs = {n: float(v) for n, v in zip(STATE_NAMES, x, strict=True)}
    if not send_b:
        del xs["B"]
    ds = {"T_out": float(d[0]), "C_out": float(d[1]), "H_out": float(d[2]), "Q_rad": float(d[3])}
    if not send_c_out:
        del ds["C_out"]
    return {"time": time_.isoformat(), "x": xs, "d": ds}


def sensed(x: np.ndarray, sd: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The climate as sensors with white noise ``sd`` (T [K], C [ppm], RH [%]) report it, inside the physical
    ranges (C >= 0, RH in [0, 100]); B is the crop model's and passes unchanged."""
    y = np.asarray(x, float).copy()
    y[:3] += sd * rng.standard_normal(3)
    y[1] = max(y[1], 0.0)
    y[2] = min(max(y[2], 0.0), 100.0)
    return y


def drive(ctx: RunContext, date: dt.date, level: float, draw: int, steps: int, client: Any,
          on_step: Any = None, pace_s: float = 0.0, sensor_noise: tuple[float, ...] | None = None) -> pd.DataFrame:
    """Play ``steps`` control steps of ``date`` to ``client``, a request at most every ``pace_s`` seconds of
    wall time (0: as fast as the controller answers); the trajectory with each answer's latency [ms].

    ``sensor_noise`` (SD of T [K], C [ppm], RH [%]): the controller is sent the climate with white sensor noise,
    seeded from (seed, date, draw), and the trajectory gains what it was sent as ``T_measured``, ``C_measured``
    and ``RH_measured`` beside the plant's state."""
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
    sim = evaluation_plant(cfg, ctx.store, date, draw)  # plant.model: ghcli's own model or GreenLight's greenhouse
    x = np.asarray(p.x[0], float).copy()
    if hasattr(sim, "start"):  # GreenLight: its state after a spin-up day, the same evaluate starts from
        x = sim.start(rec, date, x, spin_up_rules(cfg))
    midnight = dt.datetime.combine(date, dt.time())
    noise = None if sensor_noise is None else (np.asarray(sensor_noise, float), np.random.default_rng(
        np.random.SeedSequence([cfg.seed, date.toordinal(), draw, 0x73656E73])))
    rows = []
    import gc

    gc.collect()
    gc.freeze()  # the client's own collections are not the controller's latency
    next_at = time.perf_counter()
    for k in range(steps):
        if pace_s > 0:
            time.sleep(max(0.0, next_at - time.perf_counter()))
            next_at = max(next_at + pace_s, time.perf_counter())
        at = midnight + dt.timedelta(seconds=k * cfg.nmpc.dt)
        y = x if noise is None else sensed(x, *noise)
        req = measurement(at, y, d_act[k])
        t0 = time.perf_counter()
        ans = client.send(req)
        latency = (time.perf_counter() - t0) * 1e3
        if "error" in ans:
            raise GhcliError(f"plant-sim: the controller refused step {k}: {ans['error']}")
        u = np.array([ans["u"][n_] for n_ in INPUT_NAMES])
        x_next = sim.step(x, u, d_act[k])
        rows.append({"step": k, "time": at.isoformat(), **{n_: x[j] for j, n_ in enumerate(STATE_NAMES)},
                     **{n_: d_act[k, j] for j, n_ in enumerate(DIST_NAMES)},
                     **{n_: u[j] for j, n_ in enumerate(INPUT_NAMES)},
                     **{f"{n_}_next": x_next[j] for j, n_ in enumerate(STATE_NAMES)},
                     "source": ans["source"], "plan": ans.get("plan"), "warnings": "; ".join(ans["warnings"]),
                     "latency_ms": latency,
                     **({} if noise is None else {f"{n_}_measured": y[j] for j, n_ in enumerate(STATE_NAMES[:3])})})
        x = x_next
        if on_step is not None:
            on_step(k)
    return pd.DataFrame(rows)


def write(df: pd.DataFrame, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, out)


def latency(df: pd.DataFrame) -> dict[str, float]:
    ms = df["latency_ms"].to_numpy()
    return {"steps": int(len(ms)), "latency_ms_median": float(np.median(ms)),
            "latency_ms_p99": float(np.percentile(ms, 99)), "latency_ms_max": float(ms.max())}
