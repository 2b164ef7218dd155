"""A small built-in benchmark: planner, NMPC (both solvers) and policy inference on fixed inputs."""

from __future__ import annotations

import dataclasses
import datetime as dt
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.control.loop import timing_stats
from ghcli.learning.export import CPolicy, ExtensionPolicy, compile_c, compile_extension
from ghcli.learning.fit import PolicyNet, weights_of
from ghcli.learning.policy import NumpyPolicy
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.toolchain import c_compiler
from ghcli.weather.records import day_weather, load_weather

DATES = (dt.date(2001, 3, 20), dt.date(2001, 5, 2), dt.date(2001, 7, 15))


def bench_planner(cfg: Config, dates: tuple[dt.date, ...] = DATES) -> dict[str, Any]:
    """Build time [s] and per-day solve times [s] of the day planner (in-process; with ``plan.start =
    "coarse"`` its coarse twin included, in build and solve times)."""
    from ghcli.solvers.factories import build_planner

    rec = load_weather(cfg.weather.source)
    t0 = time.perf_counter()
    planner = build_planner(cfg)
    build = time.perf_counter() - t0
    sols = [planner.solve(np.asarray(cfg.plan.x0, float), day_weather(rec, d, cfg.plan.dt, cfg.plan.n_steps)[1])
            for d in dates]
    times = np.array([s.solve_s for s in sols])
    return {"build_s": build, "solve_s_median": float(np.median(times)), "solve_s_max": float(times.max()),
            "iterations_mean": float(np.mean([s.iterations for s in sols])), "sols": sols}


def bench_nmpc(cfg: Config, sol: Any, date: dt.date, steps: int, level: float = 0.1,
               store_dir: Path | None = None) -> dict[str, dict[str, float]]:
    """Per-solve wall times [ms] of each NMPC path over ``steps`` closed-loop steps: sqpmethod in CasADi's
    virtual machine, the same sqpmethod compiled to C (if there is a compiler), and IPOPT; and how far
    the compiled path's applied inputs lie from the interpreted one's."""
    from ghcli.solvers.factories import nmpc_library
    from ghcli.store.artifacts import Store

    rec = load_weather(cfg.weather.source)
    store = Store(store_dir or Path(tempfile.mkdtemp(prefix="bench-nmpc-")))
    t0 = time.perf_counter()
    lib = nmpc_library(cfg, store)
    compile_s = time.perf_counter() - t0
    paths: dict[str, tuple[Config, Any]] = {"sqp": (cfg, None)}
    if lib is not None:
        paths["sqp compiled"] = (cfg, lib)
    paths["ipopt"] = (dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, solver="ipopt")), None)
    out, applied = {}, {}
    for name, (c, library) in paths.items():
        res = simulate_day(c, rec, date, sol.x, sol.u, TrackingNmpc(c, library=library), level, 0, steps).result
        stats = timing_stats(res.info["wall_ms"], "ms")
        if library is None:
            stats["iterations_mean"] = float(np.mean(res.info["iterations"]))
        stats["failures"] = int(np.sum(~res.info["success"]))
        out[name] = stats
        applied[name] = (res.u, res.info["success"])
    if lib is not None:
        (ui, si), (uc, sc) = applied["sqp"], applied["sqp compiled"]
        out["sqp compiled"].update({"compile_s": compile_s, "max_abs_du_vs_sqp": float(np.abs(uc - ui).max()),
                                    "same_success_flags": bool(np.array_equal(si, sc))})
    return out


def bench_policy(cfg: Config, calls: int = 20000) -> dict[str, dict[str, float]]:
    """Single-call latency [us] of the numpy and compiled C paths (default architecture, random weights)."""
    import torch

    torch.manual_seed(0)
    w = weights_of(PolicyNet(tuple(cfg.train.hidden), cfg.train.activation))
    x = np.random.default_rng(0).normal(size=16)
    paths = {"numpy": NumpyPolicy(w)}
    if c_compiler() is not None:
        build = Path(tempfile.mkdtemp()) / "c"
        paths["c (ctypes)"] = CPolicy(compile_c(w, build))
        ext = ExtensionPolicy(compile_extension(w, build))
        ext.input[:] = x
    out = {}
    if c_compiler() is not None:
        run, ts = ext.run, np.empty(calls)
        for i in range(calls):
            t0 = time.perf_counter_ns()
            run()
            ts[i] = time.perf_counter_ns() - t0
        out["c (extension, the closed-loop path)"] = {"us_median": float(np.median(ts) / 1e3),
                                                      "us_mean": float(ts.mean() / 1e3),
                                                      "us_p95": float(np.percentile(ts, 95) / 1e3)}
    for name, fn in paths.items():
        ts = np.empty(calls)
        for i in range(calls):
            t0 = time.perf_counter_ns()
            fn(x)
            ts[i] = time.perf_counter_ns() - t0
        out[name] = {"us_median": float(np.median(ts) / 1e3), "us_mean": float(ts.mean() / 1e3),
                     "us_p95": float(np.percentile(ts, 95) / 1e3)}
    return out


def machine() -> dict[str, Any]:
    """The CPU a timing was taken on: its model name, family and model numbers (the name alone, e.g. "AMD
    EPYC", does not tell one generation from another), widest vector extension and cores."""
    import os
    import platform

    info = {"model name": platform.processor() or platform.machine()}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "cpu family", "model", "flags") and key not in info.get("_seen", ()):
                    info[key] = value.strip()
                    info.setdefault("_seen", set()).add(key)
                if not line.strip() and "_seen" in info:
                    break  # the first processor is enough
    except OSError:
        pass
    flags = set(info.get("flags", "").split())
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "SSE" if flags else "unknown"
    cpu = info["model name"]
    if "cpu family" in info:
        cpu += f" (family {info['cpu family']} model {info.get('model', '?')}, {isa})"
    return {"cpu": cpu, "cores": os.cpu_count() or 1}
