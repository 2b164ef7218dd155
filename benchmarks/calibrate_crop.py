"""How much of the crop's deficit against GreenLight each candidate cause accounts for, one at a time.

Runs ghcli's model under the matched rules of ``compare_greenlight.py`` on its day sets, with one
parameter change at a time (and their combination), against GreenLight's figures cached in
``benchmarks/results/greenlight_reference.json`` by ``compare_greenlight.py`` (GreenLight is not run
here).  Also evaluates ghcli's crop alone along GreenLight's own climate (air temperature, CO2, RH and
radiation of each day), which separates the crop from the single-air-node climate.

    python benchmarks/calibrate_crop.py [--set calibration]

Prints, per variant, ghcli's growth / GreenLight's on every day, the geometric mean ratio on the days
on which GreenLight's crop grows more than 5 g DM m-2 d-1, and the ranges of the growth, heating and
transpiration ratios that the calibration bands bound; writes benchmarks/results/calibration.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math
import sys
from pathlib import Path

import numpy as np

from ghcli.config import Config
from ghcli.model.greenhouse import greenhouse_fluxes
from ghcli.weather.records import load_weather

sys.path.insert(0, str(Path(__file__).parent))
from compare_greenlight import DAY_SETS, DM_CONTENT, ghcli_day

# the model before calibration (ghcli 0.12.0)
BASE = {"R_d25": 1.1, "Q10_d": math.exp(13.6e-6 * 66405), "k_tot": 0.7, "R_m25": 0.132, "k_B_CO2": 7.5e-6,
        "n_co2_sides": 1.0, "k_U": 4.8}
# one candidate at a time on BASE, each with its source (docs/validation.md, Calibration)
CANDIDATES = {"leaf respiration as TOMSIM leaf maintenance": {"R_d25": 0.435, "Q10_d": 2.0},
              "maintenance on Vanthoor's coefficients": {"R_m25": 0.105},
              "conversion 0.78 (Vanthoor c_G 0.28)": {"k_B_CO2": 8.18e-6},
              "CO2 through both leaf sides": {"n_co2_sides": 2.0}, "cover U 6.0 (single glass)": {"k_U": 6.0},
              "cover PAR transmittance as GreenLight's (not adopted)": {"k_tot": 0.75}}


def config(changes: dict | None) -> Config:
    """BASE with ``changes``; None: ghcli's defaults as they are."""
    cfg = Config()
    if changes is None:
        return cfg
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **{**BASE, **changes}))


def crop_on_greenlight_climate(cfg: Config, ref: dict) -> float:
    """ghcli's crop growth [g DM m-2 d-1] along GreenLight's own climate of the day (300 s samples)."""
    s = {k: np.asarray(v) for k, v in ref["series"].items()}
    total = 0.0
    for T, C, RH, Q in zip(s["tAir"], s["co2InPpm"], s["rhIn"], s["iGlob"], strict=True):
        q = greenhouse_fluxes(np.array([T, C, RH, 1.0]), np.zeros(4), np.array([10.0, 420.0, 5.0, Q]), cfg.model)
        total += float(q["P_crop"]) * 300
    return total * cfg.model.k_B_CO2 * DM_CONTENT * 1000


def ratio_ranges(rows: list[dict]) -> dict[str, tuple[float, float]]:
    """Min and max of ghcli / GreenLight where the bands apply: growth where GreenLight's exceeds 5 g DM
    m-2 d-1, heating where it exceeds 1 kWh m-2 d-1, transpiration on every day."""
    def rng(v: list[float]) -> tuple[float, float]:
        return (min(v), max(v)) if v else (float("nan"), float("nan"))
    return {"growth": rng([r["growth"] / r["gl_growth"] for r in rows if r["gl_growth"] > 5]),
            "heating": rng([r["heat"] / r["gl_heat"] for r in rows if r["gl_heat"] > 1]),
            "transpiration": rng([r["transpiration"] / r["gl_transpiration"] for r in rows])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", default="calibration", choices=sorted(DAY_SETS))
    ap.add_argument("--reference", type=Path, default=Path("benchmarks/results/greenlight_reference.json"))
    ap.add_argument("--variant", action="append", default=[], help="extra NAME=k1:v1,k2:v2 variant")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/calibration.json"))
    args = ap.parse_args()
    refs = {(v["record"], v["day"]): v for v in json.loads(args.reference.read_text()).values()}
    days = [(rec, d) for rec, ds in DAY_SETS[args.set].items() for d in ds]
    variants: dict[str, dict | None] = {"before calibration": {}, **CANDIDATES, "adopted (ghcli's defaults)": None}
    for spec in args.variant:
        name, _, body = spec.partition("=")
        variants[name] = {k: float(v) for k, v in (kv.split(":") for kv in body.split(","))}
    records = {rec: load_weather(rec) for rec, _ in days}
    out = {}
    for name, changes in variants.items():
        cfg = config(changes)
        rows = []
        for rec, d in days:
            ref = refs[(rec, d)]
            g = ghcli_day(cfg, records[rec], dt.date.fromisoformat(d))
            rows.append(
                {"record": rec, "day": d, "growth": g["growth_gDM_m2"], "heat": g["heat_kWh_m2"],
                 "transpiration": g["transpiration_kg_m2"],
                 "growth_on_gl_climate": crop_on_greenlight_climate(cfg, ref), "gl_growth": ref["growth_gDM_m2"],
                 "gl_heat": ref["heat_kWh_m2"], "gl_transpiration": ref["transpiration_kg_m2"]}
            )
        bright = [r for r in rows if r["gl_growth"] > 5]
        gm = math.exp(np.mean([math.log(max(r["growth"], 1e-3) / r["gl_growth"]) for r in bright]))
        gm_c = math.exp(np.mean([math.log(max(r["growth_on_gl_climate"], 1e-3) / r["gl_growth"]) for r in bright]))
        out[name] = {"changes": changes or {}, "rows": rows, "bright_geomean": gm, "bright_geomean_on_gl_climate": gm_c}
        bands = ratio_ranges(rows)
        out[name].update(bands)
        cells = " ".join(f"{r['growth'] / r['gl_growth']:5.2f}" for r in rows)
        print(f"{name:54s} bright-day growth ratio {gm:.2f} (crop on GreenLight's climate {gm_c:.2f}); ranges: "
              + ", ".join(f"{k} {lo:.2f}-{hi:.2f}" for k, (lo, hi) in bands.items())
              + f" | {cells}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"set": args.set, "variants": out}, indent=1))


if __name__ == "__main__":
    main()
