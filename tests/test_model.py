"""The greenhouse model: numbers vs symbols, signs of the responses, photosynthesis reference values."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from ghcli.config import GreenhouseParams
from ghcli.model.greenhouse import (
    build_rhs,
    canopy_photosynthesis,
    greenhouse_fluxes,
    greenhouse_rhs,
    h_sat,
    h_sat_exact,
    stomatal_resistance,
)

P = GreenhouseParams()
X = [20.0, 800.0, 75.0, 1.0]
D = [5.0, 415.0, 0.8 * float(h_sat_exact(5.0)), 300.0]
F = build_rhs(P)


def rhs(x, u, d) -> np.ndarray:
    return np.asarray(F(x, u, d)).ravel()


def test_numbers_and_symbols_agree():
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = [rng.uniform(14, 30), rng.uniform(300, 1000), rng.uniform(20, 99), rng.uniform(0, 2)]
        u = rng.uniform(0, 1, 4).tolist()
        d = [rng.uniform(-10, 35), rng.uniform(380, 450), rng.uniform(2, 15), rng.uniform(0, 900)]
        plain = np.array([float(v) for v in ca.vertsplit(ca.DM(greenhouse_rhs(x, u, d, P)))])
        assert_allclose(plain, rhs(x, u, d), rtol=1e-12, atol=1e-15)
        assert np.all(np.isfinite(plain))


@pytest.mark.parametrize("T_out", [-10.0, 5.0, 25.0])
def test_more_heating_never_lowers_dT(T_out):
    d = [T_out, 415.0, 5.0, 200.0]
    dT = [rhs(X, [0.2, 0.1, h, 0.0], d)[0] for h in np.linspace(0, 1, 11)]
    assert np.all(np.diff(dT) > 0)


def test_venting_pulls_towards_outdoor():
    for d in ([5.0, 415.0, 4.0, 0.0], [28.0, 415.0, 20.0, 0.0]):
        x = [20.0, 900.0, 85.0, 1.0]
        closed, open_ = rhs(x, [0, 0, 0, 0], d), rhs(x, [1, 0, 0, 0], d)
        sign_T = np.sign(d[0] - x[0])
        assert (open_[0] - closed[0]) * sign_T > 0  # T moves towards T_out
        assert open_[1] < closed[1]  # C above C_out falls faster
        hs = float(h_sat(x[0]))
        sign_H = np.sign(d[2] - x[2] / 100 * hs)
        # dH_a/dt from dRH/dt and dT/dt (chain rule on H_a = RH/100 H_sat(T))
        dHa_open = open_[2] / 100 * hs + x[2] / 100 * hs * 0.0572 * open_[0]
        dHa_closed = closed[2] / 100 * hs + x[2] / 100 * hs * 0.0572 * closed[0]
        assert (dHa_open - dHa_closed) * sign_H > 0  # H_a moves towards H_out


def _pnc(T, C, Q, RH=75.0, p=P):
    H_a = RH / 100 * float(h_sat(T))
    R_n = 0.86 * (1 - np.exp(-0.7 * p.k_LAI)) * p.k_tot * Q
    return float(canopy_photosynthesis(T, C, Q, stomatal_resistance(T, C, H_a, R_n, p), p))


def test_photosynthesis_dark_light_and_co2():
    R_d = -_pnc(20, 800, 0.0)
    assert R_d > 0  # dark: respiration only, gross assimilation zero
    assert_allclose(_pnc(20, 400, 0.0), _pnc(20, 1000, 0.0), rtol=1e-9)
    light = [_pnc(20, 800, q) for q in (0, 100, 300, 500, 800, 1000)]
    assert np.all(np.diff(light) > 0)
    gains = np.diff(light) / np.diff([0, 100, 300, 500, 800, 1000])
    assert np.all(np.diff(gains) < 0)  # saturating in light
    co2 = [_pnc(20, c, 400) for c in (300, 500, 800, 1200, 2000)]
    assert np.all(np.diff(co2) > 0)
    assert (co2[-1] - co2[-2]) / 800 < (co2[1] - co2[0]) / 200  # saturating in CO2


# model reference section 3.4: Option A, LAI 3, k_tot 0.7, RH 75 %, r_b 275 [mg CO2 m-2 s-1], with the
# leaf model's own respiration (R_d 1.1 umol m-2 s-1 at 25 degC, Q10 exp(13.6e-6 x 66405)) and CO2 through
# one leaf side: the implementation at the reference's settings, before the calibration to GreenLight
P_REFERENCE = dataclasses.replace(P, R_d25=1.1, Q10_d=math.exp(13.6e-6 * 66405), n_co2_sides=1.0)
REFERENCE = {(20, 400): [-0.092, 0.244, 0.668, 0.914, 1.130], (20, 800): [-0.092, 0.314, 0.900, 1.291, 1.674],
             (25, 800): [-0.145, 0.259, 0.866, 1.292, 1.725], (30, 800): [-0.228, 0.154, 0.697, 1.056, 1.404]}


@pytest.mark.parametrize(("T", "C"), list(REFERENCE))
def test_photosynthesis_reference_values(T, C):
    got = [_pnc(T, C, q, p=P_REFERENCE) for q in (0, 100, 300, 500, 800)]
    assert_allclose(got, REFERENCE[(T, C)], rtol=0.02, atol=1e-3)


def test_flag_resolutions():
    q = greenhouse_fluxes(X, [0, 0, 0, 1], D, P)
    assert float(q["Q_trans"]) < 0  # F1: transpiration cools
    assert float(q["H_cool"]) > 0  # F3: condensation on the cooling pipe follows u_Qc
    assert float(greenhouse_fluxes(X, [0, 0, 1, 0], D, P)["H_cool"]) == pytest.approx(0.0, abs=1e-12)
    assert float(q["Q_sun"]) == pytest.approx(P.k_tot * D[3])  # F2: inside radiation
    cold = greenhouse_fluxes([18, 800, 80, 1], [0] * 4, [-15, 415, 1.0, 0], P)
    assert float(cold["H_cov"]) > 0
    # F4: no condensation when the air is drier than saturation at the cover
    dry = greenhouse_fluxes([18, 800, 20, 1], [0] * 4, [10, 415, 1.0, 0], P)
    assert float(dry["H_cov"]) < 1e-4


# ---- energy and mass accounting (issue: numbers a grower can trust) ----

def test_cooler_total_heat_is_its_capacity_and_is_priced():
    """Sensible + latent heat removed by the cooler equals u_Qc P_c_max, and that total is what L_cool prices."""
    from ghcli.config import Config
    from ghcli.model.economics import cost_parts

    cfg = Config()
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = np.array([rng.uniform(14, 30), rng.uniform(300, 1000), rng.uniform(20, 100), 1.0])
        u = np.array([rng.uniform(0, 1), 0.0, 0.0, rng.uniform(0, 1)])
        d = np.array([rng.uniform(-5, 35), 415.0, rng.uniform(2, 15), rng.uniform(0, 900)])
        q = greenhouse_fluxes(x, u, d, P)
        sensible, latent = float(q["Q_cool"]), float(q["Q_cool_latent"])
        assert sensible >= 0 and latent >= 0
        assert sensible + latent <= u[3] * P.P_c_max * (1 + 1e-9) + 1e-9  # never above the capacity
        assert latent == pytest.approx(P.k_L * float(q["H_cool"]), rel=1e-9)  # the condensed vapour's heat
        paid_kWh = float(cost_parts(x, u, 3600.0, cfg)["L_cool"]) / cfg.economics.p_E * cfg.economics.COP_c
        assert paid_kWh == pytest.approx(u[3] * P.P_c_max * P.k_A_gh / 1000, rel=1e-9)
        assert paid_kWh >= (sensible + latent) * P.k_A_gh / 1000 * (1 - 1e-9)  # all heat removed is paid for
    # a warm, humid coil load is capacity-limited: the whole capacity is used (and paid for)
    full = greenhouse_fluxes([26, 800, 85, 1], [0, 0, 0, 1], D, P)
    assert float(full["Q_cool"] + full["Q_cool_latent"]) == pytest.approx(P.P_c_max, rel=1e-3)
    # humid air takes a larger latent share than dry air at the same temperature
    wet = greenhouse_fluxes([25, 800, 90, 1], [0, 0, 0, 1], D, P)
    dry = greenhouse_fluxes([25, 800, 40, 1], [0, 0, 0, 1], D, P)
    assert float(wet["Q_cool_latent"]) > float(dry["Q_cool_latent"])
    assert float(wet["Q_cool"]) < float(dry["Q_cool"])


def test_heat_pump_adds_no_vapour_and_gas_heater_adds_vapour_and_co2_and_pays_gas():
    import dataclasses

    from ghcli.config import Config
    from ghcli.model.economics import cost_parts

    hp = greenhouse_fluxes(X, [0, 0, 1, 0], D, P)
    assert P.heater == "heat_pump"
    assert float(hp["H_heat"]) == 0.0 and float(hp["C_heat"]) == 0.0
    gas_p = dataclasses.replace(P, heater="gas")
    gas = greenhouse_fluxes(X, [0, 0, 1, 0], D, gas_p)
    assert float(gas["H_heat"]) == pytest.approx(P.k_eta * P.P_h_max)
    assert float(gas["C_heat"]) == pytest.approx(P.k_eta_co2 * P.P_h_max)
    assert rhs(X, [0, 0, 1, 0], D)[2] < np.asarray(build_rhs(gas_p)(X, [0, 0, 1, 0], D)).ravel()[2]  # wetter with gas
    cfg = Config()
    gas_cfg = dataclasses.replace(cfg, model=gas_p)
    u = np.array([0.0, 0.0, 1.0, 0.0])
    kwh = P.P_h_max * P.k_A_gh / 1000  # one hour of full heat [kWh]
    e = cfg.economics
    assert float(cost_parts(np.array(X), u, 3600.0, cfg)["L_heat"]) == pytest.approx(kwh * e.p_E / e.COP_h)
    assert float(cost_parts(np.array(X), u, 3600.0, gas_cfg)["L_heat"]) == pytest.approx(
        kwh * cfg.economics.p_gas / P.eta_gas
    )


def _sunny_day(total_MJ: float, daylength_h: float, C: float) -> tuple[float, float]:
    """Daily dry-matter gain [g DM m-2] with the climate held at 22/18 degC, RH 75 %, and the PAR [mol m-2]
    intercepted by the canopy, for a sine-shaped day of ``total_MJ`` outdoor global radiation."""
    step = 300.0
    h = np.arange(0, 86400, step) / 3600
    rise = 12 - daylength_h / 2
    shape = np.where((h > rise) & (h < rise + daylength_h), np.sin(np.pi * (h - rise) / daylength_h), 0.0)
    Q = shape / (shape.sum() * step) * total_MJ * 1e6
    dm = par_mol = 0.0
    for q in Q:
        T = 22.0 if q > 0 else 18.0
        f = greenhouse_fluxes(np.array([T, C, 75.0, 1.0]), np.zeros(4), np.array([15.0, 415.0, 8.0, q]), P)
        dm += float(f["P_crop"]) * step * P.k_B_CO2 * 0.065 * 1000  # fresh biomass x dry-matter content
        par_mol += 0.5 * P.k_tot * q * step * 4.57e-6 * (1 - np.exp(-0.8 * P.k_LAI))
    return dm, par_mol


def test_daily_growth_on_a_sunny_day_against_the_measured_range():
    """Radin et al. (2003, Pesq. agropec. bras. 38:1017) measured the radiation use efficiency of greenhouse
    tomato at 0.44-0.60 g DM per mol of intercepted PAR (ambient CO2).  The crop calibrated to GreenLight
    gains more than that on a 28 MJ m-2 June day (docs/validation.md, Calibration: about 0.7 g per mol),
    but less than twice the band's top, and a dull winter day grows little or nothing."""
    dm, par_mol = _sunny_day(28.0, 16.0, 415.0)
    assert 0.44 * par_mol <= dm <= 2 * 0.60 * par_mol, (dm, par_mol)
    dull, _ = _sunny_day(5.0, 8.0, 415.0)
    assert dull < dm / 4


REFERENCE_DAYS = Path(__file__).parents[1] / "benchmarks" / "results" / "greenlight_reference.json"


def test_crop_on_greenlights_climate_grows_within_the_calibration_band():
    """Along GreenLight's own climate (air T, CO2, RH, radiation every 300 s, cached by
    benchmarks/compare_greenlight.py), ghcli's crop grows within a factor 1.5 of GreenLight's crop on
    every cached day on which GreenLight's grows more than 5 g DM m-2 d-1: the crop alone, without
    ghcli's single air node."""
    ref = json.loads(REFERENCE_DAYS.read_text())
    bright = [v for v in ref.values() if v["growth_gDM_m2"] > 5]
    assert len(bright) >= 8
    for v in bright:
        s = {k: np.asarray(x) for k, x in v["series"].items()}
        gain = 0.0
        for T, C, RH, Q in zip(s["tAir"], s["co2InPpm"], s["rhIn"], s["iGlob"], strict=True):
            f = greenhouse_fluxes(np.array([T, C, RH, 1.0]), np.zeros(4), np.array([10.0, 420.0, 5.0, Q]), P)
            gain += float(f["P_crop"]) * 300 * P.k_B_CO2 * 0.065 * 1000
        ratio = gain / v["growth_gDM_m2"]
        assert 1 / 1.5 <= ratio <= 1.5, (v["record"], v["day"], ratio)


def test_maintenance_respiration_doubles_per_10_K():
    lo = greenhouse_fluxes([15, 800, 75, 1], [0] * 4, [5, 415, 5, 0], P)
    hi = greenhouse_fluxes([25, 800, 75, 1], [0] * 4, [5, 415, 5, 0], P)
    assert float(hi["R_m"]) == pytest.approx(P.R_m25) and float(lo["R_m"]) == pytest.approx(P.R_m25 / P.Q10_m)
    assert float(hi["P_crop"]) == pytest.approx(float(hi["P_nc"]) - P.R_m25)


def test_full_heat_response_within_the_effective_capacity_range():
    """Full heat from 18 degC with 5 degC outside, no sun, vents shut: the 10-minute rise must lie between what
    Vanthoor's (2011) capacities give without the floor (air, top air, canopy, cover, pipes: 3.3e4 J m-2 K-1)
    and with the 2 cm floor layer (7.4e4); the air-only 3e4 of the paper's model reference gave 2.8 K."""
    from ghcli.model.greenhouse import build_rk4

    x0 = np.array([18.0, 600.0, 75.0, 1.0])
    d = np.array([5.0, 415.0, 0.8 * float(h_sat_exact(5.0)), 0.0])
    F = build_rk4(P, 600.0, 20)
    rise = float(np.asarray(F(x0, [0, 0, 1, 0], d)).ravel()[0]) - 18.0
    q = greenhouse_fluxes(x0, [0, 0, 1, 0], d, P)
    net = float(q["Q_heat"] + q["Q_vent"] + q["Q_cov"] + q["Q_trans"])  # [W m-2] at the start
    assert 0.95 * net * 600 / 7.4e4 <= rise <= net * 600 / 3.3e4, (rise, net)
    free = float(np.asarray(build_rk4(P, 3600.0, 60)(x0, [0, 0, 0, 0], d)).ravel()[0]) - 18.0
    assert -6.0 < free < -1.0  # unheated night cooling [K h-1]: GreenLight gives 1.5-6.2 on the compared days


def test_floor_exchange_is_off_by_default_and_pulls_the_air_toward_the_floor():
    u = [0.2, 0.0, 0.3, 0.0]
    base = np.asarray(greenhouse_rhs(X, u, D, P), float).ravel()
    assert "k_floor" not in str(greenhouse_rhs(ca.SX.sym("x", 4), u, D, P))  # off: not in the expression graph
    for T_floor in (10.0, 30.0):
        q = dataclasses.replace(P, k_floor=4.0, T_floor=T_floor)
        got = np.asarray(greenhouse_rhs(X, u, D, q), float).ravel()
        assert got[0] - base[0] == pytest.approx(4.0 * (T_floor - X[0]) / P.k_C_gh, rel=1e-9)
        assert got[1] == base[1] and got[3] == base[3]  # CO2 and the crop do not see it
        assert got[2] - base[2] == pytest.approx(-X[2] * 0.0572 * (got[0] - base[0]), rel=1e-9)  # RH via dT
