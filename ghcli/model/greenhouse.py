"""Greenhouse climate and tomato crop model (paper Sec. II) as ONE pure function.

``greenhouse_rhs(x, u, d, p)`` uses only ``casadi`` operations, so it evaluates on casadi
symbols (for the planner and the NMPC) and on plain floats (for checks), and the plant
simulator integrates exactly the same expression with CVODES.

State x, input u and weather d are named in ``ghcli.model.signals``.

Changes to the paper's equations, each documented in docs/model.md: the heater is
a heat pump by default (no vapour, H_heat = 0; ``heater = "gas"`` restores k_eta and adds CO2);
the crop loses maintenance respiration R_m of stems and fruit (Q10 = 2) besides the leaves'
respiration (both calibrated to GreenLight, docs/model.md, Crop respiration); k_C_gh is an effective heat
capacity including canopy, pipes, cover
and the top floor layer.

Internally the humidity balance is written in absolute humidity H_a [g m-3] and the CO2
balance in g m-3; both are converted with the current air temperature, and dRH/dt follows
from the chain rule on RH = 100 H_a / H_sat(T).

Interpretations of the printed equations (flags of the model reference):
F1 Q_trans = -k_L H_trans (transpiration cools the air);  F2 R_n uses inside radiation
k_tot Q_rad;  F3 H_cool is driven by u_Qc, and the cooler's capacity u_Qc P_c_max is its total
(sensible + latent) heat removal, split by the coil's sensible heat ratio;  F4 cover condensation g_C max(0, H_a -
H_sat_exact(T_cvr));  F5 costs carry Delta t (see economics.py);  F6 leakage k_leak > 0;
F7 the planner integrates with Radau collocation (degree 4) and the NMPC with one RK4 step of
60 s, never explicit Euler at 300 s;  F8 the leaf model standing in for the paper's CG4 takes CO2 in
through both leaf sides (``n_co2_sides``).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ghcli.config import GreenhouseParams
from ghcli.model.signals import ND, NU, NX

M_CO2 = 44.01e-3  # mg umol-1
R_GAS = 8.314  # J mol-1 K-1
LEWIS = 0.84  # Lewis number of water vapour in air [-]
GAUSS3 = ((0.1127, 0.2778), (0.5, 0.4444), (0.8873, 0.2778))


def _is_zero(v: Any) -> bool:
    """A parameter at exactly 0 (a float, not a symbol): its term is left out of the expression graph."""
    return isinstance(v, (int, float)) and v == 0.0


def smooth_max(a: Any, b: Any, gamma: float) -> Any:
    """Paper's smooth max (a + b + sqrt((a-b)^2 + gamma)) / 2; apply to scaled arguments."""
    return (a + b + ca.sqrt((a - b) ** 2 + gamma)) / 2


def smooth_min(a: Any, b: Any, gamma: float) -> Any:
    """Smooth min, -smooth_max(-a, -b)."""
    return -smooth_max(-a, -b, gamma)


def _exp(v: Any) -> Any:
    """exp on casadi symbols, numpy arrays and floats alike."""
    return ca.exp(v) if isinstance(v, (ca.SX, ca.MX, ca.DM)) else np.exp(v)


def h_sat(T: Any) -> Any:
    """Saturated vapour concentration, paper's approximation (10-40 degC). [g m-3]"""
    return 5.5638 * _exp(0.0572 * T)


def p_sat(T: Any) -> Any:
    """Saturated vapour pressure (Vanthoor satVp). [Pa]"""
    return 610.78 * _exp(17.2694 * T / (T + 238.3))


def h_sat_exact(T: Any) -> Any:
    """Saturated vapour concentration from the exact vapour pressure. [g m-3]"""
    return 2.1668 * p_sat(T) / (T + 273.15)


def ppm_to_gm3(T: Any) -> Any:
    """Factor from CO2 ppm to g m-3 at air temperature T [degC]. [g m-3 ppm-1]"""
    return 0.53637 / (T + 273.15)


def rh_to_h(RH: Any, T: Any) -> Any:
    """Absolute humidity from RH [%] with the paper's H_sat. [g m-3]"""
    return RH / 100 * h_sat(T)


def stomatal_resistance(T: Any, C: Any, H_a: Any, R_n: Any, p: GreenhouseParams) -> Any:
    """Stanghellini stomatal resistance for H2O, tomato (UniSim). [s m-1]"""
    rad_abs = R_n / (2 * p.k_LAI)
    f_R = (rad_abs + 4.3) / (rad_abs + 0.54)
    f_T = 1 + 2.2593e-2 * (T + 273.15 - 297.66) ** 2
    day = 0.5 * (1 + ca.tanh(R_n - 3.0))  # smooth night/day switch at 3 W m-2
    f_C_day = smooth_min(1 + 6.08e-7 * (C - 200) ** 2, 1.49, p.gamma)
    f_C = 1 + day * (f_C_day - 1)
    p_v = H_a * (T + 273.15) / 2.1668
    vpd_hpa = 0.01 * (p_sat(T) - p_v)
    f_D = 4 / (1 + 255 * ca.exp(-0.5427 * vpd_hpa)) ** 0.25
    return 82 * f_R * f_T * f_C * f_D


def canopy_photosynthesis(T: Any, C: Any, Q_rad: Any, r_s: Any, p: GreenhouseParams) -> Any:
    """Net canopy CO2 uptake, Gijzen/Farquhar leaf model, 3-point Gauss canopy (CG4 stand-in).

    Parameters: T air=leaf temperature [degC], C [ppm], Q_rad outdoor global radiation
    [W m-2], r_s stomatal resistance for H2O [s m-1].  Returns P_n,c [mg CO2 m-2 s-1].
    """
    T_K = T + 273.15
    x25 = (T - 25) / (T_K * R_GAS * 298.15)
    rho_C = 1.98 * 273.15 / T_K
    K_C = 310 * ca.exp(59356 * x25)
    K_O = 155 * ca.exp(35948 * x25)
    V_Cmax = 0.45 * 2.5 * 87 * ca.exp(58520 * x25)
    D = (1 + ca.exp((710 - 220000 / T_K) / R_GAS)) / (1 + ca.exp((710 - 220000 / 298.15) / R_GAS))
    P_J = (M_CO2 / 4) * 210.15 * ca.exp(37000 * x25) / D
    K_M = K_C * (1 + 210 / K_O) * rho_C
    Gamma = K_C * 210 * 0.21 / (2 * K_O)
    lue_raw = (M_CO2 / 4) * ((1 - 0.3) / 2) * 4.59 * (C - Gamma) / (C + 2 * Gamma)
    LUE = smooth_max(0, 1e3 * lue_raw, p.gamma) * 1e-3  # scaled to ug J-1 inside the max
    r_c = K_M / (V_Cmax * M_CO2)
    r_t = (1.6 * r_s + 1.37 * p.r_b) / p.n_co2_sides + r_c  # stomata and boundary layer of each side in parallel
    P_NC = (C - Gamma) * rho_C / r_t
    theta = 0.7
    P_nmax = (P_J + P_NC - ca.sqrt((P_J + P_NC) ** 2 - 4 * theta * P_J * P_NC)) / (2 * theta)
    R_d = p.R_d25 * M_CO2 * p.Q10_d ** ((T - 25) / 10)
    P_gmax = P_nmax + R_d
    I_par = 0.5 * p.k_tot * Q_rad
    k_d, sigma = 0.8, 0.2
    rho = (1 - (1 - sigma) ** 0.5) / (1 + (1 - sigma) ** 0.5)
    gross = 0
    for x_i, w_i in GAUSS3:
        I_a = (1 - rho) * k_d * I_par * ca.exp(-k_d * x_i * p.k_LAI)
        gross = gross + w_i * P_gmax * (1 - ca.exp(-LUE * I_a / P_gmax))
    return p.k_LAI * (gross - R_d)


def _sqrt(v: Any) -> Any:
    return ca.sqrt(v) if isinstance(v, (ca.SX, ca.MX, ca.DM)) else np.sqrt(v)


def cooler_heat(T: Any, H_a: Any, u_Qc: Any, p: GreenhouseParams) -> tuple[Any, Any]:
    """Heat the cooler removes from the air: (sensible, latent) [W m-2], both >= 0.

    The coil at T_cool can take up at most its contact potential, sensible alpha A_pipe (T - T_cool)
    with alpha = rho c_p k_cool Le^(2/3) (Lewis analogy; docs/model.md, Cooler) plus latent k_L A_pipe k_cool
    (H_a - H_sat(T_cool)); the chiller at most P_c_max.  At setting u_Qc the total is
    u_Qc min(P_c_max, potential), split in the ratio of the two potentials, so condensation is never
    free: the total is what ``economics.cost_parts`` prices.  Works on casadi symbols and arrays.
    """

    def smax0(a: Any, scale: float) -> Any:  # smooth max(0, a) on a / scale (the paper's form)
        z = a / scale
        return (z + _sqrt(z * z + p.gamma)) / 2 * scale

    alpha = p.k_rho_air * p.k_c_air * p.k_cool * LEWIS ** (2 / 3)  # [W m-2 K-1]
    pot_s = alpha * p.k_A_pipe * smax0(T - p.T_cool, 10.0)
    pot_l = p.k_L * p.k_cool * p.k_A_pipe * smax0(H_a - h_sat_exact(p.T_cool), 1.0)
    pot = pot_s + pot_l
    a, b = p.P_c_max / 100, pot / 100
    total = u_Qc * (a + b - _sqrt((a - b) ** 2 + p.gamma)) / 2 * 100  # u_Qc * smooth min(P_c_max, pot) [W m-2]
    return total * pot_s / (pot + 1e-6), total * pot_l / (pot + 1e-6)


def greenhouse_fluxes(x: Any, u: Any, d: Any, p: GreenhouseParams) -> dict[str, Any]:
    """All intermediate fluxes of the model, by the paper's names (units in the keys' docs)."""
    T, C, RH = x[0], x[1], x[2]
    u_V, u_C, u_Qh, u_Qc = u[0], u[1], u[2], u[3]
    T_out, C_out, H_out, Q_rad = d[0], d[1], d[2], d[3]
    g = p.gamma
    H_sat = h_sat(T)
    H_a = RH / 100 * H_sat
    vent = p.k_u_vent * u_V + p.k_leak  # [m s-1]
    Q_in = p.k_tot * Q_rad  # inside radiation (F2) [W m-2]
    R_n = 0.86 * (1 - ca.exp(-0.7 * p.k_LAI)) * Q_in
    eps = 0.6498 * ca.exp(0.0572 * T)
    r_s = stomatal_resistance(T, C, H_a, R_n, p)
    g_e = 2 * p.k_LAI / ((1 + eps) * p.r_b + r_s)  # [m s-1]
    H_v = H_sat + eps * p.r_b / (2 * p.k_LAI) * R_n / p.k_L
    H_trans = g_e * (H_v - H_a)  # [g m-2 s-1]
    Q_heat = u_Qh * p.P_h_max
    gas = 1.0 if p.heater == "gas" else 0.0  # a heat pump adds neither vapour nor CO2
    Q_cool_s, Q_cool_l = cooler_heat(T, H_a, u_Qc, p)
    dT_cov = p.k_cvr * (T - T_out)  # T - T_cvr [K]
    cbrt = dT_cov / (dT_cov**2 + 1e-4) ** (1 / 3)  # smooth signed cube root
    g_C = smooth_max(0, p.k_A * 1.64 * cbrt, g) * 1e-3  # max taken in mm s-1 [m s-1]
    H_sat_cvr = h_sat_exact(T - dT_cov)
    k_c = ppm_to_gm3(T)
    P_nc = canopy_photosynthesis(T, C, Q_rad, r_s, p)
    R_m = p.R_m25 * p.Q10_m ** ((T - 25) / 10)  # maintenance of stems, fruit, roots [mg CO2 m-2 s-1]
    return {
        "H_a": H_a,
        "H_sat": H_sat,
        "R_n": R_n,
        "r_s": r_s,
        "g_e": g_e,
        "P_nc": P_nc,
        "R_m": R_m,
        "P_crop": P_nc - R_m,  # net crop CO2 uptake: canopy net photosynthesis less maintenance [mg CO2 m-2 s-1]
        "Q_sun": Q_in,
        "Q_vent": p.k_c_air * p.k_rho_air * vent * (T_out - T),
        "Q_cov": p.k_A * p.k_U * (T_out - T),
        "Q_trans": -p.k_L * H_trans,  # F1
        "Q_heat": Q_heat,
        "Q_cool": Q_cool_s,  # sensible part [W m-2]
        "Q_cool_latent": Q_cool_l,  # latent part, k_L H_cool [W m-2]
        "C_inj": u_C * p.C_max_area,
        "C_heat": gas * p.k_eta_co2 * Q_heat,  # [g m-2 s-1]
        "C_vent": vent * (C_out - C) * k_c,
        "C_phot": (P_nc - R_m) * 1e-3 * p.k_A_s_frac,
        "H_trans": H_trans,
        "H_vent": vent * (H_a - H_out),
        "H_cov": g_C * smooth_max(0, H_a - H_sat_cvr, g),  # F4
        "H_heat": gas * p.k_eta * Q_heat,
        "H_cool": Q_cool_l / p.k_L,  # F3: driven by u_Qc [g m-2 s-1]
    }


def greenhouse_rhs(x: Any, u: Any, d: Any, p: GreenhouseParams) -> Any:
    """dx/dt = f(x, u, d) [degC s-1, ppm s-1, % s-1, kg m-2 s-1] (paper eqs. 1-4)."""
    q = greenhouse_fluxes(x, u, d, p)
    T, RH = x[0], x[2]
    Q = q["Q_sun"] + q["Q_vent"] + q["Q_cov"] + q["Q_trans"] + q["Q_heat"] - q["Q_cool"]
    if not _is_zero(p.k_floor):
        Q = Q + p.k_floor * (p.T_floor - T)
    dT = Q / p.k_C_gh
    dC_gm3 = (q["C_inj"] + q["C_heat"] + q["C_vent"] - q["C_phot"]) / p.h_gh
    dH_a = (q["H_trans"] - q["H_vent"] - q["H_cov"] + q["H_heat"] - q["H_cool"]) / p.h_gh
    dC = dC_gm3 / ppm_to_gm3(T)
    dRH = 100 / q["H_sat"] * dH_a - RH * 0.0572 * dT
    dB = p.k_B_CO2 * q["P_crop"]
    return ca.vertcat(dT, dC, dRH, dB)


def build_rhs(p: GreenhouseParams) -> ca.Function:
    """The model as a named casadi Function f(x, u, d) -> xdot, expanded to SX."""
    x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
    return ca.Function("f", [x, u, d], [greenhouse_rhs(x, u, d, p)], ["x", "u", "d"], ["xdot"])


def build_rk4(p: GreenhouseParams, dt: float, n_sub: int) -> ca.Function:
    """Discrete model x+ = F(x, u, d) by ``n_sub`` RK4 steps over ``dt`` [s], u and d held."""
    f = build_rhs(p)
    x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
    h = dt / n_sub
    xk = x
    for _ in range(n_sub):
        k1 = f(xk, u, d)
        k2 = f(xk + h / 2 * k1, u, d)
        k3 = f(xk + h / 2 * k2, u, d)
        k4 = f(xk + h * k3, u, d)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u, d], [xk], ["x", "u", "d"], ["x_next"])


def build_collocation(p: GreenhouseParams, dt: float, degree: int = 4) -> tuple[ca.Function, int]:
    """Radau collocation residuals over one interval of ``dt`` [s] (paper: orthogonal collocation).

    Returns G(x0, xc, u, d) -> (residuals (NX*degree), x_end (NX)), where xc stacks the
    ``degree`` collocation states, and the degree.  Residuals are scaled by 1/dt.
    """
    tau = ca.collocation_points(degree, "radau")
    C, D, _B = ca.collocation_coeff(tau)
    f = build_rhs(p)
    x0, u, d = ca.SX.sym("x0", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
    xc = ca.SX.sym("xc", NX, degree)
    Z = ca.horzcat(x0, xc)
    res = []
    for j in range(degree):
        xp = Z @ C[:, j]
        res.append(xp / dt - f(xc[:, j], u, d))
    x_end = Z @ D
    G = ca.Function("G", [x0, ca.vec(xc), u, d], [ca.vertcat(*res), x_end], ["x0", "xc", "u", "d"], ["res", "x_end"])
    return G, degree


def build_collocation_step(p: GreenhouseParams, dt: float, degree: int = 4) -> ca.Function:
    """The planner's discretisation as a simulator: x+ = Phi(x, u, d), collocation equations solved by Newton."""
    G, deg = build_collocation(p, dt, degree)
    x0, u, d = ca.MX.sym("x0", NX), ca.MX.sym("u", NU), ca.MX.sym("d", ND)
    xc = ca.MX.sym("xc", NX * deg)
    res, x_end = G(x0, xc, u, d)
    rf = ca.rootfinder("rf", "newton", ca.Function("g", [xc, ca.vertcat(x0, u, d)], [res]), {"abstol": 1e-10})
    xc_sol = rf(ca.repmat(x0, deg, 1), ca.vertcat(x0, u, d))
    _, x_next = G(x0, xc_sol, u, d)
    return ca.Function("Phi", [x0, u, d], [x_next], ["x", "u", "d"], ["x_next"])
