"""``ghcli bridge opcua`` over a simulated day on loopback: the time of a bridge step (read the measurement
nodes, answer, write the command nodes), as the bridge measures it, and the answer's latency as the stand-in
climate computer (``ghcli plant-sim --opcua``) sees it.

    python benchmarks/bench_bridge.py --cache-dir cache --model KEY [--date 2001-06-15] [--steps 1440]

Prints a Markdown table (docs/control.md) and writes the figures as JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> None:
    from ghcli.bench import machine
    from stages import plant_opcua
    from stages.plant_sim import free_port

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache-dir", required=True)
    ap.add_argument("--model", default=None, help="a trained network; without it the NMPC answers")
    ap.add_argument("--date", default="2001-06-15")
    ap.add_argument("--steps", type=int, default=1440)
    ap.add_argument("--period", type=float, default=0.005, help="the bridge's period [s] (a day at 60 s is 24 h)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    who = ["--model", args.model] if args.model else ["--controller", "nmpc"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        bmap = Path(tmp) / "sim.toml"
        bmap.write_text(plant_opcua.map_text(f"opc.tcp://127.0.0.1:{port}/", period_s=args.period, max_age_s=60.0))
        traj = Path(tmp) / "traj.parquet"
        common = ["--cache-dir", args.cache_dir]
        sim = subprocess.Popen([sys.executable, "-m", "stages.cli", "plant-sim", "--opcua", f"127.0.0.1:{port}",
                                "--date", args.date, "--uncertainty", "0.1", "--steps", str(args.steps), *common,
                                "--out", str(traj), "--json"], stdout=subprocess.PIPE, text=True)
        bridge = subprocess.Popen([sys.executable, "-m", "stages.cli", "bridge", "opcua", "--map", str(bmap), *who,
                                   "--date", args.date, "--wait-for-plans", "--steps", str(args.steps), *common,
                                   "--json"], stdout=subprocess.PIPE, text=True)
        s_out, _ = sim.communicate()
        b_out, _ = bridge.communicate()
        if sim.returncode or bridge.returncode:
            raise SystemExit(f"plant-sim exited {sim.returncode}, bridge {bridge.returncode}")
        b = json.loads(b_out.strip().splitlines()[-1])
        s = json.loads(s_out.strip().splitlines()[-1])
        import pandas as pd

        ms = pd.read_parquet(traj)["latency_ms"].iloc[1:]  # the first waits for the controller's start
        rows.append({"controller": args.model and "network" or "nmpc", "steps": b["answered"],
                     "bridge_step_ms_median": b["step_ms_median"], "bridge_step_ms_p99": b["step_ms_p99"],
                     "bridge_step_ms_max": b["step_ms_max"], "held": b["held"],
                     "climate_computer_ms_median": float(ms.median()), "climate_computer_ms_p99":
                         float(ms.quantile(0.99)), "sources": s["sources"]})
    m = machine()
    res = {"machine": m, "date": args.date, "period_s": args.period, "runs": rows}
    print(f"Machine: {m['cpu']}, {m['cores']} cores.\n")
    print("| controller | steps | bridge step median / p99 / max [ms] | held | seen by the climate computer "
          "median / p99 [ms] |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['controller']} | {r['steps']} | {r['bridge_step_ms_median']:.2f} / {r['bridge_step_ms_p99']:.2f} /"
              f" {r['bridge_step_ms_max']:.2f} | {r['held']} | {r['climate_computer_ms_median']:.2f} / "
              f"{r['climate_computer_ms_p99']:.2f} |")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
