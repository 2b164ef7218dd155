"""Configuration: frozen dataclasses with units, defaults in code, TOML overrides.

Every field carries ``metadata`` with its unit, and model parameters also carry the
source and confidence from the project's model reference (E exact, R related model,
A assumption).  The effective configuration is serialised canonically and enters every
cache key, so any change to any field is a cache miss.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ghcli.errors import GhcliError


def par(value: Any, unit: str, source: str = "", conf: str = "") -> Any:
    """A dataclass field with unit, source and confidence metadata."""
    return field(default=value, metadata={"unit": unit, "source": source, "conf": conf})


@dataclass(frozen=True)
class GreenhouseParams:
    """Greenhouse climate and tomato crop parameters (per m² of floor unless noted)."""

    k_A_gh: float = par(1000.0, "m2", "floor area; chosen so € figures are of the paper's order (model.md 2.6 scale note)", "A")
    h_gh: float = par(4.2, "m", "mean height k_V,gh/k_A,gh, Vanthoor 2011 hGh", "R")
    k_A: float = par(1.29, "-", "cover/floor area, Vanthoor aCov/aFlr", "R")
    k_A_s_frac: float = par(1.0, "-", "cultivated area k_A,s as a fraction of k_A,gh", "A")
    k_C_gh: float = par(3.0e4, "J m-2 K-1", "van Henten 2003 c_cap_q", "R")
    k_tot: float = par(0.7, "-", "cover transmittance, Vanthoor 0.85*(1-0.1) less frame/dirt", "A")
    k_c_air: float = par(1000.0, "J kg-1 K-1", "Vanthoor cPAir", "E")
    k_rho_air: float = par(1.2, "kg m-3", "Vanthoor rhoAir0", "E")
    k_u_vent: float = par(0.03, "m3 m-2 s-1", "max ventilation, from Vanthoor eq. 8.65", "A")
    k_leak: float = par(0.75e-4, "m s-1", "leakage, van Henten c_leak (flag F6)", "R")
    k_U: float = par(4.8, "W m-2 K-1", "cover U per cover area, matches van Henten c_ai_ou", "R")
    k_LAI: float = par(3.0, "m2 m-2", "Vanthoor laiMax", "R")
    r_b: float = par(275.0, "s m-1", "leaf boundary layer resistance, Vanthoor rB", "R")
    k_L: float = par(2450.0, "J g-1", "latent heat of vaporisation, Vanthoor L", "E")
    P_h_max: float = par(250.0, "W m-2", "max heating power, sized for the hard bound (model.md 5)", "A")
    P_c_max: float = par(350.0, "W m-2", "max cooling power, sized for the hard bound (model.md 5)", "A")
    C_max_area: float = par(5.14e-3, "g m-2 s-1", "CO2 capacity C_max/k_A,gh, Vanthoor phiExtCo2/aFlr", "R")
    k_eta: float = par(4.43e-5, "g J-1", "vapour per J from a direct air heater, Vanthoor etaHeatVap", "E")
    P_v_max: float = par(0.5, "W m-2", "vent motor power", "A")
    k_A_pipe: float = par(2.7, "m2 m-2", "cooling exchanger area", "A")
    k_cool: float = par(9.4e-3, "m s-1", "vapour transfer to cooling surface (Lewis analogy)", "A")
    T_cool: float = par(12.0, "degC", "cooling-pipe temperature", "A")
    k_cvr: float = par(0.7, "-", "T - T_cvr = k_cvr (T - T_out), from the paper's bracket (model.md 2.4)", "A")
    k_B_CO2: float = par(7.5e-6, "kg (mg CO2)-1", "fresh biomass per CO2 assimilated", "A")
    gamma: float = par(1e-4, "-", "smooth-max parameter (paper)", "E")


@dataclass(frozen=True)
class Economics:
    """Prices, efficiencies and soft/hard constraint weights."""

    p_E: float = par(0.20, "EUR kWh-1", "electricity price", "A")
    p_C: float = par(0.15, "EUR kg-1", "industrial CO2 price", "A")
    p_y: float = par(0.90, "EUR kg-1", "tomato selling price (fresh weight)", "A")
    k_B_fruit: float = par(0.65, "-", "fruit fraction of fresh biomass", "A")
    COP_h: float = par(3.5, "-", "heat-pump COP of the semi-closed solar greenhouse (1 = power priced as printed; "
                       "with 1, heating alone exceeds V on most days)", "A")
    COP_c: float = par(4.0, "-", "cooling COP (heat pump / aquifer), as COP_h", "A")
    c_T: float = par(0.05, "EUR m-2 K-1 h-1", "temperature soft-bound penalty", "A")
    c_C: float = par(1e-4, "EUR m-2 ppm-1 h-1", "CO2 soft-bound penalty", "A")
    c_RH: float = par(2e-3, "EUR m-2 %-1 h-1", "RH soft-bound penalty", "A")
    c_hard: float = par(10.0, "EUR m-2 (scaled unit)-1 h-1", "exact-penalty weight on hard-bound slack (per band width)", "A")


@dataclass(frozen=True)
class Bounds:
    """Soft and hard state bounds on x = [T degC, C ppm, RH %, B kg m-2] (paper, Sec. V)."""

    x_soft_min: tuple[float, ...] = par((18.0, 500.0, 60.0), "[degC, ppm, %]")
    x_soft_max: tuple[float, ...] = par((26.0, 900.0, 90.0), "[degC, ppm, %]")
    x_hard_min: tuple[float, ...] = par((14.0, 300.0, 10.0, 0.0), "[degC, ppm, %, kg m-2]")
    x_hard_max: tuple[float, ...] = par((30.0, 1000.0, 100.0, 100.0), "[degC, ppm, %, kg m-2]")


@dataclass(frozen=True)
class WeatherConfig:
    """Weather source and forecast-error model."""

    source: str = par("greensboro", "-", "bundled name (greensboro, bleiswijk) or a file path")
    co2_out_ppm: float = par(415.0, "ppm", "outdoor CO2 where the record has none")
    max_gap_s: float = par(3600.0, "s", "longest NaN run or time gap filled by interpolation")
    error_tau_s: float = par(3600.0, "s", "correlation time of the forecast error")
    error_T_floor: float = par(5.0, "K", "T_out error scale floor: level * max(|T_out|, floor)")


@dataclass(frozen=True)
class PlanConfig:
    """Upper-level economic OCP (paper Sec. III-A)."""

    dt: float = par(300.0, "s", "Delta t_o")
    n_steps: int = par(288, "-", "N_o")
    x0: tuple[float, ...] = par((20.0, 600.0, 75.0, 1.0), "[degC, ppm, %, kg m-2]", "documented default initial state")
    discretisation: str = par("collocation", "-", "collocation (Radau, paper) or rk4 (explicit Euler at 300 s diverges, F7)")
    collocation_degree: int = par(4, "-", "collocation degree (paper: 4)")
    n_substeps: int = par(3, "-", "RK4 sub-steps per interval when discretisation = rk4")
    max_iter: int = par(1000, "-", "IPOPT iterations")
    mu_init: float = par(1e-3, "-", "IPOPT initial barrier parameter; with max_soc = 0: 519 iterations on 7 sampled days against 938 with IPOPT's defaults", "A")
    max_soc: int = par(0, "-", "IPOPT second-order-correction trials (IPOPT's 4 cycled near the smoothed soft-bound kinks)", "A")
    tol: float = par(1e-6, "-", "IPOPT tolerance")
    acceptable_tol: float = par(1e-4, "-", "IPOPT acceptable tolerance (3 consecutive iterations)")
    du_weight: float = par(0.5, "EUR per (unit step of u)^2", "input-move regularisation of the plan (not in the paper)", "A")


@dataclass(frozen=True)
class NmpcConfig:
    """Lower-level tracking NMPC (paper Sec. III-B)."""

    dt: float = par(60.0, "s", "Delta t_c")
    n_horizon: int = par(5, "-", "N")
    q: float = par(100.0, "-", "Q = q I on scaled states; P = Q")
    r: float = par(1.0, "-", "R = r I")
    x_scale: tuple[float, ...] = par((8.0, 400.0, 30.0, 1.0), "[K, ppm, %, kg m-2]", "state scaling: soft-band widths; B weakly weighted")
    solver: str = par("sqp", "-", "sqp (sqpmethod+qrqp) or ipopt")
    max_iter: int = par(50, "-", "solver iterations")
    c_hard: float = par(1e4, "-", "exact-penalty weight on scaled hard-bound slack")


@dataclass(frozen=True)
class DatasetConfig:
    """Closed-loop NMPC labelling (paper Sec. V-A)."""

    months: float = par(8.0, "months", "length of the record to label (30.44 d per month)")
    start: str = par("03-01", "MM-DD or YYYY-MM-DD", "first day")
    uncertainty_levels: tuple[float, ...] = par((0.01, 0.1, 0.2, 0.3), "-", "forecast-error levels drawn per day")
    x0_spread: tuple[float, ...] = par((3.0, 150.0, 10.0, 0.0), "[K, ppm, %, kg m-2]", "uniform perturbation of each day's x0")
    kick_every_s: float = par(14400.0, "s", "period of seeded state kicks")
    kick_spread: tuple[float, ...] = par((2.0, 100.0, 8.0, 0.0), "[K, ppm, %, kg m-2]", "uniform size of a kick")
    warmup_s: float = par(3600.0, "s", "samples before this are labelled origin=warmup")
    steps_per_day: int = par(1440, "-", "closed-loop steps per day (1440 = 24 h at 60 s)")


@dataclass(frozen=True)
class TrainConfig:
    """Policy network and its training (paper Sec. IV)."""

    hidden: tuple[int, ...] = par((26, 26, 26, 26, 26), "-", "hidden widths: 5 x 26 = 3,358 params, 13.4 kB fp32")
    activation: str = par("relu", "-", "relu, tanh or gelu")
    lr: float = par(1e-3, "-", "Adam learning rate")
    batch_size: int = par(512, "-", "batch size")
    max_epochs: int = par(400, "-", "epoch limit")
    patience: int = par(40, "-", "early-stopping patience [epochs]")
    lr_patience: int = par(10, "-", "epochs without improvement before the learning rate is reduced")
    lr_factor: float = par(0.5, "-", "learning-rate reduction factor on a plateau")
    val_fraction: float = par(0.2, "-", "fraction of days held out (split by day)")
    max_bytes: int = par(14000, "B", "memory budget for the search (fp32)")
    loss: str = par("applied", "-", "applied: squared error of the clipped input u = clip(net, 0, 1), free beyond a bound the label sits on; mse: plain MSE", "A")
    dagger_rounds: int = par(1, "-", "DAgger rounds: the network drives, the NMPC labels, retrain (0 = plain cloning)")
    dagger_fraction: float = par(0.6, "-", "share of the training days (seeded, new each round) the network drives in a DAgger round; 1.0 took training past 10 min", "A")


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop comparison (paper Sec. V-B)."""

    days: int = par(10, "-", "number of held-out days")
    seeds: int = par(1, "-", "noise draws per day")
    safety: bool = par(True, "-", "one-step model check before applying the network's u")


@dataclass(frozen=True)
class Config:
    """The effective configuration; one root seed."""

    seed: int = par(0, "-", "root seed for every random stream")
    model: GreenhouseParams = field(default_factory=GreenhouseParams)
    economics: Economics = field(default_factory=Economics)
    bounds: Bounds = field(default_factory=Bounds)
    weather: WeatherConfig = field(default_factory=WeatherConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluate: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), the canonical form that enters keys."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def section(self, name: str) -> dict[str, Any]:
        """One section as a plain dict."""
        return self.to_dict()[name]


_CHOICES = {("nmpc", "solver"): {"sqp", "ipopt"}, ("plan", "discretisation"): {"collocation", "rk4"}, ("train", "activation"): {"relu", "tanh", "gelu"},
            ("train", "loss"): {"applied", "mse"}}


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
        if not isinstance(value, list) or (name != "hidden" and len(value) != len(default)):
            raise GhcliError(f"config: {where} must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_coerce(section, name, default[0] if default else 0.0, v) for v in value)
    raise GhcliError(f"config: {where} has an unsupported type")


def _validate(cfg: Config) -> None:
    checks = [
        (cfg.model.k_A_gh > 0 and cfg.model.h_gh > 0, "model.k_A_gh and model.h_gh must be positive"),
        (cfg.plan.dt > 0 and cfg.plan.n_steps > 0, "plan.dt and plan.n_steps must be positive"),
        (cfg.plan.n_substeps >= 1, "plan.n_substeps must be at least 1"),
        (cfg.nmpc.dt > 0 and cfg.nmpc.n_horizon >= 1, "nmpc.dt and nmpc.n_horizon must be positive"),
        (cfg.plan.dt % cfg.nmpc.dt == 0, "plan.dt must be a multiple of nmpc.dt"),
        (cfg.nmpc.r > 0 and cfg.nmpc.q >= 0, "nmpc.r must be > 0 and nmpc.q >= 0 (R > 0, Q >= 0)"),
        (all(s > 0 for s in cfg.nmpc.x_scale), "nmpc.x_scale entries must be positive"),
        (0 < cfg.train.val_fraction < 1, "train.val_fraction must lie in (0, 1)"),
        (0 < cfg.train.dagger_fraction <= 1, "train.dagger_fraction must lie in (0, 1]"),
        (len(cfg.train.hidden) >= 1 and all(h > 0 for h in cfg.train.hidden), "train.hidden must list positive widths"),
        (cfg.dataset.months > 0, "dataset.months must be positive"),
        (all(0 <= v <= 1 for v in cfg.dataset.uncertainty_levels), "dataset.uncertainty_levels must lie in [0, 1]"),
        (1 <= cfg.dataset.steps_per_day <= 1440, "dataset.steps_per_day must lie in [1, 1440]"),
    ]
    lo, hi = cfg.bounds.x_soft_min, cfg.bounds.x_soft_max
    checks.append((all(a < b for a, b in zip(lo, hi, strict=True)), "bounds: x_soft_min must be below x_soft_max"))
    lo, hi = cfg.bounds.x_hard_min, cfg.bounds.x_hard_max
    checks.append((all(a < b for a, b in zip(lo, hi, strict=True)), "bounds: x_hard_min must be below x_hard_max"))
    for ok, message in checks:
        if not ok:
            raise GhcliError(f"config: {message}")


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
        for key, item in value.items():
            if key not in known:
                raise GhcliError(f"config: unknown key {name}.{key}")
            changes[key] = _coerce(name, key, getattr(current, key), item)
        top[name] = dataclasses.replace(current, **changes)
    out = dataclasses.replace(cfg, **top)
    _validate(out)
    return out


def load_config(path: Path | None) -> Config:
    """Defaults, overridden by the TOML file at ``path`` when given."""
    cfg = Config()
    if path is None:
        return cfg
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise GhcliError(f"config: file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise GhcliError(f"config: {path} is not valid TOML ({exc})") from None
    return apply_overrides(cfg, data)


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
            rows.append((f"{top.name}.{f.name}", repr(getattr(value, f.name)), f.metadata.get("unit", ""),
                         f"{src} [{conf}]" if conf else src))
    return rows
