"""Print the README's result tables (markdown) from evaluate artifacts in a store.

    python scripts/tables.py --cache-dir cache KEY [--independent KEY2]
    python scripts/tables.py --cache-dir cache --plant-error KEY0,KEY1,KEY2,KEY3   # one per plant error
    python scripts/tables.py --cache-dir cache --greenlight GLKEY --own KEY       # GreenLight's plant and ghcli's
    python scripts/tables.py --headline benchmarks/results/evaluate_headline_runs.parquet   # README's figures

KEY (a prefix of at least 6 hex digits) is an ``ghcli evaluate`` artifact; KEY2, if given, the same
network evaluated with ``weather.error_model = "independent"``.  Prints the main table (S, L, V,
violations, fallbacks, step time), the paired differences, the parts of L next to V, and the
two-error-model table next to the paper's Table I; for an evaluation with ``--replan-every``, also
static against re-planned per controller (paired, with violation minutes and re-planning time) and
all four controllers under both error models next to Table I.
"""

from __future__ import annotations

import argparse
import calendar

import numpy as np
import pandas as pd

from ghcli.config import Config
from ghcli.evaluation.summary import imitation_gap, mean_ci
from ghcli.model.economics import PART_NAMES
from ghcli.plants.drawn import UNCERTAIN
from ghcli.store.artifacts import Store

PAPER_S = {"nmpc": (113.33, 68.76, 76.44, 70.25), "network": (100.24, 103.08, 101.63, 99.21)}


def ci95(v: np.ndarray) -> float:
    """Half-width of the 95 % CI of the mean, the evaluation's own (Student t for every sample size)."""
    return mean_ci(np.asarray(v, float))[1]


def runs(store: Store, prefix: str) -> pd.DataFrame:
    key = store.resolve("evaluate", prefix, "KEY")
    return store.get("evaluate", key).table("runs.parquet").to_pandas()


def step(ms: float) -> str:
    return f"{ms:.2f} ms" if ms >= 0.1 else f"{ms * 1e3:.2f} us"


LABEL = {"rules": "rules", "rules_untuned": "rules as written", "nmpc": "NMPC", "nmpc_of": "offset-free NMPC",
         "network": "network",
         "nmpc_replan": "re-planned NMPC", "nmpc_of_replan": "re-planned offset-free NMPC",
         "network_replan": "re-planned network"}


def fallbacks(s: pd.DataFrame, name: str) -> str:
    """Fallbacks a day: the safety layer's and, for the network, the guard's after a comma."""
    fb = f"{s['fallbacks'].mean():.1f}"
    return fb + (
        f", {s['guard_fallbacks'].mean():.1f}" if name.startswith("network") and "guard_fallbacks" in s else ""
    )


def main_table(df: pd.DataFrame) -> str:
    out = ["| uncertainty | controller | S [EUR] (± 95 % CI) | L [EUR] | V [EUR] | soft viol. [min] | hard viol. [min] "
           "| fallbacks (safety, guard) | step mean (SD) |", "|---|---|---|---|---|---|---|---|---|"]
    for level, g in df.groupby("uncertainty"):
        tuned = (g["controller"] == "rules_untuned").any()  # the rules row is then the tuned rules
        for name, label in LABEL.items():
            s = g[g["controller"] == name]
            if s.empty:
                continue
            label = "tuned rules" if name == "rules" and tuned else label
            fb = fallbacks(s, name)
            out.append(f"| {level * 100:g} % | {label} | {s['S_eur'].mean():.2f} ± {ci95(s['S_eur'].to_numpy()):.2f} | "
                       f"{s['L_eur'].mean():.2f} | {s['V_eur'].mean():.2f} | {s['soft_violation_min'].mean():.1f} | "
                       f"{s['hard_violation_min'].mean():.1f} | {fb} | "
                       f"{step(s['step_ms_mean'].mean())} ({step(s['step_ms_sd'].mean())}) |")
    return "\n".join(out)


def gap_text(g: pd.DataFrame, nmpc: str = "nmpc", network: str = "network") -> str:
    """The network's paired shortfall against the NMPC: EUR a day, % of the NMPC's L, worst run, EUR/m2/year."""
    gp = imitation_gap(g, nmpc, network, Config().model.k_A_gh)
    return (
        f"{gp['eur_day']:+.2f} ± {gp['eur_day_ci95']:.2f} EUR a day = {gp['pct_L']:+.2f} ± {gp['pct_L_ci95']:.2f} % "
        f"of the NMPC's L (worst run {gp['pct_L_worst_run']:+.2f} %; {gp['eur_m2_year']:+.3f} EUR m-2 a-1; "
        f"guard fallbacks {gp['guard_fallbacks_day']:.1f} a day)"
    )


def paired(df: pd.DataFrame) -> str:
    parts = []
    for level, g in df.groupby("uncertainty"):
        a = g[g["controller"] == "nmpc"].sort_values(["date", "draw"])
        b = g[g["controller"] == "network"].sort_values(["date", "draw"])
        speed = a["step_ms_mean"].mean() / b["step_ms_mean"].mean()
        parts.append(f"{level * 100:g} %: {gap_text(g)}, speed-up per step {speed:,.0f}x")
    return "The network's shortfall in S against the NMPC (NMPC's S - network's S, paired): " + "; ".join(parts) + "."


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
    out = [
        "| uncertainty | controller | S static | S re-planned | re-planned - static (paired) | soft min static -> re | "
        "hard min static -> re | re-plans/day, failed | re-plan solve [s/day] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for level, g in df.groupby("uncertainty"):
        for name, label in (("nmpc", "NMPC"), ("network", "network")):
            st, re = g[g["controller"] == name], g[g["controller"] == f"{name}_replan"]
            if re.empty:
                continue
            d = _pair(g, name, f"{name}_replan", "S_eur")
            out.append(
                f"| {level * 100:g} % | {label} | {st['S_eur'].mean():.2f} ± {ci95(st['S_eur'].to_numpy()):.2f} | "
                f"{re['S_eur'].mean():.2f} ± {ci95(re['S_eur'].to_numpy()):.2f} | {d.mean():+.2f} ± {ci95(d):.2f} | "
                f"{st['soft_violation_min'].mean():.0f} -> {re['soft_violation_min'].mean():.0f} | "
                f"{st['hard_violation_min'].mean():.1f} -> {re['hard_violation_min'].mean():.1f} | "
                f"{re['replans'].mean():.0f}, {re['replan_failures'].sum():.0f} | "
                f"{re['replan_s'].mean():.1f} (max one {re['replan_s_max'].max():.1f} s) |"
            )
        if (g["controller"] == "nmpc_replan").any():
            d = _pair(g, "nmpc_replan", "network_replan", "S_eur")
            out.append(
                f"| {level * 100:g} % | network - NMPC, re-planned | | | {d.mean():+.2f} ± {ci95(d):.2f} | | | | |"
            )
    gaps = [f"{level * 100:g} %: {gap_text(g, 'nmpc_replan', 'network_replan')}"
            for level, g in df.groupby("uncertainty")
            if (g["controller"] == "nmpc_replan").any()]
    return "\n".join(out) + "\n\nRe-planned network's shortfall against the re-planned NMPC: " + "; ".join(gaps) + "."


def replan_models_table(cor: pd.DataFrame, ind: pd.DataFrame) -> str:
    """S of the four controllers under both error models, next to the paper's Table I."""
    names = ("nmpc", "nmpc_replan", "network", "network_replan")
    head = " | ".join(f"{m}: {n}" for m in ("corr.", "indep.") for n in ("NMPC", "NMPC re", "net", "net re"))
    out = [f"| uncertainty | {head} | paper NMPC | paper DNN |", "|---|" + "---|" * 10]
    for i, (level, g) in enumerate(cor.groupby("uncertainty")):
        h = ind[ind["uncertainty"] == level]
        cells = [f"{f[f['controller'] == n]['S_eur'].mean():.1f}" if (f["controller"] == n).any() else "-"
                 for f in (g, h)
                 for n in names]
        out.append(f"| {level * 100:g} % | " + " | ".join(cells) + f" | {PAPER_S['nmpc'][i]:.2f} | "
                   f"{PAPER_S['network'][i]:.2f} |")
    return "\n".join(out)


def vs_rules(df: pd.DataFrame) -> str:
    """Each model-based controller's S less the rules', paired by day and draw."""
    parts = []
    for level, g in df.groupby("uncertainty"):
        cells = [f"{LABEL[n]} {_pair(g, 'rules', n, 'S_eur').mean():+.2f} ± {ci95(_pair(g, 'rules', n, 'S_eur')):.2f}"
                 for n in ("nmpc", "nmpc_of", "network")
                 if (g["controller"] == n).any()]
        parts.append(f"{level * 100:g} %: " + ", ".join(cells))
    return "Paired S - rules' S [EUR]: " + "; ".join(parts) + "."


def decomposition(df: pd.DataFrame, level: float = 0.01) -> str:
    """S = V - L of the NMPC at ``level``: V as growth x price, each part of L as energy or mass x price."""
    cfg = Config()
    e, p = cfg.economics, cfg.model
    A = p.k_A_gh
    g = df[(df["uncertainty"] == level) & (df["controller"] == "nmpc")].mean(numeric_only=True)
    eur_per_kg = e.p_y * e.k_B_fruit * p.k_A_s_frac
    rows = [("V: crop", f"{g['biomass_kg_m2']:.3f} kg fresh m-2 ({g['biomass_kg_m2'] * 65:.1f} g DM m-2)",
             f"{eur_per_kg:.3f} EUR per kg fresh (p_y {e.p_y} x fruit {e.k_B_fruit})", g["V_eur"]),
            ("L: heating", f"{g['heat_kWh'] / A:.3f} kWh heat m-2", f"p_E / COP_h = {e.p_E / e.COP_h:.4f} EUR kWh-1",
             g["L_heat"]),
            ("L: cooling", f"{g['cool_kWh'] / A:.3f} kWh heat m-2 ({g['cool_kWh'] / A / e.COP_c:.3f} kWh el.)",
             f"p_E / COP_c = {e.p_E / e.COP_c:.4f} EUR kWh-1", g["L_cool"]),
            ("L: CO2", f"{g['co2_kg'] / A * 1000:.0f} g CO2 m-2", f"p_C = {e.p_C} EUR kg-1", g["L_co2"]),
            ("L: ventilation", f"{g['L_vent'] / (e.p_E * A) * 1000:.2f} Wh el. m-2", f"p_E = {e.p_E} EUR kWh-1",
             g["L_vent"]), ("L: soft-band penalties", f"{g['soft_violation_min']:.0f} min outside the band",
                            "c_T, c_C, c_RH per unit and hour", g["L_penalty"])]
    out = [f"| part ({level * 100:g} %, NMPC) | per m2 and day | price | EUR per day ({A:.0f} m2) |",
           "|---|---|---|---|"]
    out += [f"| {a} | {b} | {c} | {d:.2f} |" for a, b, c, d in rows]
    out.append(f"| **S = V - L** | | | **{g['S_eur']:.2f}** (L {g['L_eur']:.2f}) |")
    return "\n".join(out)


def plant_error_table(frames: list[pd.DataFrame]) -> str:
    """Per plant error and forecast-error level: each controller's S, tracking RMSE and violations; the
    paired difference to the plain NMPC (offset-free NMPC, network) and to the rules (NMPC, network); with
    ``--replan-every`` also the re-planned controllers, paired against the re-planned plain NMPC."""
    out = [
        "| plant error | forecast error | controller | S [EUR] | S - NMPC's S (paired) | S - rules' S (paired) | RMSE T [K] "  # noqa: E501
        "| RMSE RH [%] | RMSE T, RH - NMPC's (paired) | soft [min] | hard [min] | fallbacks (network: safety, guard) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for df in frames:
        err = f"{_plant_error(df):g}"
        for level, g in df.groupby("uncertainty"):
            for name in ("rules", "nmpc", "nmpc_of", "network", "nmpc_replan", "nmpc_of_replan", "network_replan"):
                s = g[g["controller"] == name]
                if s.empty:
                    continue
                ref = "nmpc_replan" if name.endswith("_replan") else "nmpc"  # the plain NMPC of the same kind
                vs_n = _pair(g, ref, name, "S_eur") if name not in (ref, "rules") else None
                vs_r = _pair(g, "rules", name, "S_eur") if name != "rules" else None
                rm = [_pair(g, ref, name, c) for c in ("rmse_T", "rmse_RH")] if name not in (ref, "rules") else None
                out.append(
                    f"| {err} | {level * 100:g} % | {LABEL[name]} | {s['S_eur'].mean():.1f} ± {ci95(s['S_eur'].to_numpy()):.1f} | "  # noqa: E501
                    + (f"{vs_n.mean():+.1f} ± {ci95(vs_n):.1f}" if vs_n is not None else "")
                    + " | "
                    + (f"{vs_r.mean():+.1f} ± {ci95(vs_r):.1f}" if vs_r is not None else "")
                    + " | "
                    f"{s['rmse_T'].mean():.3f} | {s['rmse_RH'].mean():.2f} | "
                    + (f"{rm[0].mean():+.3f} ± {ci95(rm[0]):.3f}, {rm[1].mean():+.2f} ± {ci95(rm[1]):.2f}"
                       if rm
                       else "")
                    + f" | {s['soft_violation_min'].mean():.0f} | {s['hard_violation_min'].mean():.1f} | "
                    f"{fallbacks(s, name)} |"
                )
    return "\n".join(out)


def _plant_error(df: pd.DataFrame) -> float:
    """The evaluation's plant.error, recovered exactly from one drawn plant: k_U's factor is 1 + e z with
    z the seeded draw of ``ghcli.plant.plant_params`` (seed 0)."""
    if "plant_k_U" not in df or np.allclose(df["plant_k_U"], 1.0):
        return 0.0
    import datetime as dt

    r = df.iloc[0]
    rng = np.random.default_rng(
        np.random.SeedSequence([0, dt.date.fromisoformat(r["date"]).toordinal(), int(r["draw"]), 0x706C616E])
    )
    z = np.clip(rng.standard_normal(len(UNCERTAIN)), -2.0, 2.0)[list(UNCERTAIN).index("k_U")]
    return float(np.round((r["plant_k_U"] - 1.0) / (UNCERTAIN["k_U"] * z), 6))


def greenlight_table(gl: pd.DataFrame, own: pd.DataFrame) -> str:
    """The same controllers, days and draws on GreenLight's greenhouse and on ghcli's own plant."""
    out = ["| forecast error | controller | plant | S [EUR] (± 95 % CI) | L [EUR] | V [EUR] | soft [min] | hard [min] "
           "| fallbacks (network: safety, guard) | wall [s per day] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for level in sorted(gl["uncertainty"].unique()):
        for name in ("rules", "nmpc", "nmpc_of", "network"):
            for plant, df in (("GreenLight", gl), ("ghcli", own)):
                s = df[(df["uncertainty"] == level) & (df["controller"] == name)]
                if s.empty:
                    continue
                out.append(f"| {level * 100:g} % | {LABEL[name]} | {plant} | {s['S_eur'].mean():.1f} ± "
                           f"{ci95(s['S_eur'].to_numpy()):.1f} | {s['L_eur'].mean():.1f} | {s['V_eur'].mean():.1f} | "
                           f"{s['soft_violation_min'].mean():.0f} | {s['hard_violation_min'].mean():.1f} | "
                           f"{fallbacks(s, name)} | {s['wall_s'].mean():.1f} |")
    return "\n".join(out)


def tune_table(settings: pd.DataFrame) -> str:
    """A tune artifact's set-points per month with the mean S of the rules as written and tuned on its days."""
    out = ["| month | tuning days | heat [degC] | vent [degC] (+ band) | cool [degC] (+ band) | RH vent [%] (+ band) "
           "| CO2 by day [ppm] | S as written [EUR] | S tuned [EUR] |", "|---|---|---|---|---|---|---|---|---|"]
    for _, r in settings.sort_values("month").iterrows():
        days = ", ".join(d[5:] for d in r["days"].split(","))
        out.append(f"| {calendar.month_abbr[int(r['month'])]} | {days} | {r['T_heat']:.1f} | {r['T_vent']:.1f} "
                   f"(+{r['vent_band']:.1f}) | {r['T_cool']:.1f} (+{r['cool_band']:.1f}) | {r['RH_vent']:.0f} "
                   f"(+{r['rh_band']:.0f}) | {r['CO2_day']:.0f} | {r['S_untuned']:.1f} | {r['S_tuned']:.1f} |")
    return "\n".join(out)


def readme_table(df: pd.DataFrame) -> str:
    """The README's table: S, L, V, violation minutes and step time per level and controller."""
    out = ["| forecast error | controller | S (± 95 % CI) | L | V | soft [min] | hard [min] | step |",
           "|---|---|---|---|---|---|---|---|"]
    for level, g in df.groupby("uncertainty"):
        if round(level * 100) not in (1, 10, 30):
            continue
        tuned = (g["controller"] == "rules_untuned").any()  # the rules row is then the tuned rules
        for name in ("rules", "rules_untuned", "nmpc", "network"):
            s = g[g["controller"] == name]
            if s.empty:
                continue
            ci = ci95(s["S_eur"].to_numpy())
            label = "tuned rules" if name == "rules" and tuned else LABEL[name]
            out.append(f"| {level * 100:g} % | {label} | {s['S_eur'].mean():.2f} ± {ci:.2f} | "
                       f"{s['L_eur'].mean():.2f} | {s['V_eur'].mean():.2f} | {s['soft_violation_min'].mean():.1f} | "
                       f"{s['hard_violation_min'].mean():.1f} | {step(s['step_ms_mean'].mean())} |")
    return "\n".join(out)


def headline(df: pd.DataFrame, level: float = 0.01) -> dict[str, str]:
    """The README's headline figures at ``level``, each as the text the README prints."""
    g = df[np.isclose(df["uncertainty"], level)]
    gain = _pair(g, "rules", "nmpc", "S_eur")
    cash = {n: g[g["controller"] == n].sort_values(["date", "draw"]) for n in ("rules", "nmpc")}
    cash_gain = ((cash["nmpc"]["V_eur"] - cash["nmpc"]["L_eur"] + cash["nmpc"]["L_penalty"]).to_numpy()
                 - (cash["rules"]["V_eur"] - cash["rules"]["L_eur"] + cash["rules"]["L_penalty"]).to_numpy())
    gp = imitation_gap(g, "nmpc", "network", Config().model.k_A_gh)
    nm, nw = (g[g["controller"] == n]["step_ms_mean"].mean() for n in ("nmpc", "network"))
    g10 = df[np.isclose(df["uncertainty"], 0.1)]
    gain10 = _pair(g10, "rules", "nmpc", "S_eur") if len(g10) else np.zeros(2)
    untuned = {}
    if (g["controller"] == "rules_untuned").any():  # the rules row is the tuned rules; beside them as written
        gu, tg = _pair(g, "rules_untuned", "nmpc", "S_eur"), _pair(g, "rules_untuned", "rules", "S_eur")
        untuned = {"gain_untuned": f"{gu.mean():+.0f} ± {ci95(gu):.0f} EUR a day",
                   "tuning_gain": f"{tg.mean():+.0f} ± {ci95(tg):.0f} EUR a day"}
    return {"gain": f"{gain.mean():+.0f} ± {ci95(gain):.0f} EUR a day", **untuned,
            "gain_10": f"{gain10.mean():+.0f} ± {ci95(gain10):.0f} EUR a day",
            "worst": f"{gp['pct_L_worst_run']:.2f} % of that day's L",
            "cash": f"{cash_gain.mean():+.0f} EUR",
            "penalty": f"{gain.mean() - cash_gain.mean():+.0f} EUR",
            "shortfall": f"{gp['eur_day']:.2f} ± {gp['eur_day_ci95']:.2f} EUR a day",
            "shortfall_pct": f"{gp['pct_L']:.2f} % of the NMPC's L",
            "speedup": f"{nm / nw:.0f}x faster"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("key", nargs="?")
    ap.add_argument("--independent")
    ap.add_argument("--plant-error", help="evaluate keys, one per plant error, comma-separated")
    ap.add_argument("--greenlight", help="an evaluation on GreenLight's plant (with --own: the same on ghcli's)")
    ap.add_argument("--own")
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--runs", help="an evaluation's runs.parquet (a committed result file): its main table")
    ap.add_argument("--tune", help="a tune artifact's key: its set-points per month")
    ap.add_argument("--headline", help="an evaluation's runs.parquet: the README's table and headline figures")
    args = ap.parse_args()
    if args.headline:
        df = pd.read_parquet(args.headline)
        print(readme_table(df), "\n")
        print(main_table(df), "\n")
        for name, text in headline(df).items():
            print(f"{name}: {text}")
        return
    if args.runs:
        df = pd.read_parquet(args.runs)
        print(main_table(df), "\n")
        if (df["controller"] == "rules").any():
            print(vs_rules(df))
        return
    store = Store(args.cache_dir)
    if args.tune:
        art = store.get("tune", store.resolve("tune", args.tune, "--tune"))
        print(tune_table(art.table("settings.parquet").to_pandas()))
        return
    if args.plant_error:
        print(plant_error_table([runs(store, k) for k in args.plant_error.split(",")]))
        return
    if args.greenlight:
        print(greenlight_table(runs(store, args.greenlight), runs(store, args.own)))
        return
    df = runs(store, args.key)
    print(main_table(df), "\n")
    print(paired(df), "\n")
    if (df["controller"] == "rules").any():
        print(vs_rules(df), "\n")
    print(l_over_v(df), "\n")
    print(decomposition(df), "\n")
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
