"""Golden closed loop for tests/test_nmpc.py.  Regenerate with:  python -m tests.regen_golden"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd

from ghcli.config import Config
from ghcli.control.day import simulate_day
from ghcli.solvers.factories import planner
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.weather.records import load_weather

GOLDEN = Path(__file__).parent / "data" / "nmpc_golden.parquet"
DATE = dt.date(2001, 7, 15)
STEPS = 40
LEVEL = 0.1


def golden_loop(cfg: Config | None = None) -> pd.DataFrame:
    """40 NMPC steps from the plan's x0 on 15 July (default config, 10 % forecast error, seed 0)."""
    cfg = cfg or Config()
    rec = load_weather("greensboro")
    from ghcli.weather.records import day_weather

    _, d = day_weather(rec, DATE, cfg.plan.dt, cfg.plan.n_steps)
    sol = planner(cfg).solve(np.asarray(cfg.plan.x0, float), d)
    res = simulate_day(cfg, rec, DATE, sol.x, sol.u, TrackingNmpc(cfg), LEVEL, 0, STEPS).result
    df = pd.DataFrame(res.x[1:], columns=["T", "C", "RH", "B"])
    df[["u_V", "u_C", "u_Qh", "u_Qc"]] = res.u
    df["iterations"] = res.info["iterations"]
    return df


if __name__ == "__main__":  # pragma: no cover
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    golden_loop().to_parquet(GOLDEN, index=False)
    print(f"wrote {GOLDEN}")
