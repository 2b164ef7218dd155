"""Training variants the product does not offer, judged in closed loop on the network's validation days.

Each variant is a first fit only (no DAgger round) on the training split of a trained network's
dataset, with the product's one-cycle schedule and applied loss (``stages.train``; ``base`` is the
product's first fit, up to rounding); what a variant changes is one or more of:

  seed=S           the training seed (how far two equal fits lie apart)
  residual         the output is u_ref + net(w): the network learns the NMPC's correction to the plan
  weights=a:b:c:d  the squared error of u_V, u_C, u_Qh, u_Qc weighted (e.g. by what each costs)
  power=p          the applied error to the power p instead of train.loss_power (2: squared, the
                   previous default; 1: absolute error), also for choosing the best epoch
  over=k           errors above the label (the network commanding more heat, cooling, CO2 or
                   venting than the NMPC, which is paid for) weighted by k, also in the criterion

Then every variant's network and the NMPC drive each validation day (days neither trained nor
tested on) at one error level, and the script prints the paired network - NMPC S gap [EUR/day] with
its standard error, its share of the NMPC's mean S, the test MSE and the soft-band minutes.

Usage:  python benchmarks/imitation_variants.py --cache-dir cache --model KEY
        [--variants base,seed=1,residual,weights=1:1:2:4,power=1.5+seed=1] [--level 0.01] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import time

import numpy as np
import pandas as pd
import torch
from joblib import Parallel, delayed

from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.control.network import NetworkController
from ghcli.learning.fit import PolicyNet, split_days, weights_of
from ghcli.learning.policy import NumpyPolicy, PolicyWeights
from ghcli.model.economics import score
from ghcli.model.signals import INPUT_NAMES, W_NAMES
from ghcli.solvers.factories import nmpc_library, tracking_nmpc
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record as sim_record
from ghcli.weather.records import with_absolute_source
from stages import generate, pipeline, train

UREF = slice(2 * 4, 3 * 4)  # u_ref in w = [x, x_ref, u_ref, d]


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    seed: int = 0
    residual: bool = False
    weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    power: float | None = None  # the exponent of the applied error; None: the product's train.loss_power
    over: float = 1.0  # weight of errors above the label (the network commanding more than the NMPC, which costs)


def parse(spec: str) -> Variant:
    """One variant: ``base`` or changes joined by ``+`` (e.g. ``power=1.5+seed=1``)."""
    v = Variant(spec)
    if spec == "base":
        return v
    for part in spec.split("+"):
        key, _, value = part.partition("=")
        if key == "residual" and not value:
            v = dataclasses.replace(v, residual=True)
        elif key == "seed":
            v = dataclasses.replace(v, seed=int(value))
        elif key == "power":
            v = dataclasses.replace(v, power=float(value))
        elif key == "over":
            v = dataclasses.replace(v, over=float(value))
        elif key == "weights":
            v = dataclasses.replace(v, weights=tuple(float(x) for x in value.split(":")))
        else:
            raise SystemExit(f"unknown variant {part!r} (base, seed=S, residual, weights=a:b:c:d, power=p, over=k; "
                             "joined by +)")
    return v


def _over_loss(pred: torch.Tensor, y: torch.Tensor, power: float, over: float) -> torch.Tensor:
    """fit.applied_loss with errors above the label weighted by ``over``."""
    err = pred - y
    free = ((y <= fit.BOUND_TOL) & (err < 0)) | ((y >= 1 - fit.BOUND_TOL) & (err > 0))
    kept = torch.where(free, torch.zeros_like(err), err).abs().pow(power)
    return torch.where(err > 0, over * kept, kept).mean()


class Residual(torch.nn.Module):
    """u_ref + net(w) (raw, unclipped)."""

    def __init__(self, net: PolicyNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.net(w) + w[:, UREF]


def fit(x_tr: np.ndarray, y_tr: np.ndarray, x_va: np.ndarray, y_va: np.ndarray, tc, v: Variant) -> torch.nn.Module:
    """The product's one-cycle fit (``ghcli.learning.fit.fit``, schedule "onecycle") with the variant's change."""
    torch.manual_seed(v.seed)
    torch.use_deterministic_algorithms(True)
    net = PolicyNet(tuple(tc.hidden), tc.activation)
    net.mean.copy_(torch.from_numpy(x_tr.mean(0).astype(np.float32)))
    net.std.copy_(torch.from_numpy(np.maximum(x_tr.std(0), 1e-6).astype(np.float32)))
    model = Residual(net) if v.residual else net
    power = tc.loss_power if v.power is None else v.power
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
    steps = tc.max_epochs * -(-len(x_tr) // tc.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=steps + 1, pct_start=0.15)
    X, Y = (torch.from_numpy(a.astype(np.float32)) for a in (x_tr, y_tr))
    Xv, Yv = (torch.from_numpy(a.astype(np.float32)) for a in (x_va, y_va))
    wt = torch.tensor(v.weights, dtype=torch.float32)
    gen = torch.Generator().manual_seed(v.seed)
    best, best_state = np.inf, None
    for _ in range(tc.max_epochs):
        net.train()
        perm = torch.randperm(len(X), generator=gen)
        for i in range(0, len(X), tc.batch_size):
            idx = perm[i:i + tc.batch_size]
            opt.zero_grad()
            # fit.applied_loss per output, then weighted: weights of 1 give the product's loss exactly
            pred = model(X[idx])
            per = torch.stack([fit.applied_loss(pred[:, j], Y[idx, j], power) for j in range(4)]) if v.over == 1.0 \
                else torch.stack([_over_loss(pred[:, j], Y[idx, j], power, v.over) for j in range(4)])
            (per * wt).mean().backward()
            opt.step()
            sched.step()
        model.eval()
        with torch.no_grad():
            pv = model(Xv)
            e = fit.applied_error(pv, Yv, power)
            if v.over != 1.0:  # the same asymmetry in the criterion that picks the epoch
                e = torch.where(pv.clamp(0, 1) > Yv, v.over * e, e)
            val = float(e.mean())
        if val < best:
            best, best_state = val, {k: t.clone() for k, t in net.state_dict().items()}
    net.load_state_dict(best_state)
    return model.eval()


class ResidualPolicy:
    """NumpyPolicy of the inner network, plus u_ref (the interface NetworkController needs)."""

    def __init__(self, weights: PolicyWeights, residual: bool) -> None:
        self.policy, self.residual = NumpyPolicy(weights), residual

    def raw(self, w: np.ndarray) -> np.ndarray:
        w = np.asarray(w, float)
        return self.policy.raw(w) + (w[..., UREF] if self.residual else 0.0)

    def __call__(self, w: np.ndarray) -> np.ndarray:
        return np.clip(self.raw(w), 0.0, 1.0)


def _day(root: str, date: dt.date, level: float, nets: dict[str, tuple[PolicyWeights, bool]]) -> list[dict]:
    cfg = with_absolute_source(Config())
    store = Store(root)
    ctx = RunContext(config=cfg, store=store, quiet=True)
    plan = pipeline.plan(ctx, pipeline.record(ctx), date)[0]
    rec = sim_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    ctrls = {"nmpc": tracking_nmpc(cfg, store)}
    for name, (weights, residual) in nets.items():
        pol = ResidualPolicy(weights, residual)
        ctrls[name] = NetworkController(cfg, pol, pol, cfg.evaluate.safety,
                                        TrackingNmpc(cfg, library=nmpc_library(cfg, store)))
    rows = []
    for name, ctrl in ctrls.items():
        run = simulate_day(cfg, rec, date, plan.x, plan.u, ctrl, level, 0, cfg.dataset.steps_per_day)
        m = score(run.result.x, run.result.u, cfg.nmpc.dt, cfg)
        rows.append({"date": date.isoformat(), "controller": name, "S_eur": m["S_eur"],
                     "soft_violation_min": m["soft_violation_min"]})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--model", required=True, help="train key (or prefix): its dataset and day split are used")
    ap.add_argument("--variants", default="base,seed=1,seed=2,residual,weights=1:1:2:4")
    ap.add_argument("--level", type=float, default=0.01)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    variants = [parse(s) for s in args.variants.split(",")]
    cfg = Config()
    torch.set_num_threads(1)
    store = Store(args.cache_dir)
    art = store.get(train.STAGE, store.resolve(train.STAGE, args.model, "--model"))
    rows = generate.load_rows(store, art.meta["payload"]["dataset"])
    rows = rows[rows["success"].astype(bool)]
    split = dict(
        zip(("train", "val", "test"), split_days(rows["day"].to_numpy(), cfg.seed, cfg.train.val_fraction), strict=True)
    )
    xy = {n: (rows[rows.day.isin(s)][list(W_NAMES)].to_numpy(), rows[rows.day.isin(s)][list(INPUT_NAMES)].to_numpy())
          for n, s in split.items()}
    Xt, Yt = (torch.from_numpy(a.astype(np.float32)) for a in xy["test"])
    nets, facts = {}, {}
    for v in variants:
        t0 = time.perf_counter()
        model = fit(*xy["train"], *xy["val"], cfg.train, v)
        with torch.no_grad():
            mse = float(((model(Xt).clamp(0, 1) - Yt) ** 2).mean())
        inner = model.net if v.residual else model
        nets[v.name] = (weights_of(inner), v.residual)
        facts[v.name] = {"fit_s": time.perf_counter() - t0, "test_mse": mse}
        print(f"{v.name}: fit {facts[v.name]['fit_s']:.0f} s, test MSE {mse:.3e}", flush=True)
    days = [dt.date.fromisoformat(d) for d in sorted(split["val"])]
    root = str(store.root.resolve())
    parts = Parallel(n_jobs=args.jobs)(delayed(_day)(root, d, args.level, nets) for d in days)
    df = pd.DataFrame([r for p in parts for r in p])
    s = df.pivot_table(index="date", columns="controller", values="S_eur")
    soft = df.groupby("controller")["soft_violation_min"].sum()
    ref = float(s["nmpc"].mean())
    print(
        f"{len(days)} validation days at {args.level:g}: NMPC S {ref:.2f} EUR/day, soft-band minutes {soft['nmpc']:.0f}"
    )
    for v in variants:
        gap = s[v.name] - s["nmpc"]
        print(f"{v.name:>16}: gap {gap.mean():+.2f} ± {gap.std(ddof=1) / np.sqrt(len(gap)):.2f} EUR/day "
              f"({100 * gap.mean() / abs(ref):+.1f} % of |S|), test MSE {facts[v.name]['test_mse']:.3e}, "
              f"soft-band minutes {soft[v.name]:.0f}")


if __name__ == "__main__":
    main()
