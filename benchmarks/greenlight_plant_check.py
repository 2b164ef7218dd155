"""ghcli's CasADi rebuild of GreenLight against GreenLight's own solver, on the comparison's days.

For each day it exports GreenLight's model with the comparison's modifications (``compare_greenlight.py``:
GreenLight's own climate controller on ghcli's set-points, the mature crop), keeps GreenLight's controller
in the equations (``build_model(replace_controls=False)``), integrates the spin-up and the compared day with
CVODES in 60 s intervals under the comparison's weather (linear in time, sampled at each interval's
midpoint), and compares with GreenLight's own run cached in ``benchmarks/results/greenlight_reference.json``:
the air temperature (RMS and largest difference every 300 s), heating and growth of the day.

    python benchmarks/greenlight_plant_check.py --greenlight-python ~/glenv/bin/python [--days 2001-06-15,...]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from ghcli.plants.greenlight import build_model, export
from ghcli.weather.records import load_weather

sys.path.insert(0, str(Path(__file__).parent))
from compare_greenlight import DAY_SETS, greenlight_mods, greenlight_resources, greenlight_weather, read_greenlight


def rebuild_day(python: str, rec_name: str, day: dt.date, work: Path, cache: Path) -> dict:
    """The comparison day on the CasADi rebuild: tAir every 300 s of the compared day, heat and growth."""
    rec = load_weather(rec_name)
    gl_file = None
    if rec_name == "bleiswijk":
        gl_file = greenlight_resources(python) / "models/katzin_2021/input_data/test_data/Bleiswijk_from_20091020.csv"
    weather = work / f"w_{rec_name}_{day}.csv"
    greenlight_weather(rec, day, weather, gl_file)
    w = read_greenlight(weather)
    t0 = time.perf_counter()
    exp = export(python, greenlight_mods(None), cache)
    t_export = time.perf_counter() - t0
    m = build_model(exp, replace_controls=False)
    aux = m.aux
    quad = ca.vertcat(aux["hBoilPipe"], aux["mcAirBuf"] - aux["mcBufAir"] - aux["mcOrgAir"])
    step = 60.0
    f = ca.integrator("gl", "cvodes", {"x": m.y, "p": m.w, "ode": m.dy, "quad": quad}, 0.0, step,
                      {"reltol": 1e-6, "abstol": 1e-3, "max_num_steps": 50000})
    y = np.array([exp["init"][k] for k in exp["states"]], float)
    cols = w[["Time", *exp["inputs"]]].to_numpy(float)
    i_air = exp["states"].index("tAir")
    t_air, heat, growth = [], 0.0, 0.0
    t1 = time.perf_counter()
    for k in range(int(2 * 86400 / step)):
        t = (k + 0.5) * step
        wk = np.array([np.interp(t, cols[:, 0], cols[:, j]) for j in range(1, cols.shape[1])])
        if k * step >= 86400 and k % 5 == 0:
            t_air.append(y[i_air])
        out = f(x0=y, p=wk)
        y = np.asarray(out["xf"]).ravel()
        if k * step >= 86400:
            q = np.asarray(out["qf"]).ravel()
            heat += q[0] / 3.6e6
            growth += q[1] / 1000
    return {"tAir": t_air, "heat_kWh_m2": heat, "growth_gDM_m2": growth, "export_s": t_export,
            "two_days_s": time.perf_counter() - t1}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--greenlight-python", required=True)
    ap.add_argument("--days", default="", help="record:day,... (default: every day of both sets)")
    ap.add_argument("--reference", type=Path, default=Path("benchmarks/results/greenlight_reference.json"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/greenlight_plant_check.json"))
    args = ap.parse_args()
    refs = {(v["record"], v["day"]): v for v in json.loads(args.reference.read_text()).values()}
    days = [tuple(s.split(":")) for s in args.days.split(",")] if args.days else [
        (r, d) for sets in DAY_SETS.values() for r, ds in sets.items() for d in ds]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rec_name, text in days:
            got = rebuild_day(args.greenlight_python, rec_name, dt.date.fromisoformat(text), Path(tmp), Path(tmp))
            ref = refs[(rec_name, text)]
            diff = np.asarray(got["tAir"]) - np.asarray(ref["series"]["tAir"])
            row = {"record": rec_name, "day": text, "tAir_rms_K": float(np.sqrt(np.mean(diff**2))),
                   "tAir_max_K": float(np.max(np.abs(diff))), "heat": [got["heat_kWh_m2"], ref["heat_kWh_m2"]],
                   "growth": [got["growth_gDM_m2"], ref["growth_gDM_m2"]], "two_days_s": got["two_days_s"]}
            rows.append(row)
            print(f"{rec_name} {text}: tAir RMS {row['tAir_rms_K']:.3f} K (max {row['tAir_max_K']:.2f}), heat "
                  f"{row['heat'][0]:.3f} / {row['heat'][1]:.3f} kWh m-2, growth {row['growth'][0]:.2f} / "
                  f"{row['growth'][1]:.2f} g m-2, two days {row['two_days_s']:.1f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(pd.DataFrame(rows).to_dict("records"), indent=1))


if __name__ == "__main__":
    main()
