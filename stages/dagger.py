"""DAgger relabelling for the ``train`` stage: the network drives the plant, the NMPC labels every state it visits.

Behaviour cloning sees only the states the NMPC itself visits; the network's small errors
take it elsewhere (e.g. just past the plan's RH = 90 % edge at night).  One DAgger round
runs the network in closed loop on the training days, solves the NMPC at each visited state
(the label, not applied) and returns those pairs for retraining.  The day is the dataset's
day (same plan, start state and level) under another noise draw (100 + round).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ghcli.closed_loop import W_NAMES
from ghcli.config import Config
from ghcli.context import RunContext
from ghcli.model import INPUT_NAMES
from ghcli.policy import NumpyPolicy, PolicyWeights
from ghcli.simulate import controller, perturbation, record, simulate_day
from ghcli.store import Store
from stages import plan as plan_stage


@dataclass
class _LabelledStep:
    u: np.ndarray
    label: np.ndarray
    success: bool


class _Labeller:
    """Applies the network's u; records the NMPC's u at the same state as the label."""

    def __init__(self, cfg: Config, weights: PolicyWeights, store: Store) -> None:
        self.policy = NumpyPolicy(weights)
        self.nmpc = controller(cfg, store)

    def reset(self) -> None:
        self.nmpc.reset()

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> _LabelledStep:
        w = np.concatenate([x, xref[0], uref[0], d[0]])
        res = self.nmpc.step(x, xref, uref, d)
        return _LabelledStep(u=self.policy(w), label=res.u, success=res.success)


def relabel_day(cfg: Config, store_root: str, date_iso: str, weights: PolicyWeights, round_: int,
                replan_every_s: float = 0.0, plant_error: float = 0.0) -> pd.DataFrame:
    """Worker: one day under the network with NMPC labels, on the weather ``cfg.weather.source``; with
    ``replan_every_s`` > 0 the day re-plans that often (``replan.every_s``), so w holds re-planned references;
    with ``plant_error`` > 0 the plant is the random plant of (seed, day, draw 100 + round) at that
    ``plant.error`` (the NMPC that labels keeps the nominal model)."""
    from ghcli.simulate import evaluation_plant, replanner

    rp = None
    if replan_every_s > 0:
        cfg = dataclasses.replace(cfg, replan=dataclasses.replace(cfg.replan, every_s=float(replan_every_s)))
    ctx = RunContext(config=cfg, store=Store(store_root), quiet=True)
    if replan_every_s > 0:
        rp = replanner(cfg, ctx.store)
    rec = record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    date = dt.date.fromisoformat(date_iso)
    n = cfg.dataset.steps_per_day
    plan, _ = plan_stage.get(ctx, rec, date)
    pert = perturbation(cfg, date, plan.x[0], n)
    plant = None
    if plant_error > 0:
        mismatched = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, error=float(plant_error)))
        plant = evaluation_plant(mismatched, ctx.store, date, 100 + round_)
    day = simulate_day(cfg, rec, date, plan.x, plan.u, _Labeller(cfg, weights, ctx.store), pert.level, 100 + round_, n,
                       x_start=pert.x_start, replanner=rp, plant_=plant)
    df = pd.DataFrame(day.result.w, columns=list(W_NAMES))
    df[list(INPUT_NAMES)] = day.result.info["label"]
    df["success"] = day.result.info["success"]
    df.insert(0, "day", date_iso)
    df["origin"] = f"dagger{round_}" + ("_mismatch" if plant is not None else "") + ("_replan" if rp is not None else "")
    return df
