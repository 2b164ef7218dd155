"""Configuration: frozen dataclasses with units, defaults in code, TOML overrides.

Every field carries ``metadata`` with its unit, and model parameters also carry the
source and confidence from the project's model reference (E exact, R related model,
A assumption).  The effective configuration is serialised canonically and enters every
cache key, so any change to any field is a cache miss.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ghcli.errors import GhcliError

_NO_LEGACY = object()


def par(value: Any, unit: str, source: str = "", conf: str = "", *, lo: float | None = None, hi: float | None = None,
        lo_open: bool = False, hi_open: bool = False, legacy: Any = _NO_LEGACY,
        choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with unit, source and confidence metadata and its admissible range.

    ``lo``/``hi`` bound every number of the field (each entry of a tuple); ``lo_open`` and
    ``hi_open`` make the bound strict.  Floats must also be finite.  The range is checked
    whenever a configuration is made (defaults, TOML, command-line options alike).
    ``legacy`` marks a field added after artifacts were keyed: at that value (the behaviour the
    code had before the field existed, whatever the default is now) it stays out of cache keys
    (``Config.key_dict``), so existing artifacts keep their keys; any other value enters them.
    ``choices`` lists the allowed values of a string field.
    """
    return field(default=value, metadata={"unit": unit, "source": source, "conf": conf, "lo": lo, "hi": hi,
                                          "lo_open": lo_open, "hi_open": hi_open, "legacy": legacy,
                                          "choices": choices})


POS = {"lo": 0.0, "lo_open": True}  # > 0
NONNEG = {"lo": 0.0}  # >= 0
FRAC = {"lo": 0.0, "hi": 1.0}  # [0, 1]


@dataclass(frozen=True)
class GreenhouseParams:
    """Greenhouse climate and tomato crop parameters (per m² of floor unless noted)."""

    k_A_gh: float = par(1000.0, "m2", "floor area: a research compartment, EUR of the paper's order (docs/model.md, Scale)", "A", **POS, hi=1e7)
    h_gh: float = par(4.2, "m", "mean height k_V,gh/k_A,gh, Vanthoor 2011 hGh", "R", **POS, hi=50.0)
    k_A: float = par(1.29, "-", "cover/floor area, Vanthoor aCov/aFlr", "R", lo=1.0, hi=5.0)
    k_A_s_frac: float = par(1.0, "-", "cultivated area k_A,s as a fraction of k_A,gh", "A", lo=0.0, lo_open=True, hi=1.0)
    k_C_gh: float = par(7.4e4, "J m-2 K-1", "effective heat capacity: sum of Vanthoor 2011 capacities of air, canopy, cover, pipes and "
                        "2 cm of floor (docs/model.md, Heat capacity)", "R", lo=1e3, hi=1e7)
    k_tot: float = par(0.7, "-", "cover transmittance, Vanthoor 0.85*(1-0.1) less frame/dirt", "A", lo=0.0, lo_open=True, hi=1.0)
    k_c_air: float = par(1000.0, "J kg-1 K-1", "Vanthoor cPAir", "E", **POS)
    k_rho_air: float = par(1.2, "kg m-3", "Vanthoor rhoAir0", "E", **POS)
    k_u_vent: float = par(0.03, "m3 m-2 s-1", "max ventilation, from Vanthoor eq. 8.65", "A", **NONNEG, hi=1.0)
    k_leak: float = par(0.75e-4, "m s-1", "leakage, van Henten c_leak (flag F6)", "R", **NONNEG, hi=0.1)
    k_U: float = par(6.0, "W m-2 K-1", "cover U per cover area, single glass; calibrated to GreenLight (docs/validation.md)", "R", **POS, hi=100.0)
    k_LAI: float = par(3.0, "m2 m-2", "Vanthoor laiMax", "R", **POS, hi=10.0)
    r_b: float = par(275.0, "s m-1", "leaf boundary layer resistance, Vanthoor rB", "R", **POS, hi=1e4)
    k_L: float = par(2450.0, "J g-1", "latent heat of vaporisation, Vanthoor L", "E", **POS)
    P_h_max: float = par(250.0, "W m-2", "max heating power, sized for the hard bound (docs/model.md, Actuator sizing)", "A", **NONNEG, hi=5000.0)
    P_c_max: float = par(700.0, "W m-2", "total (sensible + latent) heat removed at u_Qc = 1, sized for the 30 degC hard bound "
                         "(docs/model.md, Cooler)", "A", **NONNEG, hi=5000.0)
    C_max_area: float = par(5.14e-3, "g m-2 s-1", "CO2 capacity C_max/k_A,gh, Vanthoor phiExtCo2/aFlr", "R", **NONNEG, hi=1.0)
    heater: str = par("heat_pump", "-", "heat_pump (electric, no vapour or CO2) or gas (direct-fired: k_eta vapour, k_eta_co2 CO2; "
                      "docs/model.md, Heating)", "A", choices=("heat_pump", "gas"))
    k_eta: float = par(4.43e-5, "g J-1", "vapour per J from a direct air heater (heater = gas only), Vanthoor etaHeatVap", "E", **NONNEG, hi=1e-3)
    k_eta_co2: float = par(5.7e-5, "g J-1", "CO2 per J from a direct air heater (heater = gas only), Vanthoor etaHeatCO2", "E", **NONNEG, hi=1e-3)
    eta_gas: float = par(0.95, "-", "heat delivered per J of gas (LHV) by a direct air heater (heater = gas only)", "A", **POS, hi=1.0)
    P_v_max: float = par(0.5, "W m-2", "vent motor power", "A", **NONNEG, hi=1000.0)
    k_A_pipe: float = par(2.7, "m2 m-2", "cooling exchanger area", "A", **NONNEG, hi=100.0)
    k_cool: float = par(9.4e-3, "m s-1", "vapour transfer to cooling surface (Lewis analogy)", "A", **NONNEG, hi=1.0)
    T_cool: float = par(12.0, "degC", "cooling-pipe temperature", "A", lo=-20.0, hi=40.0)
    k_cvr: float = par(0.7, "-", "T - T_cvr = k_cvr (T - T_out), from the paper's bracket (docs/model.md, Cover temperature)", "A", lo=0.0, lo_open=True, hi=1.0)
    k_B_CO2: float = par(8.18e-6, "kg (mg CO2)-1", "(30/44) CH2O per CO2 x 0.78 growth conversion (Vanthoor 2011 c_G 0.28) / 0.065 dry-matter content "
                         "(docs/model.md, Crop conversion)", "A", **POS, hi=1e-3)
    R_m25: float = par(0.105, "mg CO2 m-2 s-1", "maintenance of stems and fruit at 25 degC: Vanthoor 2011 cStemM, cFruitM on a standing crop "
                       "(docs/model.md, Crop respiration)", "R", **NONNEG, hi=10.0)
    Q10_m: float = par(2.0, "-", "temperature sensitivity of maintenance respiration (Heuvelink 1996, Vanthoor 2011)", "R", lo=1.0, hi=5.0)
    R_d25: float = par(0.435, "umol CO2 m-2 leaf s-1", "leaf respiration at 25 degC: TOMSIM leaf maintenance (Heuvelink 1996) "
                       "(docs/model.md, Crop respiration)", "R", **NONNEG, hi=10.0)
    Q10_d: float = par(2.0, "-", "temperature sensitivity of leaf respiration (Heuvelink 1996)", "R", lo=1.0, hi=5.0)
    n_co2_sides: float = par(2.0, "-", "leaf sides CO2 enters by: 2, tomato's leaves are amphistomatous, as in the "
                             "transpiration's 2 LAI (docs/model.md, Crop photosynthesis)", "R",
                             lo=1.0, hi=2.0)
    gamma: float = par(1e-4, "-", "smooth-max parameter (paper)", "E", **POS, hi=1.0)
    k_floor: float = par(0.0, "W m-2 K-1", "heat exchange of the air with a floor and structure held at T_floor (0: none, the "
                         "paper's; docs/model.md, Floor exchange)", "A", **NONNEG, hi=100.0, legacy=0.0)
    T_floor: float = par(15.0, "degC", "temperature of the floor and structure the air exchanges heat with (k_floor > 0)", "A",
                         lo=-10.0, hi=40.0, legacy=15.0)


@dataclass(frozen=True)
class Economics:
    """Prices, efficiencies and soft/hard constraint weights."""

    p_E: float = par(0.20, "EUR kWh-1", "electricity price", "A", **NONNEG, hi=100.0)
    p_C: float = par(0.15, "EUR kg-1", "industrial CO2 price", "A", **NONNEG, hi=100.0)
    p_y: float = par(0.90, "EUR kg-1", "tomato selling price (fresh weight)", "A", **NONNEG, hi=1000.0)
    k_B_fruit: float = par(0.65, "-", "fruit fraction of fresh biomass", "A", lo=0.0, lo_open=True, hi=1.0)
    COP_h: float = par(3.5, "-", "heat-pump COP of the semi-closed solar greenhouse (1 = power priced as printed; "
                       "with 1, heating alone exceeds V on most days)", "A", **POS, hi=20.0)
    COP_c: float = par(4.0, "-", "cooling COP (heat pump / aquifer), as COP_h; applies to the total (sensible + latent) load", "A", **POS, hi=20.0)
    p_gas: float = par(0.05, "EUR kWh-1", "gas price per kWh (LHV), used when model.heater = gas", "A", **NONNEG, hi=100.0)
    c_T: float = par(0.05, "EUR m-2 K-1 h-1", "temperature soft-bound penalty", "A", **NONNEG)
    c_C: float = par(1e-4, "EUR m-2 ppm-1 h-1", "CO2 soft-bound penalty", "A", **NONNEG)
    c_RH: float = par(2e-3, "EUR m-2 %-1 h-1", "RH soft-bound penalty", "A", **NONNEG)
    c_hard: float = par(10.0, "EUR m-2 (scaled unit)-1 h-1", "exact-penalty weight on hard-bound slack (per band width)", "A", **NONNEG)


@dataclass(frozen=True)
class Bounds:
    """Soft and hard state bounds on x = [T degC, C ppm, RH %, B kg m-2] (paper, Sec. V)."""

    x_soft_min: tuple[float, ...] = par((18.0, 500.0, 60.0), "[degC, ppm, %]", lo=-50.0, hi=5000.0)
    x_soft_max: tuple[float, ...] = par((26.0, 900.0, 90.0), "[degC, ppm, %]", lo=-50.0, hi=5000.0)
    x_hard_min: tuple[float, ...] = par((14.0, 300.0, 10.0, 0.0), "[degC, ppm, %, kg m-2]", lo=-50.0, hi=5000.0)
    x_hard_max: tuple[float, ...] = par((30.0, 1000.0, 100.0, 100.0), "[degC, ppm, %, kg m-2]", lo=-50.0, hi=5000.0)


@dataclass(frozen=True)
class WeatherConfig:
    """Weather source and forecast-error model."""

    source: str = par("greensboro", "-", "bundled name (greensboro, bleiswijk) or a file path")
    co2_out_ppm: float = par(415.0, "ppm", "outdoor CO2 where the record has none", lo=150.0, hi=5000.0)
    max_gap_s: float = par(3600.0, "s", "longest NaN run or time gap filled by interpolation", **NONNEG, hi=86400.0)
    error_model: str = par("correlated", "-", "correlated (OU process, correlation time error_tau_s) or independent (white noise per "
                           "control step)", "A", choices=("correlated", "independent"))
    error_tau_s: float = par(3600.0, "s", "correlation time of the forecast error (error_model = correlated)", **POS)
    error_T_floor: float = par(5.0, "K", "T_out error scale floor: level * max(|T_out|, floor)", **NONNEG, hi=50.0)


@dataclass(frozen=True)
class PlanConfig:
    """Upper-level economic OCP (paper Sec. III-A)."""

    dt: float = par(300.0, "s", "Delta t_o", **POS, hi=86400.0)
    n_steps: int = par(288, "-", "N_o", lo=1, hi=2880)
    x0: tuple[float, ...] = par((20.0, 600.0, 75.0, 1.0), "[degC, ppm, %, kg m-2]", "documented default initial state")
    discretisation: str = par("collocation", "-", "collocation (Radau, paper) or rk4 (explicit Euler at 300 s diverges, F7)",
                             choices=("collocation", "rk4"))
    collocation_degree: int = par(4, "-", "collocation degree (paper: 4)", lo=1, hi=9)
    n_substeps: int = par(3, "-", "RK4 sub-steps per interval when discretisation = rk4", lo=1, hi=100)
    max_iter: int = par(1000, "-", "IPOPT iterations", lo=1, hi=100000)
    mu_init: float = par(1e-3, "-", "IPOPT initial barrier parameter (docs/experiments.md, planner)", "A", **POS, hi=1e3)
    max_soc: int = par(0, "-", "IPOPT second-order-correction trials (docs/experiments.md, planner)", "A", lo=0, hi=100)
    tol: float = par(1e-6, "-", "IPOPT tolerance", **POS, hi=1.0)
    acceptable_tol: float = par(1e-4, "-", "IPOPT acceptable tolerance (acceptable_iter consecutive iterations)", **POS, hi=1.0)
    acceptable_iter: int = par(15, "-", "IPOPT iterations in a row at the acceptable tolerance before it stops there (IPOPT's "
                               "default; docs/experiments.md)", "A", lo=0, hi=100000, legacy=3)
    soft_penalty: str = par("smooth", "-", "soft-band penalty in the planner: smooth (paper eq. 8) or slack (exact epigraph slacks; "
                            "docs/model.md, Bounds and penalties)", "A", choices=("smooth", "slack"))
    ordering: str = par("qamd", "-", "MUMPS fill-reducing pivot order of IPOPT's linear solves (ICNTL(7)); auto: MUMPS's own "
                        "choice (docs/experiments.md, planner)", "A", legacy="auto",
                        choices=("qamd", "amd", "amf", "pord", "auto"))
    du_weight: float = par(0.5, "EUR per (unit step of u)^2", "input-move regularisation of the plan (not in the paper)", "A", **NONNEG)
    start: str = par("coarse", "-", "cold (states x0 tiled, inputs 0.05) or coarse (the day solved on coarser grids first, "
                     "refined primal-dual; docs/model.md, Planner start)", "A", legacy="cold", choices=("coarse", "cold"))
    coarse_factor: int = par(6, "-", "steps of the full grid per step of the coarse problem when start = coarse "
                             "(6: 48 steps of 30 min); must divide n_steps", lo=2, hi=288, legacy=6)
    mid_factor: int = par(2, "-", "with start = coarse, an intermediate grid this many times coarser than the full one (2: "
                          "144 x 10 min; 1: none); must divide coarse_factor", "A", lo=1, hi=288, legacy=1)


@dataclass(frozen=True)
class NmpcConfig:
    """Lower-level tracking NMPC (paper Sec. III-B)."""

    dt: float = par(60.0, "s", "Delta t_c", **POS, hi=86400.0)
    n_horizon: int = par(5, "-", "N", lo=1, hi=100)
    q: float = par(100.0, "-", "Q = q diag(q_states) on scaled states; P = Q", **NONNEG)
    q_states: tuple[float, ...] = par((1.0, 1.0, 1.0, 1.0), "-", "multipliers of Q and P per state (T, C, RH, B); 0 on RH "
                                      "with c_soft on RH tracks RH to the soft band, not to the plan's reference "
                                      "(docs/model.md, Zone tracking)", **NONNEG, legacy=(1.0, 1.0, 1.0, 1.0))
    r: float = par(1.0, "-", "R = r diag(r_inputs)", **POS)
    r_inputs: tuple[float, ...] = par((1.0, 1.0, 1.0, 1.0), "-", "multipliers of R per input (u_V, u_C, u_Qh, u_Qc); a large "
                                      "one on u_Qc keeps the cooler to the plan's use of it (docs/model.md, Zone tracking)",
                                      **POS, legacy=(1.0, 1.0, 1.0, 1.0))
    x_scale: tuple[float, ...] = par((8.0, 400.0, 30.0, 1.0), "[K, ppm, %, kg m-2]", "state scaling: soft-band widths; B weakly weighted", **POS)
    solver: str = par("sqp", "-", "sqp (sqpmethod+qrqp) or ipopt", choices=("sqp", "ipopt"))
    max_iter: int = par(50, "-", "solver iterations", lo=1, hi=100000)
    accept_small_step: bool = par(False, "-", "take a solve that stopped on a vanishing SQP step at a primal-feasible iterate "
                                  "as solved, not as failed (docs/model.md, Zone tracking)", legacy=False)
    c_hard: float = par(1e4, "-", "exact-penalty weight on scaled hard-bound slack", **NONNEG)
    c_soft: tuple[float, ...] = par((0.0, 0.0, 0.0), "-", "exact-penalty weights on scaled soft-band slack of T, C, RH "
                                    "(0: the paper's NMPC, none built; docs/model.md, The band check)", **NONNEG,
                                    legacy=(0.0, 0.0, 0.0))
    soft_margin: tuple[float, ...] = par((0.0, 0.0, 0.0), "[K, ppm, %]", "the soft band narrowed by this on each side for "
                                         "the NMPC's slacks (c_soft), a back-off for a plant that is not the model "
                                         "(docs/model.md, Zone tracking)", **NONNEG, legacy=(0.0, 0.0, 0.0))
    disturbance: str = par("none", "-", "none, or estimated: an additive disturbance on dT/dt, dC/dt, dRH/dt estimated from the "
                           "one-step prediction error (docs/model.md, Offset-free NMPC)", choices=("none", "estimated"),
                           legacy="none")
    disturbance_tau_s: float = par(300.0, "s", "time constant of the disturbance estimator (docs/model.md, Offset-free NMPC)", "A",
                                   **POS, hi=86400.0, legacy=600.0)
    disturbance_target: str = par("input", "-", "input: u_ref moved to the input that cancels the estimated disturbance "
                                  "(target calculation); none: u_ref as planned (docs/model.md, Offset-free NMPC)", "A",
                                  choices=("none", "input"), legacy="none")


@dataclass(frozen=True)
class DatasetConfig:
    """Closed-loop NMPC labelling (paper Sec. V-A)."""

    months: float = par(8.0, "months", "length of the record to label (30.44 d per month)", **POS, hi=120.0)
    start: str = par("03-01", "MM-DD or YYYY-MM-DD", "first day")
    uncertainty_levels: tuple[float, ...] = par((0.01, 0.1, 0.2, 0.3), "-", "forecast-error levels drawn per day", **FRAC)
    x0_spread: tuple[float, ...] = par((3.0, 150.0, 10.0, 0.0), "[K, ppm, %, kg m-2]", "uniform perturbation of each day's x0", **NONNEG)
    kick_every_s: float = par(14400.0, "s", "period of seeded state kicks", **POS)
    kick_spread: tuple[float, ...] = par((2.0, 100.0, 8.0, 0.0), "[K, ppm, %, kg m-2]", "uniform size of a kick", **NONNEG)
    warmup_s: float = par(3600.0, "s", "samples before this are labelled origin=warmup", **NONNEG)
    steps_per_day: int = par(1440, "-", "closed-loop steps per day (1440 = 24 h at 60 s)", lo=1, hi=86400)


@dataclass(frozen=True)
class TrainConfig:
    """Policy network and its training (paper Sec. IV)."""

    hidden: tuple[int, ...] = par((26, 26, 26, 26, 26), "-", "hidden widths: 5 x 26 = 3,358 params, 13.4 kB fp32", lo=1, hi=4096)
    activation: str = par("relu", "-", "hidden-layer activation", choices=("relu", "tanh", "gelu"))
    schedule: str = par("onecycle", "-", "onecycle (warm-up to lr, cosine down over max_epochs) or plateau (lr cut by lr_factor, early "
                        "stop; docs/experiments.md, training)", "A", choices=("onecycle", "plateau"))
    lr: float = par(5e-3, "-", "Adam learning rate (onecycle: its peak)", **POS, hi=1.0)
    batch_size: int = par(512, "-", "batch size (docs/experiments.md, training)", lo=1, hi=1 << 24)
    max_epochs: int = par(120, "-", "epochs (onecycle: the schedule's length; plateau: the limit)", lo=1, hi=100000)
    patience: int = par(40, "-", "early-stopping patience [epochs] (schedule = plateau)", lo=1)
    lr_patience: int = par(10, "-", "epochs without improvement before the learning rate is reduced (schedule = plateau)", lo=0)
    lr_factor: float = par(0.5, "-", "learning-rate reduction factor on a plateau (schedule = plateau)", lo=0.0, lo_open=True, hi=1.0, hi_open=True)
    val_fraction: float = par(0.2, "-", "fraction of days held out (split by day)", lo=0.0, lo_open=True, hi=1.0, hi_open=True)
    max_bytes: int = par(14000, "B", "memory budget for the search (fp32)", lo=1)
    loss: str = par("applied", "-", "applied: |clip(net, 0, 1) - u| ** loss_power, free beyond a bound the label sits on; mse: "
                  "plain MSE", "A", choices=("applied", "mse"))
    loss_power: float = par(1.5, "-", "exponent p of the applied loss |clip(net, 0, 1) - u_NMPC| ** p and of the epoch criterion; "
                            "2 = squared error (docs/model.md, The network)", "A", lo=1.0, hi=4.0)
    refit_epochs: int = par(60, "-", "epochs of the refit after a DAgger round, continuing from the network that drove; 0 = "
                            "refit from scratch", "A", lo=0, hi=100000)
    refit_lr: float = par(2e-3, "-", "peak learning rate of the continued refit (refit_epochs > 0)", "A", **POS, hi=1.0)
    dagger_rounds: int = par(1, "-", "DAgger rounds: the network drives, the NMPC labels, retrain (0 = plain cloning)", lo=0, hi=20)
    init_seed: int = par(0, "-", "seed of the weights' initialisation and batch order, beside the root seed (the split, "
                         "the dataset and DAgger's days stay): the spread between trainings", legacy=0, lo=0, hi=1 << 31)
    guard_quantile: float = par(0.999, "-", "guard threshold: this quantile of the validation rows' Mahalanobis d2 "
                                "(docs/model.md, The guard)",
                                "A", lo=0.5, hi=1.0)
    guard_box_budget: float = par(0.01, "-", "guard box: the narrowest training-quantile box leaving at most this share of validation "
                                  "rows outside", "A", lo=0.0, hi=0.5)
    dagger_replan_share: float = par(0.0, "-", "share of a DAgger round's days (seeded) that re-plan every dagger_replan_every_s, so "
                                     "the network meets re-planned references (docs/model.md, The network)", "A", legacy=0.0, **FRAC)
    dagger_replan_every_s: float = par(3600.0, "s", "re-planning interval of those days (replan.every_s)", "A", lo=300.0, hi=86400.0)
    dagger_plant_error: float = par(0.0, "-", "plant.error of the random plants DAgger's days run on (per day and round; docs/experiments.md, "
                                    "Training); 0 = the nominal plant",
                                    "A", legacy=0.0, lo=0.0, hi=0.5)
    dagger_fraction: float = par(0.6, "-", "share of the training days (seeded, new each round) the network drives in a DAgger round", "A", lo=0.0, lo_open=True, hi=1.0)


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop comparison (paper Sec. V-B)."""

    days: int = par(10, "-", "number of held-out days", lo=1, hi=366)
    seeds: int = par(1, "-", "noise draws per day", lo=1, hi=1000)
    safety: bool = par(True, "-", "one-step model check before applying the network's u")
    min_input: float = par(0.0, "-", "actuator minimum for both controllers: a command below this fraction is applied as 0; "
                           "0 = raw commands (docs/results.md)", "A", lo=0.0, hi=0.5)
    guard: bool = par(True, "-", "a network step whose w is outside its trained region goes to the NMPC (guard fallback)",
                      legacy=False)
    band: bool = par(False, "-", "a network step whose one-step prediction leaves the soft band (where penalties act) goes "
                     "to the NMPC (band fallback; docs/model.md, The band check)", legacy=False)
    band_eur_h: float = par(0.0, "EUR h-1", "band check: hand over when the predicted next state's soft-band penalty "
                            "(the economics' c_T, c_C, c_RH over the compartment) exceeds this rate", "A", lo=0.0,
                            hi=1e6, legacy=0.0)
    band_c_soft: tuple[float, ...] = par((100.0, 0.0, 15.0), "-", "band check: the fallback NMPC's nmpc.c_soft for T, C, RH "
                                         "(validation days: T 100, RH at its economic ratio 0.15, C 0; docs/model.md, "
                                         "The band check)", "A", **NONNEG, hi=1e8,
                                         legacy=(0.0, 0.0, 0.0))
    offset_free: bool = par(False, "-", "also run the offset-free NMPC (nmpc.disturbance = estimated) beside the plain one",
                            legacy=False)
    controllers: str = par("rules,nmpc,network", "-", "the controllers evaluated, any subset of rules, nmpc, network "
                           "(comma-separated); without network nothing is labelled or trained", legacy="rules,nmpc,network")

    @property
    def controller_set(self) -> tuple[str, ...]:
        """``controllers`` as names, in ``EVALUATED`` order."""
        names = {c.strip() for c in self.controllers.split(",") if c.strip()}
        return tuple(c for c in EVALUATED if c in names)


EVALUATED = ("rules", "nmpc", "network")  # what evaluate.controllers chooses from
# what GreenLight's greenhouse takes from GreenhouseParams (ghcli.plants.factory.greenlight_params)
GREENLIGHT_ACTUATORS = ("P_h_max", "C_max_area", "P_c_max", "T_cool", "k_A_pipe", "k_cool", "k_L", "gamma",
                        "k_c_air", "k_rho_air")


@dataclass(frozen=True)
class PlantConfig:
    """The simulated greenhouse the controllers run on in ``evaluate`` and ``plant-sim``."""

    model: str = par("ghcli", "-", "ghcli: the controllers' own model, integrated by CVODES; greenlight: GreenLight 2.0.5's "
                     "Katzin 2021 greenhouse (docs/greenlight.md)", choices=("ghcli", "greenlight"), legacy="ghcli")
    greenlight_python: str = par("", "-", "interpreter of GreenLight's own environment (it pins numpy < 2); not in any key")
    error: float = par(0.0, "-", "random plants: each day and draw, the uncertain parameters deviate by about this fraction "
                       "(docs/model.md, Plant uncertainty); 0 = the model itself", lo=0.0, hi=0.5, legacy=0.0)
    overrides: tuple = par((), "-", "model parameters of the plant alone, as [plant] NAME = value entries (any [model] name; "
                           "on GreenLight's greenhouse its actuators only)",
                           legacy=())


@dataclass(frozen=True)
class ReplanConfig:
    """Re-planning in the closed loop (not in the paper; ``ghcli.replan``)."""

    every_s: float = par(0.0, "s", "re-solve the rest of the day's OCP from the measured state this often (a multiple of "
                         "plan.dt); 0 = off, the paper's single plan", **NONNEG, hi=86400.0)
    forecast: str = par("persist", "-", "forecast a re-plan uses: persist (the measured error decays as the error model says) or "
                        "none", choices=("persist", "none"))
    min_error: float = par(0.05, "-", "re-plan at a due time only if the measured forecast error |d - f| / s (largest channel) is "
                           "at least this; 0 = always (docs/model.md, Re-planning)", "A", **NONNEG, hi=1.0)
    max_deviation: float = par(0.0, "-", "re-plan at a due time also if T, C or RH is this many nmpc.x_scale widths off "
                               "the tracked reference; 0 = off (docs/model.md, Re-planning)", "A", **NONNEG, hi=10.0,
                               legacy=0.0)


@dataclass(frozen=True)
class IdentifyConfig:
    """``ghcli identify``: the model fitted to a compartment's measurements (docs/identification.md)."""

    params: str = par("k_C_gh,k_U,k_u_vent,k_leak,k_LAI,k_tot,P_h_max,P_c_max,C_max_area", "-", "the [model] parameters fitted, comma-separated")
    segment_s: float = par(3600.0, "s", "length of the shooting windows, each started from its measured state", lo=600.0, hi=86400.0)
    noise: tuple[float, ...] = par((0.2, 15.0, 1.5), "[K, ppm, %]", "measurement noise of T, C, RH: the residuals' weights", **POS)
    prior_sd: float = par(0.5, "-", "relative SD of the prior toward the configured value (weak: a parameter the data cannot see stays)", "A", **POS, hi=10.0)
    identified_ratio: float = par(0.5, "-", "a parameter is identified when its standard error is below this share of its prior's", "A", **POS, hi=1.0)
    min_duration_s: float = par(3600.0, "s", "least measured time an identification takes", lo=60.0, hi=1e7)


@dataclass(frozen=True)
class TuneConfig:
    """The rules' set-points tuned per month by CMA-ES on days the evaluation does not use (``ghcli tune``,
    ``ghcli.evaluation.tuning``): the ``rules`` row of every evaluation; the set-points as written stay ``rules
    (untuned)``."""

    rules: bool = par(True, "-", "tune the rules per month (the rules row); off: the rules as written, no untuned row",
                      legacy=False)
    days: int = par(2, "-", "days of each month the rules are tuned on, spread over it (never an evaluated or test day)",
                    lo=1, hi=31)
    draws: int = par(1, "-", "forecast-error draws per tuning day", lo=1, hi=20)
    uncertainty: float = par(0.01, "-", "forecast error the tuning days are simulated at (the rules see only the actual "
                             "weather)", **NONNEG, hi=1.0)
    popsize: int = par(8, "-", "CMA-ES population: candidate set-points per generation", lo=2, hi=200)
    generations: int = par(4, "-", "CMA-ES generations; the rules as written are the first generation's first candidate",
                           lo=1, hi=1000)
    sigma: float = par(0.25, "-", "CMA-ES initial step, a share of each set-point's range", **POS, hi=1.0)


@dataclass(frozen=True)
class ControlConfig:
    """``ghcli control`` and ``ghcli bridge``: what a running controller trusts (docs/control.md)."""

    command_decimals: int = par(0, "-", "answers' commands rounded to this many decimals (6: to 1e-6); 0: as computed. evaluate "
                                "rounds alike, so it stays the deployed controller", "A", lo=0, hi=12, legacy=0)
    max_jump: tuple[float, ...] = par((5.0, 1500.0, 60.0), "[K, ppm, %] per minute", "T, C, RH moved further since the last plausible "
                                      "measurement: a sensor fault, the last command held (docs/control.md)", "A", **POS)


@dataclass(frozen=True)
class Config:
    """The effective configuration; one root seed."""

    seed: int = par(0, "-", "root seed for every random stream", lo=0, hi=2**32 - 1)
    model: GreenhouseParams = field(default_factory=GreenhouseParams)
    economics: Economics = field(default_factory=Economics)
    bounds: Bounds = field(default_factory=Bounds)
    weather: WeatherConfig = field(default_factory=WeatherConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluate: EvalConfig = field(default_factory=EvalConfig)
    replan: ReplanConfig = field(default_factory=ReplanConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    tune: TuneConfig = field(default_factory=TuneConfig)

    @functools.cached_property
    def _canonical(self) -> str:
        """``to_dict``'s JSON, made once per (frozen) configuration: every stage key reads it, a dataset's
        key through one shard key per day."""
        return json.dumps(dataclasses.asdict(self))

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), the canonical form that enters keys; a fresh copy."""
        return json.loads(self._canonical)

    def section(self, name: str) -> dict[str, Any]:
        """One section as a plain dict."""
        return self.to_dict()[name]

    def key_dict(self) -> dict[str, Any]:
        """``to_dict`` without the fields that sit at their ``legacy`` value or do nothing (the disturbance
        estimator's settings of an NMPC that estimates none, the band check's without the check): what cache
        keys hash; a fresh copy."""
        return json.loads(self._key_canonical)

    @functools.cached_property
    def _key_canonical(self) -> str:
        data = self.to_dict()
        for f in fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                for g in fields(value):
                    if g.metadata.get("legacy", _NO_LEGACY) is not _NO_LEGACY and getattr(value, g.name) == g.metadata["legacy"]:
                        del data[f.name][g.name]
        if self.nmpc.disturbance == "none":  # they act on the offset-free NMPC alone (evaluate's key adds them)
            for name in ("disturbance_tau_s", "disturbance_target"):
                data["nmpc"].pop(name, None)
        if not self.tune.rules:  # the tuning's settings do nothing without it
            data["tune"] = {}
        if not self.evaluate.band:  # the band check's settings do nothing without it
            for name in ("band_eur_h", "band_c_soft"):
                data["evaluate"].pop(name, None)
        return json.dumps(data)


def _choices() -> dict[tuple[str, str], tuple[str, ...]]:
    """The allowed values of every string field, as declared next to it (``par(..., choices=...)``)."""
    out = {}
    for top in fields(Config):
        section = top.default_factory() if top.default_factory is not dataclasses.MISSING else None
        for f in fields(section) if dataclasses.is_dataclass(section) else ():
            if f.metadata.get("choices"):
                out[(top.name, f.name)] = tuple(f.metadata["choices"])
    return out


_CHOICES = _choices()


_VARIABLE_LENGTH = {("dataset", "uncertainty_levels"), ("train", "hidden")}


def _coerce(section: str, name: str, default: Any, value: Any) -> Any:
    where = f"{section}.{name}" if section else name
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise GhcliError(f"config: {where} must be true or false, got {value!r}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if not isinstance(value, int) or isinstance(value, bool):
            raise GhcliError(f"config: {where} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise GhcliError(f"config: {where} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise GhcliError(f"config: {where} must be a string, got {value!r}")
        allowed = _CHOICES.get((section, name))
        if allowed and value not in allowed:
            raise GhcliError(f"config: {where} must be one of {sorted(allowed)}, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise GhcliError(f"config: {where} must be a list of numbers, got {value!r}")
        if (section, name) not in _VARIABLE_LENGTH and len(value) != len(default):
            raise GhcliError(f"config: {where} must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_coerce(section, name, default[0] if default else 0.0, v) for v in value)
    raise GhcliError(f"config: {where} has an unsupported type")


def _range_problem(value: Any, meta: dict[str, Any]) -> str | None:
    """Why ``value`` (a number or a tuple of numbers) is outside the field's range, or None."""
    values = value if isinstance(value, tuple) else (value,)
    lo, hi = meta.get("lo"), meta.get("hi")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if isinstance(v, float) and not math.isfinite(v):
            return f"must be a finite number, got {v!r}"
        if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
            break
        if hi is not None and (v > hi or (meta.get("hi_open") and v == hi)):
            break
    else:
        return None
    left = "(" if meta.get("lo_open") else "["
    right = ")" if meta.get("hi_open") else "]"
    span = f"{left}{'-inf' if lo is None else _num(lo)}, {'inf' if hi is None else _num(hi)}{right}"
    return f"must lie in {span}, got {list(value) if isinstance(value, tuple) else value!r}"


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


def _check_fields(obj: Any, prefix: str) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        where = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            _check_fields(value, f"{f.name}.")
            continue
        problem = _range_problem(value, dict(f.metadata))
        if problem:
            raise GhcliError(f"config: {where} {problem}")


def _validate(cfg: Config) -> None:
    """Every field's own range, then the relations between fields."""
    _check_fields(cfg, "")
    b, pc, nc, ds = cfg.bounds, cfg.plan, cfg.nmpc, cfg.dataset
    unknown = {c.strip() for c in cfg.evaluate.controllers.split(",")} - set(EVALUATED) - {""}
    bad = sorted(set(dict(cfg.plant.overrides)) - set(GREENLIGHT_ACTUATORS))  # not GreenLight's actuators
    checks = [
        (86400 % nc.dt == 0, "nmpc.dt must divide a day (86400 s)"),
        (pc.dt % nc.dt == 0, "plan.dt must be a multiple of nmpc.dt"),
        (cfg.replan.every_s % pc.dt == 0, f"replan.every_s must be a multiple of plan.dt ({pc.dt:g} s)"),
        (pc.start == "cold" or pc.n_steps % pc.coarse_factor == 0,
         f"plan.coarse_factor ({pc.coarse_factor}) must divide plan.n_steps ({pc.n_steps}) when plan.start = coarse"),
        (pc.start == "cold" or pc.mid_factor == 1 or (pc.mid_factor < pc.coarse_factor and pc.coarse_factor % pc.mid_factor == 0),
         f"plan.mid_factor ({pc.mid_factor}) must be 1 or divide plan.coarse_factor ({pc.coarse_factor}) and be smaller"),
        (ds.steps_per_day * nc.dt <= 86400, "dataset.steps_per_day * nmpc.dt must not exceed a day (86400 s)"),
        (len(ds.uncertainty_levels) >= 1, "dataset.uncertainty_levels must list at least one level"),
        (len(cfg.train.hidden) >= 1, "train.hidden must list at least one width"),
        (len(nc.c_soft) == 3, f"nmpc.c_soft must list 3 weights (T, C, RH), got {len(nc.c_soft)}"),
        (any(a >= c for a, c in zip(b.x_soft_min, b.x_soft_max, strict=True))  # that error is below
         or all(2 * m < c - a for m, a, c in zip(nc.soft_margin, b.x_soft_min, b.x_soft_max, strict=False)),
         "nmpc.soft_margin: each margin (T, C, RH) must be less than half the soft band's width"),
        (len(cfg.evaluate.band_c_soft) == 3, f"evaluate.band_c_soft must list 3 weights (T, C, RH), got {len(cfg.evaluate.band_c_soft)}"),
        (bool(cfg.weather.source.strip()), "weather.source must not be empty"),
        (not unknown,
         f"evaluate.controllers: unknown controller {', '.join(sorted(unknown))} (use {', '.join(EVALUATED)})"),
        (bool(cfg.evaluate.controller_set), f"evaluate.controllers must name at least one of {', '.join(EVALUATED)}"),
        (all(a < c for a, c in zip(b.x_soft_min, b.x_soft_max, strict=True)), "bounds: x_soft_min must be below x_soft_max"),
        (all(a < c for a, c in zip(b.x_hard_min, b.x_hard_max, strict=True)), "bounds: x_hard_min must be below x_hard_max"),
        (all(h <= s for h, s in zip(b.x_hard_min, b.x_soft_min, strict=False)) and all(s <= h for s, h in zip(b.x_soft_max, b.x_hard_max, strict=False)),  # no soft band on B
         "bounds: the soft band must lie inside the hard box"),
        (b.x_hard_min[1] >= 0 and b.x_hard_min[2] >= 0 and b.x_hard_max[2] <= 100 and b.x_hard_min[3] >= 0,
         "bounds: C >= 0 ppm, 0 <= RH <= 100 % and B >= 0 in the hard box"),
        (all(lo <= v <= hi for v, lo, hi in zip(pc.x0, b.x_hard_min, b.x_hard_max, strict=True)),
         f"plan.x0 {list(pc.x0)} must lie inside the hard box {list(b.x_hard_min)}..{list(b.x_hard_max)}"),
        (cfg.model.k_A_pipe * cfg.model.k_cool == 0 or cfg.model.P_c_max > 0, "model: a cooling exchanger needs P_c_max > 0"),
        (cfg.plant.model == "ghcli" or cfg.plant.error == 0,
         "plant.error applies to plant.model = ghcli (GreenLight's greenhouse is its own)"),
        (cfg.plant.model == "ghcli" or not bad,
         f"[plant] overrides on GreenLight's greenhouse name only its actuators ({', '.join(GREENLIGHT_ACTUATORS)}), "
         f"not {', '.join(bad)}"),
    ]
    for ok, message in checks:
        if not ok:
            raise GhcliError(f"config: {message}")
    parse_start(ds.start)


def parse_start(text: str) -> tuple[int | None, int, int]:
    """dataset.start 'MM-DD' or 'YYYY-MM-DD' as (year or None, month, day); an error names the value."""
    import datetime as _dt

    try:
        if len(text) == 5 and text[2] == "-":
            _dt.date(2001, int(text[:2]), int(text[3:]))
            return None, int(text[:2]), int(text[3:])
        d = _dt.date.fromisoformat(text)
        return d.year, d.month, d.day
    except ValueError:
        raise GhcliError(f"config: dataset.start {text!r} is not a date MM-DD or YYYY-MM-DD") from None


_MODEL_FIELDS = {f.name: f for f in fields(GreenhouseParams)}


def _plant_override(key: str, value: Any) -> Any:
    """A [plant] entry naming a model parameter: the parameter's own type and range apply."""
    f = _MODEL_FIELDS[key]
    out = _coerce("plant", key, f.default, value)
    problem = _range_problem(out, dict(f.metadata))
    if problem:
        raise GhcliError(f"config: plant.{key} {problem}")
    return out


def apply_overrides(cfg: Config, data: dict[str, Any]) -> Config:
    """Return ``cfg`` with the nested ``data`` (as read from TOML) applied; unknown keys are errors."""
    top: dict[str, Any] = {}
    sections = {f.name: f for f in fields(Config)}
    for name, value in data.items():
        if name not in sections:
            raise GhcliError(f"config: unknown key {name!r} (known: {', '.join(sections)})")
        current = getattr(cfg, name)
        if not dataclasses.is_dataclass(current):
            top[name] = _coerce("", name, current, value)
            continue
        if not isinstance(value, dict):
            raise GhcliError(f"config: [{name}] must be a table")
        known = {f.name for f in fields(current)}
        changes = {}
        plant_params = dict(current.overrides) if name == "plant" else {}
        for key, item in value.items():
            if name == "plant" and key not in known and key in _MODEL_FIELDS:  # a model parameter of the plant alone
                plant_params[key] = _plant_override(key, item)
                continue
            if name == "plant" and key == "overrides":  # the same as a table: overrides = {k_U = 7.2}
                if not isinstance(item, dict):
                    raise GhcliError("config: plant.overrides must be a table of model parameters, e.g. {k_U = 7.2}")
                for k, v in item.items():
                    if k not in _MODEL_FIELDS:
                        raise GhcliError(f"config: plant.overrides.{k} is not a model parameter")
                    plant_params[k] = _plant_override(k, v)
                continue
            if key not in known:
                raise GhcliError(f"config: unknown key {name}.{key}")
            changes[key] = _coerce(name, key, getattr(current, key), item)
        if name == "plant" and plant_params:
            changes["overrides"] = tuple(sorted(plant_params.items()))
        top[name] = dataclasses.replace(current, **changes)
    out = dataclasses.replace(cfg, **top)
    _validate(out)
    return out


def _read_toml(path: Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        raise GhcliError(f"config: {path} is a directory, not a TOML file")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GhcliError(f"config: file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GhcliError(f"config: cannot read {path} as UTF-8 text ({type(exc).__name__})") from None
    except tomllib.TOMLDecodeError as exc:
        raise GhcliError(f"config: {path} is not valid TOML ({exc})") from None


def load_config(paths: Path | str | list[Path | str] | tuple | None,
                options: dict[str, tuple[str, Any]] | None = None) -> Config:
    """Defaults, overridden by the TOML files ``paths`` in order (a later file overrides an earlier one; each is
    checked as it is applied, and an error names its file), then by command-line ``options``.

    ``options`` maps a dotted key (``"dataset.months"``, ``"seed"``) to (option name, value);
    ``None`` values are skipped.  Every value is checked as a TOML value would be, and an error
    names the option that carried it.
    """
    cfg = Config()
    files = [] if paths is None else [paths] if isinstance(paths, (str, Path)) else list(paths)
    for path in files:
        data = _read_toml(Path(path))
        try:
            cfg = apply_overrides(cfg, data)
        except GhcliError as exc:
            raise GhcliError(f"{str(exc)} (in {path})" if len(files) > 1 else str(exc)) from None
    for dotted, (option, value) in (options or {}).items():
        if value is None:
            continue
        section, _, name = dotted.rpartition(".")
        data = {section: {name: value}} if section else {name: value}
        try:
            cfg = apply_overrides(cfg, data)
        except GhcliError as exc:
            raise GhcliError(f"{option} {value!r}: {str(exc).removeprefix('config: ')}") from None
    return cfg


def describe(cfg: Config) -> list[tuple[str, str, str, str]]:
    """Rows of (key, value, unit, source) for ``ghcli config show``."""
    rows = []
    for top in fields(cfg):
        value = getattr(cfg, top.name)
        if not dataclasses.is_dataclass(value):
            rows.append((top.name, repr(value), top.metadata.get("unit", ""), top.metadata.get("source", "")))
            continue
        for f in fields(value):
            src = f.metadata.get("source", "")
            conf = f.metadata.get("conf", "")
            unit = " | ".join(f.metadata["choices"]) if f.metadata.get("choices") else f.metadata.get("unit", "")
            rows.append((f"{top.name}.{f.name}", repr(getattr(value, f.name)), unit, f"{src} [{conf}]" if conf else src))
    return rows
