"""The rules controller: GreenLight's climate rules, with a grower's set-points inside ghcli's soft band."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.control.rules import RulesController, RuleSettings, rules

CFG = Config()
S = RuleSettings.inside_band(CFG)


def _u(T=22.0, C=700.0, RH=70.0, q=0.0, s=S):
    return rules(np.array([T, C, RH, 1.0]), q, s)


def test_settings_follow_the_soft_band():
    lo, hi = CFG.bounds.x_soft_min, CFG.bounds.x_soft_max
    assert S.T_heat - 1 == lo[0] and S.T_vent + S.vent_band == hi[0] and S.RH_vent + S.rh_band == hi[2]
    wide = dataclasses.replace(CFG, bounds=dataclasses.replace(CFG.bounds, x_soft_min=(16.0, 500.0, 60.0)))
    assert RuleSettings.inside_band(wide).T_heat == 17.0
    g = RuleSettings.greenlight(CFG)
    assert (g.T_heat, g.T_vent, g.RH_vent, g.cooling) == (lo[0], hi[0], hi[2], False)


@pytest.mark.parametrize(("T", "heat"), [(17.9, 1.0), (18.5, 0.5), (19.1, 0.0)])
def test_heating_is_full_at_the_soft_minimum_and_off_above_it(T, heat):
    assert _u(T=T)[2] == pytest.approx(heat, abs=0.02)


def test_vents_open_for_heat_and_humidity_inside_the_band_and_shut_when_cold():
    assert _u(T=26.0, q=500.0)[0] > 0.98 and _u(T=21.5, q=500.0)[0] < 0.02
    assert _u(RH=90.0)[0] > 0.98 and _u(RH=79.0)[0] < 0.02  # humidity alone
    assert _u(T=16.5, RH=95.0)[0] < 0.02  # but not below the heating set-point
    assert _u(T=26.5, s=RuleSettings.greenlight(CFG))[0] < 0.05  # GreenLight's: from the band's edge


def test_co2_in_daylight_only_and_cooling_around_the_soft_maximum():
    assert _u(C=600.0, q=300.0)[1] > 0.98 and _u(C=600.0, q=0.0)[1] < 0.02
    assert _u(C=850.0, q=300.0)[1] < 0.02  # above the set-point
    assert _u(T=27.0, q=500.0)[3] > 0.98 and _u(T=24.9, q=500.0)[3] < 0.02
    assert _u(T=35.0, q=500.0, s=RuleSettings.greenlight(CFG))[3] == 0.0


def test_the_controller_reads_the_measured_weather_not_the_references():
    ctrl = RulesController(CFG)
    x = np.array([22.0, 600.0, 70.0, 1.0])
    d = np.array([[10.0, 420.0, 5.0, 300.0]] * 5)
    a = ctrl.step(x, np.zeros((6, 4)), np.zeros((5, 4)), d)
    b = ctrl.step(x, np.ones((6, 4)), np.ones((5, 4)), d)
    assert np.array_equal(a.u, b.u) and a.success and not a.fallback and a.wall_ms >= 0
    assert np.array_equal(a.u, rules(x, 300.0, ctrl.settings))
