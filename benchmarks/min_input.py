"""What an actuator minimum (``evaluate.min_input``) does, measured on the network's validation days.

Both controllers, the NMPC and the network, run every validation day of the network (days it was not
trained or tested on: the 10 % of the non-test days its early stopping watched) at each error level,
with commands below u_min applied as 0, for each u_min of the sweep; prints the mean S per level,
controller and u_min, and the paired network - NMPC difference.  The evaluation's held-out test days
are not used, so a choice made from it does not look at the figures it is judged by.
With ``--network-only`` the minimum applies to the network's commands alone (an output dead band) and
the NMPC runs with its raw commands.

Usage:  python benchmarks/min_input.py --cache-dir cache --model KEY [--levels 0.01,0.1,0.2,0.3]
        [--sweep 0,0.02,0.05,0.1] [--network-only] [--jobs 2] [--out results.json]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json

import numpy as np
import pandas as pd
from joblib import Parallel, delayed

from ghcli.config import Config
from ghcli.control.assembly import MinimumInput
from ghcli.control.day import simulate_day
from ghcli.control.network import NetworkController
from ghcli.learning.fit import split_days
from ghcli.learning.policy import NumpyPolicy
from ghcli.model.economics import score
from ghcli.solvers.factories import nmpc_library, tracking_nmpc
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record as sim_record
from ghcli.weather.records import with_absolute_source
from stages import generate, pipeline, train


def _day(root: str, model: str, date: dt.date, level: float, sweep: list[float], network_only: bool) -> list[dict]:
    cfg = with_absolute_source(Config())
    store = Store(root)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    plan = pipeline.plan(ctx, pipeline.record(ctx), date)[0]
    rec = sim_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    weights = train.load_weights(store.get(train.STAGE, model))
    policy = NumpyPolicy(weights)
    ctrls = {"nmpc": tracking_nmpc(cfg, store),  # built once per day; the loop resets them for every run
             "network": NetworkController(cfg, policy, policy, cfg.evaluate.safety,
                                          TrackingNmpc(cfg, library=nmpc_library(cfg, store)))}
    rows, raw = [], None
    for u_min in sweep:
        for name, ctrl in ctrls.items():
            shared = network_only and name == "nmpc"  # with --network-only the NMPC runs raw, once per day
            if shared and raw is not None:
                m = raw
            else:
                run = simulate_day(cfg, rec, date, plan.x, plan.u, MinimumInput(ctrl, 0.0 if shared else u_min),
                                   level, 0, cfg.dataset.steps_per_day)
                m = score(run.result.x, run.result.u, cfg.nmpc.dt, cfg)
                raw = m if shared else raw
            rows.append({"date": date.isoformat(), "level": level, "u_min": u_min, "controller": name,
                         "S_eur": m["S_eur"], "L_eur": m["L_eur"], "soft_violation_min": m["soft_violation_min"]})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--model", required=True, help="train key (or prefix)")
    ap.add_argument("--levels", default="0.01,0.1,0.2,0.3")
    ap.add_argument("--sweep", default="0,0.02,0.05,0.1")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--network-only", action="store_true",
                    help="apply u_min to the network's commands only (an output dead band); the NMPC runs raw")
    ap.add_argument("--out")
    args = ap.parse_args()
    store = Store(args.cache_dir)
    art = store.get(train.STAGE, store.resolve(train.STAGE, args.model, "--model"))
    rows = generate.load_rows(store, art.meta["payload"]["dataset"])
    _, val, _ = split_days(rows["day"].to_numpy(), Config().seed, Config().train.val_fraction)
    days = [dt.date.fromisoformat(d) for d in sorted(val)]
    levels = [float(v) for v in args.levels.split(",")]
    sweep = [float(v) for v in args.sweep.split(",")]
    root = str(store.root.resolve())
    parts = Parallel(n_jobs=args.jobs)(
        delayed(_day)(root, art.key, d, lv, sweep, args.network_only) for d in days for lv in levels
    )
    df = pd.DataFrame([r for p in parts for r in p])
    s = df.pivot_table(index=["level", "u_min", "date"], columns="controller", values="S_eur")
    s["diff"] = s["network"] - s["nmpc"]
    g = s.groupby(level=["level", "u_min"])
    out = (g.mean()
           .rename(columns=lambda c: f"{c}_mean")
           .join(g["diff"].agg(lambda v: 1.96 * np.std(v, ddof=1) / np.sqrt(len(v))).rename("diff_ci95")))
    print(f"{len(days)} validation days: {', '.join(d.isoformat() for d in days)}")
    print(out.round(3).to_string())
    soft = df.pivot_table(index=["level", "u_min"], columns="controller", values="soft_violation_min")
    print("minutes outside the soft band per day:")
    print(soft.round(1).to_string())
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"days": [d.isoformat() for d in days], "rows": df.to_dict("records")}, f, indent=1)


if __name__ == "__main__":
    main()
