"""``ghcli control`` over a full day, measured from the client (``ghcli plant-sim``).

Runs, on one day at one forecast-error level, each as a user would run it:

* network and NMPC over stdio, the network over HTTP (latency of every answer as the client sees it);
* both again with ``--replan-every 3600`` and planning in the background (the slowest answer while the
  worker re-plans);
* the same day through ``ghcli evaluate --date D --replan-every 3600 --model KEY`` and, with answers
  waiting for due plans (``--wait-for-plans``, plant-sim's default), plant-sim's trajectories against
  evaluate's: the largest state difference, relative.

    python benchmarks/bench_control.py --cache-dir cache --model KEY [--date 2001-03-05] [--out bench-out/control.json]

Prints a Markdown table (docs/control.md) and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

STATES = ("T", "C", "RH", "B")


def cli(*args: str) -> dict:
    res = subprocess.run([sys.executable, "-m", "stages.cli", *args, "--json"], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"ghcli {' '.join(args)} failed: {res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def plant_sim(common: list[str], date: str, level: str, who: list[str], out: Path, *extra: str) -> dict:
    return cli("plant-sim", "--date", date, "--uncertainty", level, *who, *common, "--out", str(out), *extra)


def over_http(common: list[str], date: str, level: str, who: list[str], out: Path) -> dict:
    from stages.plant_sim import free_port, wait_for_server

    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", *who, *common, "--date", date,
                               "--wait-for-plans", "--http", f"127.0.0.1:{port}"], stderr=subprocess.PIPE, text=True)
    try:
        wait_for_server(port, server)
        return cli("plant-sim", "--date", date, "--uncertainty", level, "--connect", f"http://127.0.0.1:{port}",
                   *common, "--out", str(out))
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=60)


def difference(evaluated: pd.DataFrame, simulated: Path) -> float:
    got = pd.read_parquet(simulated)
    a = evaluated.sort_values("step")[list(STATES)].to_numpy()
    b = got[list(STATES)].to_numpy()
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--model", required=True, help="train key (or prefix) of the network")
    ap.add_argument("--date", default="2001-03-05")
    ap.add_argument("--uncertainty", default="0.1")
    ap.add_argument("--out", default="bench-out/control.json")
    ap.add_argument("--pace", default="0.05", help="seconds between requests in the background-planning runs")
    a = ap.parse_args()
    common = ["--cache-dir", a.cache_dir]
    net, nmpc = ["--model", a.model], ["--controller", "nmpc"]
    tmp = Path(tempfile.mkdtemp(prefix="bench-control-"))
    rows = {}
    rows["network, stdio"] = plant_sim(common, a.date, a.uncertainty, net, tmp / "net.parquet")
    rows["NMPC, stdio"] = plant_sim(common, a.date, a.uncertainty, nmpc, tmp / "nmpc.parquet")
    rows["network, HTTP"] = over_http(common, a.date, a.uncertainty, net, tmp / "net_http.parquet")
    replan = ["--replan-every", "3600"]
    paced = ["--background-planning", "--pace", a.pace]  # re-plans land while the day runs
    rows["network, stdio, re-planning in the background"] = plant_sim(
        common, a.date, a.uncertainty, [*net, *replan], tmp / "net_bg.parquet", *paced)
    rows["NMPC, stdio, re-planning in the background"] = plant_sim(
        common, a.date, a.uncertainty, [*nmpc, *replan], tmp / "nmpc_bg.parquet", *paced)
    for name, file in (("network, stdio, re-planning in the background", "net_bg.parquet"),
                       ("NMPC, stdio, re-planning in the background", "nmpc_bg.parquet")):
        bg = pd.read_parquet(tmp / file)
        rows[name]["replans_adopted"] = int(bg["plan"].nunique() - 1)
    rows["network, stdio, answers wait for re-plans"] = plant_sim(
        common, a.date, a.uncertainty, [*net, *replan], tmp / "net_wait.parquet")
    rows["NMPC, stdio, answers wait for re-plans"] = plant_sim(
        common, a.date, a.uncertainty, [*nmpc, *replan], tmp / "nmpc_wait.parquet")
    ev = cli("evaluate", "--date", a.date, "--uncertainty", a.uncertainty, "--model", a.model, *replan, *common)
    traj = pd.read_parquet(ev["artifacts"][1])
    pairs = {"network, stdio": ("network", "net.parquet"), "NMPC, stdio": ("nmpc", "nmpc.parquet"),
             "network, HTTP": ("network", "net_http.parquet"),
             "network, stdio, answers wait for re-plans": ("network_replan", "net_wait.parquet"),
             "NMPC, stdio, answers wait for re-plans": ("nmpc_replan", "nmpc_wait.parquet")}
    for name, (controller, file) in pairs.items():
        rows[name]["max_state_difference_rel"] = difference(traj[traj["controller"] == controller], tmp / file)
    from ghcli.bench import machine

    m = machine()
    print(f"ghcli control, one day ({a.date}, {float(a.uncertainty) * 100:g} %), {m['cpu']}, {m['cores']} cores\n")
    print("| run | answers | median [ms] | p99 [ms] | max [ms] | re-plans adopted | largest state difference "
          "to evaluate (relative) |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        diff = r.get("max_state_difference_rel")
        print(
            f"| {name} | {r['steps']} | {r['latency_ms_median']:.2f} | {r['latency_ms_p99']:.2f} | "
            f"{r['latency_ms_max']:.2f} | {r.get('replans_adopted', '-')} | {'-' if diff is None else f'{diff:.1e}'} |"
        )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(
        json.dumps({"machine": m, "date": a.date, "uncertainty": a.uncertainty, "runs": rows}, indent=1)
    )


if __name__ == "__main__":
    main()
