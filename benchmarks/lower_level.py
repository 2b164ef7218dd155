"""Lower-level candidates on the validation days: NMPC variants side by side on the plant at hand.

Each variant is the NMPC with ``[section] field = value`` overrides on top of the ``--config`` files (for
example the NMPC's soft-band slacks, re-planning with its triggers, the offset-free estimate).  Every
variant drives the same validation days of the default dataset split (never a test day) x draws on the
same plant and weather draws, scored as ``evaluate`` scores (``run_metrics``: on GreenLight's greenhouse
L is priced on GreenLight's own use).  The rules as written run beside them.  Printed per variant: the
means of S, L and its parts, the soft-band penalty per channel (T, CO2, RH), hard minutes, re-plans,
and the paired difference to the plain NMPC (mean and 95 % CI)::

    python benchmarks/lower_level.py --cache-dir cache --config gl.toml --config identified.toml \\
        --variant 'soft=nmpc.c_soft:100/0/15' --variant 'replan=replan.every_s:3600+replan.min_error:0' \\
        [--uncertainty 0.01] [--draws 1] [--days 20] [--dates D,D,...] [--jobs 2] [--out FILE]

A variant is ``NAME=KEY:VALUE[+KEY:VALUE...]``; a VALUE with ``/`` is a list of floats.  The plain NMPC
(``nmpc``) and the rules as written (``rules_untuned``) always run; with ``--tuned KEY`` the tuned rules too
(``rules``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import time
from typing import Any

import numpy as np
from joblib import Parallel, delayed

from ghcli.bench import machine
from ghcli.config import Config, apply_overrides, load_config
from ghcli.control.assembly import rules_controller, with_minimum
from ghcli.control.day import simulate_day
from ghcli.control.rules import RulesController
from ghcli.evaluation.runs import run_metrics
from ghcli.evaluation.summary import mean_ci
from ghcli.model.economics import soft_penalty
from ghcli.plants.factory import evaluation_plant
from ghcli.solvers.factories import compile_solvers, replanner, tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record
from stages import pipeline
from stages import tune as tune_stage
from stages.tune import settings_of, split_of

PARTS = ("S_eur", "L_eur", "V_eur", "L_heat", "L_cool", "L_co2", "L_vent", "L_penalty", "pen_T", "pen_C", "pen_RH",
         "soft_violation_min", "hard_violation_min", "rmse_T", "rmse_RH", "failures", "replans", "replans_tracking")


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``NAME=sec.field:value+...`` -> (NAME, nested overrides)."""
    name, _, rest = spec.partition("=")
    data: dict[str, Any] = {}
    for item in filter(None, rest.split("+")):
        key, _, value = item.partition(":")
        section, _, field = key.rpartition(".")
        v: Any = [float(x) for x in value.split("/")] if "/" in value else value
        v = {"true": True, "false": False}.get(v, v) if isinstance(v, str) else v
        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                pass
        (data.setdefault(section, {}) if section else data)[field] = v
    return name, data


def penalty_split(cfg: Config, x: np.ndarray, dt_s: float) -> dict[str, float]:
    """The soft-band penalty [EUR] of a day per channel, as ``score`` charges it (on x[1:])."""
    e, b, A = cfg.economics, cfg.bounds, cfg.model.k_A_gh
    out = {}
    for j, (name, c) in enumerate((("pen_T", e.c_T), ("pen_C", e.c_C), ("pen_RH", e.c_RH))):
        out[name] = float(np.sum(soft_penalty(x[1:, j], b.x_soft_min[j], b.x_soft_max[j], c, None)) * A * dt_s / 3600)
    return out


def one_day(cfgs: dict[str, Config], root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, level: float,
            draws: int, tuned: str | None = None) -> list[dict]:
    store = Store(root)
    base = cfgs["nmpc"]
    rec = cached_record(base.weather.source, base.weather.co2_out_ppm, base.weather.max_gap_s)
    rows = []
    rules = None
    if tuned:  # ghcli tune's set-points of the day's month, read once per day
        rules = RulesController(base, by_month=settings_of(base, store.get(tune_stage.STAGE, tuned)))
        rules.for_day(date)
    for draw in range(draws):
        sim = evaluation_plant(base, store, date, draw)
        todo = [("rules_untuned", base, rules_controller(base), None)]
        if rules is not None:
            todo.append(("rules", base, with_minimum(base, rules), None))
        for name, c in cfgs.items():
            ctrl = with_minimum(c, tracking_nmpc(c, store))
            todo.append((name, c, ctrl, replanner(c, store) if c.replan.every_s > 0 else None))
        for name, c, ctrl, rp in todo:
            t0 = time.perf_counter()
            day = simulate_day(c, rec, date, plan_x, plan_u, ctrl, level, draw, c.dataset.steps_per_day,
                               replanner=rp, plant=sim, as_answered=True)
            m = run_metrics(c, day, sim, time.perf_counter() - t0)
            m.update(penalty_split(c, day.result.x, c.nmpc.dt))
            rows.append({"date": date.isoformat(), "draw": draw, "controller": name,
                         **{k: float(m.get(k, 0.0)) for k in (*PARTS, "wall_s")}})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--config", action="append", default=[])
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--uncertainty", type=float, default=0.01)
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--days", type=int, default=0, help="at most this many validation days, spread (0: all)")
    ap.add_argument("--dates", help="these days instead (YYYY-MM-DD,...; e.g. a tune artifact's tuning days)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tuned", help="a tune key or prefix: the tuned rules run beside the variants (row rules)")
    ap.add_argument("--out")
    args = ap.parse_args()
    cfg = load_config(args.config)
    store = Store(args.cache_dir)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    rec, season = pipeline.season(ctx)
    val, _test = split_of(ctx, season)
    dates = sorted(dt.date.fromisoformat(d) for d in (args.dates.split(",") if args.dates else val))
    if args.days and len(dates) > args.days:
        dates = [dates[i] for i in np.unique(np.linspace(0, len(dates) - 1, args.days).round().astype(int))]
    tuned = store.resolve(tune_stage.STAGE, args.tuned, "--tuned") if args.tuned else None
    cfgs = {"nmpc": cfg}
    for spec in args.variant:
        name, data = parse_variant(spec)
        cfgs[name] = apply_overrides(cfg, data)
    for c in cfgs.values():
        compile_solvers(c, store, ("nmpc", "replan") if c.replan.every_s > 0 else ("nmpc",))
    plans = {d: pipeline.plan(ctx, rec, d)[0] for d in dates}
    t0 = time.perf_counter()
    out = Parallel(n_jobs=args.jobs)(
        delayed(one_day)(cfgs, str(store.root.resolve()), d, plans[d].x, plans[d].u, args.uncertainty, args.draws,
                         tuned)
        for d in dates)
    rows = [r for day in out for r in day]
    runs = {(r["date"], r["draw"], r["controller"]): r for r in rows}
    pairs = sorted({(r["date"], r["draw"]) for r in rows})
    report: dict[str, Any] = {"machine": machine(), "configs": args.config, "variants": args.variant,
                              "uncertainty": args.uncertainty, "draws": args.draws,
                              "days": [d.isoformat() for d in dates], "wall_s": time.perf_counter() - t0,
                              "controllers": {}, "runs": rows}
    plain = [runs[(d, k, "nmpc")] for d, k in pairs]
    for name in ["rules_untuned", *(["rules"] if tuned else []), *cfgs]:
        mine = [runs[(d, k, name)] for d, k in pairs]
        entry: dict[str, Any] = {c: float(np.mean([r[c] for r in mine])) for c in PARTS}
        if name != "nmpc":
            diff = np.array([a["S_eur"] - b["S_eur"] for a, b in zip(mine, plain, strict=True)])
            entry["d_S_vs_nmpc"] = mean_ci(diff)
        report["controllers"][name] = entry
    if args.out:
        with open(args.out, "w") as f:
            f.write(json.dumps(report, indent=1) + "\n")
    print(f"{len(dates)} validation days x {args.draws} draws at {args.uncertainty:g}, {report['wall_s']:.0f} s")
    print(f"{'controller':16s} {'S':>8s} {'dS':>16s} {'L':>7s} {'heat':>6s} {'cool':>6s} {'co2':>5s} {'pen':>6s} "
          f"{'pen T/C/RH':>17s} {'soft':>5s} {'hard':>5s} {'fail':>5s} {'repl':>5s}")
    for name, e in report["controllers"].items():
        d = e.get("d_S_vs_nmpc", (0.0, 0.0))
        print(f"{name:16s} {e['S_eur']:8.1f} {d[0]:+8.1f} ± {d[1]:5.1f} {e['L_eur']:7.1f} {e['L_heat']:6.1f} "
              f"{e['L_cool']:6.1f} {e['L_co2']:5.1f} {e['L_penalty']:6.1f} {e['pen_T']:5.0f}/{e['pen_C']:4.0f}/"
              f"{e['pen_RH']:4.0f} {e['soft_violation_min']:5.0f} {e['hard_violation_min']:5.1f} {e['failures']:5.1f} "
              f"{e['replans']:5.1f}")


if __name__ == "__main__":
    main()
