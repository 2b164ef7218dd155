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
from collections.abc import Callable

import pandas as pd

from ghcli.config import Config
from ghcli.control.labelling import NetworkLabeller, dataset_day
from ghcli.learning.policy import PolicyWeights
from ghcli.model.signals import INPUT_NAMES, W_NAMES
from ghcli.plants.factory import evaluation_plant
from ghcli.solvers.factories import replanner, tracking_nmpc
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import cached_record


def relabel_day(cfg: Config, store_root: str, date_iso: str, weights: PolicyWeights, round_: int, plan_of: Callable,
                replan_every_s: float = 0.0, plant_error: float = 0.0) -> pd.DataFrame:
    """Worker: one day under the network with NMPC labels, on the weather ``cfg.weather.source``; with
    ``replan_every_s`` > 0 the day re-plans that often (``replan.every_s``), so w holds re-planned references;
    with ``plant_error`` > 0 the plant is the random plant of (seed, day, draw 100 + round) at that
    ``plant.error`` (the NMPC that labels keeps the nominal model).  ``plan_of``: ``stages.pipeline.plan``."""
    if replan_every_s > 0:
        cfg = dataclasses.replace(cfg, replan=dataclasses.replace(cfg.replan, every_s=float(replan_every_s)))
    ctx = RunContext(config=cfg, store=Store(store_root), quiet=True)
    rp = replanner(cfg, ctx.store) if replan_every_s > 0 else None
    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    date = dt.date.fromisoformat(date_iso)
    plan, _ = plan_of(ctx, rec, date)
    plant = None
    if plant_error > 0:
        mismatched = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, error=float(plant_error)))
        plant = evaluation_plant(mismatched, ctx.store, date, 100 + round_)
    labeller = NetworkLabeller(weights, tracking_nmpc(cfg, ctx.store))
    day, _ = dataset_day(cfg, rec, date, plan.x, plan.u, labeller, 100 + round_, kicked=False, replanner=rp,
                         plant=plant)
    df = pd.DataFrame(day.result.w, columns=list(W_NAMES))
    df[list(INPUT_NAMES)] = day.result.info["label"]
    df["success"] = day.result.info["success"]
    df.insert(0, "day", date_iso)
    df["origin"] = (
        f"dagger{round_}" + ("_mismatch" if plant is not None else "") + ("_replan" if rp is not None else "")
    )
    return df
