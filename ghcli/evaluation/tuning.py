"""The grower's rules tuned: set-points chosen per month by CMA-ES (the ``cma`` package) to maximise S.

A grower adjusts the climate computer's set-points by season; the tuned rules are that grower at their
best on the plant at hand.  Each month's set-points (``SPACE``: heating, venting for heat and for humidity
with their bands, CO2 in daylight, cooling with its band) are searched in a box around the soft band, each
scaled to [0, 1], starting from the rules as written (``RuleSettings.inside_band``), which are also the
first generation's first candidate, so the tuned rules are never worse than the untuned on the tuning days.
A candidate's score is its mean S [EUR per day] over the month's tuning days and draws, each a closed-loop
day of ``simulate_day`` on ``evaluation_plant``: the plant, weather and actuators' minimum every
evaluation uses, priced as ``evaluate`` prices it.  The months are searched side by side, one generation
at a time, every (month, candidate) a task for a joblib or Dask worker (``run``'s ``par``).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.config import Config
from ghcli.control.rules import RuleSettings

# (field, low, high): each bound relative to the soft band's lower / upper edge [degC, ppm, %] or absolute
SPACE: tuple[tuple[str, Callable[[Config], float], Callable[[Config], float]], ...] = (
    ("T_heat", lambda c: c.bounds.x_soft_min[0] - 1.0, lambda c: c.bounds.x_soft_max[0] - 3.0),  # [degC]
    ("T_vent", lambda c: c.bounds.x_soft_min[0] + 1.0, lambda c: c.bounds.x_soft_max[0] + 2.0),  # [degC]
    ("vent_band", lambda c: 1.0, lambda c: 8.0),  # [K]
    ("RH_vent", lambda c: c.bounds.x_soft_min[2], lambda c: min(c.bounds.x_soft_max[2] + 5.0, 99.0)),  # [%]
    ("rh_band", lambda c: 2.0, lambda c: 20.0),  # [%]
    ("CO2_day", lambda c: c.bounds.x_hard_min[1] + 100.0, lambda c: c.bounds.x_hard_max[1]),  # [ppm]
    ("T_cool", lambda c: c.bounds.x_soft_max[0] - 4.0, lambda c: c.bounds.x_hard_max[0]),  # [degC]
    ("cool_band", lambda c: 0.5, lambda c: 4.0),  # [K]
)
NAMES = tuple(name for name, _, _ in SPACE)


def box(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The lower and upper bound of every set-point of ``SPACE`` for ``cfg``'s bounds."""
    return np.array([lo(cfg) for _, lo, _ in SPACE]), np.array([hi(cfg) for _, _, hi in SPACE])


def to_settings(cfg: Config, z: np.ndarray, base: RuleSettings) -> RuleSettings:
    """The set-points of the scaled point ``z`` in [0, 1]^k (clipped), the rest of ``base``."""
    lo, hi = box(cfg)
    v = lo + np.clip(np.asarray(z, float), 0.0, 1.0) * (hi - lo)
    return dataclasses.replace(base, **{n: float(x) for n, x in zip(NAMES, v, strict=True)})


def to_unit(cfg: Config, s: RuleSettings) -> np.ndarray:
    """``s``'s set-points scaled to [0, 1] (clipped to the box)."""
    lo, hi = box(cfg)
    return np.clip((np.array([getattr(s, n) for n in NAMES]) - lo) / (hi - lo), 0.0, 1.0)


def rules_day_s(cfg: Config, root: str, date: dt.date, settings: RuleSettings, level: float, draw: int) -> float:
    """S [EUR per day] of one closed-loop day of the rules with ``settings`` on the evaluation's plant, as
    ``evaluate`` reports it (``run_metrics``: on GreenLight's greenhouse its own heat, CO2 and cooling)."""
    from ghcli.control.assembly import rules_controller
    from ghcli.control.day import simulate_day
    from ghcli.evaluation.runs import run_metrics
    from ghcli.plants.factory import evaluation_plant
    from ghcli.store.artifacts import Store
    from ghcli.weather.records import cached_record

    rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    sim = evaluation_plant(cfg, Store(root), date, draw)
    x0 = np.asarray(cfg.plan.x0, float)
    flat_x, flat_u = np.tile(x0, (cfg.plan.n_steps + 1, 1)), np.zeros((cfg.plan.n_steps, 4))  # the rules use no plan
    day = simulate_day(cfg, rec, date, flat_x, flat_u, rules_controller(cfg, settings), level, draw,
                       cfg.dataset.steps_per_day, plant=sim, as_answered=True)
    return float(run_metrics(cfg, day, sim, 0.0)["S_eur"])


def candidate_s(cfg: Config, root: str, month: int, index: int, dates: list[dt.date],
                settings: RuleSettings) -> tuple[int, int, float]:
    """(month, index, mean S) of one candidate over its month's tuning days x ``tune.draws`` draws."""
    t = cfg.tune
    s = [rules_day_s(cfg, root, d, settings, t.uncertainty, draw) for d in dates for draw in range(t.draws)]
    return month, index, float(np.mean(s))


@dataclass
class MonthTuning:
    """One month's search: its days, the untuned and the best score [EUR per day], the best set-points and
    every generation's best and mean."""

    month: int
    dates: list[dt.date]
    untuned_s: float = float("nan")
    best_s: float = -float("inf")
    best: RuleSettings | None = None
    evaluations: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


def run(cfg: Config, root: str, days_by_month: dict[int, list[dt.date]],
        par: Callable[[Iterable[Any]], Iterable[tuple[int, int, float]]], delayed: Callable[[Any], Any],
        on_generation: Callable[[int], None] | None = None) -> dict[int, MonthTuning]:
    """CMA-ES over every month of ``days_by_month`` side by side, ``tune.generations`` generations of
    ``tune.popsize`` candidates; ``par`` (a joblib ``Parallel``) evaluates each generation's tasks made with
    ``delayed``.  Reproducible: each month's search is seeded from the root seed and the month."""
    import cma

    t, base = cfg.tune, RuleSettings.inside_band(cfg)
    z0 = to_unit(cfg, base)
    out = {m: MonthTuning(m, dates) for m, dates in days_by_month.items()}
    es = {}
    for m in out:
        seed = int(np.random.SeedSequence([cfg.seed, m, 0x7475]).generate_state(1)[0] % (2**31 - 2)) + 1
        es[m] = cma.CMAEvolutionStrategy(z0, t.sigma, {"bounds": [0.0, 1.0], "popsize": t.popsize, "seed": seed,
                                                       "verbose": -9, "tolfun": 0.0, "tolx": 0.0})
        es[m].inject([z0], force=True)  # the rules as written: the first generation's first candidate
    for g in range(t.generations):
        asked = {m: es[m].ask() for m in out}
        tasks = [delayed(candidate_s)(cfg, root, m, i, out[m].dates, to_settings(cfg, z, base))
                 for m in out for i, z in enumerate(asked[m])]
        scores: dict[int, list[float]] = {m: [float("nan")] * len(asked[m]) for m in out}
        for m, i, s in par(tasks):
            scores[m][i] = s
        for m, tm in out.items():
            s = np.array(scores[m])
            es[m].tell(asked[m], list(-s))  # CMA-ES minimises
            if g == 0:
                tm.untuned_s = float(s[0])
            k = int(np.argmax(s))
            if s[k] > tm.best_s:
                tm.best_s, tm.best = float(s[k]), to_settings(cfg, asked[m][k], base)
            tm.evaluations += len(s)
            tm.history.append({"generation": g, "best_s": float(np.max(s)), "mean_s": float(np.mean(s))})
        if on_generation is not None:
            on_generation(g + 1)
    return out


def lines(settings: dict[Any, Any]) -> list[str]:
    """The tuned set-points (``RuleSettings`` or their dicts, by month), a heading and one line per month:
    heating, venting for heat (set-point + band), cooling [degC], venting for humidity [%], CO2 by day [ppm]."""
    import calendar

    def v(s: Any, n: str) -> float:
        return float(s[n] if isinstance(s, dict) else getattr(s, n))

    return ["tuned rules (set-point+band):"] + [
            f"  {calendar.month_abbr[int(m)]}: heat {v(s, 'T_heat'):.1f} vent {v(s, 'T_vent'):.1f}+"
            f"{v(s, 'vent_band'):.1f} cool {v(s, 'T_cool'):.1f}+{v(s, 'cool_band'):.1f} degC, RH "
            f"{v(s, 'RH_vent'):.0f}+{v(s, 'rh_band'):.0f} %, CO2 {v(s, 'CO2_day'):.0f} ppm"
            for m, s in sorted(settings.items(), key=lambda kv: int(kv[0]))]
