"""GreenLight's greenhouse (Katzin 2021, on Vanthoor 2011) as ghcli's plant: ``[plant] model = "greenlight"``.

GreenLight 2.0.5 turns its JSON model description into one Python assignment per variable; it runs in
its own interpreter (``plant.greenlight_python``: it pins numpy < 2), once per set of modifications, to
export them (``ghcli/data/greenlight_export.py``; cached in the store under ``greenlight/``).  Here they
are evaluated on CasADi symbols, which gives GreenLight's right-hand side as one CasADi function with
exact derivatives, integrated by CVODES over each control interval (docs/greenlight.md).  Its controls
(``uBoil``, ``uRoof``, ``uExtCo2``, ``uMechCool``) are replaced by ghcli's command; its own climate
controller is not used.  Lamps and screens stay off.

Mapping (every quantity per m2 of floor):

  u_V  -> uRoof      roof vent opening [-]
  u_C  -> uExtCo2    CO2 valve [-]; phiExtCo2 = C_max_area x floor area (the same kg per hour)
  u_Qh -> uBoil      boiler into the heating pipes [-]; pBoil = P_h_max x floor area (the same heat)
  u_Qc -> uMechCool  mechanical cooling [-]; copMechCool = COP_c, pMechCool = P_c_max / COP_c x floor
                     area, tMechCool = T_cool (the same total heat removal and electricity), the command
                     scaled by what the coil can take up from GreenLight's air at the interval's start
                     (``ghcli.model.greenhouse.cooler_heat``): Vanthoor's cooler removes u COP P at any air
                     temperature above the coil's, and is singular at it
  d    -> tOut, vpOut (from H_out), co2Out (from C_out), iGlob (Q_rad); tSky by Swinbank's clear-sky
          formula, wind 2 m s-1, tSoOut the record's mean air temperature (a record has none of them)
  x    <- [tAir degC, co2InPpm ppm, rhIn %, B]: B = B_0 + net CH2O gain / (1e6 x dm_content) [kg m-2],
          the net gain being GreenLight's net assimilation less growth and maintenance respiration
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ghcli.datafiles import data_file
from ghcli.errors import GhcliError

EXPORTER = data_file("greenlight_export.py")
GREENLIGHT_VERSION = "2.0.5"  # the GreenLight the mapping below is written for
CONTROLS = ("uRoof", "uExtCo2", "uBoil", "uMechCool")  # in the order of ghcli's u
DM_CONTENT = 0.065  # dry-matter content of fresh tomato: B's unit (docs/model.md, Crop conversion)
# GreenLight's crop started mature (LAI 2.9 = ghcli's k_LAI 3 less GreenLight's harvest margin, stems and
# fruit as ghcli's standing crop of maintenance respiration, docs/model.md, Crop respiration)
CROP_INIT = {"cLeaf": 2.9 / 2.66e-5, "cStem": 2.5e5, "cFruit": 3.5e5, "cBuf": 1.0e3, "tCanSum": 2000.0}
# quadratures over each interval: heat into the pipes [J m-2], CO2 injected [mg m-2], net CH2O gain
# [mg m-2], transpiration [kg m-2], cooling electricity [J m-2]
QUADRATURES = ("heat_J", "co2_mg", "ch2o_mg", "transpiration_kg", "cool_el_J")


def plant_mods(p: Any, e: Any) -> list[dict]:
    """GreenLight modifications of the plant: ghcli's actuator capacities (model params ``p``, economics
    ``e``), lamps and screens off, the mature crop.  [GreenLight's units: W, mg s-1, degC]"""
    a_flr = 4e4  # GreenLight's Katzin 2021 floor area [m2]; capacities are scaled by it
    defs = {"thetaLampMax": "0", "thetaIntLampMax": "0", "thScrSpDay": "-100", "thScrSpNight": "-100",
            "pBoil": repr(p.P_h_max * a_flr), "phiExtCo2": repr(p.C_max_area * 1e3 * a_flr),
            "copMechCool": repr(e.COP_c), "pMechCool": repr(p.P_c_max / e.COP_c * a_flr),
            "tMechCool": repr(p.T_cool), "aFlr": repr(a_flr)}
    return [{k: {"definition": v} for k, v in defs.items()}, {k: {"init": repr(v)} for k, v in CROP_INIT.items()}]


def model_key(mods: list[dict]) -> str:
    """The exported model's identity: GreenLight's version, the modifications and the exporter."""
    return hashlib.sha256(json.dumps([GREENLIGHT_VERSION, mods, EXPORTER.read_bytes().hex()]).encode()).hexdigest()


def export(python: str, mods: list[dict], cache_dir: Path) -> dict:
    """GreenLight's model with ``mods``, exported by its own interpreter ``python``; cached by ``model_key``."""
    path = cache_dir / f"katzin2021-{model_key(mods)[:16]}.json"
    if path.exists():
        return json.loads(path.read_text())
    if not python or not Path(python).exists():
        raise GhcliError(f"plant.greenlight_python: {python or '(not set)'} is not an interpreter with greenlight "
                         "2.0.5 (python -m venv ~/glenv && ~/glenv/bin/pip install greenlight==2.0.5)")
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    spec = path.with_suffix(f".{os.getpid()}.spec")
    spec.write_text(json.dumps({"mods": mods, "out": str(tmp)}))
    try:
        run = subprocess.run([python, str(EXPORTER), str(spec)], capture_output=True, text=True)
        if run.returncode != 0:
            last = (run.stderr.strip().splitlines() or ["no output"])[-1]
            raise GhcliError(f"plant.greenlight_python: GreenLight's export failed: {last}")
        found = json.loads(tmp.read_text()).get("greenlight_version")
        if found != GREENLIGHT_VERSION:
            raise GhcliError(f"plant.greenlight_python: {python} has GreenLight {found}; the plant is built for "
                             f"GreenLight {GREENLIGHT_VERSION}")
        os.replace(tmp, path)
    finally:
        spec.unlink(missing_ok=True)
        tmp.unlink(missing_ok=True)
    return json.loads(path.read_text())


class _CasadiNumpy:
    """The numpy functions GreenLight's assignments use, on CasADi symbols.  ``abs`` is sqrt(v^2 + 1e-24)
    (1e-12 from |v|) so that |v|^0.33 v has a finite derivative at v = 0; ``exp`` is capped at exp(700),
    where numpy overflows to inf (GreenLight's logistic switches then give their limit)."""

    pi = np.pi

    @staticmethod
    def exp(v: Any) -> Any:
        return ca.exp(ca.fmin(v, 700.0))

    @staticmethod
    def abs(v: Any) -> Any:
        return ca.sqrt(v * v + 1e-24)

    log, sqrt, cos, sin = staticmethod(ca.log), staticmethod(ca.sqrt), staticmethod(ca.cos), staticmethod(ca.sin)
    mod, logical_and, logical_or = staticmethod(ca.fmod), staticmethod(ca.logic_and), staticmethod(ca.logic_or)


@dataclass
class GreenLightModel:
    """GreenLight's right-hand side on CasADi symbols: y (states), w (weather inputs), u (ghcli's command)."""

    export: dict
    y: ca.SX
    w: ca.SX
    u: ca.SX
    dy: ca.SX
    aux: dict[str, ca.SX]

    @property
    def states(self) -> list[str]:
        return self.export["states"]

    @property
    def inputs(self) -> list[str]:
        return self.export["inputs"]

    def index(self, state: str) -> int:
        return self.export["states"].index(state)


def build_model(export_: dict, replace_controls: bool = True) -> GreenLightModel:
    """Evaluate GreenLight's assignments on symbols; with ``replace_controls`` its four controls are u."""
    ny, nw, aux_names = len(export_["states"]), len(export_["inputs"]), export_["aux"]
    y, w, u = ca.SX.sym("y", ny), ca.SX.sym("w", nw), ca.SX.sym("u", 4)
    a: list[Any] = [ca.SX(0)] * len(aux_names)
    dy: list[Any] = [ca.SX(0)] * ny
    yl = [y[i] for i in range(ny)]
    d = [ca.SX(0), *[w[i] for i in range(nw)]]  # d[0] is GreenLight's time, which its equations do not use
    control_at = {aux_names.index(c): j for j, c in enumerate(CONTROLS)} if replace_controls else {}
    ns = {"np": _CasadiNumpy, "a": a, "dy": dy, "y": yl, "d": d, "u": u}
    for i, cmd in enumerate(export_["commands"]):
        if i in control_at:
            a[i] = u[control_at[i]]
            continue
        exec(cmd, ns)  # GreenLight's own model assignments, exported by its own interpreter
    aux = {name: a[i] for i, name in enumerate(aux_names)}
    return GreenLightModel(export_, y, w, u, ca.vertcat(*dy), aux)


def weather_inputs(d: np.ndarray, day_rad_MJ: float, t_soil: float, elevation_m: float = 0.0) -> np.ndarray:
    """GreenLight's inputs from ghcli's weather d = [T_out degC, C_out ppm, H_out g m-3, Q_rad W m-2].

    tOut [degC], vpOut [Pa] (ideal gas, 2.1668 g K J-1), co2Out [mg m-3] at T_out and 101325 Pa, wind
    2 m s-1, tSky [degC] by Swinbank's clear-sky 0.0552 T^1.5, tSoOut [degC], iGlob [W m-2], dayRadSum
    [MJ m-2 d-1], isDay, isDaySmooth [-] and hElevation [m] in GreenLight's input order.
    """
    T, C, H, Q = (float(v) for v in d)
    TK = T + 273.15
    is_day = 1.0 if Q > 0 else 0.0
    return np.array([T, H * TK / 2.1668, C * 1e-6 * 101325 * 44.01 / (8.314 * TK) * 1000, 2.0,
                     0.0552 * TK**1.5 - 273.15, t_soil, Q, day_rad_MJ, is_day, is_day, elevation_m])


class GreenLightPlant:
    """GreenLight's greenhouse, advanced one control interval ``dt_s`` [s] at a time by CVODES.

    Stateful: ``start`` sets GreenLight's full state (28 states) for a day, ``step`` applies one command
    under one weather sample (both held over the interval) and returns the measured x (4,).  ``totals``
    accumulates GreenLight's own energy, CO2, crop and water figures since ``start``.
    """

    def __init__(self, export_: dict, dt_s: float, params: Any, B0: float = 1.0, rtol: float = 1e-6,
                 atol: float = 1e-3) -> None:
        m = build_model(export_)
        self.params = params  # ghcli's GreenhouseParams: the cooler's coil (``cooler_heat``)
        self.model, self.dt, self.B0 = m, float(dt_s), float(B0)
        aux = m.aux
        quad = ca.vertcat(aux["hBoilPipe"], aux["mcExtAir"], aux["mcAirBuf"] - aux["mcBufAir"] - aux["mcOrgAir"],
                          aux["mvCanAir"], m.u[3] * aux["pMechCool"] / aux["aFlr"])
        p = ca.vertcat(m.u, m.w)
        opts = {"reltol": rtol, "abstol": atol, "max_num_steps": 50000}
        self._int = ca.integrator("greenlight", "cvodes", {"x": m.y, "p": p, "ode": m.dy, "quad": quad},
                                  0.0, self.dt, opts)
        self._measure = ca.Function("measure", [m.y], [ca.vertcat(m.y[m.index("tAir")], aux["co2InPpm"], aux["rhIn"])])
        self._air = ca.Function("air", [m.y], [ca.vertcat(m.y[m.index("tAir")], m.y[m.index("vpAir")])])
        self.nw = len(m.inputs)
        self.y = np.array([export_["init"][k] for k in m.states], float)
        self.ch2o_mg = 0.0
        self.totals = dict.fromkeys(QUADRATURES, 0.0)
        self.t_soil, self.day_rad_MJ = 10.0, 0.0
        self._spun: dict[dt.date, np.ndarray] = {}

    def start(self, rec: Any, date: dt.date, x0: np.ndarray,
              spin_up: Callable[[np.ndarray, float], np.ndarray]) -> np.ndarray:
        """GreenLight's state at midnight of ``date`` after a spin-up day: the day before (the day itself at
        the record's start) under ``spin_up(x, Q_rad) -> u`` (the grower's rules, ``ghcli.control.rules``) on the
        record's weather, from GreenLight's initial state with the mature crop.  The same state for every
        controller and draw of the day; B restarts at ``x0``'s B.  Returns the measured x (4,) the controllers
        start from."""
        from ghcli.weather.records import day_weather

        n = int(round(86400 / self.dt))
        _, d_day = day_weather(rec, date, self.dt, n)
        self.t_soil = float(np.mean(rec.data["T_out"]))
        self.day_rad_MJ = float(d_day[:, 3].sum() * self.dt / 1e6)
        if date not in self._spun:
            spin = date - dt.timedelta(days=1) if date > rec.first_day else date
            _, d = day_weather(rec, spin, self.dt, n)
            y0 = np.array([self.model.export["init"][k] for k in self.model.states], float)
            y0[self.model.index("time_state")] = float((spin - dt.date(spin.year, 1, 1)).days)
            x = self.set_state(y0)
            day_rad = self.day_rad_MJ
            self.day_rad_MJ = float(d[:, 3].sum() * self.dt / 1e6)
            for k in range(n):
                x = self.step(x, spin_up(x, d[k, 3]), d[k])
            self.day_rad_MJ = day_rad
            self._spun[date] = self.y.copy()
        return self.set_state(self._spun[date], B0=float(x0[3]))

    def set_state(self, y: np.ndarray, B0: float | None = None) -> np.ndarray:
        """Restart from GreenLight's state ``y``; B counts from ``B0`` again.  Returns the measured x."""
        self.y = np.asarray(y, float).copy()
        if B0 is not None:
            self.B0 = float(B0)
        self.ch2o_mg = 0.0
        self.totals = dict.fromkeys(QUADRATURES, 0.0)
        return self.measure()

    def measure(self) -> np.ndarray:
        """x = [T degC, C ppm, RH %, B kg m-2] of GreenLight's state."""
        tcr = np.asarray(self._measure(self.y)).ravel()
        return np.array([tcr[0], tcr[1], tcr[2], self.B0 + self.ch2o_mg / (1e6 * DM_CONTENT)])

    def actuators(self, u: np.ndarray) -> np.ndarray:
        """GreenLight's [uRoof, uExtCo2, uBoil, uMechCool] [-] for ghcli's command u (4,) in the current state."""
        from ghcli.model.greenhouse import cooler_heat

        a = np.clip(np.asarray(u, float), 0.0, 1.0)
        if a[3] > 0:
            T, vp = (float(v) for v in np.asarray(self._air(self.y)).ravel())
            sens, lat = cooler_heat(T, vp * 2.1668 / (T + 273.15), a[3], self.params)
            a[3] = min(a[3], float(sens + lat) / self.params.P_c_max)
        return a

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Advance ``dt`` under command u (4,) [-] and weather d (4,); ``x`` (ghcli's state) is not read."""
        w = weather_inputs(d, self.day_rad_MJ, self.t_soil)
        out = self._int(x0=self.y, p=np.concatenate([self.actuators(u), w]))
        y = np.asarray(out["xf"]).ravel()
        if not np.all(np.isfinite(y)):
            raise RuntimeError("plant: GreenLight's integration failed")
        q = np.asarray(out["qf"]).ravel()
        self.y = y
        for name, v in zip(QUADRATURES, q, strict=True):
            self.totals[name] += float(v)
        self.ch2o_mg += float(q[2])
        return self.measure()
