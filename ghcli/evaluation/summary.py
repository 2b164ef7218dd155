"""The summary of an evaluation's runs: per level and controller the mean and 95 % confidence interval of every
reported figure, the paired differences (network - NMPC, every controller - the rules), the imitation gap and,
with re-planning, re-planned - static."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from ghcli.evaluation.runs import REPLAN_REPORT
from ghcli.model.economics import PART_NAMES

# nmpc_of: the offset-free NMPC (evaluate.offset_free); *_replan with replan.every_s > 0
CONTROLLERS = ("rules", "rules_untuned", "nmpc", "nmpc_of", "network", "nmpc_replan", "nmpc_of_replan",
               "network_replan")
PAIRED_VS_NMPC = ("S_eur", "rmse_T", "rmse_C", "rmse_RH", "hard_violation_min")
GREENLIGHT_REPORT = ("gl_heat_kWh", "gl_co2_kg", "gl_cool_el_kWh", "gl_ch2o_g_m2", "gl_transpiration_kg_m2")
REPORT = ("S_eur", "L_eur", "V_eur", *PART_NAMES, "biomass_kg_m2", "heat_kWh", "cool_kWh", "co2_kg",
          "soft_violation_min", "hard_violation_min", "rmse_T", "rmse_C", "rmse_RH", "step_ms_mean", "step_ms_sd",
          "step_ms_median", "step_ms_p95", "step_ms_max", "fallbacks", "guard_fallbacks", "band_fallbacks",
          "clipped_steps", "failures", "wall_s", *REPLAN_REPORT, *GREENLIGHT_REPORT)
T975 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23, 15: 2.13, 20: 2.09,
        30: 2.04}


def t975(df: int) -> float:
    """Two-sided 95 % Student t quantile (table; 1.96 beyond 30 degrees of freedom)."""
    if df <= 0:
        return float("nan")
    keys = [k for k in sorted(T975) if k >= df]
    return T975[keys[0]] if keys else 1.96


def mean_ci(v: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (nan for one value)."""
    v = np.asarray(v, float)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(t975(len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))


def _paired(g: pd.DataFrame, a: str, b: str, col: str) -> tuple[float, float]:
    """Mean and 95 % CI half-width of b - a in ``col``, paired by (date, draw)."""
    va = g[g["controller"] == a].sort_values(["date", "draw"])[col].to_numpy()
    vb = g[g["controller"] == b].sort_values(["date", "draw"])[col].to_numpy()
    return mean_ci(vb - va)


def imitation_gap(g: pd.DataFrame, nmpc: str, network: str, area_m2: float) -> dict[str, float]:
    """The network's shortfall in S against the NMPC, paired by (date, draw): EUR per day with its 95 % CI,
    as a share of the NMPC's mean cost L [%], the worst single run's shortfall as a share of that run's
    L [%], and EUR per m2 of floor and year (365 such days)."""
    a = g[g["controller"] == nmpc].sort_values(["date", "draw"])
    b = g[g["controller"] == network].sort_values(["date", "draw"])
    short = a["S_eur"].to_numpy() - b["S_eur"].to_numpy()
    L = a["L_eur"].to_numpy()
    m, ci = mean_ci(short)
    return {"eur_day": m, "eur_day_ci95": ci, "pct_L": 100 * m / float(np.mean(L)),
            "pct_L_ci95": 100 * ci / float(np.mean(L)), "pct_L_worst_run": float(np.max(100 * short / L)),
            "eur_m2_year": 365 * m / area_m2,
            **{f"{c}_day": float(b[c].mean()) if c in b else 0.0 for c in ("guard_fallbacks", "band_fallbacks")}}


def summarise(runs: pd.DataFrame, area_m2: float = 1000.0) -> dict[str, Any]:
    """Per level and controller: mean and CI95 of the report columns; paired differences.

    ``paired_vs_rules``: each controller's S less the rules' S, paired by (date, draw).

    ``paired_S_diff_eur``: network - NMPC on the static plan; with re-planning also
    ``paired_S_diff_replan_eur`` (network - NMPC, both re-planning) and ``replan_gain``: re-planned
    minus static, per controller, for S and the violation minutes.
    """
    out: dict[str, Any] = {}
    for level, g in runs.groupby("uncertainty"):
        entry: dict[str, Any] = {}
        present = [c for c in CONTROLLERS if (g["controller"] == c).any()]
        for name in present:
            sub = g[g["controller"] == name]
            stats = {}
            for col in REPORT:
                if col in sub:
                    m, ci = mean_ci(sub[col].to_numpy())
                    stats[col] = m
                    stats[f"{col}_ci95"] = ci
            stats["runs"] = len(sub)
            entry[name] = stats
        both = "nmpc" in present and "network" in present
        if both:
            entry["paired_S_diff_eur"], entry["paired_S_diff_ci95"] = _paired(g, "nmpc", "network", "S_eur")
        entry["paired_vs_nmpc"] = {} if "nmpc" not in present else {
            name: {
                col: dict(zip(("mean", "ci95"), _paired(g, "nmpc", name, col), strict=True)) for col in PAIRED_VS_NMPC
            }
            for name in present
            if name not in ("nmpc", "rules", "rules_untuned")
        }
        if "rules" in present:  # what optimal control gains over the grower's rules, paired
            entry["paired_vs_rules"] = {
                name: dict(zip(("mean", "ci95"), _paired(g, "rules", name, "S_eur"), strict=True))
                for name in present
                if name != "rules"
            }
        if both:
            entry["gap"] = imitation_gap(g, "nmpc", "network", area_m2)
            a, b = entry["nmpc"]["S_eur"], entry["network"]["S_eur"]
            entry["S_ratio"] = float(b / a) if a != 0 else float("nan")
            entry["speedup"] = entry["nmpc"]["step_ms_mean"] / entry["network"]["step_ms_mean"]
        if "nmpc_replan" in present and "network_replan" in present:
            entry["gap_replan"] = imitation_gap(g, "nmpc_replan", "network_replan", area_m2)
            entry["paired_S_diff_replan_eur"], entry["paired_S_diff_replan_ci95"] = _paired(g, "nmpc_replan",
                                                                                            "network_replan", "S_eur")
        replanned = [name for name in ("nmpc", "network") if name in present and f"{name}_replan" in present]
        if replanned:
            entry["replan_gain"] = {
                name: {col: dict(zip(("mean", "ci95"), _paired(g, name, f"{name}_replan", col), strict=True))
                       for col in ("S_eur", "soft_violation_min", "hard_violation_min")}
                for name in replanned
            }
        out[f"{level:g}"] = entry
    return out
