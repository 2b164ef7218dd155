"""Configuration: defaults, TOML overrides, errors, and ``config show``."""

from __future__ import annotations

import json

import pytest

from ghcli.config import Config, load_config
from ghcli.errors import GhcliError


def test_override_and_show(runner, tmp_path):
    from stages.cli import app

    p = tmp_path / "c.toml"
    p.write_text('seed = 7\n[economics]\np_E = 0.3\n[bounds]\nx_soft_min = [17, 450, 55]\n[nmpc]\nsolver = "ipopt"\n')
    cfg = load_config(p)
    assert cfg.seed == 7 and cfg.economics.p_E == 0.3 and cfg.bounds.x_soft_min == (17.0, 450.0, 55.0)
    assert cfg.nmpc.solver == "ipopt" and cfg.model == Config().model
    res = runner.invoke(app, ["config", "show", "--config", str(p), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["economics"]["p_E"] == 0.3
    res = runner.invoke(app, ["config", "show"])
    assert res.exit_code == 0 and "EUR kWh-1" in res.stdout


@pytest.mark.parametrize(("text", "words"), [("[economics]\np_X = 1\n", "unknown key economics.p_X"),
                                             ("[nope]\na = 1\n", "unknown key 'nope'"),
                                             ("[economics]\np_E = 'cheap'\n", "economics.p_E must be a number"),
                                             ("[nmpc]\nsolver = 'magic'\n", "must be one of"),
                                             ("[bounds]\nx_soft_min = [1, 2]\n", "must be a list of 3"),
                                             ("[bounds]\nx_soft_min = [30, 500, 60]\n", "x_soft_min must be below"),
                                             ("[plan]\nn_steps = 2.5\n", "must be an integer"),
                                             ("[nmpc]\nsoft_margin = [5.0, 0, 0]\n", "less than half the soft band"),
                                             ("[nmpc]\nq_states = [1, 1, -1, 1]\n", "nmpc.q_states must lie in"),
                                             ("seed = [", "not valid TOML")])
def test_bad_config(tmp_path, runner, text, words):
    from stages.cli import app

    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(GhcliError, match=words.replace("[", r"\[")):
        load_config(p)
    res = runner.invoke(app, ["weather", "--config", str(p), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception  # CliRunner keeps tracebacks
    assert not (tmp_path / "c").exists()


def test_greenlight_actuators_come_from_the_plant_not_the_model(tmp_path):
    """An identified [model] (capacity factors fitted to GreenLight's response) leaves GreenLight's boiler,
    CO2 supply and cooler as logged; [plant] overrides set them, and only them."""
    from ghcli.plants import greenlight
    from ghcli.plants.factory import greenlight_params

    def mods(text: str) -> str:
        path = tmp_path / "c.toml"
        path.write_text('[plant]\nmodel = "greenlight"\n' + text)
        cfg = load_config(path)
        return greenlight.model_key(greenlight.plant_mods(greenlight_params(cfg), cfg.economics))

    base = Config()
    default = greenlight.model_key(greenlight.plant_mods(base.model, base.economics))
    assert mods("") == default
    assert mods("[model]\nP_h_max = 29.0\nk_U = 0.3\n") == default  # the controllers' model only
    assert mods("P_h_max = 300.0\n") != default  # the plant's boiler
    with pytest.raises(GhcliError, match="actuators"):
        mods("k_U = 3.0\n")
