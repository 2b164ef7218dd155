"""NMPC solve times over a full day (1440 steps): sqpmethod interpreted and compiled to C (same run), and
IPOPT; with the largest difference between the inputs the two sqpmethod paths apply.

Usage:  python benchmarks/bench_nmpc.py [--date 2001-07-15] [--uncertainty 0.1]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json

import numpy as np

from ghcli.bench import bench_nmpc
from ghcli.config import Config
from ghcli.solvers.planner import DayPlanner
from ghcli.weather.records import day_weather, load_weather


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--date", default="2001-07-15")
    ap.add_argument("--uncertainty", type=float, default=0.1)
    args = ap.parse_args()
    cfg = Config()
    date = dt.date.fromisoformat(args.date)
    _, d = day_weather(load_weather(cfg.weather.source), date, cfg.plan.dt, cfg.plan.n_steps)
    sol = DayPlanner(cfg).solve(np.asarray(cfg.plan.x0, float), d)
    print(json.dumps({"date": args.date, "uncertainty": args.uncertainty,
                      **bench_nmpc(cfg, sol, date, 1440, args.uncertainty)}))


if __name__ == "__main__":
    main()
