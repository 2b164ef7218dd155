"""Write a real EnergyPlus EPW file (the full 35-field format) from a canonical hourly table, for tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

HEADER = """LOCATION,Greensboro Piedmont Triad Intl,NC,USA,TMY3,723170,36.10,-79.95,-5.0,273.0
DESIGN CONDITIONS,0
TYPICAL/EXTREME PERIODS,0
GROUND TEMPERATURES,0
HOLIDAYS/DAYLIGHT SAVINGS,No,0,0,0
COMMENTS 1,Written by the ghcli test suite from the bundled TMY3 record
COMMENTS 2,
DATA PERIODS,1,1,Data,Sunday, 1/ 1,12/31
"""


def write_epw(df: pd.DataFrame, path: Path) -> Path:
    """``df``: hourly rows with time (mid-interval), T_out, RH_out, Q_rad."""
    lines = [HEADER.rstrip("\n")]
    for _, r in df.iterrows():
        t = r["time"] + pd.Timedelta(minutes=30)
        hour = t.hour if t.hour != 0 else 24
        day = t if t.hour != 0 else t - pd.Timedelta(days=1)
        dew = r["T_out"] - (100 - r["RH_out"]) / 5
        fields = [1988, day.month, day.day, hour, 60, "?9?9?9?9E0?9?9?9?9?9?9?9?9?9?9?9?9?9?9?9*9*9?9?9?9",
                  f"{r['T_out']:.1f}", f"{dew:.1f}", f"{np.clip(r['RH_out'], 0, 100):.0f}", 99300, 0, 1415, 300,
                  f"{r['Q_rad']:.0f}", 0, 0, 0, 0, 0, 0, 200, 2.0, 5, 5, 16.1, 1370, 9, 999999999, 0, 0.1, 0, 88,
                  0.2, 0, 0]
        lines.append(",".join(str(f) for f in fields))
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)
