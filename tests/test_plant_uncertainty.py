"""A plant of its own: [plant] overrides and random plants reach the simulated plant alone."""

from __future__ import annotations

import dataclasses
import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from ghcli.config import Config, load_config
from ghcli.plants.cvodes import CvodesPlant
from ghcli.plants.drawn import UNCERTAIN, plant_params
from ghcli.solvers.nmpc import TrackingNmpc

DAY = dt.date(2001, 6, 15)
X = np.array([22.0, 700.0, 75.0, 1.0])
U = np.array([0.2, 0.3, 0.1, 0.2])
D = np.array([15.0, 415.0, 8.0, 400.0])


def _cfg(tmp_path: Path, text: str) -> Config:
    p = tmp_path / "plant.toml"
    p.write_text(text)
    return load_config(p)


def test_overrides_reach_the_plant_alone(tmp_path):
    base, over = Config(), _cfg(tmp_path, "[plant]\nk_U = 9.0\nk_C_gh = 1.2e5\n")
    assert over.model == base.model  # the controllers' model is untouched
    p = plant_params(over, DAY, 0)
    assert (p.k_U, p.k_C_gh) == (9.0, 1.2e5) and p.k_LAI == base.model.k_LAI
    nominal, plant = CvodesPlant(base.model, 60.0).step(X, U, D), CvodesPlant(p, 60.0).step(X, U, D)
    assert not np.allclose(nominal[:3], plant[:3])
    # the NMPC's command, on the same measurement and references, is the nominal one
    a, b = TrackingNmpc(base), TrackingNmpc(over)
    ref = (np.tile(X, (6, 1)), np.tile(U, (5, 1)), np.tile(D, (5, 1)))
    assert np.array_equal(a.step(X, *ref).u, b.step(X, *ref).u)


def test_no_overrides_and_no_error_are_the_model_itself(tmp_path):
    base = Config()
    zero = _cfg(tmp_path, "[plant]\nerror = 0.0\n")
    assert plant_params(base, DAY, 0) is base.model and plant_params(zero, DAY, 3) is zero.model
    assert zero.key_dict() == base.key_dict()  # no key changes either


def test_a_drawn_plant_depends_on_seed_day_and_draw_alone(tmp_path):
    cfg = _cfg(tmp_path, "[plant]\nerror = 0.2\n")
    p = plant_params(cfg, DAY, 1)
    assert p == plant_params(cfg, DAY, 1)  # reproducible
    other_weather = dataclasses.replace(cfg, weather=dataclasses.replace(cfg.weather, error_model="independent"))
    assert plant_params(other_weather, DAY, 1) == p  # independent of the weather's error
    assert plant_params(cfg, DAY, 2) != p and plant_params(cfg, DAY + dt.timedelta(days=1), 1) != p
    assert plant_params(dataclasses.replace(cfg, seed=1), DAY, 1) != p
    changed = {n for n in UNCERTAIN if getattr(p, n) != getattr(cfg.model, n)}
    assert changed == set(UNCERTAIN)
    factors = np.array([getattr(p, n) / getattr(cfg.model, n) for n in UNCERTAIN])
    assert np.all(np.abs(factors - 1) <= 0.2 * 2 * max(UNCERTAIN.values()) + 1e-12)


@pytest.mark.parametrize(
    "text,words",
    [("[plant]\nk_U = -1\n", "plant.k_U"), ("[plant]\nnot_a_parameter = 1\n", "plant.not_a_parameter"),
     ("[plant]\nerror = 0.9\n", "plant.error"),
     ('[plant]\nmodel = "greenlight"\nk_U = 7.0\n', "name only its actuators"),
     ('[plant]\nmodel = "greenlight"\nerror = 0.1\n', "plant.error applies to plant.model = ghcli")],
)
def test_bad_plant_settings_are_refused(tmp_path, text, words):
    from ghcli.errors import GhcliError

    with pytest.raises(GhcliError, match=words):
        _cfg(tmp_path, text)
