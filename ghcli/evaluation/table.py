"""The one table of an evaluation, from its summary: ``markdown`` (``results.md``, every figure) and ``terminal``
(80 columns, what ``ghcli evaluate`` prints), both in ``CONTROLLERS`` order."""

from __future__ import annotations

from typing import Any

import pandas as pd
from rich import box
from rich.table import Table
from rich.text import Text

from ghcli.evaluation.summary import CONTROLLERS

# short names of the controllers on the terminal (results.md and results.json keep the run names)
LABELS = {"rules": "rules", "rules_untuned": "rules untuned",
          "nmpc": "NMPC", "nmpc_of": "NMPC of", "network": "net", "nmpc_replan": "NMPC re",
          "nmpc_of_replan": "NMPC of re", "network_replan": "net re"}


def level_entries(summary: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The per-level entries of an evaluation summary (its keys that are uncertainty levels)."""
    out = []
    for level, entry in summary.items():
        try:
            float(level)
        except ValueError:
            continue
        if isinstance(entry, dict):
            out.append((level, entry))
    return out


def markdown(summary: dict[str, Any], runs: pd.DataFrame) -> str:
    """Tables I and II of the paper, as measured here (and static against re-planned, if run)."""
    lines = ["| uncertainty | controller | S [EUR] | L [EUR] | V [EUR] | soft viol. [min] | hard viol. [min] | "
             "step mean [ms] | step SD [ms] | fallbacks | runs |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for level, entry in level_entries(summary):
        for name in CONTROLLERS:
            if name not in entry:
                continue
            s = entry[name]
            ci = s.get("S_eur_ci95", float("nan"))
            lines.append(f"| {float(level) * 100:g} % | {name} | {s['S_eur']:.2f} ± {ci:.2f} | {s['L_eur']:.2f} | "
                         f"{s['V_eur']:.2f} | {s['soft_violation_min']:.1f} | {s['hard_violation_min']:.1f} | "
                         f"{s['step_ms_mean']:.4f} | {s['step_ms_sd']:.4f} | {s['fallbacks']:.1f} | {s['runs']} |")
    lines.append("")
    lines.append("| uncertainty | controller | paired S - rules' S [EUR] |")
    lines.append("|---|---|---|")
    for level, entry in level_entries(summary):
        for name, d in entry.get("paired_vs_rules", {}).items():
            lines.append(f"| {float(level) * 100:g} % | {name} | {d['mean']:+.2f} ± {d['ci95']:.2f} |")
    lines.append("")
    lines.append("| uncertainty | paired S diff network - NMPC [EUR] | S ratio network/NMPC | speed-up per step |")
    lines.append("|---|---|---|---|")
    for level, entry in level_entries(summary):
        if "paired_S_diff_eur" not in entry:  # the NMPC or the network not evaluated
            continue
        lines.append(f"| {float(level) * 100:g} % | {entry['paired_S_diff_eur']:.2f} ± "
                     f"{entry['paired_S_diff_ci95']:.2f} | {entry['S_ratio']:.4f} | {entry['speedup']:.0f}x |")
    if any("replan_gain" in e for _, e in level_entries(summary)):
        lines += ["",
                  "| uncertainty | controller | re-planned - static: S [EUR] | soft viol. [min] | hard viol. [min] | "
                  "re-plans/day | re-plan time [s/day] |", "|---|---|---|---|---|---|---|"]
        for level, entry in level_entries(summary):
            if "replan_gain" not in entry:
                continue
            for name, gain in entry["replan_gain"].items():
                r = entry[f"{name}_replan"]
                cells = [f"{gain[c]['mean']:+.2f} ± {gain[c]['ci95']:.2f}"
                         for c in ("S_eur", "soft_violation_min", "hard_violation_min")]
                lines.append(f"| {float(level) * 100:g} % | {name} | {' | '.join(cells)} | {r['replans']:.0f} | "
                             f"{r['replan_s']:.1f} |")
    u_min = summary.get("min_input", 0.0)
    lines += ["", f"Actuator minimum (both controllers): commands below {u_min:g} of full scale applied as 0."
                  if u_min
                  else "Raw commands applied (no actuator minimum)."]
    return "\n".join(lines) + "\n"


def terminal(metrics: dict[str, Any], about: dict[str, Any], key: str, cached: bool) -> Table:
    """The evaluation as a table that fits an 80-column terminal (units in the caption)."""
    where = f"on {about.get('weather')}"
    if about.get("trained_on") and about.get("trained_on") != about.get("weather"):
        where += f", network trained on {about.get('trained_on')}"
    n_days = len(about.get("dates") or [])
    entries = level_entries(metrics)
    shown = [w for n, w in (("rules", "rules"), ("nmpc", "NMPC"), ("network", "network"))
             if entries and n in entries[0][1]]
    title = " and ".join([", ".join(shown[:-1]), shown[-1]] if len(shown) > 1 else shown)
    t = Table(
        title=Text(f"{title[:1].upper()}{title[1:]} {where}, {n_days} day(s) x {about.get('seeds')} draw(s)  "
                   f"evaluate/{key[:12]}{' (cached)' if cached else ''}"),
        box=box.SIMPLE_HEAD,
        padding=(0, 1, 0, 0),
        caption=Text(
            "S = V - L, L, V [EUR/day, mean ± 95 % CI]; soft, hard: minutes/day outside the bounds; "
            "step: time per control step [ms]; fb: fallbacks/day (network: safety/guard[/band]); net-NMPC: "
            "paired difference of S and the speed-up of the step; NMPC-rules, net-rules: paired S against the rules' "
            "(tuned; untuned-rules: the rules as written less the tuned); "
            "re: re-planning every replan.every_s; re-st: paired "
            "re-planned - static (step column: re-planning solve time per day [s])"
        ),
        caption_justify="left",
    )
    for col in ("unc.", "ctrl", "S ± CI", "L", "V", "soft", "hard", "step", "fb"):
        t.add_column(col, justify="right", no_wrap=True)
    label = LABELS
    for level, entry in level_entries(metrics):
        for name in CONTROLLERS:
            if name not in entry:
                continue
            s = entry[name]
            t.add_row(f"{float(level) * 100:g}%", label[name], f"{s['S_eur']:.1f}±{s['S_eur_ci95']:.1f}",
                      f"{s['L_eur']:.1f}", f"{s['V_eur']:.1f}", f"{s['soft_violation_min']:.0f}",
                      f"{s['hard_violation_min']:.1f}", f"{s['step_ms_mean']:.3g}",
                      f"{s['fallbacks']:.1f}"
                      + "".join(f"/{s[c]:.1f}"
                                for c in ("guard_fallbacks", "band_fallbacks")
                                if name.startswith("network") and c in s and (c == "guard_fallbacks" or s[c] > 0)))
        for name in ("rules_untuned", "nmpc", "network"):
            vs = entry.get("paired_vs_rules", {}).get(name)
            if vs is not None:
                short = "untuned" if name == "rules_untuned" else label[name]
                t.add_row("", f"{short}-rules", f"{vs['mean']:.1f}±{vs['ci95']:.1f}", "", "", "", "", "", "")
        if "paired_S_diff_eur" in entry:
            t.add_row("", "net-NMPC", f"{entry['paired_S_diff_eur']:.1f}±{entry['paired_S_diff_ci95']:.1f}", "", "", "",
                      "", f"/{entry['speedup']:.0f}", "", end_section="replan_gain" not in entry)
        else:
            t.add_section()
        for name, gain in entry.get("replan_gain", {}).items():
            g = {c: gain[c] for c in ("S_eur", "soft_violation_min", "hard_violation_min")}
            t.add_row("", f"{label[name]} re-st", f"{g['S_eur']['mean']:+.1f}±{g['S_eur']['ci95']:.1f}", "", "",
                      f"{g['soft_violation_min']['mean']:+.0f}", f"{g['hard_violation_min']['mean']:+.1f}",
                      f"{entry[name + '_replan']['replan_s']:.0f}s", "",
                      end_section=name == list(entry["replan_gain"])[-1])
    return t
