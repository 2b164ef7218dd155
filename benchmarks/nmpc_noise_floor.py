"""How far apart are two exact NMPCs? The paired S difference between the tracking NMPC solved by
sqpmethod+qrqp (the default) and by IPOPT (``nmpc.solver = "ipopt"``, tol 1e-8), same problem, same
plans, same weather, on the evaluation's days: the floor below which "the network is within x % of
the NMPC's S" cannot be told from solver tolerance.

Usage:  python benchmarks/nmpc_noise_floor.py --cache-dir cache --evaluate KEY [--uncertainty 0.01]
(KEY: an evaluate artifact whose days and stored plans are used.)  Prints JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math

import numpy as np

from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.evaluation.summary import t975
from ghcli.model.economics import score
from ghcli.solvers.factories import tracking_nmpc
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record
from stages import evaluate, pipeline


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--evaluate", required=True, help="evaluate key (or prefix) whose days to use")
    ap.add_argument("--uncertainty", type=float, default=0.01)
    args = ap.parse_args()
    cfg = Config()
    store = Store(args.cache_dir)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    art = store.get(evaluate.STAGE, store.resolve(evaluate.STAGE, args.evaluate, "--evaluate"))
    dates = [dt.date.fromisoformat(d) for d in art.meta["payload"]["dates"]]
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    sqp = tracking_nmpc(cfg, store)
    ipopt = TrackingNmpc(dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, solver="ipopt")))
    rows = []
    for date in dates:
        plan, _ = pipeline.plan(ctx, rec, date)
        s = {}
        for name, ctrl in (("sqp", sqp), ("ipopt", ipopt)):
            day = simulate_day(cfg, rec, date, plan.x, plan.u, ctrl, args.uncertainty, 0, cfg.dataset.steps_per_day)
            s[name] = score(day.result.x, day.result.u, cfg.nmpc.dt, cfg)["S_eur"]
        rows.append({"date": date.isoformat(), "S_sqp": s["sqp"], "S_ipopt": s["ipopt"], "diff": s["ipopt"] - s["sqp"]})
        print(json.dumps(rows[-1]), flush=True)
    diff = np.array([r["diff"] for r in rows])
    s_sqp = np.mean([r["S_sqp"] for r in rows])
    ci = float(t975(len(diff) - 1) * diff.std(ddof=1) / math.sqrt(len(diff)))
    print(json.dumps({"uncertainty": args.uncertainty, "days": len(rows), "S_sqp_mean": s_sqp,
                      "paired_diff_mean": float(diff.mean()), "paired_diff_ci95": ci,
                      "mean_abs_diff": float(np.abs(diff).mean()),
                      "mean_abs_diff_pct_of_S": float(100 * np.abs(diff).mean() / abs(s_sqp))}))


if __name__ == "__main__":
    main()
