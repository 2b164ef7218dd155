"""``ghcli identify`` on logged compartments, as a user would run it (docs/identification.md).

Two experiments, each logged with ``ghcli plant-sim --controller rules --out`` (one file per day) and fitted
with ``ghcli identify --data ... --validate ... --json``; the sensors add white noise (``--sensor-noise``
``SENSOR_NOISE``), which is what the controller and the identification see:

* ``recovery``: 5 random plants of ghcli's own structure (``plant.error`` 0.2, seeds 1-5; each plant drawn
  once, on the first fitted day, and written as ``[plant]`` overrides so that it is the same greenhouse every
  day), 3 fitted days and 2 validation days each.  Per identified parameter: the error against the plant's
  value, in standard errors and relative; the validation RMSE against the same simulation with the plant's
  true parameters.
* ``greenlight``: GreenLight's greenhouse (``[plant] model = "greenlight"``) in Greensboro and Bleiswijk, 3
  fitted days and 5 validation days each; the identified and the default model's open-loop validation RMSE.

    python benchmarks/bench_identify.py recovery --cache-dir bench-cache \
        [--out benchmarks/results/identify_recovery.json]
    python benchmarks/bench_identify.py greenlight --cache-dir bench-cache --greenlight-python PY
    python benchmarks/bench_identify.py greenlight ... --model-config floor.toml --params ...,k_floor,T_floor

Prints Markdown tables and writes the figures as JSON.  The time of each ``ghcli identify`` is its wall time as
a subprocess (import, reading, the fit, the validation).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SENSOR_NOISE = "0.2,15,1.5"  # SD of T [K], CO2 [ppm], RH [%]: a greenhouse's aspirated sensors and NDIR CO2
FIT_DAYS = ("2001-04-20", "2001-04-21", "2001-04-22")
VALIDATION_DAYS = ("2001-04-24", "2001-04-25")
GREENLIGHT = {
    "greensboro": (("2001-04-20", "2001-06-25", "2001-09-15"),
                   ("2001-03-05", "2001-05-14", "2001-07-09", "2001-08-31", "2001-10-30")),
    "bleiswijk": (("2009-11-01", "2009-12-01", "2010-01-20"),
                  ("2009-10-20", "2009-11-17", "2009-12-14", "2010-01-10", "2010-02-07")),
}


def cli(*args: str, env: dict | None = None) -> tuple[dict, float]:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "stages.cli", *args, "--json"], capture_output=True, text=True,
                         env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"ghcli {' '.join(args)} failed ({res.returncode}): {res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1]), wall


def machine() -> str:
    from ghcli.bench import machine as cpu

    m = cpu()
    return f"{m['cpu']}, {m['cores']} cores"


def log_days(days: tuple[str, ...], common: list[str], folder: Path) -> list[Path]:
    """One ``plant-sim --controller rules`` file per day (kept if already there: they are the data)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for day in days:
        p = folder / f"{day}.parquet"
        if not p.exists():
            cli("plant-sim", "--date", day, "--controller", "rules", "--sensor-noise", SENSOR_NOISE, *common,
                "--out", str(p))
        out.append(p)
    return out


def identify(data: list[Path], validate: list[Path], common: list[str]) -> tuple[dict, float]:
    args = ["identify"]
    for p in data:
        args += ["--data", str(p)]
    for p in validate:
        args += ["--validate", str(p)]
    return cli(*args, *common)


def true_validation(cfg_path: Path, validate: list[Path], cache: str) -> dict[str, float]:
    """Validation RMSE of the plant's own parameters (the floor: what the RK4 discretisation leaves)."""
    from ghcli.config import load_config
    from ghcli.control import measurements
    from ghcli.plants.drawn import plant_params
    from ghcli.solvers.identify import rmse, simulate

    cfg = load_config([cfg_path])
    true = plant_params(cfg, dt.date.fromisoformat(FIT_DAYS[0]), 0)
    segs = []
    for p in validate:
        segs += measurements.read(str(p), Path(cache), None, cfg.weather.co2_out_ppm, cfg.nmpc.dt)
    return rmse(segs, simulate(cfg, segs, true))


def recovery(args: argparse.Namespace) -> dict:
    from ghcli.config import Config
    from ghcli.plants.drawn import UNCERTAIN, plant_params

    root = Path(args.work) / "recovery"
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in range(1, 6):
        drawn = plant_params(dataclasses.replace(Config(), seed=seed, plant=dataclasses.replace(
            Config().plant, error=0.2)), dt.date.fromisoformat(FIT_DAYS[0]), 0)
        toml = root / f"plant{seed}.toml"
        toml.write_text("[plant]\n" + "".join(f"{n} = {float(getattr(drawn, n))!r}\n" for n in UNCERTAIN))
        common = ["--cache-dir", args.cache_dir, "--config", str(toml)]
        fit = log_days(FIT_DAYS, common, root / f"plant{seed}")
        val = log_days(VALIDATION_DAYS, common, root / f"plant{seed}")
        res, wall = identify(fit, val, ["--cache-dir", args.cache_dir])
        m = res["metrics"]
        truth = true_validation(toml, val, args.cache_dir)
        params = {}
        for name, p in m["params"].items():
            want = getattr(drawn, name)
            params[name] = {**p, "true": want, "rel_err": (p["value"] - want) / want,
                            "z": (p["value"] - want) / p["std"] if p["std"] > 0 else 0.0}
        rows.append({"seed": seed, "wall_s": wall, "solve_s": m["solve_s"], "params": params,
                     "validation": m["validation"], "true_validation": truth, "data_hours": m["data"]["hours"]})
        print(f"plant {seed}: identify {wall:.1f} s, validation T {m['validation']['after']['T']:.3f} K "
              f"(true parameters {truth['T']:.3f})", file=sys.stderr, flush=True)
    return {"experiment": "recovery", "machine": machine(), "plants": rows}


def greenlight(args: argparse.Namespace) -> dict:
    root = Path(args.work) / "greenlight"
    root.mkdir(parents=True, exist_ok=True)
    toml = root / "gl.toml"
    toml.write_text(f"[plant]\nmodel = \"greenlight\"\ngreenlight_python = {json.dumps(args.greenlight_python)}\n")
    out = []
    for record, (fit_days, val_days) in GREENLIGHT.items():
        common = ["--cache-dir", args.cache_dir, "--weather", record]
        fit = log_days(fit_days, [*common, "--config", str(toml)], root / record)
        val = log_days(val_days, [*common, "--config", str(toml)], root / record)
        extra = ["--config", args.model_config] if args.model_config else []
        extra += ["--params", args.params] if args.params else []
        label = Path(args.model_config).stem if args.model_config else "default"
        res, wall = identify(fit, val, [*common, *extra, "--write", str(root / f"{record}-{label}.toml")])
        m = res["metrics"]
        out.append({"record": record, "model": label, "wall_s": wall, "params": m["params"], "fit_rmse": m["fit_rmse"],
                    "validation": m["validation"]})
        v = m["validation"]
        print(f"{record}: identify {wall:.1f} s; validation T {v['before']['T']:.2f} -> {v['after']['T']:.2f} K, "
              f"RH {v['before']['RH']:.1f} -> {v['after']['RH']:.1f} %, C {v['before']['C']:.0f} -> "
              f"{v['after']['C']:.0f} ppm", file=sys.stderr, flush=True)
    return {"experiment": "greenlight", "machine": machine(), "records": out}


def markdown(res: dict) -> str:
    lines = [f"Machine: {res['machine']}.", ""]
    if res["experiment"] == "recovery":
        lines += ["| plant | identified | not identified | worst rel. error | worst error / std | validation T, C, RH "
                  "(identified) | (true parameters) | identify [s] |", "|---|---|---|---|---|---|---|---|"]
        for r in res["plants"]:
            ok = {n: p for n, p in r["params"].items() if p["identified"]}
            no = [n for n, p in r["params"].items() if not p["identified"]]
            worst = max(ok.values(), key=lambda p: abs(p["rel_err"]))
            wz = max(ok.values(), key=lambda p: abs(p["z"]))
            v, t = r["validation"]["after"], r["true_validation"]
            lines.append(f"| {r['seed']} | {len(ok)} | {', '.join(no) or '-'} | {100 * worst['rel_err']:+.2f} % | "
                         f"{wz['z']:+.2f} | {v['T']:.3f} K, {v['C']:.1f} ppm, {v['RH']:.2f} % | {t['T']:.3f} K, "
                         f"{t['C']:.1f} ppm, {t['RH']:.2f} % | {r['wall_s']:.1f} |")
    else:
        lines += ["| record | model | T [K] default -> identified | RH [%] | CO2 [ppm] | hourly restarts T, RH, CO2 | "
                  "identify [s] |", "|---|---|---|---|---|---|---|"]
        for r in res["records"]:
            v, h = r["validation"], r["validation"]["hourly"]
            lines.append(f"| {r['record']} | {r['model']} | {v['before']['T']:.2f} -> {v['after']['T']:.2f} | "
                         f"{v['before']['RH']:.1f} -> {v['after']['RH']:.1f} | "
                         f"{v['before']['C']:.0f} -> {v['after']['C']:.0f} | "
                         f"{h['after']['T']:.2f} K, {h['after']['RH']:.1f} %, {h['after']['C']:.0f} ppm | "
                         f"{r['wall_s']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", choices=("recovery", "greenlight"))
    ap.add_argument("--cache-dir", default="bench-cache")
    ap.add_argument("--work", default="bench-out/identify", help="folder of the logged days and configurations")
    ap.add_argument("--greenlight-python", default=os.environ.get("GHCLI_GREENLIGHT_PYTHON", ""))
    ap.add_argument("--model-config", default=None, help="a model configuration (e.g. flagged terms) to fit with")
    ap.add_argument("--params", default=None, help="the parameters to fit (default: identify.params)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.experiment == "greenlight" and not args.greenlight_python:
        raise SystemExit("--greenlight-python: GreenLight's virtual environment's python is needed")
    res = recovery(args) if args.experiment == "recovery" else greenlight(args)
    print(markdown(res))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
