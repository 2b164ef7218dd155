"""Plan every day of a record and report status counts and solve times (Must-show of the planner).

Usage:  python benchmarks/bench_plan.py [greensboro|bleiswijk|all] [--jobs 2]
Each worker builds the planner once and solves its share of days; times are IPOPT wall times.
"""

from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import time

import numpy as np
from joblib import Parallel, delayed

from ghcli.config import Config
from ghcli.weather import day_weather, load_weather


def _solve(source: str, dates: list[str]) -> list[dict]:
    from ghcli.ocp import DayPlanner

    cfg = Config()
    rec = load_weather(source)
    planner = DayPlanner(cfg)
    out = []
    for d in dates:
        _, w = day_weather(rec, dt.date.fromisoformat(d), cfg.plan.dt, cfg.plan.n_steps)
        sol = planner.solve(np.asarray(cfg.plan.x0, float), w)
        out.append({"date": d, "status": sol.status, "success": sol.success, "solve_s": sol.solve_s,
                    "iterations": sol.iterations, "max_slack": float(sol.slack.max())})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("record", nargs="?", default="all")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (1 = solve times without a second solve on the other core)")
    ap.add_argument("--out", help="write the per-day rows and summaries as JSON to this file")
    args = ap.parse_args()
    report = []
    for source in (["greensboro", "bleiswijk"] if args.record == "all" else [args.record]):
        rec = load_weather(source)
        days = [(rec.first_day + dt.timedelta(days=i)).isoformat()
                for i in range((rec.last_day - rec.first_day).days + 1)]
        chunks = [days[i::args.jobs * 4] for i in range(args.jobs * 4)]
        t0 = time.perf_counter()
        rows = [r for part in Parallel(n_jobs=args.jobs)(delayed(_solve)(source, c) for c in chunks) for r in part]
        wall = time.perf_counter() - t0
        s = np.array([r["solve_s"] for r in rows])
        summary = {"record": source, "days": len(rows), "status": dict(collections.Counter(r["status"] for r in rows)),
                   "failed": [r["date"] for r in rows if not r["success"]],
                   "solve_s_median": float(np.median(s)), "solve_s_p95": float(np.percentile(s, 95)),
                   "solve_s_max": float(s.max()), "iterations_median": float(np.median([r["iterations"] for r in rows])),
                   "iterations_max": int(max(r["iterations"] for r in rows)), "jobs": args.jobs,
                   "days_with_hard_slack": sum(r["max_slack"] > 1e-4 for r in rows), "wall_s": wall}
        print(json.dumps(summary), flush=True)
        report.append({"summary": summary, "days": sorted(rows, key=lambda r: r["date"])})
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
