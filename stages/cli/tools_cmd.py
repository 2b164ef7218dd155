"""Tools around the pipeline: the effective configuration, the artifact store, and a quick benchmark."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ghcli.config import describe, load_config
from ghcli.errors import GhcliError
from ghcli.store.artifacts import Store
from stages.cli.common import CacheOpt, ConfigOpt, JsonOpt, echo, err_console, one_line_errors, warn


def config_show(
    config: ConfigOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the configuration as JSON.")] = False,
) -> None:
    """Print the effective configuration with units and sources."""
    cfg = one_line_errors(lambda: load_config(config))
    if as_json:
        sys.stdout.write(json.dumps(cfg.to_dict()) + "\n")
        return
    table = Table(title="effective configuration")
    for col in ("key", "value", "unit", "source [confidence]"):
        table.add_column(col, overflow="fold")
    for row in describe(cfg):
        table.add_row(*row)
    Console().print(table, markup=False)


def _stage_versions() -> dict[str, int]:
    from stages import STAGE_VERSIONS

    return dict(STAGE_VERSIONS)


def _store(cache_dir: str | None) -> Store:
    return Store(cache_dir, notice=warn)


def cache_ls(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """List artifacts with stage, key, size and age."""
    store = one_line_errors(lambda: _store(cache_dir))
    rows = one_line_errors(store.entries)
    if as_json:
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    table = Table(title=Text(f"artifacts in {store.root}"))
    for col in ("stage", "key", "size", "age", "status"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["stage"], r["key"][:16], _size(r["bytes"]), _age(r["age_s"]), "ok" if r["ok"] else r["problem"])
    Console().print(table, markup=False)


def cache_verify(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Check every artifact's files and metadata against the hashes in its meta.json; exit 1 if any fails."""
    rows = one_line_errors(lambda: _store(cache_dir).entries())
    bad = [r for r in rows if not r["ok"] and not r["live"]]
    if as_json:
        sys.stdout.write(json.dumps({"checked": len(rows), "bad": bad}) + "\n")
    else:
        for r in bad:
            echo(f"bad {r['stage']}/{r['key'][:16]}: {r['problem']}", err=True)
        echo(f"{len(rows)} artifacts checked, {len(bad)} bad")
    if bad:
        raise typer.Exit(1)


def cache_gc(cache_dir: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """Remove damaged artifacts, the quarantine (.trash), dead writers' leftovers and outdated stage versions.

    Refuses a folder that is not a ghcli store; never touches a live writer's temporary folder.
    """
    removed = one_line_errors(lambda: _store(cache_dir).gc(_stage_versions()))
    if as_json:
        sys.stdout.write(json.dumps({"removed": removed}) + "\n")
        return
    for r in removed:
        echo(f"removed {r['stage']}/{r['key'][:16]} ({r['reason']}, {_size(r['bytes'])})")
    echo(f"{len(removed)} removed")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _age(s: float) -> str:
    return (f"{s:.0f} s"
            if s < 120
            else f"{s / 60:.0f} min"
            if s < 7200
            else f"{s / 3600:.1f} h"
            if s < 172800
            else f"{s / 86400:.0f} d")


def bench(steps: Annotated[
              int, typer.Option("--steps", help="Closed-loop NMPC steps per solver, 1 to 1440 (1440 = one day).")
          ] = 300, config: ConfigOpt = None, as_json: JsonOpt = False) -> None:
    """Time the planner [s], the NMPC solvers [ms per solve] and the policy [us per call] on this machine."""
    from ghcli import bench as b

    def go() -> dict[str, Any]:
        if not 1 <= steps <= 1440:
            raise GhcliError(f"--steps {steps}: expected 1 to 1440 closed-loop steps")
        cfg = load_config(config)
        with err_console.status("benchmarking the planner (3 days)"):
            plan = b.bench_planner(cfg)
        with err_console.status(f"benchmarking the NMPC ({steps} steps per solver)"):
            nmpc_ = b.bench_nmpc(cfg, plan["sols"][-1], b.DATES[-1], steps)
        pol = b.bench_policy(cfg)
        plan.pop("sols")
        return {"machine": b.machine(), "planner": plan, "nmpc": nmpc_, "policy": pol}

    out = one_line_errors(go)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
        return
    t = Table(title=f"ghcli bench on {out['machine']['cpu']}, {out['machine']['cores']} cores")
    for col in ("component", "measure", "value"):
        t.add_column(col)
    p = out["planner"]
    t.add_row("planner (IPOPT)", "build", f"{p['build_s']:.2f} s")
    t.add_row("", "solve per day, median / max", f"{p['solve_s_median']:.2f} s / {p['solve_s_max']:.2f} s")
    for solver, s in out["nmpc"].items():
        t.add_row(f"NMPC ({solver})", "solve median / p95 / max",
                  f"{s['ms_median']:.2f} ms / {s['ms_p95']:.2f} ms / {s['ms_max']:.2f} ms")
    for name, s in out["policy"].items():
        t.add_row(f"policy ({name})", "call median / p95", f"{s['us_median']:.2f} us / {s['us_p95']:.2f} us")
    fastest = min(s["us_median"] for s in out["policy"].values())
    t.add_row("speed-up", "NMPC (sqp) / fastest policy, medians",
              f"{out['nmpc']['sqp']['ms_median'] * 1e3 / fastest:.0f}x")
    Console().print(t, markup=False)
