"""Regenerate the README's figures from the store (nothing is solved that the store does not hold).

Usage:  python scripts/figures.py [--cache-dir cache] [--evaluate KEY] [--out docs/img]

Writes
* ``plan_day.png``: the planned day (states with soft and hard bands, inputs) of the first day of
  the evaluation, from its plan artifact;
* ``nmpc_vs_network.png``: NMPC and network over that day at 10 % forecast error (or the
  evaluation's first level), with the plan's reference, from the evaluation's trajectories;
* ``static_vs_replanned.png`` (an evaluation with ``--replan-every``): the NMPC on the static plan
  and re-planning, at the highest level, with both references.
The evaluation is the newest in the store unless ``--evaluate`` names one (key or prefix).
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

import numpy as np

from ghcli.config import Config
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.plots import plot_day
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from stages import pipeline


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--evaluate", help="evaluate artifact key or prefix [default: the newest]")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--replan-date", help="day of the static-vs-re-planned figure [default: the first]")
    args = ap.parse_args()
    store = Store(args.cache_dir)
    if args.evaluate:
        key = store.resolve("evaluate", args.evaluate, "--evaluate")
    else:
        rows = [r for r in store.entries() if r["stage"] == "evaluate" and r["ok"]]
        if not rows:
            raise SystemExit(f"no evaluate artifact in {store.root}: run ghcli evaluate first")
        key = min(rows, key=lambda r: r["age_s"])["key"]
    art = store.get("evaluate", key)
    tr = art.table("trajectories.parquet").to_pandas()
    levels = sorted(tr["uncertainty"].unique())
    level = 0.1 if 0.1 in levels else levels[0]
    date = sorted(tr["date"].unique())[0]
    day = tr[(tr["uncertainty"] == level) & (tr["date"] == date) & (tr["draw"] == 0)]
    cfg = Config()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ctx = RunContext(config=cfg, store=store, quiet=True)
    rec = pipeline.record(ctx)
    plan, cached = pipeline.plan(ctx, rec, dt.date.fromisoformat(date))
    hours_p = np.arange(len(plan.x)) * cfg.plan.dt / 3600
    p1 = plot_day(out / "plan_day.png", cfg, hours_p, {"plan": (plan.x, plan.u)}, None, None,
                  f"The economic plan of {date} ({rec.name}): S = {plan.metrics['S_eur']:.1f} EUR")
    runs = {}
    for name, g in day[day["controller"].isin(["nmpc", "network"])].groupby("controller"):
        x = np.vstack([g[list(STATE_NAMES)].to_numpy(), g[[f"{s}_next" for s in STATE_NAMES]].to_numpy()[-1:]])
        runs["NMPC" if name == "nmpc" else "network"] = (x, g[list(INPUT_NAMES)].to_numpy())
    xr = day[day["controller"] == "nmpc"][[f"{s}_ref" for s in STATE_NAMES]].to_numpy()
    hours = np.arange(len(xr) + 1) * cfg.nmpc.dt / 3600
    p2 = plot_day(out / "nmpc_vs_network.png", cfg, hours, runs, xr, hours[:-1],
                  f"NMPC and network on {date}, {level * 100:g} % forecast error (same plant, same weather)")
    print(f"wrote {p1} (plan {'from the store' if cached else 'solved'}) and {p2} from evaluate/{key[:12]}")
    if (tr["controller"] == "nmpc_replan").any():  # static against re-planned at the highest level
        top = max(levels)
        day = tr[(tr["uncertainty"] == top) & (tr["draw"] == 0)]
        date = args.replan_date or sorted(day["date"].unique())[0]
        day = day[day["date"] == date]
        runs = {}
        for name, label in (("nmpc", "NMPC, static plan"), ("nmpc_replan", "NMPC, re-planned")):
            g = day[day["controller"] == name]
            x = np.vstack([g[list(STATE_NAMES)].to_numpy(), g[[f"{s}_next" for s in STATE_NAMES]].to_numpy()[-1:]])
            runs[label] = (x, g[list(INPUT_NAMES)].to_numpy())
        g = day[day["controller"] == "nmpc_replan"]
        xr_re = g[[f"{s}_ref" for s in STATE_NAMES]].to_numpy()
        runs["re-planned reference"] = (xr_re, np.full((0, 4), np.nan))
        xr = day[day["controller"] == "nmpc"][[f"{s}_ref" for s in STATE_NAMES]].to_numpy()
        hours = np.arange(len(xr) + 1) * cfg.nmpc.dt / 3600
        every = art.meta["payload"].get("replan_every_s", 0) / 3600
        p3 = plot_day(out / "static_vs_replanned.png", cfg, hours, runs, xr, hours[:-1],
                      f"NMPC on {date}, {top * 100:g} % correlated forecast error: the midnight plan (dashed) "
                      f"against re-planning every {every:g} h")
        print(f"wrote {p3}")


if __name__ == "__main__":
    main()
