"""The CVODES plant and the one-day error of the controllers' discretisations against it."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.model.greenhouse import build_collocation_step, build_rhs, build_rk4
from ghcli.plants.cvodes import CvodesPlant
from ghcli.weather.records import day_weather, load_weather


def _inputs(n: int, dt_s: float) -> np.ndarray:
    t = np.arange(n) * dt_s / 3600
    u = np.zeros((n, 4))
    u[:, 0] = 0.3 * (np.sin(2 * np.pi * t / 24) > 0.2)  # vent by day
    u[:, 1] = 0.4 * ((t > 7) & (t < 18))  # CO2 by day
    u[:, 2] = 0.3 * ((t < 6) | (t > 20))  # heat at night
    u[:, 3] = 0.2 * ((t > 11) & (t < 16))  # cool at noon
    return u


@pytest.fixture(scope="module")
def day():
    cfg = Config()
    rec = load_weather("greensboro")
    _, d300 = day_weather(rec, dt.date(2001, 5, 20), 300, 288)
    d60 = np.repeat(d300, 5, axis=0)  # inputs and weather held over 300 s blocks, so that every
    u60 = np.repeat(_inputs(288, 300), 5, axis=0)  # discretisation sees exactly what the plant sees
    x0 = np.array([20.0, 600.0, 75.0, 1.0])
    truth = CvodesPlant(cfg.model, 60).simulate(x0, u60, d60)
    return cfg, d60, u60, x0, truth


def _discrete(cfg, dt_s, n_sub, d60, u60, x0):
    F = build_collocation_step(cfg.model, dt_s, 4) if n_sub == 0 else build_rk4(cfg.model, dt_s, n_sub)
    k = int(dt_s // 60)
    xs = [x0]
    for i in range(0, 1440, k):
        xs.append(np.asarray(F(xs[-1], u60[i], d60[i])).ravel())
    return np.array(xs), k


@pytest.mark.parametrize(("dt_s", "n_sub", "limit"), [
    (60, 1, (1e-3, 0.02, 5e-3)),  # the NMPC's prediction model: one RK4 step of 60 s
    (300, 0, (2e-3, 0.05, 0.02)),  # the planner's: Radau collocation, degree 4, 300 s
    (300, 3, (2e-3, 0.05, 0.02)),  # RK4 with 3 sub-steps at 300 s, the alternative plan.discretisation
])
def test_discretisation_one_day_error(day, dt_s, n_sub, limit):
    """One-day error against CVODES; the weather is held over each step (sampled every 300 s for 300 s)."""
    cfg, d60, u60, x0, truth = day
    xs, k = _discrete(cfg, dt_s, n_sub, d60, u60, x0)
    err = np.abs(xs - truth[::k])
    worst = err.max(axis=0)
    name = "collocation deg 4" if n_sub == 0 else f"RK4 x{n_sub}"
    print(f"\n{name} dt={dt_s:.0f}s: max |error| T {worst[0]:.4f} K, C {worst[1]:.3f} ppm, "
          f"RH {worst[2]:.4f} %, B {worst[3]:.2e} kg m-2 over one day")
    assert worst[0] < limit[0] and worst[1] < limit[1] and worst[2] < limit[2]


def test_explicit_euler_at_300s_is_unusable(day):
    """Flag F7: the paper's printed explicit Euler step at 300 s is unstable under full venting."""
    cfg, d60, _, _, _ = day
    f = build_rhs(cfg.model)
    x = np.array([20.0, 900.0, 80.0, 1.0])
    cs = []
    for _ in range(6):
        x = x + 300 * np.asarray(f(x, [1, 0, 0, 0], d60[600])).ravel()
        cs.append(x[1])
    assert min(cs) < 0 or max(cs) > 2000  # oscillates through unphysical values


def test_plant_is_deterministic(day):
    cfg, d60, u60, x0, truth = day
    again = CvodesPlant(cfg.model, 60).simulate(x0, u60[:100], d60[:100])
    np.testing.assert_allclose(again, truth[:101], rtol=0, atol=0)
