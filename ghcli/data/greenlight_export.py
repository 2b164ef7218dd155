"""Export GreenLight 2.0.5's Katzin 2021 greenhouse as its right-hand side, for ghcli's GreenLight plant.

Runs in GreenLight's own interpreter (``plant.greenlight_python``; GreenLight pins numpy < 2) and imports
nothing from ghcli.  GreenLight parses its JSON model description into one Python assignment per model
variable (``a[i] = ...``) and one per state derivative (``dy[j] = ...``), in an order in which each can be
evaluated; this script loads the model once, with the given modifications, and writes those
assignments with the names of the states, inputs and auxiliary variables, and the initial state:

    python greenlight_export.py SPEC.json     SPEC: {"mods": [GreenLight modification dicts], "out": path}

ghcli rebuilds the right-hand side from them in CasADi (``ghcli.greenlight``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
from importlib import metadata, resources

WEATHER_COLUMNS = ["Time", "tOut", "vpOut", "co2Out", "wind", "tSky", "tSoOut", "iGlob", "dayRadSum", "isDay",
                   "isDaySmooth", "hElevation"]
WEATHER_UNITS = ["s", "°C", "Pa", "mg m**-3", "m s**-1", "°C", "°C", "W m**-2", "MJ m**-2", "-", "-",
                 "m above sea level"]


def main(spec_path: str) -> None:
    with open(spec_path, encoding="utf-8") as f:
        spec = json.load(f)
    from greenlight import GreenLight

    models = str(resources.files("greenlight") / "models")
    with tempfile.TemporaryDirectory() as tmp:
        weather = os.path.join(tmp, "weather.csv")  # two rows: the inputs are declared by the file's columns
        with open(weather, "w", encoding="utf-8") as f:
            f.write(",".join(WEATHER_COLUMNS) + "\n" + ",".join(WEATHER_COLUMNS) + "\n" + ",".join(WEATHER_UNITS) + "\n")
            f.write("0,10,1000,700,2,0,10,0,0,0,0,0\n86400,10,1000,700,2,0,10,0,0,0,0,0\n")
        prompt = ["katzin_2021/definition/main_katzin_2021.json", weather, *spec["mods"]]
        mdl = GreenLight(base_path=models, input_prompt=prompt, output_path=os.path.join(tmp, "out.csv"))
        with contextlib.redirect_stdout(io.StringIO()):
            mdl.load()
    inputs = [k for k in mdl.input_data.columns if k != "Time"]
    assert inputs == list(mdl.inputs), (inputs, list(mdl.inputs))
    out = {
        "greenlight_version": metadata.version("greenlight"),
        "commands": mdl.commands,
        "states": list(mdl.states),
        "inputs": inputs,
        "aux": [k for k in mdl.solving_order if k not in mdl.inputs],
        "init": {k: float(mdl.init[k]) for k in mdl.states},
    }
    with open(spec["out"], "w", encoding="utf-8") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main(sys.argv[1])
