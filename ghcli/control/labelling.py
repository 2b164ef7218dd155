"""Days of the dataset: the NMPC's closed loops that ``generate`` labels, and DAgger's days, on which the network
drives and the NMPC labels every state it visits.  Both start from the day's seeded perturbation
(``ghcli.control.day.perturbation``: forecast-error level and start state), so a DAgger day is its dataset
day under another noise draw."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.control.day import DayRun, Perturbation, perturbation, simulate_day
from ghcli.learning.policy import NumpyPolicy, PolicyWeights
from ghcli.model.signals import W
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.solvers.planner import DayPlanner
from ghcli.weather.records import WeatherRecord


@dataclass
class LabelledStep:
    """The network's command (applied) and the NMPC's at the same state (the label)."""

    u: np.ndarray
    label: np.ndarray
    success: bool


class NetworkLabeller:
    """A controller that applies the network's u and records the NMPC's u at the same state as the label."""

    def __init__(self, weights: PolicyWeights, nmpc: TrackingNmpc) -> None:
        self.policy, self.nmpc = NumpyPolicy(weights), nmpc

    def reset(self) -> None:
        self.nmpc.reset()

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> LabelledStep:
        w = W.pack(x=x, x_ref=xref[0], u_ref=uref[0], d=d[0])
        res = self.nmpc.step(x, xref, uref, d)
        return LabelledStep(u=self.policy(w), label=res.u, success=res.success)


def dataset_day(cfg: Config, rec: WeatherRecord, date: dt.date, plan_x: np.ndarray, plan_u: np.ndarray,
                controller: Any, draw: int, kicked: bool, replanner: DayPlanner | None = None,
                plant: Any = None) -> tuple[DayRun, Perturbation]:
    """A dataset day of ``date`` under ``controller``: the day's perturbation (its level and start state, and with
    ``kicked`` its state kicks) at noise ``draw``."""
    n = cfg.dataset.steps_per_day
    pert = perturbation(cfg, date, plan_x[0], n)
    day = simulate_day(cfg, rec, date, plan_x, plan_u, controller, pert.level, draw, n, x_start=pert.x_start,
                       kicks=pert.kicks if kicked else None, replanner=replanner, plant=plant)
    return day, pert


def origins(cfg: Config, kicks: dict[int, np.ndarray], n: int) -> np.ndarray:
    """Each step's origin: ``warmup`` (the first ``dataset.warmup_s``), ``kick`` (30 min after a kick) or
    ``nominal``."""
    t_s = np.arange(n) * cfg.nmpc.dt
    origin = np.full(n, "nominal", dtype=object)
    for k in kicks:
        origin[(t_s >= k * cfg.nmpc.dt) & (t_s < k * cfg.nmpc.dt + 1800)] = "kick"
    origin[t_s < cfg.dataset.warmup_s] = "warmup"
    return origin
