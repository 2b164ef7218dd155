"""The offset-free NMPC's solve time next to the plain NMPC's, in one run, and its estimator's cost per step.

Both compiled (sqpmethod + qrqp as C, from the store), over the same full day (1440 steps) at 10 %
forecast error on a random plant (``plant.error``), one after the other in one process; the offset-free
NMPC with its target calculation (the default) and without it, whose step cost is the estimator alone
(``estimator_us`` is the estimator's update plus, with the target, its input correction):

    python benchmarks/bench_offset_free.py --cache-dir cache [--date 2001-07-15] [--plant-error 0.2]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json

import numpy as np

from ghcli.bench import machine
from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.solvers.factories import tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record
from stages import pipeline


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--date", default="2001-07-15")
    ap.add_argument("--uncertainty", type=float, default=0.1)
    ap.add_argument("--plant-error", type=float, default=0.2)
    args = ap.parse_args()
    base = Config()
    cfg = dataclasses.replace(base, plant=dataclasses.replace(base.plant, error=args.plant_error))
    store = Store(args.cache_dir)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    date = dt.date.fromisoformat(args.date)
    plan = pipeline.plan(ctx, rec, date)[0]
    out = {"machine": machine(), "date": args.date, "uncertainty": args.uncertainty,
           "plant_error": args.plant_error}
    of = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, disturbance="estimated"))
    no_target = dataclasses.replace(of, nmpc=dataclasses.replace(of.nmpc, disturbance_target="none"))
    for name, c in (("plain", cfg), ("offset_free", of), ("offset_free_no_target", no_target)):
        nmpc = tracking_nmpc(c, store)
        day = simulate_day(c, rec, date, plan.x, plan.u, nmpc, args.uncertainty, 0, 1440)
        ms = day.result.info["wall_ms"]
        est = day.result.info["estimator_us"]
        out[name] = {"compiled": nmpc.compiled, "solve_ms_median": float(np.median(ms)),
                     "solve_ms_p95": float(np.percentile(ms, 95)), "estimator_us_mean": float(np.mean(est)),
                     "estimator_us_p95": float(np.percentile(est, 95)),
                     "failures": int(np.sum(~day.result.info["success"]))}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
