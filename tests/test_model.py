"""The greenhouse model: numbers vs symbols, signs of the responses, photosynthesis reference values."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from ghcli.config import GreenhouseParams
from ghcli.model import (build_rhs, canopy_photosynthesis, greenhouse_fluxes, greenhouse_rhs, h_sat,
                         h_sat_exact, stomatal_resistance)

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


def _pnc(T, C, Q, RH=75.0):
    H_a = RH / 100 * float(h_sat(T))
    R_n = 0.86 * (1 - np.exp(-0.7 * P.k_LAI)) * P.k_tot * Q
    return float(canopy_photosynthesis(T, C, Q, stomatal_resistance(T, C, H_a, R_n, P), P))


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


# model reference section 3.4: Option A, LAI 3, k_tot 0.7, RH 75 %, r_b 275 [mg CO2 m-2 s-1]
REFERENCE = {(20, 400): [-0.092, 0.244, 0.668, 0.914, 1.130], (20, 800): [-0.092, 0.314, 0.900, 1.291, 1.674],
             (25, 800): [-0.145, 0.259, 0.866, 1.292, 1.725], (30, 800): [-0.228, 0.154, 0.697, 1.056, 1.404]}


@pytest.mark.parametrize(("T", "C"), list(REFERENCE))
def test_photosynthesis_reference_values(T, C):
    got = [_pnc(T, C, q) for q in (0, 100, 300, 500, 800)]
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
