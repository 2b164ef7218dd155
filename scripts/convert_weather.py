"""Convert the two published weather records into ghcli's package data (Parquet).

Usage:  python scripts/convert_weather.py SRC_DIR
where SRC_DIR holds ``723170TYA.CSV`` (NREL TMY3, Greensboro NC) and
``Bleiswijk_from_20091020.csv`` (GreenLight test data).  Writes canonical tables
(time, T_out degC, C_out ppm, H_out g m-3, Q_rad W m-2, RH_out %) at the native step to
``ghcli/data/weather/``.  Attribution and licences: ``ghcli/data/weather/README.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from ghcli.weather.records import canonicalise, h_from_vp, ppm_from_mgm3, read_tmy3

OUT = Path(__file__).resolve().parents[1] / "ghcli" / "data" / "weather"


def convert_bleiswijk(path: Path) -> pd.DataFrame:
    raw = pd.read_csv(path, skiprows=[1, 2], encoding="latin-1")
    T = raw["tOut"].to_numpy(np.float64)
    return pd.DataFrame({"time": pd.Timestamp("2009-10-20") + pd.to_timedelta(raw["Time"], unit="s"), "T_out": T,
                         "C_out": ppm_from_mgm3(raw["co2Out"].to_numpy(np.float64), T),
                         "H_out": h_from_vp(raw["vpOut"].to_numpy(np.float64), T),
                         "Q_rad": raw["iGlob"].to_numpy(np.float64)})


def main(src: Path) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    records = {
        "greensboro_tmy3.parquet": canonicalise(read_tmy3(src / "723170TYA.CSV", 415.0), "greensboro", True, 3600),
        "bleiswijk_2009.parquet": canonicalise(convert_bleiswijk(src / "Bleiswijk_from_20091020.csv"),
                                               "bleiswijk", False, 3600),
    }
    for name, rec in records.items():
        rec.data.to_parquet(OUT / name, compression="zstd", index=False)
        print(f"{name}: {len(rec.data)} rows, {rec.covered()}, digest {rec.digest[:12]}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
