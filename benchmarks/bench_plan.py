"""Plan every day of a record and report status counts and solve times (Must-show of the planner).

Usage:  python benchmarks/bench_plan.py [greensboro|bleiswijk|all] [--jobs 2] [--start cold|coarse]
        [--labelling] [--every K] [--compare-cold] [--warm] [--in-process] [--out FILE]
The planner is compiled once (in a temporary store) and loaded by every worker (``--in-process``: each
worker builds the SX solver instead); each worker solves its share of days; times are IPOPT wall times.
``--start coarse`` solves each day from its own coarse solution (``plan.start``; the time includes the
coarse solve); ``--compare-cold`` then also solves it cold and reports how the two optima differ.
``--warm`` also solves each day from the previous day's cold solution and reports how the two optima differ.
Every summary has a ``profile``: the share of the solve time in CasADi's function and derivative evaluations
of the full-grid solve (the rest: the coarser solves, IPOPT's linear algebra and its bookkeeping).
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
from ghcli.weather.records import day_weather, load_weather

FUNCS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_grad", "nlp_hess_l")  # CasADi's callbacks to IPOPT


def _profile(planner, sol) -> dict[str, float]:
    """CasADi's function and derivative evaluations in the day's full-grid solve [s] (IPOPT reports no wall
    total per solve; the shares below divide by the day's solve time, which includes the coarser solves)."""
    final = planner._from_coarse if sol.start == "coarse" else planner.solver
    st = final.stats() if final is not None else {}
    evals = {f: float(st.get(f"t_wall_{f}", 0.0)) for f in FUNCS}
    return {"full_eval_s": sum(evals.values()), **{f"full_{f}_s": v for f, v in evals.items()}}


def _solve(source: str, dates: list[str], library: dict[str, str | None], warm: bool, start: str = "cold",
           compare_cold: bool = False, mid_factor: int = Config().plan.mid_factor) -> list[dict]:
    """Solve ``dates`` in order from ``start``; with ``warm`` also from the previous day's cold primal-dual
    solution, with ``compare_cold`` (start = coarse) also cold."""
    import dataclasses

    from ghcli.solvers.factories import chain_planner
    from ghcli.solvers.planner import DayPlanner

    cfg = Config()
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, start=start, mid_factor=mid_factor))
    rec = load_weather(source)
    planner = chain_planner(cfg, library)
    cold = DayPlanner(Config(), library=library.get("plan")) if compare_cold and start != "cold" else None
    out, prev = [], None
    x0 = np.asarray(cfg.plan.x0, float)
    for d in dates:
        _, w = day_weather(rec, dt.date.fromisoformat(d), cfg.plan.dt, cfg.plan.n_steps)
        row = {"date": d}
        if warm and prev is not None:
            ws = planner.solve(x0, w, warm=prev)
            row.update({"warm_status": ws.status, "warm_solve_s": ws.solve_s, "warm_iterations": ws.iterations,
                        "warm_objective": ws.objective, "warm_u": ws.u})
        sol = planner.solve(x0, w)
        prev = planner.last
        row.update({"status": sol.status, "success": sol.success, "solve_s": sol.solve_s, "iterations": sol.iterations,
                    "objective": sol.objective, "max_slack": float(sol.slack.max()), "start": sol.start,
                    "coarse_iterations": sol.coarse_iterations, **_profile(planner, sol)})
        if cold is not None:
            cs = cold.solve(x0, w)
            row.update({"cold_status": cs.status, "cold_solve_s": cs.solve_s, "cold_iterations": cs.iterations,
                        "cold_objective": cs.objective, "cold_du_max": float(np.abs(cs.u - sol.u).max()),
                        "cold_minus_objective": cs.objective - sol.objective})
        if "warm_u" in row:
            row["warm_du_max"] = float(np.abs(row.pop("warm_u") - sol.u).max())
            row["warm_rel_objective"] = float(abs(row["warm_objective"] - sol.objective) / max(abs(sol.objective), 1.0))
        out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("record", nargs="?", default="all")
    ap.add_argument("--jobs", type=int, default=2,
                    help="worker processes (1 = solve times without a second solve on the other core)")
    ap.add_argument("--out", help="write the per-day rows and summaries as JSON to this file")
    ap.add_argument("--warm", action="store_true",
                    help="also solve each day from the previous day's solution "
                    "(consecutive days per worker) and report how far the warm and cold optima lie apart")
    ap.add_argument("--in-process", action="store_true",
                    help="the SX solver built in each process, not the compiled one")
    ap.add_argument("--start", choices=("cold", "coarse"), default="cold", help="plan.start: the starting point")
    ap.add_argument("--mid-factor", type=int, default=Config().plan.mid_factor,
                    help="plan.mid_factor with --start coarse (1: coarse grid refined straight onto the full grid)")
    ap.add_argument("--compare-cold", action="store_true", help="with --start coarse, also solve every day cold")
    ap.add_argument("--every", type=int, default=1, help="every k-th day only (a sample spread over the record)")
    ap.add_argument("--labelling", action="store_true",
                    help="only the days the default dataset labels (dataset.start, dataset.months: 244 in Greensboro)")
    args = ap.parse_args()
    library: dict[str, str | None] = {}
    if not args.in_process:
        import dataclasses
        import tempfile

        from ghcli.solvers.factories import compile_solvers
        from ghcli.store.artifacts import Store

        t0 = time.perf_counter()
        cfg = Config()
        cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, start=args.start, mid_factor=args.mid_factor))
        libs = compile_solvers(cfg, Store(tempfile.mkdtemp(prefix="bench-plan-")), ("plan",), print)
        library = {k: None if v is None else str(v) for k, v in libs.items()}
        print(json.dumps({"compiled": library, "compile_s": time.perf_counter() - t0}), flush=True)
    report = []
    for source in ["greensboro", "bleiswijk"] if args.record == "all" else [args.record]:
        rec = load_weather(source)
        days = [
            (rec.first_day + dt.timedelta(days=i)).isoformat() for i in range((rec.last_day - rec.first_day).days + 1)
        ]
        if args.labelling:
            from stages.generate import days as season_days

            ds = Config().dataset
            days = [d.isoformat() for d in season_days(rec, ds.start, ds.months)]
        days = days[:: max(args.every, 1)]
        n_chunks = args.jobs * 4
        if args.warm:  # consecutive days per chunk, so that each day's neighbour is the day before
            size = -(-len(days) // n_chunks)
            chunks = [days[i : i + size] for i in range(0, len(days), size)]
        else:
            chunks = [days[i::n_chunks] for i in range(n_chunks)]
        t0 = time.perf_counter()
        rows = [r
                for part in Parallel(n_jobs=args.jobs)(
                    delayed(_solve)(source, c, library, args.warm, args.start, args.compare_cold, args.mid_factor)
                    for c in chunks
                )
                for r in part]
        wall = time.perf_counter() - t0
        s = np.array([r["solve_s"] for r in rows])
        summary = {"record": source, "days": len(rows), "status": dict(collections.Counter(r["status"] for r in rows)),
                   "failed": [r["date"] for r in rows if not r["success"]], "solve_s_median": float(np.median(s)),
                   "solve_s_p95": float(np.percentile(s, 95)), "solve_s_max": float(s.max()),
                   "iterations_median": float(np.median([r["iterations"] for r in rows])),
                   "iterations_max": int(max(r["iterations"] for r in rows)), "jobs": args.jobs,
                   "days_with_hard_slack": sum(r["max_slack"] > 1e-4 for r in rows), "wall_s": wall,
                   "compiled": library.get("plan") is not None, "start": args.start,
                   "starts": dict(collections.Counter(r["start"] for r in rows))}
        total = float(s.sum())
        summary["profile"] = {  # shares of the summed solve time over the days
            "full_eval_share": float(sum(r["full_eval_s"] for r in rows)) / total,
            **{f"{f}_share": float(sum(r[f"full_{f}_s"] for r in rows)) / total for f in FUNCS},
            "ms_per_iteration_median": float(np.median([1e3 * r["solve_s"] / max(r["iterations"]
                                                        + r["coarse_iterations"], 1) for r in rows])),
        }
        cold = [r for r in rows if "cold_status" in r]
        if cold:
            cs = np.array([r["cold_solve_s"] for r in cold])
            gain = np.array([r["cold_minus_objective"] for r in cold])
            summary.update(
                {"cold_solve_s_median": float(np.median(cs)), "cold_solve_s_p95": float(np.percentile(cs, 95)),
                 "cold_solve_s_max": float(cs.max()),
                 "cold_iterations_median": float(np.median([r["cold_iterations"] for r in cold])),
                 "cold_status": dict(collections.Counter(r["cold_status"] for r in cold)),
                 "cold_minus_objective_min": float(gain.min()), "cold_minus_objective_median": float(np.median(gain)),
                 "cold_minus_objective_max": float(gain.max()),
                 "days_within_0.01_eur": int((np.abs(gain) <= 0.01).sum()),
                 "days_start_better_by_0.01_eur": int((gain > 0.01).sum()),
                 "days_cold_better_by_0.01_eur": int((gain < -0.01).sum()),
                 "cold_du_max": float(max(r["cold_du_max"] for r in cold))}
            )
        warm = [r for r in rows if "warm_status" in r]
        if warm:
            ws = np.array([r["warm_solve_s"] for r in warm])
            rel = np.array([r["warm_rel_objective"] for r in warm])
            summary.update({"warm_days": len(warm), "warm_solve_s_median": float(np.median(ws)),
                            "warm_solve_s_p95": float(np.percentile(ws, 95)), "warm_solve_s_max": float(ws.max()),
                            "warm_iterations_median": float(np.median([r["warm_iterations"] for r in warm])),
                            "warm_status": dict(collections.Counter(r["warm_status"] for r in warm)),
                            "warm_vs_cold_rel_objective_median": float(np.median(rel)),
                            "warm_vs_cold_rel_objective_max": float(rel.max()),
                            "warm_vs_cold_days_within_1e-4": int((rel <= 1e-4).sum()),
                            "warm_vs_cold_du_max": float(max(r["warm_du_max"] for r in warm))})
        print(json.dumps(summary), flush=True)
        report.append({"summary": summary, "days": sorted(rows, key=lambda r: r["date"])})
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
