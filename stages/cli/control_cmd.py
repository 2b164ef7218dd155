"""``ghcli control`` (the controller as a service) and ``ghcli plant-sim`` (the simulated greenhouse played to it)."""

from __future__ import annotations

import datetime as dt
import uuid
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
    GuardOpt,
    JsonOpt,
    ModelOpt,
    ReplanOpt,
    SafetyOpt,
    SeedOpt,
    context,
    echo,
    one_line_errors,
    setting,
    warn,
)
from stages.cli.output import print_json

ForecastOpt = setting(str | None, "--forecast", "weather.source",
                      "Weather forecast the plans use: a file in any format ghcli reads (read again at every planning "
                      "time) or a bundled record")
ControllerOpt = Annotated[str | None, typer.Option(
    "--controller", help="network (needs --model), nmpc, or rules (the grower's rule-based controller, as in "
                         "evaluate: no model) [default: network with --model, else an error].")]
KINDS = ("network", "nmpc", "rules")
TunedOpt = Annotated[str | None, typer.Option(
    "--tuned", metavar="KEY", help="With --controller rules: the set-points ghcli tune chose per month (tune key or "
                                   "unique prefix, from ghcli tune --json) [default: the rules as written].")]


def control(
    model: ModelOpt = None, controller_kind: ControllerOpt = None, forecast: ForecastOpt = None,
    date: Annotated[str | None, typer.Option("--date", help="First day, YYYY-MM-DD (typical-year records use month "
                                                            "and day) [default: today].")] = None,
    start_time: Annotated[str | None, typer.Option("--start-time", help="Time of the first request, HH:MM (local "
                                                                        "standard time); earlier requests are refused "
                                                                        "[default: 00:00].")] = None,
    replan_every: ReplanOpt = None, safety: SafetyOpt = None, guard: GuardOpt = None, band: BandOpt = None,
    seed: SeedOpt = None,
    b_start: Annotated[float | None, typer.Option("--b-start", help="Crop fresh weight B [kg m-2] to start from "
                                                                    "when requests omit x.B [default: plan.x0's "
                                                                    "B].")] = None,
    http: Annotated[str | None, typer.Option("--http", help="Serve HTTP on HOST:PORT instead of stdio (127.0.0.1 "
                                                            "unless --token-file).")] = None,
    token_file: Annotated[str | None, typer.Option("--token-file", help="File holding the bearer token every HTTP "
                                                                        "request must carry (required off "
                                                                        "127.0.0.1).")] = None,
    run: Annotated[str | None, typer.Option("--run", help="Name of the run's log in the store (runs/NAME) [default: "
                                                          "DATE-CONTROLLER-random].")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run --run NAME (default: the latest) after a "
                                                          "crash: same plans, same log.")] = False,
    report_run: Annotated[str | None, typer.Option("--report", help="Print S, L, V [EUR], violation minutes and "
                                                                    "sources of run NAME, as evaluate scores them, and "
                                                                    "exit.")] = None,
    html_file: Annotated[str | None, typer.Option("--html", metavar="FILE", help="With --report: write the run's "
                                                                               "last day as the grower's page (the "
                                                                               "page --http serves at /).")] = None,
    tuned: TunedOpt = None,
    wait_for_plans: Annotated[bool, typer.Option("--wait-for-plans", help="An answer that is due a plan waits for it "
                                                                          "(the evaluated controller, for simulation); "
                                                                          "default: plans are solved in the background "
                                                                          "and adopted when ready.")] = False,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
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
        raise GhcliError("--controller: give --model KEY (the network), --controller nmpc or --controller rules"
                         if kind is None
                         else f"--controller {kind!r}: expected network, nmpc or rules")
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
    if p["html_file"] is not None and p["report_run"] is None:
        raise GhcliError("--html FILE: only with --report RUN (a running controller serves the page at GET /)")
    if p["report_run"] is not None:
        out = report(ctx.store, p["report_run"], ctx.config)
        if p["html_file"] is not None:
            out["html"] = str(_write_page(ctx, p["report_run"], p["html_file"]))
        print_json(out) if p["as_json"] else _print_report(out)
        return 0
    kind = controller_kind(p["controller_kind"], p["model"])
    host, port, token = http_address(p["http"], p["token_file"])
    start = parse_start_time(p["start_time"])
    tuned_key, tuned = tuned_settings(ctx, p["tuned"], kind)
    weights, train_key = None, None
    if kind == "network":
        from stages import pipeline
        from stages.train import load_weights

        art = pipeline.trained(ctx, p["model"])
        weights, train_key = load_weights(art), art.key
    log, first, state, name = _open_log(ctx, p, kind, train_key, start, tuned_key)
    return _serve(ctx, p, kind, weights, train_key, log, first, state, name, start, host, port, token, tuned)


def tuned_settings(ctx: Any, text: str | None, kind: str) -> tuple[str | None, dict[int, Any] | None]:
    """``--tuned KEY``: (the tune artifact's key, its set-points per month), or (None, None) without it."""
    if text is None:
        return None, None
    if kind != "rules":
        raise GhcliError(f"--tuned {text}: only with --controller rules (the tuned set-points are the rules')")
    from stages import tune as tune_stage

    key = ctx.store.resolve(tune_stage.STAGE, text, "--tuned")
    art = ctx.store.get(tune_stage.STAGE, key)
    if art is None:
        raise GhcliError(f"--tuned {text}: the tune artifact {key} is incomplete; run ghcli tune again")
    return key, tune_stage.settings_of(ctx.config, art)


def _open_log(ctx: Any, p: dict[str, Any], kind: str, train_key: str | None, start: dt.time,
              tuned_key: str | None = None) -> tuple:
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
        if (log.about.get("controller") != kind or log.about.get("model") != train_key
                or log.about.get("tuned") != tuned_key):
            raise GhcliError(f"--resume {name}: the run was made with --controller {log.about.get('controller')} "
                             f"--model {log.about.get('model')} --tuned {log.about.get('tuned')}; resume it with "
                             "the same")
        return log, first, state, name
    first = parse_date(p["date"]) if p["date"] else dt.date.today()
    name = p["run"] or f"{first.isoformat()}-{kind}-{uuid.uuid4().hex[:6]}"
    log = RunLog.create(store, name, {"controller": kind, "model": train_key, "tuned": tuned_key,
                                      "first_day": first.isoformat(),
                                      "start_time": start.isoformat(), "version": __version__,
                                      "config": ctx.config.to_dict()})
    return log, first, None, name


def _serve(ctx: Any, p: dict[str, Any], kind: str, weights: Any, train_key: str | None, log: Any, first: dt.date,
           state: dict | None, name: str, start: dt.time, host: str | None, port: int | None, token: str | None,
           tuned: dict[int, Any] | None = None) -> int:
    from stages.control.runtime import Runtime
    from stages.control.serve import serve_http, serve_stdio

    echo(f"ghcli: control: loading the solvers (compiled once per store) and planning {first}", err=True)
    rt = Runtime(ctx, kind, weights, train_key, first, log, b_start=p["b_start"], wait_for_plans=p["wait_for_plans"],
                 notice=warn, tuned=tuned)
    if state is None:
        rt.not_before = dt.datetime.combine(first, start)
    else:
        rt.resume_from(state)
    facts = {"run": name, "controller": kind, "plan": rt.session_plan, "resumed": bool(p["resume"])}
    return serve_stdio(rt, facts=facts) if host is None else serve_http(rt, host, port, token)


def _write_page(ctx: Any, name: str, path: str) -> Any:
    """The grower's page of run ``name``'s last day, with the plan it started the day with, into ``path``."""
    import os
    from pathlib import Path

    from ghcli.control.page import render, view_of_rows
    from ghcli.control.runlog import RunLog
    from stages import plan as plan_stage

    target = Path(path)
    if target.suffix.lower() not in (".html", ".htm"):
        raise GhcliError(f"--html {path!r}: expected an .html file name")
    log = RunLog.open(ctx.store, name)
    df = log.table()
    day = str(df["day"].dropna().iloc[-1])
    art = ctx.store.get(plan_stage.STAGE, log.about.get("plans", {}).get(day, "")) \
        if log.about.get("plans", {}).get(day) else None
    x_ref = plan_stage.from_artifact(art).x if art is not None else None
    facts = {"controller": log.about.get("controller"), "run": name, "plan": log.about.get("plans", {}).get(day)}
    view = view_of_rows(df[df["day"].isna() | (df["day"] == day)], ctx.config, "ghcli control", facts, x_ref,
                        ctx.config.plan.dt)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(render(view), encoding="utf-8")
    os.replace(tmp, target)
    return target


def _print_report(out: dict[str, Any]) -> None:
    t = Table(title=Text(f"control run {out['run']} ({out['controller']}): {out['first']} to {out['last']}"),
              caption=Text("S = V - L, L, V [EUR/day]; soft, hard: minutes outside the bounds; refused: "
                           "requests answered with an error"), caption_justify="left")
    for col in ("day", "steps", "S", "L", "V", "soft", "hard", "sources", "p99 [ms]"):
        t.add_column(col, justify="right")
    for day, m in out["days"].items():
        t.add_row(day, str(m["steps"]), f"{m['S_eur']:.2f}", f"{m['L_eur']:.2f}", f"{m['V_eur']:.2f}",
                  f"{m['soft_violation_min']:.0f}", f"{m['hard_violation_min']:.1f}",
                  " ".join(f"{k} {v}" for k, v in m["sources"].items()), f"{m['answer_ms_p99']:.2f}")
    Console().print(t, markup=False)
    echo(f"refused requests: {out['refused']}")
    if out.get("html"):
        echo(f"page: {out['html']}")
