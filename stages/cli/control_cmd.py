"""``ghcli control`` (the controller as a service) and ``ghcli plant-sim`` (the simulated greenhouse played to it)."""

from __future__ import annotations

import datetime as dt
import os
import uuid
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ghcli.errors import GhcliError
from ghcli.weather.records import parse_date
from stages.cli.common import (
    BandOpt,
    CacheOpt,
    ConfigOpt,
    DateOpt,
    GuardOpt,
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
    print_json,
    setting,
    settings_of,
    warn,
)

ForecastOpt = setting(str | None, "--forecast", "weather.source",
                      "Weather forecast the plans use: a file in any format ghcli reads (read again at every planning "
                      "time) or a bundled record")
ControllerOpt = Annotated[str | None, typer.Option(
    "--controller", help="network (needs --model), nmpc, or rules (the grower's rule-based controller, as in "
                         "evaluate: no model) [default: network with --model, else an error].")]
KINDS = ("network", "nmpc", "rules")


def control(
    model: ModelOpt = None,
    controller_kind: ControllerOpt = None,
    forecast: ForecastOpt = None,
    date: Annotated[
        str | None,
        typer.Option("--date", help="First day, YYYY-MM-DD (typical-year records use month and day) [default: today]."),
    ] = None,
    start_time: Annotated[
        str | None,
        typer.Option(
            "--start-time",
            help="Time of the first request, HH:MM (local "
            "standard time); earlier requests are refused "
            "[default: 00:00].",
        ),
    ] = None,
    replan_every: ReplanOpt = None,
    safety: SafetyOpt = None,
    guard: GuardOpt = None,
    band: BandOpt = None,
    seed: SeedOpt = None,
    b_start: Annotated[
        float | None,
        typer.Option(
            "--b-start",
            help="Crop fresh weight B [kg m-2] to start from when requests omit x.B [default: plan.x0's B].",
        ),
    ] = None,
    http: Annotated[
        str | None,
        typer.Option("--http", help="Serve HTTP on HOST:PORT instead of stdio (127.0.0.1 unless --token-file)."),
    ] = None,
    token_file: Annotated[
        str | None,
        typer.Option(
            "--token-file", help="File holding the bearer token every HTTP request must carry (required off 127.0.0.1)."
        ),
    ] = None,
    run: Annotated[
        str | None,
        typer.Option("--run", help="Name of the run's log in the store (runs/NAME) [default: DATE-CONTROLLER-random]."),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume", help="Continue the run --run NAME (default: the latest) after a crash: same plans, same log."
        ),
    ] = False,
    report_run: Annotated[
        str | None,
        typer.Option(
            "--report",
            help="Print S, L, V [EUR], violation minutes and sources of run NAME, as evaluate scores them, and exit.",
        ),
    ] = None,
    wait_for_plans: Annotated[
        bool,
        typer.Option(
            "--wait-for-plans",
            help="An answer that is due a plan waits for it "
            "(the evaluated controller, for simulation); "
            "default: plans are solved in the background "
            "and adopted when ready.",
        ),
    ] = False,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run the controller for a greenhouse: one JSON measurement in, one JSON command out (protocol 1).

    Over stdio (default) one request per line on stdin, one answer per line on stdout, logs on stderr;
    with --http, POST /v1/step, GET /v1/plan, GET /v1/health. Every step is logged to the store.
    See docs/control.md.
    """
    params = dict(locals())
    raise typer.Exit(one_line_errors(lambda: _control(params)))


def controller_kind(kind: str | None, model: str | None) -> str:
    kind = kind or ("network" if model else None)
    if kind not in KINDS:
        raise GhcliError(
            "--controller: give --model KEY (the network), --controller nmpc or --controller rules"
            if kind is None
            else f"--controller {kind!r}: expected network, nmpc or rules"
        )
    if kind == "network" and not model:
        raise GhcliError("--controller network needs --model KEY (a trained network)")
    return kind


def http_address(http: str | None, token_file: str | None) -> tuple[str | None, int | None, str | None]:
    """(host, port, token) of ``--http HOST:PORT`` and ``--token-file``; all None for stdio."""
    from stages.control.serve import read_token

    if http is None:
        return None, None, None
    host, _, port_s = http.rpartition(":")
    if not host or not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise GhcliError(f"--http {http!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    if token_file is None and host not in ("127.0.0.1", "localhost", "::1"):
        raise GhcliError(f"--http {http}: serving off 127.0.0.1 needs --token-file")
    return host, int(port_s), read_token(token_file) if token_file is not None else None


def parse_start_time(text: str | None) -> dt.time:
    if text is None:
        return dt.time()
    try:
        return dt.time.fromisoformat(text)
    except ValueError:
        raise GhcliError(f"--start-time {text!r}: expected HH:MM or HH:MM:SS") from None


def _control(p: dict[str, Any]) -> int:
    from ghcli.control.runlog import report

    ctx = context(control, p, quiet=True)
    if p["report_run"] is not None:
        out = report(ctx.store, p["report_run"], ctx.config)
        print_json(out) if p["as_json"] else _print_report(out)
        return 0
    kind = controller_kind(p["controller_kind"], p["model"])
    host, port, token = http_address(p["http"], p["token_file"])
    start = parse_start_time(p["start_time"])
    weights, train_key = None, None
    if kind == "network":
        from stages import pipeline
        from stages.train import load_weights

        art = pipeline.trained(ctx, p["model"])
        weights, train_key = load_weights(art), art.key
    log, first, state, name = _open_log(ctx, p, kind, train_key, start)
    return _serve(ctx, p, kind, weights, train_key, log, first, state, name, start, host, port, token)


def _open_log(ctx: Any, p: dict[str, Any], kind: str, train_key: str | None, start: dt.time) -> tuple:
    """The run's log, new or resumed: (log, first day, resumed state or None, run name)."""
    from ghcli import __version__
    from ghcli.control.runlog import RunLog, resume_state

    store = ctx.store
    if p["resume"]:
        name = p["run"] or RunLog.latest(store)
        log = RunLog.open(store, name)
        state = resume_state(log)
        log.about["resumed"] = True
        first = state.get("day") or dt.date.fromisoformat(log.about["first_day"])
        if log.about.get("controller") != kind or log.about.get("model") != train_key:
            raise GhcliError(
                f"--resume {name}: the run was made with --controller {log.about.get('controller')} "
                f"--model {log.about.get('model')}; resume it with the same"
            )
        return log, first, state, name
    first = parse_date(p["date"]) if p["date"] else dt.date.today()
    name = p["run"] or f"{first.isoformat()}-{kind}-{uuid.uuid4().hex[:6]}"
    log = RunLog.create(
        store,
        name,
        {
            "controller": kind,
            "model": train_key,
            "first_day": first.isoformat(),
            "start_time": start.isoformat(),
            "version": __version__,
            "config": ctx.config.to_dict(),
        },
    )
    return log, first, None, name


def _serve(
    ctx: Any,
    p: dict[str, Any],
    kind: str,
    weights: Any,
    train_key: str | None,
    log: Any,
    first: dt.date,
    state: dict | None,
    name: str,
    start: dt.time,
    host: str | None,
    port: int | None,
    token: str | None,
) -> int:
    from stages.control.runtime import Runtime
    from stages.control.serve import serve_http, serve_stdio

    echo(f"ghcli: control: loading the solvers (compiled once per store) and planning {first}", err=True)
    rt = Runtime(
        ctx, kind, weights, train_key, first, log, b_start=p["b_start"], wait_for_plans=p["wait_for_plans"], notice=warn
    )
    if state is None:
        rt.not_before = dt.datetime.combine(first, start)
    else:
        rt.resume_from(state)
    facts = {"run": name, "controller": kind, "plan": rt.session_plan, "resumed": bool(p["resume"])}
    return serve_stdio(rt, facts=facts) if host is None else serve_http(rt, host, port, token)


def _print_report(out: dict[str, Any]) -> None:
    t = Table(
        title=Text(f"control run {out['run']} ({out['controller']}): {out['first']} to {out['last']}"),
        caption=Text(
            "S = V - L, L, V [EUR/day]; soft, hard: minutes outside the bounds; refused: "
            "requests answered with an error"
        ),
        caption_justify="left",
    )
    for col in ("day", "steps", "S", "L", "V", "soft", "hard", "sources", "p99 [ms]"):
        t.add_column(col, justify="right")
    for day, m in out["days"].items():
        t.add_row(
            day,
            str(m["steps"]),
            f"{m['S_eur']:.2f}",
            f"{m['L_eur']:.2f}",
            f"{m['V_eur']:.2f}",
            f"{m['soft_violation_min']:.0f}",
            f"{m['hard_violation_min']:.1f}",
            " ".join(f"{k} {v}" for k, v in m["sources"].items()),
            f"{m['answer_ms_p99']:.2f}",
        )
    Console().print(t, markup=False)
    echo(f"refused requests: {out['refused']}")


def plant_sim(
    date: DateOpt,
    uncertainty: Annotated[
        str,
        typer.Option("--uncertainty", help="Forecast error level of the simulated weather, a fraction (0.1 = 10 %)."),
    ] = "0",
    draw: Annotated[
        int, typer.Option("--draw", help="Noise draw of the day, as evaluate's draws (0 = the first).")
    ] = 0,
    steps: Annotated[
        int | None, typer.Option("--steps", help="Control steps to simulate [default: a day, dataset.steps_per_day].")
    ] = None,
    connect: Annotated[
        str,
        typer.Option(
            "--connect",
            help="stdio (start ghcli control here, with these settings) or http://HOST:PORT of a running one.",
        ),
    ] = "stdio",
    token_file: Annotated[
        str | None, typer.Option("--token-file", help="Bearer token file for --connect http://...")
    ] = None,
    out: Annotated[
        str | None,
        typer.Option(
            "--out", help="Write the trajectory (state, command, source, latency per step) to this .parquet file."
        ),
    ] = None,
    pace: Annotated[
        float,
        typer.Option(
            "--pace",
            help="Seconds of wall time between requests, at least (60 = real "
            "time; 0 = as fast as the controller answers).",
        ),
    ] = 0.0,
    background_planning: Annotated[
        bool,
        typer.Option(
            "--background-planning",
            help="With --connect stdio: let ghcli control plan in the background as on a "
            "greenhouse (default: answers wait for due plans, the evaluated "
            "controller).",
        ),
    ] = False,
    model: ModelOpt = None,
    controller_kind: Annotated[
        str | None, typer.Option("--controller", help="network (with --model), nmpc or rules, for --connect stdio.")
    ] = None,
    replan_every: ReplanOpt = None,
    safety: SafetyOpt = None,
    seed: SeedOpt = None,
    weather: WeatherOpt = None,
    config: ConfigOpt = None,
    cache_dir: CacheOpt = None,
    as_json: JsonOpt = False,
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
    for flag, value in (
        ("--model", p["model"]),
        ("--controller", p["controller_kind"]),
        ("--config", p["config"]),
        ("--cache-dir", p["cache_dir"]),
    ):
        if value is not None:
            args += [flag, str(value)]
    return args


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
    ctx = context(plant_sim, p)
    n = p["steps"] if p["steps"] is not None else ctx.config.dataset.steps_per_day
    if p["connect"] == "stdio":
        args = ["--date", day.isoformat(), "--run", f"plant-sim-{os.getpid()}-{os.urandom(3).hex()}", *child_args(p)]
        client = stage.StdioClient(args if p["background_planning"] else [*args, "--wait-for-plans"])
    else:
        client = stage.HttpClient(p["connect"], read_token(p["token_file"]) if p["token_file"] else None)
    try:
        df = stage.drive(ctx, day, level, p["draw"], n, client, pace_s=p["pace"])
    finally:
        client.close()
    if target is not None:
        stage.write(df, target)
    return {
        "date": day.isoformat(),
        "uncertainty": level,
        "draw": p["draw"],
        **stage.latency(df),
        "sources": {str(k): int(v) for k, v in df["source"].value_counts().items()},
        "out": str(target) if target else None,
    }
