"""``ghcli identify``: the model fitted to a compartment's measurements (docs/identification.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ghcli.errors import GhcliError
from stages.cli.common import CacheOpt, ConfigOpt, JsonOpt, context, echo, one_line_errors, setting
from stages.cli.output import out_dir, print_json

DataOpt = Annotated[list[str] | None, typer.Option(
    "--data", metavar="PATH", help="Measurements: a ghcli control run (its folder or run:NAME), a plant-sim --out "
                                   "file, evaluate's trajectories.parquet, or a CSV/Parquet export with time, T "
                                   "[degC], C [ppm], RH [%], u_V, u_C, u_Qh, u_Qc [fractions of capacity], T_out, "
                                   "RH_out or H_out, Q_rad, optional C_out; repeatable.")]
ParamsOpt = setting(str | None, "--params", "identify.params", "Parameters to fit, comma-separated [model] names")
WeatherOpt = Annotated[str | None, typer.Option(
    "--weather", help="Outdoor weather for measurements that lack it: a bundled record or a weather file.")]


def identify(
    data: DataOpt = None, params: ParamsOpt = None, weather: WeatherOpt = None,
    validate: Annotated[list[str] | None, typer.Option(
        "--validate", metavar="PATH", help="Measurements not used for the fit (same forms as --data): the open-loop "
                                           "RMSE of T [K], C [ppm], RH [%] before and after; repeatable.")] = None,
    write: Annotated[str | None, typer.Option("--write", help="Write the identified parameters as a [model] table to "
                                                              "this .toml file (for --config).")] = None,
    plot: Annotated[str | None, typer.Option("--plot", help="Folder for PNG figures: measured against simulated, "
                                                            "before and after.")] = None,
    config: ConfigOpt = None, cache_dir: CacheOpt = None, as_json: JsonOpt = False,
) -> None:
    """Fit the greenhouse model's parameters to logged climate and actuator data (multiple shooting, IPOPT).

    Reports each parameter's estimate with its standard error and whether the data identify it, and the fit's
    RMSE of T [K], C [ppm] and RH [%]; --validate adds the open-loop RMSE on other days.
    """
    params_ = dict(locals())
    res, ok = one_line_errors(lambda: _identify(params_))
    if as_json:
        print_json(res)
    else:
        _print(res)
    if not ok:
        echo("ghcli: error: the identification did not converge; no TOML written", err=True)
        raise typer.Exit(1)


def _identify(p: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    from stages import identify as stage
    from stages import pipeline

    if p["write"] is not None and Path(p["write"]).suffix != ".toml":
        raise GhcliError(f"--write {p['write']!r}: expected a .toml file name")
    ctx = context(identify, p)
    rec = None
    if p["weather"] is not None:
        from ghcli.weather.records import load_weather

        w = ctx.config.weather
        rec = load_weather(p["weather"], w.co2_out_ppm, w.max_gap_s)
    holdout = stage.load(ctx, p["validate"], rec) if p["validate"] else None  # checked before any fitting
    res, art, segments = pipeline.identification(ctx, p["data"] or [], p["params"], rec)
    out = res.as_json()
    ok = bool(res.metrics["success"])
    if holdout is not None:
        out["metrics"]["validation"] = stage.validate(ctx, art, holdout)
    if p["write"] is not None and ok:
        out["artifacts"].append(str(stage.write_toml(art, Path(p["write"]))))
    if p["plot"] is not None:
        with out_dir(p["plot"], "--plot") as folder:
            out["artifacts"] += stage.figures(ctx, art, segments, folder, "fit")
            if holdout is not None:
                out["artifacts"] += stage.figures(ctx, art, holdout, folder, "validation")
    return out, ok


def _print(res: dict[str, Any]) -> None:
    m = res["metrics"]
    t = Table(title=Text(f"identify/{res['key'][:12]}{' (cached)' if res['cached'] else ''}: "
                         f"{m['data']['hours']:.1f} h in {m['data']['segments']} segment(s), {m['status']}"),
              caption=Text("estimate ± standard error; identified: the error is clearly below the prior's"),
              caption_justify="left")
    for col in ("parameter", "configured", "estimate", "± std", "identified"):
        t.add_column(col, justify="right")
    for name, q in m["params"].items():
        t.add_row(name, f"{q['prior']:.4g}", f"{q['value']:.4g}", f"{q['std']:.2g}", "yes" if q["identified"] else "no")
    Console().print(t, markup=False)
    fit = m["fit_rmse"]
    echo("fit RMSE (hourly restarts), before -> after: " + ", ".join(
        f"{ch} {fit['before'][ch]:.3g} -> {fit['after'][ch]:.3g}" for ch in ("T", "C", "RH")) + " [K, ppm, %]")
    v = m.get("validation")
    if v is not None:
        echo("validation RMSE (open loop), before -> after: " + ", ".join(
            f"{ch} {v['before'][ch]:.3g} -> {v['after'][ch]:.3g}" for ch in ("T", "C", "RH")) + " [K, ppm, %]")
    for a in res["artifacts"]:
        echo(f"artifact: {a}")
