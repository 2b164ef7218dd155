"""Print the README's result tables (markdown) from evaluate artifacts in a store.

    python scripts/tables.py --cache-dir cache KEY [--independent KEY2]

KEY (a prefix of at least 6 hex digits) is an ``ghcli evaluate`` artifact; KEY2, if given, the same
network evaluated with ``weather.error_model = "independent"``.  Prints the main table (S, L, V,
violations, fallbacks, step time), the paired differences, the parts of L next to V, and the
two-error-model table next to the paper's Table I; for an evaluation with ``--replan-every``, also
static against re-planned per controller (paired, with violation minutes and re-planning time) and
all four controllers under both error models next to Table I.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from ghcli.economics import PART_NAMES
from ghcli.store import Store
from stages.evaluate import mean_ci

PAPER_S = {"nmpc": (113.33, 68.76, 76.44, 70.25), "network": (100.24, 103.08, 101.63, 99.21)}


def ci95(v: np.ndarray) -> float:
    """Half-width of the 95 % CI of the mean, the evaluation's own (Student t for every sample size)."""
    return mean_ci(np.asarray(v, float))[1]


def runs(store: Store, prefix: str) -> pd.DataFrame:
    key = store.resolve("evaluate", prefix, "KEY")
    return store.get("evaluate", key).table("runs.parquet").to_pandas()


def step(ms: float) -> str:
    return f"{ms:.2f} ms" if ms >= 0.1 else f"{ms * 1e3:.2f} us"


def main_table(df: pd.DataFrame) -> str:
    out = ["| uncertainty | controller | S [EUR] (± 95 % CI) | L [EUR] | V [EUR] | soft viol. [min] | hard viol. [min] "
           "| fallbacks | step mean (SD) |", "|---|---|---|---|---|---|---|---|---|"]
    for level, g in df.groupby("uncertainty"):
        for name, label in (("nmpc", "NMPC"), ("network", "network")):
            s = g[g["controller"] == name]
            out.append(f"| {level * 100:g} % | {label} | {s['S_eur'].mean():.2f} ± {ci95(s['S_eur'].to_numpy()):.2f} | "
                       f"{s['L_eur'].mean():.2f} | {s['V_eur'].mean():.2f} | {s['soft_violation_min'].mean():.1f} | "
                       f"{s['hard_violation_min'].mean():.1f} | {s['fallbacks'].mean():.1f} | "
                       f"{step(s['step_ms_mean'].mean())} ({step(s['step_ms_sd'].mean())}) |")
    return "\n".join(out)


def paired(df: pd.DataFrame) -> str:
    parts = []
    for level, g in df.groupby("uncertainty"):
        a = g[g["controller"] == "nmpc"].sort_values(["date", "draw"])
        b = g[g["controller"] == "network"].sort_values(["date", "draw"])
        d = b["S_eur"].to_numpy() - a["S_eur"].to_numpy()
        pct = 100 * d.mean() / abs(a["S_eur"].mean())
        speed = a["step_ms_mean"].mean() / b["step_ms_mean"].mean()
        parts.append(f"{level * 100:g} %: {d.mean():+.2f} ± {ci95(d):.2f} EUR ({pct:+.1f} % of the NMPC's S; "
                     f"speed-up per step {speed:,.0f}x)")
    return "Paired difference network - NMPC in S: " + "; ".join(parts) + "."


def l_over_v(df: pd.DataFrame) -> str:
    out = ["| uncertainty | " + " | ".join(PART_NAMES) + " | L | V | L/V |", "|" + "---|" * (len(PART_NAMES) + 4)]
    for level, g in df[df["controller"] == "nmpc"].groupby("uncertainty"):
        cells = [f"{g[p].mean():.2f}" for p in PART_NAMES]
        out.append(f"| {level * 100:g} % | " + " | ".join(cells) + f" | {g['L_eur'].mean():.2f} | "
                   f"{g['V_eur'].mean():.2f} | {g['L_eur'].mean() / g['V_eur'].mean():.2f} |")
    return "\n".join(out)


def models_table(cor: pd.DataFrame, ind: pd.DataFrame) -> str:
    out = ["| uncertainty | NMPC S, correlated | network S, correlated | NMPC S, independent | network S, independent "
           "| paper NMPC S | paper DNN S |", "|---|---|---|---|---|---|---|"]
    for i, (level, g) in enumerate(cor.groupby("uncertainty")):
        h = ind[ind["uncertainty"] == level]
        cells = []
        for frame in (g, h):
            for name in ("nmpc", "network"):
                s = frame[frame["controller"] == name]["S_eur"].to_numpy()
                cells.append(f"{s.mean():.2f} ± {ci95(s):.2f}" if len(s) else "-")
        out.append(f"| {level * 100:g} % | " + " | ".join(cells) + f" | {PAPER_S['nmpc'][i]:.2f} | "
                   f"{PAPER_S['network'][i]:.2f} |")
    return "\n".join(out)


def _pair(g: pd.DataFrame, a: str, b: str, col: str) -> np.ndarray:
    va = g[g["controller"] == a].sort_values(["date", "draw"])[col].to_numpy()
    vb = g[g["controller"] == b].sort_values(["date", "draw"])[col].to_numpy()
    return vb - va


def replan_table(df: pd.DataFrame) -> str:
    """Static against re-planned, per level and controller: S, paired gain, violation minutes, re-plan time."""
    out = ["| uncertainty | controller | S static | S re-planned | re-planned - static (paired) | soft min static -> re | "
           "hard min static -> re | re-plans/day, failed | re-plan solve [s/day] |", "|---|---|---|---|---|---|---|---|---|"]
    for level, g in df.groupby("uncertainty"):
        for name, label in (("nmpc", "NMPC"), ("network", "network")):
            st, re = g[g["controller"] == name], g[g["controller"] == f"{name}_replan"]
            if re.empty:
                continue
            d = _pair(g, name, f"{name}_replan", "S_eur")
            out.append(f"| {level * 100:g} % | {label} | {st['S_eur'].mean():.2f} ± {ci95(st['S_eur'].to_numpy()):.2f} | "
                       f"{re['S_eur'].mean():.2f} ± {ci95(re['S_eur'].to_numpy()):.2f} | {d.mean():+.2f} ± {ci95(d):.2f} | "
                       f"{st['soft_violation_min'].mean():.0f} -> {re['soft_violation_min'].mean():.0f} | "
                       f"{st['hard_violation_min'].mean():.1f} -> {re['hard_violation_min'].mean():.1f} | "
                       f"{re['replans'].mean():.0f}, {re['replan_failures'].sum():.0f} | "
                       f"{re['replan_s'].mean():.1f} (max one {re['replan_s_max'].max():.1f} s) |")
        if (g["controller"] == "nmpc_replan").any():
            d = _pair(g, "nmpc_replan", "network_replan", "S_eur")
            out.append(f"| {level * 100:g} % | network - NMPC, re-planned | | | {d.mean():+.2f} ± {ci95(d):.2f} | | | | |")
    return "\n".join(out)


def replan_models_table(cor: pd.DataFrame, ind: pd.DataFrame) -> str:
    """S of the four controllers under both error models, next to the paper's Table I."""
    names = ("nmpc", "nmpc_replan", "network", "network_replan")
    head = " | ".join(f"{m}: {n}" for m in ("corr.", "indep.") for n in ("NMPC", "NMPC re", "net", "net re"))
    out = [f"| uncertainty | {head} | paper NMPC | paper DNN |", "|---|" + "---|" * 10]
    for i, (level, g) in enumerate(cor.groupby("uncertainty")):
        h = ind[ind["uncertainty"] == level]
        cells = [f"{f[f['controller'] == n]['S_eur'].mean():.1f}" if (f["controller"] == n).any() else "-"
                 for f in (g, h) for n in names]
        out.append(f"| {level * 100:g} % | " + " | ".join(cells) + f" | {PAPER_S['nmpc'][i]:.2f} | "
                   f"{PAPER_S['network'][i]:.2f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("key")
    ap.add_argument("--independent")
    ap.add_argument("--cache-dir", default="cache")
    args = ap.parse_args()
    store = Store(args.cache_dir)
    df = runs(store, args.key)
    print(main_table(df), "\n")
    print(paired(df), "\n")
    print(l_over_v(df), "\n")
    replanned = (df["controller"] == "nmpc_replan").any()
    if replanned:
        print(replan_table(df), "\n")
    if args.independent:
        ind = runs(store, args.independent)
        print(main_table(ind), "\n")
        print(paired(ind), "\n")
        print(l_over_v(ind), "\n")
        print(models_table(df, ind), "\n")
        if replanned:
            print(replan_table(ind), "\n")
            print(replan_models_table(df, ind))


if __name__ == "__main__":
    main()
