"""Weather: bundled records, EPW/TMY3/CSV readers, day selection, bad input, forecast error model."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from ghcli.errors import GhcliError
from ghcli.weather.forecast_error import actual_weather, noise
from ghcli.weather.records import day_weather, load_weather, resolve_day, table
from tests.conftest import invoke_json
from tests.epw import write_epw


def test_bundled_default_is_a_full_year(runner, tmp_path):
    out = invoke_json(runner, ["weather", "--cache-dir", str(tmp_path)])
    m = out["metrics"]
    assert out["stage"] == "weather" and len(out["key"]) == 64 and not out["cached"]
    assert m["step_s"] == 300 and m["rows"] == 105120 and m["months"] >= 8
    assert -20 < m["T_out_min"] < 0 < 30 < m["T_out_max"] < 40
    again = invoke_json(runner, ["weather", "--cache-dir", str(tmp_path)])
    assert again["cached"] and again["key"] == out["key"]


def test_bleiswijk_record(runner, tmp_path):
    m = invoke_json(runner, ["weather", "--weather", "bleiswijk", "--cache-dir", str(tmp_path)])["metrics"]
    assert m["rows"] == 31968 and m["days"] == 111 and not m["typical_year"]
    rec = load_weather("bleiswijk")
    assert 390 < rec.data["C_out"].mean() < 410  # mg m-3 converted to ppm
    assert rec.data["RH_out"].max() <= 100


def test_epw_file(runner, tmp_path):
    rec = load_weather("greensboro")
    epw = write_epw(rec.data, tmp_path / "greensboro.epw")
    m = invoke_json(runner, ["weather", "--weather", str(epw), "--cache-dir", str(tmp_path / "c"), "--step", "60"])
    assert m["metrics"]["rows"] == 365 * 1440 and m["metrics"]["typical_year"]
    back = load_weather(str(epw))
    assert np.allclose(back.data["T_out"], rec.data["T_out"], atol=0.051)
    assert np.allclose(back.data["Q_rad"], rec.data["Q_rad"], atol=0.51)


def test_user_tmy3_and_schema_csv(tmp_path):
    import shutil
    from importlib import resources

    import pvlib

    src = resources.files(pvlib) / "data" / "703165TY.csv"
    shutil.copy(src, tmp_path / "sand_point.csv")
    rec = load_weather(str(tmp_path / "sand_point.csv"))
    assert rec.typical_year and len(rec.data) == 8760
    df = pd.DataFrame({"time": pd.date_range("2020-06-01", periods=96, freq="15min"),
                       "T_out": 20.0, "RH_out": 60.0, "Q_rad": 100.0})
    df.to_csv(tmp_path / "mine.csv", index=False)
    mine = load_weather(str(tmp_path / "mine.csv"))
    assert not mine.typical_year and mine.first_day == dt.date(2020, 6, 1)
    assert mine.data["C_out"].iloc[0] == 415.0


def test_day_selection():
    tmy = load_weather("greensboro")
    t0 = resolve_day(tmy, dt.date(2031, 7, 4))  # typical year: month and day select the day
    assert str(t0).startswith("2001-07-04")
    times, d = day_weather(tmy, dt.date(2001, 12, 31), 300, 300)  # wraps past the year end
    assert d.shape == (300, 4) and np.all(np.isfinite(d))
    nl = load_weather("bleiswijk")
    with pytest.raises(GhcliError, match="2009-10-20 to 2010-02-07"):
        resolve_day(nl, dt.date(2010, 3, 1))
    assert len(table(nl, 3600)) == 111 * 24


def test_forecast_error_model():
    rec = load_weather("greensboro")
    _, fc = day_weather(rec, dt.date(2001, 7, 1), 60, 1440)
    e1, e2 = noise(0, 5, 0, 1440, 60, 3600), noise(0, 5, 0, 1440, 60, 3600)
    assert np.array_equal(e1, e2)
    assert not np.array_equal(e1, noise(1, 5, 0, 1440, 60, 3600))
    a = actual_weather(fc, 0.1, e1)
    assert np.all(a[:, 3] >= 0) and np.all(a[:, 2] >= 0)
    from ghcli.model.greenhouse import h_sat_exact

    assert np.all(a[:, 2] <= h_sat_exact(a[:, 0]) + 1e-12)  # RH <= 100 %
    rel = (a[:, 1] - fc[:, 1]) / fc[:, 1]
    assert 0.05 < rel.std() < 0.15  # about 10 % of C_out
    assert np.corrcoef(rel[:-1], rel[1:])[0, 1] > 0.9  # time-correlated
    assert np.array_equal(actual_weather(fc, 0.0, e1)[:, :2], fc[:, :2])
    white = noise(0, 5, 0, 1440, 60, 3600, "independent")
    assert abs(np.corrcoef(white[:-1, 1], white[1:, 1])[0, 1]) < 0.1  # no memory from step to step
    assert 0.9 < white.std() < 1.1 and np.array_equal(white[0], e1[0])


def _bad_csv(tmp_path, kind):
    t = pd.date_range("2020-01-01", periods=48, freq="h")
    df = pd.DataFrame({"time": t, "T_out": 5.0, "RH_out": 80.0, "Q_rad": 0.0})
    if kind == "missing":
        df = df.drop(columns=["Q_rad"])
    elif kind == "nan":
        df.loc[5:12, "T_out"] = np.nan
    elif kind == "range":
        df.loc[3, "T_out"] = 95.0
    elif kind == "gap":
        df = df.drop(index=range(10, 20))
    path = tmp_path / f"{kind}.csv"
    df.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(("kind", "words"), [("missing", "missing column"), ("nan", "T_out is missing"),
                                              ("range", "outside the physical range"), ("gap", "gap of")])
def test_bad_weather_is_one_line_exit_2(runner, tmp_path, kind, words):
    from stages.cli import app

    cache = tmp_path / "cache"
    res = runner.invoke(app, ["weather", "--weather", str(_bad_csv(tmp_path, kind)), "--cache-dir", str(cache)])
    assert res.exit_code == 2
    assert words in res.stderr and len(res.stderr.strip().splitlines()) <= 2  # one line (may wrap once)
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert not cache.exists() or not any(cache.rglob("*.parquet"))


def test_unknown_file_and_date_outside_record(runner, tmp_path):
    from stages.cli import app

    res = runner.invoke(app, ["weather", "--weather", str(tmp_path / "nope.epw"), "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "no bundled record or file" in res.stderr
    res = runner.invoke(app, ["plan", "--date", "2011-05-01", "--weather", "bleiswijk", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "covers 2009-10-20 to 2010-02-07" in res.stderr
    assert not (tmp_path / "plan").exists()
    res = runner.invoke(app, ["plan", "--date", "2011-13-01", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "not a calendar date YYYY-MM-DD" in res.stderr
