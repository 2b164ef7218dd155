"""The grower's page of a control run: today's plan with the soft band and the hard box, the measured climate,
the commands, each step's source, S, L and V so far, the last measurement's time, warnings and estimated fields.

``render`` makes one self-contained HTML page (inline CSS, server-side SVG, no request off the machine, readable
on a phone); ``live=True`` adds a few lines of script that poll ``v1/live`` and replace the page's body after
each step.  ``ghcli control --http`` serves it at ``GET /``; ``ghcli control --report RUN --html FILE`` writes it
for a past run.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ghcli.model.signals import INPUT_NAMES

SOURCE_COLOURS = {"network": "#2b8a3e", "nmpc": "#1c7ed6", "rules": "#868e96", "fallback": "#f08c00",
                  "guard": "#e8590c", "band": "#ae3ec9", "hold": "#c92a2a"}
COMMAND_COLOURS = {"u_V": "#1c7ed6", "u_C": "#2b8a3e", "u_Qh": "#c92a2a", "u_Qc": "#15aabf"}
CHANNELS = (("T", "air temperature", "degC"), ("C", "CO2", "ppm"), ("RH", "relative humidity", "%"))


@dataclass
class View:
    """What the page shows: hours of the day of each logged step and of each plan point, the measured climate
    (n, 3) [degC, ppm, %], the commands (n, 4) [-], the sources (n,), the plan's references (m, 3), the bounds,
    and the facts of the header."""

    title: str
    day: str | None
    hours: np.ndarray
    x: np.ndarray
    u: np.ndarray
    sources: list[str]
    plan_hours: np.ndarray
    x_ref: np.ndarray | None
    soft: tuple[tuple[float, ...], tuple[float, ...]]
    hard: tuple[tuple[float, ...], tuple[float, ...]]
    facts: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    estimated: list[str] = field(default_factory=list)
    steps: int = 0


def _fmt(v: float) -> str:
    return f"{v:.1f}"


def _ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    """About ``n`` round values between ``lo`` and ``hi`` (steps of 1, 2 or 5 times a power of ten)."""
    raw = (hi - lo) / max(1, n - 1)
    mag = 10 ** np.floor(np.log10(raw)) if raw > 0 else 1.0
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = np.ceil(lo / step) * step
    return [float(round(v, 10)) for v in np.arange(first, hi + 1e-9 * step, step)]


def _panel(title: str, unit: str, hours: np.ndarray, series: list[tuple[str, np.ndarray, np.ndarray, str, str]],
           soft: tuple[float, float] | None = None, hard: tuple[float, float] | None = None,
           y_range: tuple[float, float] | None = None) -> str:
    """One SVG chart over the day (0-24 h): ``series`` of (label, hours, values, colour, dash)."""
    w, h, left, right, top, bottom = 640, 200, 56, 24, 26, 26
    pw, ph = w - left - right, h - top - bottom
    vals = [v[np.isfinite(v)] for _, _, v, _, _ in series if len(v)]
    finite = np.concatenate(vals) if vals else np.zeros(0)
    lo, hi = y_range if y_range is not None else (
        (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0))
    for b in (soft, hard):
        if b is not None and y_range is None:
            lo, hi = min(lo, b[0]), max(hi, b[1])
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    pad = 0.04 * (hi - lo)
    lo, hi = lo - pad, hi + pad

    def X(t: np.ndarray) -> np.ndarray:
        return left + pw * np.clip(t, 0, 24) / 24.0

    def Y(v: np.ndarray) -> np.ndarray:
        return top + ph * (1 - (v - lo) / (hi - lo))

    out = [f'<svg viewBox="0 0 {w} {h}" role="img" aria-label="{html.escape(title)}">',
           f'<text x="{left}" y="18" class="t">{html.escape(title)} [{html.escape(unit)}]</text>']
    if soft is not None:
        y0, y1 = Y(np.array(soft[1])), Y(np.array(soft[0]))
        out.append(f'<rect x="{left}" y="{y0:.1f}" width="{pw}" height="{y1 - y0:.1f}" class="soft"/>')
    if hard is not None:
        for v in hard:
            out.append(f'<line x1="{left}" x2="{left + pw}" y1="{Y(np.array(v)):.1f}" y2="{Y(np.array(v)):.1f}" '
                       'class="hard"/>')
    for tick in _ticks(lo + pad, hi - pad):
        out.append(f'<text x="{left - 4}" y="{Y(np.array(tick)) + 4:.1f}" class="y">{tick:g}</text>')
    for hr in range(0, 25, 6):
        out.append(f'<text x="{X(np.array(hr)):.1f}" y="{h - 6}" class="x">{hr:02d}:00</text>')
    for label, t, v, colour, dash in series:
        ok = np.isfinite(v) & np.isfinite(t)
        if ok.sum() < 1:
            continue
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(X(t[ok]), Y(v[ok]), strict=True))
        out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="1.6" '
                   f'stroke-dasharray="{dash}"><title>{html.escape(label)}</title></polyline>')
    out.append("</svg>")
    return "".join(out)


def _sources(hours: np.ndarray, sources: list[str]) -> str:
    w, h, left, right = 640, 44, 56, 24
    pw = w - left - right
    out = [f'<svg viewBox="0 0 {w} {h}" role="img" aria-label="source of each step">',
           f'<text x="{left}" y="16" class="t">source of each step</text>']
    step_w = max(pw / 1440, 0.5)
    for t, s in zip(hours, sources, strict=True):
        if np.isfinite(t):
            out.append(f'<rect x="{left + pw * t / 24:.2f}" y="24" width="{step_w:.2f}" height="16" '
                       f'fill="{SOURCE_COLOURS.get(s, "#000")}"/>')
    out.append("</svg>")
    return "".join(out)


def body(v: View) -> str:
    """The part of the page that changes with each step."""
    f = v.facts
    last = f.get("last_time") or "no measurement yet"
    money = "".join(f"<div><b>{html.escape(k)}</b> {html.escape(str(val))}</div>" for k, val in (
        ("S so far", f.get("S")), ("L", f.get("L")), ("V", f.get("V"))) if val is not None)
    counts: dict[str, int] = {}
    for s in v.sources:
        counts[s] = counts.get(s, 0) + 1
    legend = " ".join(f'<span class="src" style="background:{SOURCE_COLOURS.get(s, "#000")}"></span>'
                      f"{html.escape(s)} {n}" for s, n in sorted(counts.items()))
    parts = [f'<div class="facts"><div><b>last measurement</b> <span id="last-time">{html.escape(last)}</span></div>'
             f"<div><b>steps</b> {v.steps}</div>{money}</div>"]
    if v.warnings:
        parts.append('<ul class="warn">' + "".join(f"<li>{html.escape(w)}</li>" for w in v.warnings) + "</ul>")
    if v.estimated:
        parts.append(f'<p class="est">estimated, not measured: {html.escape(", ".join(v.estimated))}</p>')
    for j, (key, name, unit) in enumerate(CHANNELS):
        series = [(f"measured {key}", v.hours, v.x[:, j] if len(v.x) else np.zeros(0), "#212529", "")]
        if v.x_ref is not None:
            series.insert(0, (f"plan {key}", v.plan_hours, v.x_ref[:, j], "#1c7ed6", "5,3"))
        parts.append(_panel(name, unit, v.hours, series, (v.soft[0][j], v.soft[1][j]),
                            (v.hard[0][j], v.hard[1][j])))
    cmd = [(n, v.hours, v.u[:, i] if len(v.u) else np.zeros(0), COMMAND_COLOURS[n], "")
           for i, n in enumerate(INPUT_NAMES)]
    parts.append('<p class="legend"><span class="line" style="border-color:#212529"></span>measured '
                 '<span class="line dash" style="border-color:#1c7ed6"></span>plan '
                 '<span class="src" style="background:#d3f9d8"></span>soft band '
                 '<span class="line dash" style="border-color:#c92a2a"></span>hard box</p>')
    parts.append(_panel("commands (vents, CO2, heating, cooling)", "0-1", v.hours, cmd, y_range=(0.0, 1.0)))
    parts.append('<p class="legend">' + " ".join(
        f'<span class="src" style="background:{c}"></span>{n}' for n, c in COMMAND_COLOURS.items()) + "</p>")
    parts.append(_sources(v.hours, v.sources))
    parts.append(f'<p class="legend">{legend}</p>')
    return "".join(parts)


CSS = """body{font-family:system-ui,sans-serif;margin:0 auto;max-width:720px;padding:8px;color:#212529}
h1{font-size:1.15rem;margin:4px 0}svg{width:100%;height:auto;display:block;margin:6px 0}
.t{font-size:16px;font-weight:600}.x{font-size:14px;text-anchor:middle;fill:#495057}
.y{font-size:14px;text-anchor:end;fill:#495057}.soft{fill:#d3f9d8;opacity:.7}
.hard{stroke:#c92a2a;stroke-width:1;stroke-dasharray:2,2}
.facts{display:flex;flex-wrap:wrap;gap:4px 16px;font-size:.95rem}
.warn{color:#c92a2a;font-size:.9rem;padding-left:18px}.est{color:#e8590c;font-size:.9rem}
.legend{font-size:.85rem;margin:2px 0}.src{display:inline-block;width:10px;height:10px;margin:0 3px 0 8px}
.sub{color:#495057;font-size:.85rem}
.line{display:inline-block;width:16px;height:0;border-top:2px solid;margin:0 3px 3px 8px}
.dash{border-top-style:dashed}"""

POLL = """<script>
(function(){var n=%d;var q=location.search;
function poll(){fetch('v1/live'+q,{cache:'no-store'}).then(function(r){return r.ok?r.json():null})
.then(function(j){if(j&&j.steps!==n){document.getElementById('live').innerHTML=j.html;n=j.steps;}})
.catch(function(){}).finally(function(){setTimeout(poll,1000);});}
setTimeout(poll,1000);})();
</script>"""


def render(v: View, live: bool = False) -> str:
    """The whole page (``live``: polling ``v1/live`` for each new step)."""
    sub = " &middot; ".join(html.escape(f"{k} {str(val)[:40] if k != 'plan' else str(val)[:12]}")
                            for k, val in v.facts.items() if k in ("controller", "run", "plan") and val)
    script = POLL % v.steps if live else ""
    return (f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1"><link rel="icon" href="data:,">'
            f"<title>ghcli: {html.escape(v.title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{html.escape(v.title)} {html.escape(v.day or '')}</h1><p class=\"sub\">{sub}</p>"
            f'<div id="live">{body(v)}</div>{script}</body></html>')


def live_json(v: View) -> str:
    """``GET /v1/live``: the step count and the body to show."""
    return json.dumps({"steps": v.steps, "last_time": v.facts.get("last_time"), "html": body(v)})


def view_of_rows(rows: list[dict[str, Any]] | Any, cfg: Any, title: str, facts: dict[str, Any],
                 x_ref: np.ndarray | None = None, plan_dt_s: float | None = None, steps: int | None = None) -> View:
    """A ``View`` of one day's logged rows (dicts or a DataFrame of the run log) and the plan's references
    ``x_ref`` (m, >= 3) every ``plan_dt_s`` seconds from midnight."""
    import datetime as dt

    from ghcli.model.economics import score

    recs = rows.to_dict("records") if hasattr(rows, "to_dict") else list(rows)
    ok = [r for r in recs if r.get("time") and r.get("step", -1) >= 0]
    day = ok[-1]["day"] if ok else None
    ok = [r for r in ok if r["day"] == day]

    def hour(t: str) -> float:
        tt = dt.datetime.fromisoformat(t)
        return tt.hour + tt.minute / 60 + tt.second / 3600

    hours = np.array([hour(r["time"]) for r in ok])
    x = np.array([[r["T"], r["C"], r["RH"], r["B"]] for r in ok], float).reshape(-1, 4)
    u = np.array([[r[n] for n in INPUT_NAMES] for r in ok], float).reshape(-1, 4)
    facts = dict(facts)
    if len(ok) >= 2 and np.all(np.isfinite(x)):
        m = score(x, u[:-1], cfg.nmpc.dt, cfg)
        facts.update(S=f"{m['S_eur']:.2f} EUR", L=f"{m['L_eur']:.2f} EUR", V=f"{m['V_eur']:.2f} EUR")
    last = recs[-1] if recs else None
    facts["last_time"] = ok[-1]["time"] if ok else None
    warnings = [w for w in (last.get("warnings", "") or "").split("; ") if w] if last else []
    if last and last.get("error"):
        warnings.insert(0, f"refused: {last['error']}")
    b = cfg.bounds
    plan_hours = np.arange(len(x_ref)) * (plan_dt_s or 300.0) / 3600 if x_ref is not None else np.zeros(0)
    return View(title, day, hours, x[:, :3], u, [r["source"] for r in ok], plan_hours,
                None if x_ref is None else np.asarray(x_ref, float)[:, :3],
                (tuple(b.x_soft_min[:3]), tuple(b.x_soft_max[:3])), (tuple(b.x_hard_min[:3]), tuple(b.x_hard_max[:3])),
                facts, warnings, [e for e in (last.get("estimated", "") or "").split(",") if e] if last else [],
                steps=len(recs) if steps is None else steps)
