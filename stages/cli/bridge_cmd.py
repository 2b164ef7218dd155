"""``ghcli bridge opcua``: the controller on a climate computer's OPC UA bus (docs/control.md, Connecting a
climate computer)."""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any

import typer

from ghcli.errors import GhcliError
from stages.cli.common import (
    BandOpt,
    CacheOpt,
    ConfigOpt,
    GuardOpt,
    JsonOpt,
    ModelOpt,
    ReplanOpt,
    SafetyOpt,
    SeedOpt,
    context,
    echo,
    one_line_errors,
    warn,
)
from stages.cli.control_cmd import (
    ControllerOpt,
    ForecastOpt,
    TunedOpt,
    controller_kind,
    parse_start_time,
    tuned_settings,
)
from stages.cli.output import print_json


def bridge_opcua(
    map_file: Annotated[str, typer.Option("--map", metavar="MAP.toml", help="The map of measurement, actuator and "
                                                                            "command nodes (docs/control.md).")],
    connect: Annotated[str | None, typer.Option("--connect", help="http://HOST:PORT of a running ghcli control "
                                                                  "--http [default: the controller in this "
                                                                  "process, with the options below].")] = None,
    token_file: Annotated[str | None, typer.Option("--token-file", help="Bearer token file for --connect.")] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Stop after this many answered steps [default: run "
                                                              "until SIGINT or SIGTERM].", min=1)] = None,
    model: ModelOpt = None, controller: ControllerOpt = None, tuned: TunedOpt = None, forecast: ForecastOpt = None,
    date: Annotated[str | None, typer.Option("--date", help="First day the controller plans, YYYY-MM-DD "
                                                            "[default: today].")] = None,
    start_time: Annotated[str | None, typer.Option("--start-time", help="Time of the first measurement, HH:MM "
                                                                        "[default: 00:00].")] = None,
    replan_every: ReplanOpt = None, safety: SafetyOpt = None, guard: GuardOpt = None, band: BandOpt = None,
    seed: SeedOpt = None,
    run: Annotated[str | None, typer.Option("--run", help="Name of the run's log in the store (runs/NAME) "
                                                          "[default: DATE-CONTROLLER-random].")] = None,
    wait_for_plans: Annotated[bool, typer.Option("--wait-for-plans", help="A measurement that is due a plan waits "
                                                                          "for it (the evaluated controller, for "
                                                                          "simulation).")] = False,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Read the climate computer's measurement nodes every period, ask the controller, write the command nodes.

    Holds (writes nothing new) on a failed read, a NaN or wrong-typed value, or a measurement older than
    max_age_s, and says so; a map without [command] is a read-only dry run. Ends on SIGINT or SIGTERM.
    """
    params = dict(locals())
    res = one_line_errors(lambda: _bridge(params))
    if as_json:
        print_json(res)
    else:
        echo(f"bridge: {res['answered']} steps answered, {res['written']} written, {res['held']} held "
             f"({json.dumps(res['held_by_reason'])}), {res['skipped']} reads with nothing new, "
             f"{res['connections']} connection(s); step p99 {res['step_ms_p99']:.2f} ms; run {res.get('run')}")


def _bridge(p: dict[str, Any]) -> dict[str, Any]:
    import logging

    from ghcli.control.bridge_map import load_map
    from stages.control.bridge import Bridge, RemoteController

    logging.getLogger("asyncua").setLevel(logging.ERROR)  # its session notices are not ours to print
    bmap = load_map(p["map_file"])
    bmap.credentials()  # checked before anything starts
    if p["connect"] is not None:
        from stages.control.serve import read_token
        from stages.plant_sim import HttpClient

        if not p["connect"].startswith(("http://", "https://")):
            raise GhcliError(f"--connect {p['connect']!r}: expected http://HOST:PORT of ghcli control --http")
        if p["tuned"] is not None:
            raise GhcliError(f"--tuned {p['tuned']}: give it to the ghcli control that --connect reaches")
        ctrl = RemoteController(HttpClient(p["connect"], read_token(p["token_file"]) if p["token_file"] else None))
        name = None
    else:
        ctrl, name = _local(p)
    if bmap.dry_run:
        warn(f"bridge: {bmap.path} has no [command]: a read-only dry run, nothing is written")
    bridge = Bridge(bmap, ctrl, warn, max_steps=p["steps"])
    out = asyncio.run(bridge.run())
    out["run"] = name
    out["dry_run"] = bmap.dry_run
    return out


def _local(p: dict[str, Any]) -> tuple[Any, str]:
    """The ``ghcli control`` runtime in this process, with its run log (as ``ghcli control`` builds it)."""
    from stages.cli.control_cmd import _open_log
    from stages.control.bridge import LocalController
    from stages.control.runtime import Runtime

    q = {**p, "controller_kind": p["controller"], "resume": False}
    ctx = context(bridge_opcua, p, quiet=True)
    kind = controller_kind(p["controller"], p["model"])
    start = parse_start_time(p["start_time"])
    tuned_key, tuned = tuned_settings(ctx, p["tuned"], kind)
    weights, train_key = None, None
    if kind == "network":
        from stages import pipeline
        from stages.train import load_weights

        art = pipeline.trained(ctx, p["model"])
        weights, train_key = load_weights(art), art.key
    log, first, _state, name = _open_log(ctx, q, kind, train_key, start, tuned_key)
    log.about["bridge"] = {"map": str(p["map_file"])}
    log.save_about()
    echo(f"ghcli: bridge: loading the solvers and planning {first}", err=True)
    import datetime as dt

    rt = Runtime(ctx, kind, weights, train_key, first, log, wait_for_plans=p["wait_for_plans"], notice=warn,
                 tuned=tuned)
    rt.not_before = dt.datetime.combine(first, start)
    return LocalController(rt), name
