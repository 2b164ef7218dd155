"""``ghcli plant-sim``: the simulated greenhouse of ``evaluate`` played to ``ghcli control`` (stdio or HTTP)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from ghcli.errors import GhcliError
from ghcli.weather.records import parse_date
from stages.cli.common import (
    CacheOpt,
    ConfigOpt,
    DateOpt,
    JsonOpt,
    ModelOpt,
    ReplanOpt,
    SafetyOpt,
    SeedOpt,
    WeatherOpt,
    context,
    echo,
    one_level,
    one_line_errors,
    settings_of,
)
from stages.cli.control_cmd import TunedOpt, control
from stages.cli.output import print_json


def plant_sim(
    date: DateOpt,
    uncertainty: Annotated[str, typer.Option("--uncertainty", help="Forecast error level of the simulated weather, "
                                                                   "a fraction (0.1 = 10 %).")] = "0",
    draw: Annotated[int, typer.Option("--draw", help="Noise draw of the day, as evaluate's draws (0 = the "
                                                     "first).")] = 0,
    steps: Annotated[int | None, typer.Option("--steps", help="Control steps to simulate [default: a day, "
                                                              "dataset.steps_per_day].")] = None,
    connect: Annotated[str, typer.Option("--connect", help="stdio (start ghcli control here, with these settings) or "
                                                           "http://HOST:PORT of a running one.")] = "stdio",
    token_file: Annotated[str | None, typer.Option("--token-file", help="Bearer token file for --connect "
                                                                        "http://...")] = None,
    out: Annotated[str | None, typer.Option("--out", help="Write the trajectory (state, command, source, latency per "
                                                          "step) to this .parquet file.")] = None,
    sensor_noise: Annotated[str | None, typer.Option(
        "--sensor-noise", metavar="T,C,RH", help="Send the controller the climate with white sensor noise of these "
                                                  "SDs [K, ppm, %], e.g. 0.2,15,1.5 (seeded; logged as "
                                                  "T_measured, C_measured, RH_measured).")] = None,
    opcua: Annotated[str | None, typer.Option(
        "--opcua", metavar="HOST:PORT", help="Serve the greenhouse as an OPC UA server here instead (a stand-in "
                                             "climate computer for ghcli bridge opcua; nodes in docs/control.md)."
    )] = None,
    answer_timeout: Annotated[float, typer.Option(
        "--answer-timeout", help="With --opcua: seconds to wait for a command before holding the last one.")] = 120.0,
    pace: Annotated[float, typer.Option("--pace", help="Seconds of wall time between requests, at least (60 = real "
                                                       "time; 0 = as fast as the controller answers).")] = 0.0,
    background_planning: Annotated[bool, typer.Option(
        "--background-planning", help="With --connect stdio: let ghcli control plan in the background as on a "
                                      "greenhouse (default: answers wait for due plans, the evaluated "
                                      "controller).")] = False,
    model: ModelOpt = None,
    controller_kind: Annotated[str | None, typer.Option("--controller", help="network (with --model), nmpc or rules, "
                                                                             "for --connect stdio.")] = None,
    tuned: TunedOpt = None,
    replan_every: ReplanOpt = None, safety: SafetyOpt = None, seed: SeedOpt = None, weather: WeatherOpt = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Play evaluate's simulated greenhouse (CVODES plant, seeded actual weather) to ghcli control.

    The template of a bridge to a climate computer; prints the answers' latency [ms] as the client sees it.
    """
    params = dict(locals())
    res = one_line_errors(lambda: _plant_sim(params))
    if as_json:
        print_json(res)
        return
    t = Table(title="plant-sim")
    t.add_column("measure")
    t.add_column("value", justify="right")
    for k, v in res.items():
        t.add_row(k, f"{v:.3f} ms" if k.startswith("latency") else str(v))
    Console().print(t, markup=False)


def child_args(p: dict[str, Any]) -> list[str]:
    """The ``ghcli control`` options of plant-sim's own settings, matched by configuration field (plant-sim's
    ``--weather`` is control's ``--forecast``), with its other controller options."""
    flags = {s.key: s.flag for s in settings_of(control).values()}
    args = []
    for name, s in settings_of(plant_sim).items():
        value = p[name]
        if isinstance(value, bool):
            args.append(flags[s.key] if value else "--no-" + flags[s.key].removeprefix("--"))
        elif value is not None:
            args += [flags[s.key], str(value)]
    for flag, value in (("--model", p["model"]), ("--controller", p["controller_kind"]), ("--tuned", p["tuned"]),
                        ("--cache-dir", p["cache_dir"])):
        if value is not None:
            args += [flag, str(value)]
    for path in p["config"] or []:
        args += ["--config", str(path)]
    return args


def sensor_noise_of(text: str | None) -> tuple[float, float, float] | None:
    """``--sensor-noise T,C,RH`` as three non-negative SDs [K, ppm, %]."""
    if text is None:
        return None
    try:
        sd = tuple(float(v) for v in text.split(","))
    except ValueError:
        sd = ()
    if len(sd) != 3 or not all(0 <= v <= lim for v, lim in zip(sd, (5.0, 500.0, 20.0), strict=True)):
        raise GhcliError(f"--sensor-noise {text!r}: expected three SDs T,C,RH in K, ppm and % "
                         "(at most 5, 500 and 20), e.g. 0.2,15,1.5")
    return sd  # type: ignore[return-value]


def _over_opcua(ctx: Any, p: dict[str, Any], day: Any, level: float, n: int, target: Path | None) -> dict[str, Any]:
    import asyncio
    import logging

    from stages import plant_opcua
    from stages import plant_sim as stage

    logging.getLogger("asyncua").setLevel(logging.ERROR)  # its session notices are not ours to print
    host, port = plant_opcua.opcua_address(p["opcua"])
    if not 0.1 <= p["answer_timeout"] <= 86400:
        raise GhcliError(f"--answer-timeout {p['answer_timeout']}: expected 0.1 to 86400 s")
    echo(f"ghcli: plant-sim: serving OPC UA on opc.tcp://{host}:{port}/ (namespace {plant_opcua.NAMESPACE})",
         err=True)
    df = asyncio.run(plant_opcua.serve(ctx, day, level, p["draw"], n, host, port, p["answer_timeout"]))
    if target is not None:
        stage.write(df, target)
    return {"date": day.isoformat(), "uncertainty": level, "draw": p["draw"], **stage.latency(df),
            "sources": {str(k): int(v) for k, v in df["source"].value_counts().items()},
            "out": str(target) if target else None}


def _plant_sim(p: dict[str, Any]) -> dict[str, Any]:
    from stages import plant_sim as stage
    from stages.control.serve import read_token

    level = one_level(p["uncertainty"], "plant-sim")
    day = parse_date(p["date"])
    target = Path(p["out"]) if p["out"] else None
    if target is not None and target.suffix != ".parquet":
        raise GhcliError(f"--out {p['out']!r}: expected a .parquet file name")
    if not 0 <= p["pace"] <= 3600:
        raise GhcliError(f"--pace {p['pace']}: expected 0 to 3600 s")
    noise = sensor_noise_of(p["sensor_noise"])
    ctx = context(plant_sim, p)
    n = p["steps"] if p["steps"] is not None else ctx.config.dataset.steps_per_day
    if p["opcua"] is not None:
        return _over_opcua(ctx, p, day, level, n, target)
    if p["connect"] == "stdio":
        args = ["--date", day.isoformat(), "--run", f"plant-sim-{os.getpid()}-{os.urandom(3).hex()}", *child_args(p)]
        client = stage.StdioClient(args if p["background_planning"] else [*args, "--wait-for-plans"])
    else:
        client = stage.HttpClient(p["connect"], read_token(p["token_file"]) if p["token_file"] else None)
    try:
        df = stage.drive(ctx, day, level, p["draw"], n, client, pace_s=p["pace"], sensor_noise=noise)
    finally:
        client.close()
    if target is not None:
        stage.write(df, target)
    return {"date": day.isoformat(), "uncertainty": level, "draw": p["draw"], **stage.latency(df),
            "sources": {str(k): int(v) for k, v in df["source"].value_counts().items()},
            "out": str(target) if target else None}
