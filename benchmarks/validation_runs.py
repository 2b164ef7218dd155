"""Settings chosen on the validation days: controllers side by side on days neither trained nor tested on.

Each controller drives the validation days of the default network's dataset (never its test days) x
draws on the same random plants (``plant.error``) and weather draws, and the script prints per
controller its means and the paired difference to the plain NMPC (mean and 95 % CI) of S, the
hard-violation minutes and the tracking RMSE of T and RH:

    python benchmarks/validation_runs.py --cache-dir cache [--plant-error 0.2] [--uncertainty 0.01]
        [--draws 3] [--jobs 2] [--replan-every 0] [--controllers of:none:600,of:input:600,net:KEY] [--out FILE]

A controller is ``of:TARGET:TAU_S`` (the offset-free NMPC with ``nmpc.disturbance_target`` and
``nmpc.disturbance_tau_s``; ``of:input:TAU_S:LAMBDA`` also sets the target's damping) or ``net:KEY`` (the network of
train artifact KEY as ``evaluate`` runs it: compiled, its safety layer and guard; ``net:KEY:band[:EUR_H[:T/C/RH]]``
with the band check on at that ``evaluate.band_eur_h`` and the weights ``evaluate.band_c_soft``, ``net:KEY:noband``
with it off).  The plain NMPC (``nmpc``) is always run;
``--reuse-nmpc FILE`` takes its runs from an earlier output of the same settings instead (the NMPC's
closed loops reproduce across machines, docs/results.md).  With ``--replan-every S`` every
controller re-plans the rest of the day every S seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json

import numpy as np
from joblib import Parallel, delayed

from ghcli.bench import machine
from ghcli.config import Config
from ghcli.control.assembly import evaluated_controllers, policy_extension
from ghcli.control.day import simulate_day
from ghcli.control.loop import tracking_rmse
from ghcli.control.session import inner_nmpc
from ghcli.evaluation.summary import mean_ci
from ghcli.learning.fit import split_days
from ghcli.model.economics import score
from ghcli.plants.factory import evaluation_plant
from ghcli.solvers.factories import compile_solvers, replanner, tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record
from stages import pipeline
from stages import train as train_stage


def nmpc_config(cfg: Config, spec: str) -> Config:
    """``nmpc``, or ``of:target:tau_s`` for the offset-free NMPC with those settings."""
    if spec == "nmpc" or spec.startswith("net:"):
        return cfg
    _, target, tau = spec.split(":")[:3]
    return dataclasses.replace(cfg,
                               nmpc=dataclasses.replace(cfg.nmpc, disturbance="estimated", disturbance_target=target,
                                                        disturbance_tau_s=float(tau)))


def _with_lambda(ctrl: object, spec: str) -> object:
    """``of:input:TAU:LAMBDA`` sets the target calculation's damping (``InputTarget.LAMBDA``) of this controller."""
    parts = spec.split(":")
    if len(parts) == 4:
        inner_nmpc(ctrl).target.LAMBDA = float(parts[3])
    return ctrl


def net_name(spec: str) -> str:
    """``net:KEY`` of ``net:KEY``, ``net:KEY:band``, ``net:KEY:band:EUR_H`` or ``net:KEY:band:EUR_H:T/C/RH``."""
    return ":".join(spec.split(":")[:2])


def band_config(cfg: Config, spec: str) -> Config:
    """``evaluate.band`` on for ``net:KEY:band`` (off for ``net:KEY:noband``), with ``band_eur_h`` and
    ``band_c_soft`` from ``net:KEY:band:EUR_H:T/C/RH``; else ``cfg``."""
    parts = spec.split(":")
    if len(parts) < 3:
        return cfg
    ev = dataclasses.replace(
        cfg.evaluate,
        band=parts[2] == "band",
        band_eur_h=float(parts[3]) if len(parts) > 3 else cfg.evaluate.band_eur_h,
        band_c_soft=tuple(float(v) for v in parts[4].split("/")) if len(parts) > 4 else cfg.evaluate.band_c_soft,
    )
    return dataclasses.replace(cfg, evaluate=ev)


def build(cfg: Config, store: Store, spec: str, nets: dict[str, tuple]) -> object:
    if spec.startswith("net:"):
        weights, ext = nets[net_name(spec)]
        c = band_config(cfg, spec)
        return evaluated_controllers(c, store, weights, ext).network
    return _with_lambda(tracking_nmpc(nmpc_config(cfg, spec), store), spec)


def one_day(cfg: Config, root: str, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray, level: float, draws: int,
            specs: list[str], nets: dict[str, tuple]) -> list[dict]:
    store = Store(root)
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    rp = replanner(cfg, store) if cfg.replan.every_s > 0 else None
    rows = []
    for draw in range(draws):
        sim = evaluation_plant(cfg, store, date, draw)
        for spec in specs:
            c = nmpc_config(cfg, spec)
            day = simulate_day(c, rec, date, plan_x, plan_u, build(cfg, store, spec, nets), level, draw,
                               cfg.dataset.steps_per_day, plant=sim, replanner=rp)
            m = score(day.result.x, day.result.u, cfg.nmpc.dt, cfg)
            m.update(tracking_rmse(day.result.x, day.refs.x_ref))
            info = day.result.info
            rows.append({"date": date.isoformat(), "draw": draw, "controller": spec, "S": m["S_eur"], "L": m["L_eur"],
                         "hard": m["hard_violation_min"], "rmse_T": m["rmse_T"], "rmse_RH": m["rmse_RH"],
                         "failures": int(np.sum(~info["success"].astype(bool))),
                         "guard_fallbacks": int(np.sum(info.get("guarded", np.zeros(0)))),
                         "band_fallbacks": int(np.sum(info.get("banded", np.zeros(0))))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--plant-error", type=float, default=0.2)
    ap.add_argument("--uncertainty", type=float, default=0.01)
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--replan-every", type=float, default=0.0)
    ap.add_argument("--controllers", default="of:none:600,of:input:600")
    ap.add_argument("--out")
    ap.add_argument("--reuse-nmpc", help="take the plain NMPC's runs from this earlier output of the same settings")
    args = ap.parse_args()
    base = Config()
    cfg = dataclasses.replace(base, plant=dataclasses.replace(base.plant, error=args.plant_error),
                              replan=dataclasses.replace(base.replan, every_s=args.replan_every, min_error=0.0))
    store = Store(args.cache_dir)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    rec, season = pipeline.season(ctx)
    _, val, _ = split_days(np.array([d.isoformat() for d in season]), cfg.seed, cfg.train.val_fraction)
    dates = [dt.date.fromisoformat(d) for d in sorted(val)]
    specs = ["nmpc", *args.controllers.split(",")]
    reused = []
    if args.reuse_nmpc:
        with open(args.reuse_nmpc) as f:
            prev = json.load(f)
        same = {"plant_error": args.plant_error, "uncertainty": args.uncertainty, "replan_every_s": args.replan_every,
                "days": [d.isoformat() for d in dates], "draws": args.draws}
        if any(prev.get(k) != v for k, v in same.items()):
            raise SystemExit(f"--reuse-nmpc: {args.reuse_nmpc} was run with other settings")
        reused = [r for r in prev["runs"] if r["controller"] == "nmpc"]
        specs = specs[1:]
    nets = {}
    for spec in specs:
        if spec.startswith("net:") and net_name(spec) not in nets:
            art = store.get(train_stage.STAGE, store.resolve(train_stage.STAGE, net_name(spec)[4:], "--controllers"))
            weights = train_stage.load_weights(art)
            nets[net_name(spec)] = (weights, policy_extension(ctx.store, weights, art.key)[0])
        compile_solvers(nmpc_config(cfg, spec), store, ("nmpc", "replan") if args.replan_every > 0 else ("nmpc",))
    compile_solvers(cfg, store, ("nmpc", "replan") if args.replan_every > 0 else ("nmpc",))
    plans = {d: pipeline.plan(ctx, rec, d)[0] for d in dates}
    out = Parallel(n_jobs=args.jobs)(
        delayed(one_day)(cfg, str(store.root.resolve()), d, plans[d].x, plans[d].u, args.uncertainty, args.draws, specs,
                         nets)
        for d in dates
    )
    rows = reused + [r for day in out for r in day]
    if args.out:  # the runs first: a failing summary loses no closed loop
        with open(args.out, "w") as f:
            json.dump({"runs": rows}, f)
    specs = ["nmpc", *args.controllers.split(",")]
    runs = {(r["date"], r["draw"], r["controller"]): r for r in rows}
    pairs = sorted({(r["date"], r["draw"]) for r in rows})
    report = {"machine": machine(), "plant_error": args.plant_error, "uncertainty": args.uncertainty,
              "replan_every_s": args.replan_every, "days": [d.isoformat() for d in dates], "draws": args.draws,
              "controllers": {}, "runs": rows}
    plain = [runs[(d, k, "nmpc")] for d, k in pairs]
    L_nmpc = float(np.mean([r["L"] for r in plain]))
    for spec in specs:
        mine = [runs[(d, k, spec)] for d, k in pairs]
        cols = ("S", "L", "hard", "rmse_T", "rmse_RH", "failures", "guard_fallbacks", "band_fallbacks")
        entry = {c: float(np.mean([r.get(c, 0) for r in mine])) for c in cols}  # reused rows may predate a count
        if spec != "nmpc":
            for c in ("S", "hard", "rmse_T", "rmse_RH"):
                entry[f"d_{c}"] = mean_ci(np.array([a[c] - b[c] for a, b in zip(mine, plain, strict=True)]))
            short = np.array([b["S"] - a["S"] for a, b in zip(mine, plain, strict=True)])
            entry["shortfall_pct_L"] = float(100 * short.mean() / L_nmpc)
            entry["worst_run_pct_L"] = float(max(100 * s / b["L"] for s, b in zip(short, plain, strict=True)))
        report["controllers"][spec] = entry
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
