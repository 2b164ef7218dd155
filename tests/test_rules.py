"""The rules controller: GreenLight's climate rules on ghcli's soft band."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.rules import RulesController, RuleSettings, rules

CFG = Config()
S = RuleSettings.from_config(CFG)


def test_settings_follow_the_soft_band():
    b = CFG.bounds
    assert (S.T_heat, S.T_vent, S.RH_vent) == (b.x_soft_min[0], b.x_soft_max[0], b.x_soft_max[2])
    assert S.T_vent < S.T_cool < b.x_hard_max[0]
    wide = dataclasses.replace(CFG, bounds=dataclasses.replace(b, x_soft_min=(16.0, 500.0, 60.0)))
    assert RuleSettings.from_config(wide).T_heat == 16.0


@pytest.mark.parametrize(("T", "heat"), [(15.0, 1.0), (17.5, 0.5), (18.5, 0.0)])
def test_heating_is_a_ramp_below_the_soft_minimum(T, heat):
    assert rules(np.array([T, 700.0, 70.0, 1.0]), 0.0, S)[2] == pytest.approx(heat, abs=0.02)


def test_vents_open_for_heat_and_humidity_and_shut_when_cold():
    assert rules(np.array([31.0, 700.0, 60.0, 1.0]), 500.0, S)[0] > 0.98
    assert rules(np.array([22.0, 700.0, 60.0, 1.0]), 500.0, S)[0] < 0.02
    assert rules(np.array([22.0, 700.0, 130.0, 1.0]), 0.0, S)[0] > 0.5  # humidity alone
    assert rules(np.array([16.0, 700.0, 130.0, 1.0]), 0.0, S)[0] < 0.02  # but not below the heating point


def test_co2_is_dosed_in_daylight_only_and_cooling_above_its_point():
    day, night = rules(np.array([22.0, 600.0, 70.0, 1.0]), 300.0, S), rules(np.array([22.0, 600.0, 70.0, 1.0]), 0.0, S)
    assert day[1] > 0.98 and night[1] < 0.02
    assert rules(np.array([22.0, 850.0, 70.0, 1.0]), 300.0, S)[1] < 0.02  # above the set-point
    assert rules(np.array([29.9, 700.0, 70.0, 1.0]), 500.0, S)[3] > 0.98
    assert rules(np.array([27.0, 700.0, 70.0, 1.0]), 500.0, S)[3] < 0.02
    off = RuleSettings.from_config(CFG, cooling=False)
    assert rules(np.array([35.0, 700.0, 70.0, 1.0]), 500.0, off)[3] == 0.0


def test_the_controller_reads_the_measured_weather_not_the_references():
    ctrl = RulesController(CFG)
    x = np.array([22.0, 600.0, 70.0, 1.0])
    d = np.array([[10.0, 420.0, 5.0, 300.0]] * 5)
    a = ctrl.step(x, np.zeros((6, 4)), np.zeros((5, 4)), d)
    b = ctrl.step(x, np.ones((6, 4)), np.ones((5, 4)), d)
    assert np.array_equal(a.u, b.u) and a.success and not a.fallback and a.wall_ms >= 0
    assert np.array_equal(a.u, rules(x, 300.0, ctrl.settings))
