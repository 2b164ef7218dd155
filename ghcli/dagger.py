"""DAgger relabelling: the network drives the plant, the NMPC labels every state it visits.

Behaviour cloning sees only the states the NMPC itself visits; the network's small errors
take it elsewhere (e.g. just past the plan's RH = 90 % edge at night).  One DAgger round
runs the network in closed loop on the training days, solves the NMPC at each visited state
(the label, not applied) and returns those pairs for retraining.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ghcli.closed_loop import W_NAMES, day_inputs, run_loop
from ghcli.config import Config
from ghcli.model import INPUT_NAMES
from ghcli.nmpc import TrackingNmpc
from ghcli.policy import NumpyPolicy, PolicyWeights


@dataclass
class _LabelledStep:
    u: np.ndarray
    label: np.ndarray
    success: bool


class _Labeller:
    """Applies the network's u; records the NMPC's u at the same state as the label."""

    def __init__(self, cfg: Config, weights: PolicyWeights) -> None:
        self.policy = NumpyPolicy(weights)
        self.nmpc = TrackingNmpc(cfg)

    def reset(self) -> None:
        self.nmpc.reset()

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> _LabelledStep:
        w = np.concatenate([x, xref[0], uref[0], d[0]])
        res = self.nmpc.step(x, xref, uref, d)
        return _LabelledStep(u=self.policy(w), label=res.u, success=res.success)


def relabel_day(cfg: Config, source: str, store_root: str, date_iso: str, weights: PolicyWeights,
                round_: int) -> pd.DataFrame:
    """One day under the network with NMPC labels (noise draw 100 + round, level as in the dataset)."""
    from ghcli.context import RunContext
    from ghcli.store import Store
    from stages import generate, nmpc as nmpc_stage, plan as plan_stage

    ctx = RunContext(config=cfg, store=Store(store_root), quiet=True)
    rec = generate._record(source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    date = dt.date.fromisoformat(date_iso)
    n = cfg.dataset.steps_per_day
    plan, _ = plan_stage.get(ctx, rec, date)
    level, x_start, _kicks = generate._perturbations(cfg, date, plan.x[0], n)
    refs, d_fc, d_act = day_inputs(cfg, rec, date, plan.x, plan.u, level, 100 + round_, n)
    res = run_loop(cfg, nmpc_stage.plant(cfg), _Labeller(cfg, weights), refs, d_fc, d_act, x_start, n)
    df = pd.DataFrame(res.w, columns=list(W_NAMES))
    df[list(INPUT_NAMES)] = res.info["label"]
    df["success"] = res.info["success"]
    df.insert(0, "day", date_iso)
    df["origin"] = f"dagger{round_}"
    return df
