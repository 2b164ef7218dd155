"""The CVODES plant and the one-day error of the controllers' discretisations against it."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.model import build_rk4, build_rhs
from ghcli.plant import Plant
from ghcli.weather import day_weather, load_weather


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
    _, d60 = day_weather(rec, dt.date(2001, 5, 20), 60, 1440)
    u60 = _inputs(1440, 60)
    x0 = np.array([20.0, 600.0, 75.0, 1.0])
    truth = Plant(cfg.model, 60).simulate(x0, u60, d60)
    return cfg, d60, u60, x0, truth


def _discrete(cfg, dt_s, n_sub, d60, u60, x0):
    F = build_rk4(cfg.model, dt_s, n_sub)
    k = int(dt_s // 60)
    xs = [x0]
    for i in range(0, 1440, k):
        xs.append(np.asarray(F(xs[-1], u60[i], d60[i])).ravel())
    return np.array(xs), k


@pytest.mark.parametrize(("dt_s", "n_sub", "limit"), [(60, 1, (0.05, 2.0, 0.5)), (300, 3, (0.2, 10.0, 2.0))])
def test_rk4_one_day_error(day, dt_s, n_sub, limit):
    cfg, d60, u60, x0, truth = day
    xs, k = _discrete(cfg, dt_s, n_sub, d60, u60, x0)
    err = np.abs(xs - truth[::k])
    worst = err.max(axis=0)
    print(f"\nRK4 dt={dt_s:.0f}s x{n_sub}: max |error| T {worst[0]:.4f} K, C {worst[1]:.3f} ppm, "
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
    again = Plant(cfg.model, 60).simulate(x0, u60[:100], d60[:100])
    np.testing.assert_allclose(again, truth[:101], rtol=0, atol=0)
