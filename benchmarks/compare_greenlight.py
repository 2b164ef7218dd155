"""ghcli's greenhouse model next to GreenLight 2.0.5 (Katzin 2021 / Vanthoor 2011) on the same days.

Both models run the same rule-based climate controller (GreenLight's own controller, with its
set-points matched to ghcli's soft band; ghcli gets the same rules written out below), lamps and
screens off, on the same weather, from one spin-up day before each compared day:

  heating   proportional band 1 K below 18 degC (ghcli's soft minimum; GreenLight tSpDay = tSpNight = 18)
  venting   from 26 degC (soft maximum; GreenLight heatDeadZone = 8) over 4 K, or from RH 90 % (rhMax) over 50 %,
            closed 1 K below the heating set-point (GreenLight's ventCold)
  CO2       injected below 800 ppm in daylight (co2SpDay = 800, band 100 ppm)
  no cooling (GreenLight mechAllowed = 0), no lamps (thetaLampMax = thetaIntLampMax = 0), no thermal screen
  crop      GreenLight's crop started mature: LAI 2.9 (ghcli k_LAI 3), stems 250 and fruit 350 g CH2O m-2,
            development sum 2000 degC d (as ghcli's standing crop of maintenance respiration)

Compared per day: heating energy [kWh m-2 d-1], transpiration [kg m-2 d-1], crop growth [g DM m-2 d-1]
(ghcli: Delta B x 0.065 dry-matter content; GreenLight: net photosynthesis less growth and maintenance
respiration, in g CH2O, the model's dry-matter unit) and the free cooling at midnight with heating off and
vents closed [K h-1] (first hour; both runs start from the heated night state).

GreenLight pins numpy < 2, so it usually lives in its own environment:

    python -m venv ~/glenv && ~/glenv/bin/pip install "greenlight==2.0.5"
    python benchmarks/compare_greenlight.py --greenlight-python ~/glenv/bin/python

or, in one environment, ``pip install -e ".[compare]"`` and leave out ``--greenlight-python``.
Writes a JSON of every figure and prints the README table (markdown).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from ghcli.config import Config
from ghcli.control.rules import RuleSettings
from ghcli.control.rules import rules as ghcli_rules
from ghcli.model.greenhouse import greenhouse_fluxes
from ghcli.plants.cvodes import CvodesPlant
from ghcli.weather.records import WeatherRecord, load_weather, sample

# Two sets of days, both covering the seasons of both records, with hot and dull days: the crop is
# calibrated on CALIBRATION (the ten days first compared) and reported on REPORT (chosen before
# either model was run on them).
DAY_SETS = {"calibration": {"bleiswijk": ["2009-10-25", "2009-11-15", "2009-12-10", "2010-01-10", "2010-02-01"],
                            "greensboro": ["2001-01-15", "2001-04-15", "2001-06-15", "2001-08-01", "2001-10-15"]},
            "report": {"bleiswijk": ["2009-10-30", "2009-11-28", "2009-12-22", "2010-01-22", "2010-02-05"],
                       "greensboro": ["2001-02-20", "2001-05-15", "2001-07-10", "2001-09-15", "2001-11-25"]}}
SERIES = ["tAir", "tCan", "co2InPpm", "rhIn", "iGlob", "tOut"]  # kept per 300 s for the compared day
DRIVER = Path(__file__).with_name("greenlight_driver.py")
DM_CONTENT = 0.065  # dry-matter content of fresh biomass behind k_B_CO2 [-]
SETTINGS = RuleSettings.greenlight(Config())
T_SET, T_VENT, RH_VENT, CO2_SET = SETTINGS.T_heat, SETTINGS.T_vent, SETTINGS.RH_vent, SETTINGS.CO2_day
CROP_INIT = {"cLeaf": 2.9 / 2.66e-5, "cStem": 2.5e5, "cFruit": 3.5e5, "cBuf": 1.0e3, "tCanSum": 2000.0}


def rules(x: np.ndarray, q_rad: float, heating: bool = True) -> np.ndarray:
    """The matched controller (``ghcli.rules``, without the cooler): u = [u_V, u_C, u_Qh, u_Qc] from x."""
    return ghcli_rules(x, q_rad, SETTINGS, heating)


def ghcli_day(cfg: Config, rec: WeatherRecord, day: dt.date) -> dict[str, float]:
    """ghcli's model under the matched rules: spin-up day, compared day, and the free-cooling hour."""
    p, step = cfg.model, 60.0
    plant = CvodesPlant(p, step)
    t0 = np.datetime64(dt.datetime.combine(day - dt.timedelta(days=1), dt.time()), "s")
    times = t0 + (np.arange(2 * 1440) * step).astype("timedelta64[s]")
    d = sample(rec, times)
    x = np.array([18.0, 600.0, 80.0, 1.0])
    heat = trans = 0.0
    t_max = -np.inf
    B0 = x_mid = None
    for k in range(len(times)):
        if k == 1440:
            B0, x_mid = x[3], x.copy()
        u = rules(x, d[k, 3])
        if k >= 1440:
            q = greenhouse_fluxes(x, u, d[k], p)
            heat += float(q["Q_heat"]) * step / 3.6e6
            trans += float(q["H_trans"]) * step / 1000
            t_max = max(t_max, float(x[0]))
        x = plant.step(x, u, d[k])
    xc = x_mid.copy()
    for k in range(1440, 1500):  # heating off, vents closed, from the heated midnight state
        xc = plant.step(xc, np.array([0.0, 0.0, 0.0, 0.0]), d[k])
    return {"heat_kWh_m2": heat, "transpiration_kg_m2": trans, "growth_gDM_m2": (x[3] - B0) * DM_CONTENT * 1000,
            "free_cooling_K_h": float(x_mid[0] - xc[0]), "T_minus_Tout_K": float(x_mid[0] - d[1440, 0]), "T_max": t_max}


def greenlight_weather(rec: WeatherRecord, day: dt.date, path: Path, gl_file: Path | None) -> None:
    """GreenLight katzin2021 input for the spin-up and compared day (Time 0 = spin-up midnight)."""
    start = dt.datetime.combine(day - dt.timedelta(days=1), dt.time())
    if gl_file is not None:  # GreenLight's own Bleiswijk file (latin-1), with its sky temperature and wind
        raw = pd.read_csv(gl_file, encoding="latin-1", header=None, low_memory=False)
        head, body = raw.iloc[:3], raw.iloc[3:].astype(float)
        t = (start - dt.datetime(2009, 10, 20)).total_seconds()
        body = body[(body[0] >= t) & (body[0] <= t + 2 * 86400)].copy()
        body[0] -= t
        out = pd.concat([head, body.astype(object)])
        out.to_csv(path, header=False, index=False, encoding="utf-8")
        return
    times = np.datetime64(start, "s") + (np.arange(0, 2 * 86400 + 1, 300)).astype("timedelta64[s]")
    d = sample(rec, times)
    T, C, H, Q = d.T
    vp = H * (T + 273.15) / 2.1668
    co2 = C * 1e-6 * 101325 * 44.01 / (8.314 * (T + 273.15)) * 1000  # [mg m-3]
    t_sky = 0.0552 * (T + 273.15) ** 1.5 - 273.15  # Swinbank clear sky: a TMY3 record has no sky temperature
    day_sum = pd.Series(Q).groupby(np.arange(len(Q)) // 288).transform("sum").to_numpy() * 300 / 1e6
    is_day = (Q > 0).astype(float)
    body = pd.DataFrame({"Time": np.arange(len(T)) * 300.0, "tOut": T, "vpOut": vp, "co2Out": co2, "wind": 2.0,
                         "tSky": t_sky, "tSoOut": float(np.mean(rec.data["T_out"])), "iGlob": Q, "dayRadSum": day_sum,
                         "isDay": is_day, "isDaySmooth": is_day, "hElevation": 270.0})
    units = ["s", "°C", "Pa", "mg m**-3", "m s**-1", "°C", "°C", "W m**-2", "MJ m**-2", "-", "-", "m above sea level"]
    with open(path, "w", encoding="utf-8") as f:
        f.write(",".join(body.columns) + "\n" + ",".join(body.columns) + "\n" + ",".join(units) + "\n")
        body.to_csv(f, header=False, index=False)


def greenlight_mods(heating_off_at: float | None) -> list[dict]:
    mods = {"thetaLampMax": "0", "thetaIntLampMax": "0", "tSpDay": str(T_SET), "tSpNight": str(T_SET),
            "heatDeadZone": str(T_VENT - T_SET), "rhMax": str(RH_VENT), "thScrSpDay": "-100", "thScrSpNight": "-100",
            "co2SpDay": str(CO2_SET)}
    out = [{k: {"definition": v} for k, v in mods.items()}, {k: {"init": str(v)} for k, v in CROP_INIT.items()}]
    if heating_off_at is not None:
        out.append(
            {
                "uBoil": {
                    "definition": f"(time_state < {heating_off_at}) * proportionalControl(tAir, heatSetPoint, tHeatBand, 0, 1)"  # noqa: E501
                },
                "uRoof": {"definition": f"(time_state < {heating_off_at}) * min(ventCold, max(ventHeat, ventRh))"},
            }
        )
    return out


def read_greenlight(path: Path) -> pd.DataFrame:
    raw = pd.read_csv(path, header=None, low_memory=False)
    df = raw.iloc[3:].reset_index(drop=True)
    df.columns = raw.iloc[0].tolist()
    return df.apply(pd.to_numeric)


def run_greenlight(python: str, weather: Path, mods: list[dict], out: Path) -> pd.DataFrame:
    spec = out.with_suffix(".json")
    spec.write_text(
        json.dumps({"weather": str(weather), "t_end": 2 * 86400, "mods": mods, "out": str(out), "output_step": 300})
    )
    subprocess.run([python, str(DRIVER), str(spec)], check=True, capture_output=True, text=True)
    return read_greenlight(out)


def greenlight_day(python: str, rec: WeatherRecord, day: dt.date, work: Path, gl_file: Path | None,
                   cache: dict) -> dict:
    """GreenLight's figures for one day, from ``cache`` when its inputs (weather file, modifications) are unchanged."""
    weather = work / f"w_{rec.name}_{day}.csv"
    greenlight_weather(rec, day, weather, gl_file)
    key = hashlib.sha256(
        weather.read_bytes() + json.dumps([greenlight_mods(None), greenlight_mods(1.0)]).encode()
    ).hexdigest()[:16]
    if key not in cache:
        cache[key] = {"record": rec.name, "day": str(day), **_greenlight_run_day(python, rec, day, work, weather)}
    return cache[key]


def _greenlight_run_day(python: str, rec: WeatherRecord, day: dt.date, work: Path, weather: Path) -> dict:
    with ThreadPoolExecutor(2) as pool:
        f_heat = pool.submit(run_greenlight, python, weather, greenlight_mods(None), work / f"h_{rec.name}_{day}.csv")
        f_free = pool.submit(run_greenlight, python, weather, greenlight_mods(1.0), work / f"f_{rec.name}_{day}.csv")
        h, f = f_heat.result(), f_free.result()
    s = h[(h["Time"] >= 86400) & (h["Time"] < 2 * 86400)]
    crop = {k: float((s[k] * 300).sum() / 1000) for k in ("mcAirBuf", "mcBufAir", "mcOrgAir")}  # [g CH2O m-2 d-1]
    crop["buffer_change"] = float(
        (h.loc[h["Time"] == 2 * 86400 - 300, "cBuf"].iloc[0] - h.loc[h["Time"] == 86400, "cBuf"].iloc[0]) / 1000
    )
    series = {k: [round(float(v), 4) for v in s[k]] for k in SERIES}
    heat = float(((s["hBoilPipe"] + s["hBoilGroPipe"]) * 300).sum() / 3.6e6)
    trans = float((s["mvCanAir"] * 300).sum())
    growth = float(((s["mcAirBuf"] - s["mcBufAir"] - s["mcOrgAir"]) * 300).sum() / 1000)
    t_mid = float(f.loc[f["Time"] == 86400, "tAir"].iloc[0])
    t_1h = float(f.loc[f["Time"] == 86400 + 3600, "tAir"].iloc[0])
    t_out = float(f.loc[f["Time"] == 86400, "tOut"].iloc[0])
    return {"heat_kWh_m2": heat, "transpiration_kg_m2": trans, "growth_gDM_m2": growth,
            "free_cooling_K_h": t_mid - t_1h, "T_minus_Tout_K": t_mid - t_out, "T_max": float(s["tAir"].max()),
            "crop": crop, "series": series}


def greenlight_resources(python: str) -> Path:
    code = "from importlib import resources; print(resources.files('greenlight'))"
    return Path(subprocess.run([python, "-c", code], check=True, capture_output=True, text=True).stdout.strip())


METRICS = [("heat_kWh_m2", "heating [kWh m-2 d-1]"), ("transpiration_kg_m2", "transpiration [kg m-2 d-1]"),
           ("growth_gDM_m2", "growth [g DM m-2 d-1]"), ("free_cooling_K_h", "free cooling [K h-1]"),
           ("T_max", "max air T [degC]")]


# the calibration bands (issue: growth within 1.5x where GreenLight grows more than 5 g DM m-2 d-1,
# heating within 30 % above 1 kWh m-2 d-1, transpiration within 35 %); other figures: a factor of two
BANDS = {"growth_gDM_m2": (1.5, 5.0), "heat_kWh_m2": (1.3, 1.0), "transpiration_kg_m2": (1.35, 0.0)}


def outside(key: str, a: float, b: float) -> bool:
    """Whether ghcli's ``a`` lies outside the band around GreenLight's ``b`` where the band applies."""
    factor, floor = BANDS.get(key, (2.0, 0.0))
    if key in BANDS and b <= floor:
        return False
    if key not in BANDS and not (b and a * b > 0):
        return False
    return not (b / factor <= a <= b * factor) if b > 0 else False


def table(rows: list[dict]) -> str:
    head = "| record | day | " + " | ".join(f"{label} ghcli / GreenLight" for _, label in METRICS) + " |"
    lines = [head, "|" + "---|" * (2 + len(METRICS))]
    for r in rows:
        cells = []
        for key, _ in METRICS:
            a, b = r["ghcli"][key], r["greenlight"][key]
            cells.append(f"**{a:.2f} / {b:.2f}**" if outside(key, a, b) else f"{a:.2f} / {b:.2f}")
        lines.append(f"| {r['record']} | {r['day']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--greenlight-python", default=sys.executable, help="interpreter with greenlight 2.0.5 installed")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/greenlight.json"))
    ap.add_argument("--reference", type=Path, default=Path("benchmarks/results/greenlight_reference.json"),
                    help="cache of GreenLight's figures, keyed by a hash of its inputs (reused when they match)")
    ap.add_argument("--sets", default="calibration,report", help=f"day sets, of {sorted(DAY_SETS)}")
    ap.add_argument("--records", default="bleiswijk,greensboro")
    args = ap.parse_args()
    cfg = Config()
    gl_root = greenlight_resources(args.greenlight_python)
    gl_blw = gl_root / "models/katzin_2021/input_data/test_data/Bleiswijk_from_20091020.csv"
    cache = json.loads(args.reference.read_text()) if args.reference.exists() else {}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for set_name in args.sets.split(","):
            for name in args.records.split(","):
                rec = load_weather(name)
                for text in DAY_SETS[set_name][name]:
                    day = dt.date.fromisoformat(text)
                    g = ghcli_day(cfg, rec, day)
                    gl = greenlight_day(args.greenlight_python, rec, day, Path(tmp),
                                        gl_blw if name == "bleiswijk" else None, cache)
                    args.reference.parent.mkdir(parents=True, exist_ok=True)
                    args.reference.write_text(json.dumps(cache, indent=0))
                    gl = {k: v for k, v in gl.items() if k not in ("record", "day", "series")}
                    rows.append({"set": set_name, "record": name, "day": text, "ghcli": g, "greenlight": gl})
                    print(f"{set_name} {name} {text}: " + ", ".join(f"{k} {g[k]:.2f}/{gl[k]:.2f}" for k, _ in METRICS),
                          flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "ghcli_config": cfg.section("model")}, indent=1, default=str))
    for set_name in args.sets.split(","):
        print(f"\n{set_name} days\n" + table([r for r in rows if r["set"] == set_name]))


if __name__ == "__main__":
    main()
