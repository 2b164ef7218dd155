"""Hostile input and faults: every refusal is one line on stderr, exit 2 (130 for Ctrl-C), no
traceback, and the store is byte-identical afterwards (or the damaged artifact is quarantined
and recomputed).  Data outside the store is never touched."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ghcli.store.artifacts import Store
from stages.cli import app

# ---------------------------------------------------------------- helpers


def snapshot(root: Path) -> dict[str, str]:
    """Every file below ``root`` with the SHA-256 of its bytes."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A small real store (one weather artifact) that every case starts from."""
    from typer.testing import CliRunner

    root = tmp_path_factory.mktemp("template") / "cache"
    res = CliRunner().invoke(app, ["weather", "--weather", "bleiswijk", "--step", "3600", "--cache-dir", str(root)])
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture
def cache(template, tmp_path) -> Path:
    root = tmp_path / "cache"
    shutil.copytree(template, root)
    return root


def refuse(runner, args: list[str], cache: Path, words: str, code: int = 2, env: dict | None = None) -> str:
    """Run ``args``; assert one line ``ghcli: error: ...`` naming ``words``, ``code``, and an unchanged store."""
    before = snapshot(cache)
    res = runner.invoke(app, [*args, "--cache-dir", str(cache)] if "--cache-dir" not in args else args, env=env)
    err = res.stderr
    assert res.exit_code == code, (args, res.exit_code, res.output)
    assert "Traceback" not in res.output, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), (res.exception, res.output)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ghcli: error:"), err
    assert words in lines[0], (words, lines[0])
    assert snapshot(cache) == before, "the store changed"
    return lines[0]


# ---------------------------------------------------------------- configuration values (TOML)

BAD_TOML = [
    ("[nmpc]\ndt = 0\n", "nmpc.dt must lie in (0"),
    ("[nmpc]\ndt = 7\n", "nmpc.dt must divide a day"),
    ("[economics]\nCOP_h = 0\n", "economics.COP_h must lie in (0"),
    ("[plan]\ncollocation_degree = 0\n", "plan.collocation_degree must lie in [1, 9]"),
    ("[plan]\nmax_iter = -5\n", "plan.max_iter must lie in [1"),
    ("[plan]\ntol = -1\n", "plan.tol must lie in (0"),
    ("[plan]\ndt = 450\n", "plan.dt must be a multiple of nmpc.dt"),
    ("[plan]\ncoarse_factor = 5\n", "plan.coarse_factor (5) must divide plan.n_steps (288)"),
    ("[plan]\nmid_factor = 4\n", "plan.mid_factor (4) must be 1 or divide plan.coarse_factor (6)"),
    ("[plan]\nmid_factor = 6\n", "plan.mid_factor (6) must be 1 or divide plan.coarse_factor (6)"),
    ("[plan]\nordering = \"metis\"\n", "plan.ordering must be one of"),
    ("[plan]\nx0 = [40, 600, 75, 1]\n", "plan.x0 [40.0, 600.0, 75.0, 1.0] must lie inside the hard box"),
    ("[train]\nbatch_size = 0\n", "train.batch_size must lie in [1"),
    ("[train]\nmax_epochs = 0\n", "train.max_epochs must lie in [1"),
    ("[train]\nlr = -1\n", "train.lr must lie in (0, 1]"),
    ("[train]\nval_fraction = 1.0\n", "train.val_fraction must lie in (0, 1)"),
    ("[train]\nhidden = [0, 26]\n", "train.hidden must lie in [1, 4096]"),
    ("[train]\nlr_factor = 1\n", "train.lr_factor must lie in (0, 1)"),
    ("[train]\ndagger_fraction = 0\n", "train.dagger_fraction must lie in (0, 1]"),
    ("[dataset]\nstart = \"13-45\"\n", "dataset.start '13-45' is not a date"),
    ("[dataset]\nmonths = 0\n", "dataset.months must lie in (0, 120]"),
    ("[dataset]\nuncertainty_levels = []\n", "dataset.uncertainty_levels must list at least one level"),
    ("[dataset]\nuncertainty_levels = [1.5]\n", "dataset.uncertainty_levels must lie in [0, 1]"),
    ("[economics]\np_E = -0.2\n", "economics.p_E must lie in [0, 100]"),
    ("[economics]\np_C = -1\n", "economics.p_C must lie in [0, 100]"),
    ("[economics]\np_y = -1\n", "economics.p_y must lie in [0, 1000]"),
    ("[economics]\np_E = nan\n", "economics.p_E must be a finite number"),
    ("[economics]\np_E = inf\n", "economics.p_E must be a finite number"),
    ("[economics]\np_E = 'cheap'\n", "economics.p_E must be a number"),
    ("economics = 1\n", "[economics] must be a table"),  # rich markup must not swallow "[economics]"
    ("[model]\nk_LAI = -3\n", "model.k_LAI must lie in (0, 10]"),
    ("[model]\nk_tot = 1.5\n", "model.k_tot must lie in (0, 1]"),
    ("[model]\nk_A_gh = 0\n", "model.k_A_gh must lie in (0"),
    ("[model]\ngamma = 0\n", "model.gamma must lie in (0, 1]"),
    ("[nmpc]\nr = 0\n", "nmpc.r must lie in (0"),
    ("[nmpc]\nn_horizon = 0\n", "nmpc.n_horizon must lie in [1, 100]"),
    ("[bounds]\nx_soft_min = [10, 500, 60]\n", "the soft band must lie inside the hard box"),
    ("[bounds]\nx_hard_max = [30, 1000, 120, 100]\n", "0 <= RH <= 100 %"),
    ("[weather]\nco2_out_ppm = 0\n", "weather.co2_out_ppm must lie in [150, 5000]"),
    ("[weather]\nsource = \"\"\n", "weather.source must not be empty"),
    ("[evaluate]\ndays = 0\n", "evaluate.days must lie in [1, 366]"),
    ("[replan]\nforecast = \"oracle\"\n", "replan.forecast must be one of ['none', 'persist']"),
    ("seed = -1\n", "seed must lie in [0, 4294967295]"),
    ("[economics]\np_X = 1\n", "unknown key economics.p_X"),
    ("seed = [", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "words"), BAD_TOML, ids=[f"toml{i}" for i in range(len(BAD_TOML))])
def test_bad_config_value_refused_by_show_and_stages(runner, cache, tmp_path, text, words):
    toml = tmp_path / "bad.toml"
    toml.write_text(text)
    for args in (["plan", "--date", "2009-11-01", "--weather", "bleiswijk"], ["generate"]):
        refuse(runner, [*args, "--config", str(toml)], cache, words)
    res = runner.invoke(app, ["config", "show", "--config", str(toml)])
    assert res.exit_code == 2 and words in res.stderr and len(res.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------- command-line values

def _plot_file(tmp_path: Path) -> str:
    p = tmp_path / "figs"
    p.write_text("not a folder")
    return str(p)


BAD_ARGS = [
    (["generate", "--months", "nan"], "--months nan: dataset.months must be a finite number"),
    (["generate", "--months", "inf"], "--months inf: dataset.months must be a finite number"),
    (["generate", "--months", "-1"], "--months -1.0: dataset.months must lie in (0, 120]"),
    (["generate", "--months", "13"], "a typical year has 365"),
    (["generate", "--start", "13-45"], "--start '13-45': dataset.start '13-45' is not a date"),
    (["generate", "--start", "2001-02-30"], "is not a date"),
    (["generate", "--seed", "-1"], "--seed -1: seed must lie in [0, 4294967295]"),
    (["generate", "--jobs", "0"], "--jobs 0"),
    (["generate", "--backend", "magic"], "--backend 'magic'"),
    (["generate", "--backend", "dask"], "--address"),
    (["generate", "--weather", "bleiswijk", "--months", "5"], "covers 2009-10-20 to 2010-02-07"),
    (["generate", "--weather", "bleiswijk"], "choose --start and --months inside the record"),
    (["generate", "--months", "abc"], "Invalid value for '--months'"),
    (["weather", "--step", "1.5"], "Invalid value for '--step'"),
    (["weather", "--step", "0"], "--step 0"),
    (["weather", "--step", "7"], "--step 7"),
    (["weather", "--step", "3601"], "dividing a day"),
    (["weather", "--weather", "nowhere.epw"], "no bundled record or file named 'nowhere.epw'"),
    (["evaluate", "--uncertainty", "0.1,,0.2"], "an empty item"),
    (["evaluate", "--uncertainty", "nan"], "each level must be a fraction"),
    (["evaluate", "--uncertainty", "1.5"], "each level must be a fraction"),
    (["evaluate", "--uncertainty", "0.1,0.1"], "a level is repeated"),
    (["evaluate", "--uncertainty", ""], "an empty item"),
    (["evaluate", "--date", "2001-02-30"], "not a calendar date"),
    (["evaluate", "--weather", "bleiswijk"], "choose --start and --months inside the record"),
    (["evaluate", "--weather", "bleiswijk", "--start", "2009-10-25", "--months", "1", "--date", "2001-07-15"],
     "2001-07-15 is outside the record"),
    (["evaluate", "--days", "0"], "--days 0: evaluate.days must lie in [1, 366]"),
    (["evaluate", "--seeds", "0"], "--seeds 0: evaluate.seeds must lie in [1, 1000]"),
    (["evaluate", "--jobs", "0"], "--jobs 0"),
    (["evaluate", "--replan-every", "1000"], "--replan-every 1000.0: replan.every_s must be a multiple of plan.dt"),
    (["evaluate", "--replan-every", "-3600"], "replan.every_s must lie in [0, 86400]"),
    (["evaluate", "--min-input", "0.9"], "--min-input 0.9: evaluate.min_input must lie in [0, 0.5]"),
    (["evaluate", "--min-input", "nan"], "evaluate.min_input must be a finite number"),
    (["plan", "--date", "2001-05-01", "--plot", "f.txt"], "--plot 'f.txt': expected a .png file name"),
    (["plan", "--date", "2001-13-01"], "not a calendar date"),
    (["plan", "--date", "yesterday"], "not a calendar date"),
    (["plan", "--date", "2001-02-29"], "not a calendar date"),
    (["plan", "--date", "2011-05-01", "--weather", "bleiswijk"], "covers 2009-10-20 to 2010-02-07"),
    (["plan", "--date", "2001-05-01", "--x0", "20,600"], "--x0 '20,600': expected four numbers"),
    (["plan", "--date", "2001-05-01", "--x0", "a,b,c,d"], "--x0 'a,b,c,d': expected four numbers"),
    (["plan", "--date", "2001-05-01", "--x0", "40,600,75,1"], "--x0 [40.0, 600.0, 75.0, 1.0]: plan.x0"),
    (["plan", "--date", "2001-05-01", "--x0", "nan,600,75,1"], "plan.x0 must be a finite number"),
    (["plan", "--date", "2001-05-01", "--bogus"], "No such option: --bogus"),
    (["plan"], "Missing option '--date'"),
    (["nmpc", "--date", "2001-07-15", "--uncertainty", "abc"], "--uncertainty 'abc'"),
    (["nmpc", "--date", "2001-07-15", "--uncertainty", "0.1,0.2"], "nmpc runs one level"),
    (["nmpc", "--date", "2001-07-15", "--plot", "x.pdf"], "expected a .png file name"),
    (["train", "--dataset", "abc"], "--dataset 'abc': expected a generate key"),
    (["train", "--dataset", "../plan/" + "a" * 64], "not a path or name"),
    (["train", "--dataset", "a" * 64], "no generate artifacts with that key"),
    (["train", "--search", "-1"], "--search -1"),
    (["export", "--format", "tflite"], "--format 'tflite'"),
    (["export", "--model", "../plan/" + "0" * 64], "not a path or name"),
    (["export", "--model", "0123456789"], "no train artifacts with that key"),
    (["export", "--out", ""], "--out '': expected a folder name"),
    (["export", "--out", "/proc/no/such/place"], "cannot create the folder"),
    (["evaluate", "--plot", ""], "--plot '': expected a folder name"),
    (["plan", "--date", "2001-05-01", "--plot", ""], "--plot '': expected a .png file name"),
    (["bench", "--steps", "0"], "--steps 0"),
    (["bench", "--steps", "99999"], "--steps 99999"),
]


@pytest.mark.parametrize(("args", "words"), BAD_ARGS, ids=[f"arg{i}" for i in range(len(BAD_ARGS))])
def test_bad_command_line_value(runner, cache, args, words):
    if args[0] == "bench":  # bench has no store; its refusal must come before any benchmark
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and words in res.stderr and len(res.stderr.strip().splitlines()) == 1
        return
    refuse(runner, args, cache, words)


def test_paths_of_the_wrong_kind(runner, cache, tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    a_dir = tmp_path / "somedir"
    a_dir.mkdir()
    refuse(runner, ["plan", "--date", "2001-05-01", "--cache-dir", str(a_file)], cache, "is a file, not a folder")
    refuse(runner, ["plan", "--date", "2001-05-01", "--config", str(a_dir)], cache, "is a directory, not a TOML file")
    refuse(runner, ["plan", "--date", "2001-05-01", "--config", str(tmp_path / "none.toml")], cache, "file not found")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(bytes(range(256)))
    refuse(runner, ["plan", "--date", "2001-05-01", "--config", str(binary)], cache, "cannot read")
    refuse(runner, ["export", "--out", str(a_file)], cache, "exists and is not a folder")
    refuse(runner, ["evaluate", "--plot", str(a_file)], cache, "expected a folder for the figures")
    refuse(runner, ["weather", "--weather", str(a_dir)], cache, "is a folder, not a weather file")
    assert a_file.read_text() == "x" and a_dir.is_dir()


@pytest.mark.slow  # the nmpc refusal comes after the day is planned
def test_outputs_where_no_folder_can_be(runner, cache, tmp_path):
    """A figure or a store below a file is refused before any work, with the folder named."""
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    refuse(runner, ["plan", "--date", "2001-05-01", "--plot", str(a_file / "sub" / "day.png")], cache,
           "cannot create the folder")
    refuse(runner, ["nmpc", "--date", "2001-05-01", "--plot", str(a_file / "day.png")], cache,
           "exists and is not a folder")
    refuse(runner, ["plan", "--date", "2001-05-01", "--cache-dir", str(a_file / "cache")], cache,
           "cannot create the store")
    assert a_file.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["cache", "file.txt"]


def test_empty_store_path_is_an_error(runner, tmp_path):
    for args in (["plan", "--date", "2001-05-01"], ["cache", "gc"], ["cache", "ls"]):
        res = runner.invoke(app, args, env={"GHCLI_CACHE_DIR": ""})
        assert res.exit_code == 2 and "the store path is empty" in res.stderr, res.output


# ---------------------------------------------------------------- data outside the store is never touched


def _source_tree(root: Path) -> Path:
    (root / "src" / "pkg").mkdir(parents=True)
    (root / "src" / "pkg" / "code.py").write_text("print('precious')\n")
    (root / "notes").mkdir()
    (root / "notes" / "a.txt").write_text("precious")
    return root


def test_gc_refuses_an_ordinary_folder(runner, tmp_path):
    tree = _source_tree(tmp_path / "project")
    before = snapshot(tree)
    for args in (["cache", "gc", "--cache-dir", str(tree)], ["cache", "verify", "--cache-dir", str(tree)],
                 ["cache", "ls", "--cache-dir", str(tree)], ["weather", "--cache-dir", str(tree)]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "is not a ghcli store" in res.stderr, res.output
    assert snapshot(tree) == before and not (tree / ".ghcli-store").exists()


def test_gc_in_the_current_folder_refuses(tmp_path):
    tree = _source_tree(tmp_path / "cwd")
    before = snapshot(tree)
    res = subprocess.run([sys.executable, "-m", "stages.cli", "cache", "gc", "--cache-dir", "."], cwd=tree,
                         capture_output=True, text=True)
    assert res.returncode == 2 and "is not a ghcli store" in res.stderr and "Traceback" not in res.stderr
    assert snapshot(tree) == before


@pytest.mark.parametrize("option", [["export", "--model"], ["train", "--dataset"]])
def test_a_path_given_as_key_is_refused_and_kept(runner, cache, tmp_path, option):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "thesis.tex").write_text("years of work")
    for text in (str(victim), str(victim.relative_to(tmp_path)), "../" + victim.name):
        refuse(runner, [*option, text], cache, "not a path or name")
    assert (victim / "thesis.tex").read_text() == "years of work"


# ---------------------------------------------------------------- weather files


def _five_minute(tmp_path: Path, name: str = "mine.csv", hours: int = 48) -> pd.DataFrame:
    t = pd.date_range("2020-06-01", periods=hours * 12, freq="5min")
    return pd.DataFrame({"time": t.strftime("%Y-%m-%dT%H:%M"), "T_out": 15.0, "RH_out": 70.0, "Q_rad": 100.0})


def _bad_weather(tmp_path: Path, kind: str) -> Path:
    df = _five_minute(tmp_path)
    path = tmp_path / f"{kind}.csv"
    if kind == "rh150":
        df.loc[40, "RH_out"] = 150.0
    elif kind == "rh-20":
        df.loc[41, "RH_out"] = -20.0
    elif kind == "nan_long":
        df.loc[10:40, "T_out"] = np.nan  # 2.5 h
    elif kind == "duplicate":
        df.loc[5, "time"] = df.loc[4, "time"]
    elif kind == "not_iso":
        df["time"] = "yesterday"
    elif kind == "mixed_offsets":
        df["time"] = [t + ("+01:00" if i % 2 else "") for i, t in enumerate(df["time"])]
    elif kind == "missing":
        df = df.drop(columns=["Q_rad"])
    elif kind == "no_humidity":
        df = df.drop(columns=["RH_out"])
    elif kind == "hot":
        df.loc[3, "T_out"] = 95.0
    elif kind == "one_row":
        df = df.iloc[:1]
    elif kind == "text":
        df["Q_rad"] = "sunny"
    if kind == "binary":
        path.write_bytes(b"\x00\x01\x02" * 1000)
    elif kind == "empty":
        path.write_text("")
    elif kind == "unknown_suffix":
        path = tmp_path / "weather.xlsx"
        path.write_text("x")
    elif kind == "truncated_tmy3":
        from importlib import resources

        import pvlib

        lines = (resources.files(pvlib) / "data" / "703165TY.csv").read_text().splitlines()
        path.write_text("\n".join(lines[: 2 + 24 * 90]) + "\n")  # a quarter of the year
    elif kind == "huge":
        df.to_csv(path, index=False)
        with open(path, "r+b") as fh:
            fh.truncate(300 * 1024 * 1024)  # sparse: refused by its size, never read
    else:
        df.to_csv(path, index=False)
    return path


BAD_WEATHER = [("rh150", "RH_out = 150 % in row 41"), ("rh-20", "RH_out = -20 % in row 42"),
               ("nan_long", "T_out is missing for 2.7 h"), ("duplicate", "duplicate timestamp"),
               ("not_iso", "not ISO 8601"), ("mixed_offsets", "mixes stamps with and without a UTC offset"),
               ("missing", "missing column(s) Q_rad"), ("no_humidity", "missing column RH_out or H_out"),
               ("hot", "outside the physical range"), ("one_row", "fewer than two rows"),
               ("text", "column Q_rad has no numeric values"), ("binary", "a binary file"),
               ("empty", "not a readable CSV"), ("unknown_suffix", "unknown format '.xlsx'"),
               ("truncated_tmy3", "must cover 1 January to 31 December"), ("huge", "larger than the 268 MB")]


@pytest.mark.parametrize(("kind", "words"), BAD_WEATHER, ids=[k for k, _ in BAD_WEATHER])
def test_bad_weather_file(runner, cache, tmp_path, kind, words):
    refuse(runner, ["weather", "--weather", str(_bad_weather(tmp_path, kind))], cache, words)


def test_short_nan_gap_is_interpolated(tmp_path):
    """A 30-minute gap in 5-minute data is filled (the path pandas 3 made read-only)."""
    from ghcli.weather.records import load_weather

    df = _five_minute(tmp_path)
    df["T_out"] = np.linspace(10, 20, len(df))
    truth = df["T_out"].to_numpy().copy()
    df.loc[100:105, "T_out"] = np.nan
    df.to_csv(tmp_path / "gap.csv", index=False)
    rec = load_weather(str(tmp_path / "gap.csv"))
    np.testing.assert_allclose(rec.data["T_out"].to_numpy(), truth, atol=1e-9)


def test_time_zone_offsets_become_standard_time(tmp_path):
    """A file in CET/CEST across the October change: one standard-time axis, no repeated hour."""
    from ghcli.weather.records import load_weather

    utc = pd.date_range("2020-10-24T00:00Z", periods=96, freq="h")
    local = utc.tz_convert("Europe/Amsterdam")
    df = pd.DataFrame({"time": [t.isoformat() for t in local], "T_out": 10.0, "RH_out": 80.0, "Q_rad": 0.0})
    df.to_csv(tmp_path / "dst.csv", index=False)
    rec = load_weather(str(tmp_path / "dst.csv"))
    times = rec.data["time"]
    assert times.iloc[0] == pd.Timestamp("2020-10-24T01:00")  # UTC+1, the file's standard time
    assert (times.diff().dropna() == pd.Timedelta(hours=1)).all() and times.is_unique


def test_co2_setting_applies_where_the_record_has_none():
    from ghcli.weather.records import load_weather

    assert load_weather("greensboro", co2_ppm=800).data["C_out"].eq(800).all()
    nl = load_weather("bleiswijk", co2_ppm=800).data["C_out"]
    assert 380 < nl.mean() < 420  # measured values kept


# ---------------------------------------------------------------- a damaged store


@pytest.fixture(scope="module")
def planned(tmp_path_factory) -> tuple[Path, dict]:
    """A store with one real plan (Bleiswijk, 5 Nov 2009)."""
    from typer.testing import CliRunner

    root = tmp_path_factory.mktemp("planned") / "cache"
    res = CliRunner().invoke(app, ["plan", "--date", "2009-11-05", "--weather", "bleiswijk", "--cache-dir", str(root),
                                   "--json"])
    assert res.exit_code == 0, res.output
    return root, json.loads(res.stdout)


def _plan_copy(planned, tmp_path) -> tuple[Path, Path, dict]:
    root, out = planned
    cache = tmp_path / "cache"
    shutil.copytree(root, cache)
    return cache, cache / "plan" / out["key"], out


def _edit_meta(art: Path, edit) -> None:
    meta = json.loads((art / "meta.json").read_text())
    (art / "meta.json").write_text(json.dumps(edit(meta)))


DAMAGE = {
    "edited_metric": lambda art: _edit_meta(art, lambda m: {**m, "metrics": {**m["metrics"], "S_eur": 1e6}}),
    "meta_list": lambda art: (art / "meta.json").write_text("[]"),
    "meta_no_files": lambda art: _edit_meta(art, lambda m: {k: v for k, v in m.items() if k != "files"}),
    "meta_garbage": lambda art: (art / "meta.json").write_bytes(b"\xff\xfe garbage"),
    "meta_missing": lambda art: (art / "meta.json").unlink(),
    "parquet_truncated": lambda art: (art / "data.parquet").write_bytes((art / "data.parquet").read_bytes()[:-100]),
    "parquet_removed": lambda art: (art / "data.parquet").unlink(),
    "extra_file": lambda art: (art / "payload.sh").write_text("rm -rf ~"),
}


@pytest.mark.slow  # plans a day
@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_artifact_is_quarantined_reported_and_recomputed(runner, planned, tmp_path, damage):
    cache, art, out = _plan_copy(planned, tmp_path)
    DAMAGE[damage](art)
    for cmd in (["cache", "ls"], ["cache", "verify"]):  # listing never crashes on it
        res = runner.invoke(app, [*cmd, "--cache-dir", str(cache)])
        assert res.exit_code in (0, 1) and "Traceback" not in res.output, res.output
        assert res.exception is None or isinstance(res.exception, SystemExit), res.exception  # exit 1, not a crash
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 1
    res = runner.invoke(app, ["plan", "--date", "2009-11-05", "--weather", "bleiswijk", "--cache-dir", str(cache),
                              "--json"])
    assert res.exit_code == 0, res.output
    again = json.loads(res.stdout)
    assert again["key"] == out["key"] and not again["cached"] and again["metrics"]["S_eur"] == out["metrics"]["S_eur"]
    assert "ghcli: warning:" in res.stderr and "moved to" in res.stderr
    trash = list((cache / ".trash").iterdir())
    assert len(trash) == 1 and (trash[0] / "QUARANTINED.txt").exists()  # the evidence is kept
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 0
    gc = json.loads(runner.invoke(app, ["cache", "gc", "--cache-dir", str(cache), "--json"]).stdout)["removed"]
    assert [r["reason"] for r in gc] == ["quarantined"] and not any((cache / ".trash").iterdir())


def test_concurrent_puts_of_one_key_first_wins(tmp_path):
    import pyarrow as pa

    store = Store(tmp_path / "c")
    key = "b" * 64
    results, errors = [], []

    def writer(i: int) -> None:
        try:
            results.append(store.put("x", key, {"writer": i}, tables={"a.parquet": pa.table({"v": [i] * 1000})}))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 8
    winner = store.get("x", key)
    assert winner is not None and all(r.meta["payload"] == winner.meta["payload"] for r in results)
    assert [p.name for p in (tmp_path / "c" / "x").iterdir()] == [key]  # no temporaries left


def test_gc_leaves_a_live_writers_temporary_alone(tmp_path):
    store = Store(tmp_path / "c")
    store.ensure_store()
    live = tmp_path / "c" / "plan" / f".tmp-{'1' * 12}-{'2' * 32}-{os.getpid()}"
    dead = tmp_path / "c" / "plan" / f".tmp-{'1' * 12}-{'3' * 32}-999999999"
    for d in (live, dead):
        d.mkdir(parents=True)
        (d / "part.parquet").write_bytes(b"half")
    removed = store.gc({})
    assert live.exists() and not dead.exists()
    assert [r["reason"] for r in removed] == ["temporary leftover"]


def test_stage_versions_cover_every_stage_in_the_store(tmp_path):
    """gc collects outdated shards too (it once imported a module that did not exist)."""
    import pyarrow as pa

    from stages import STAGE_VERSIONS

    store = Store(tmp_path / "c")
    old = store.put("shard", "c" * 64, {"version": STAGE_VERSIONS["shard"] - 1},
                    tables={"a.parquet": pa.table({"v": [1]})})
    removed = store.gc(STAGE_VERSIONS)
    assert [r["reason"] for r in removed] == ["outdated stage version"] and not old.path.exists()


# ---------------------------------------------------------------- weights


def _forge(small_policy, tmp_path, mutate) -> Path:
    """A copy of the small store whose policy file is replaced by ``mutate`` and re-hashed, so only the
    content checks can catch it."""
    from ghcli.store.artifacts import _meta_digest, file_sha256
    from stages import train

    root = tmp_path / "forged"
    shutil.copytree(small_policy.path.parents[1], root)
    art = root / "train" / small_policy.key
    from safetensors.numpy import load, save

    blob = (art / train.POLICY_FILE).read_bytes()
    n = int.from_bytes(blob[:8], "little")
    meta = json.loads(blob[8 : 8 + n])["__metadata__"]
    tensors, meta = mutate(dict(load(blob)), dict(meta))
    (art / train.POLICY_FILE).write_bytes(save(tensors, metadata=meta))
    doc = json.loads((art / "meta.json").read_text())
    doc["files"][train.POLICY_FILE] = {"sha256": file_sha256(art / train.POLICY_FILE),
                                       "bytes": (art / train.POLICY_FILE).stat().st_size}
    doc["meta_sha256"] = _meta_digest(doc)
    (art / "meta.json").write_text(json.dumps(doc))
    return root


FORGERIES = {
    "wider_first_layer": (lambda t, m: ({**t, "W0": np.zeros((40, 16), np.float32)}, m), "W0 is float32 (40, 16)"),
    "float64": (lambda t, m: ({**t, "b1": t["b1"].astype(np.float64)}, m), "b1 is float64"),
    "nan": (lambda t, m: ({**t, "W2": np.full_like(t["W2"], np.nan)}, m), "W2 holds non-finite values"),
    "zero_std": (lambda t, m: ({**t, "std": np.zeros(16, np.float32)}, m), "std must be positive"),
    "header_lies": (lambda t, m: (t, {**m, "hidden": "[26, 26, 26, 26, 26, 26]"}), "do not match the architecture"),
    "activation": (lambda t, m: (t, {**m, "activation": "sin"}), "unknown activation 'sin'"),
}


@pytest.mark.parametrize("forgery", list(FORGERIES))
def test_forged_weights_are_refused_before_export(runner, small_policy, tmp_path, forgery):
    mutate, words = FORGERIES[forgery]
    root = _forge(small_policy, tmp_path, mutate)
    out = tmp_path / "out"
    refuse(runner,
           ["export", "--format", "c", "--model", small_policy.key, "--out", str(out), "--cache-dir", str(root)], root,
           words)
    assert not out.exists()


def test_tampered_weights_are_reported_kept_and_retrained(small_ctx, small_policy, tmp_path):
    import dataclasses

    from stages import train

    root = tmp_path / "copy"
    shutil.copytree(small_policy.path.parents[1], root)
    f = root / "train" / small_policy.key / train.POLICY_FILE
    blob = bytearray(f.read_bytes())
    blob[-7] ^= 0x55
    f.write_bytes(bytes(blob))
    notices: list[str] = []
    ctx = dataclasses.replace(small_ctx, store=Store(root, notice=notices.append))
    from stages import pipeline

    art, cached = pipeline.network(ctx, small_policy.meta["payload"]["dataset"])
    assert not cached and art.key == small_policy.key  # retrained visibly, under the same key
    assert len(notices) == 1 and "policy.safetensors does not match its recorded hash" in notices[0]
    kept = list((root / ".trash").iterdir())
    assert len(kept) == 1 and (kept[0] / train.POLICY_FILE).read_bytes() == bytes(blob)  # the evidence


# ---------------------------------------------------------------- Ctrl-C


def _interrupt_when(args: list[str], marker: str, cache: Path, delay: float) -> subprocess.CompletedProcess:
    proc = subprocess.Popen([sys.executable, "-m", "stages.cli", *args, "--cache-dir", str(cache)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    deadline = time.time() + 240
    while time.time() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if marker in line or not line:
            break
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(args, proc.returncode, out, "".join(seen) + err)


@pytest.mark.slow
def test_ctrl_c_during_a_plan_stores_nothing(tmp_path):
    cache = tmp_path / "c"
    res = _interrupt_when(["plan", "--date", "2001-04-01"], "solving the plan", cache, 1.0)
    assert res.returncode == 130, res.stderr
    assert "interrupted" in res.stderr and "rerun" in res.stderr and "Traceback" not in res.stderr
    assert not (cache / "plan").exists() or not any((cache / "plan").iterdir())


@pytest.mark.slow
def test_ctrl_c_during_the_nmpc_loop_exits_130(tmp_path):
    cache = tmp_path / "c"
    subprocess.run([sys.executable, "-m", "stages.cli", "plan", "--date", "2001-07-15", "--cache-dir", str(cache)],
                   check=True, capture_output=True)
    # IPOPT's NMPC (tens of ms a step) outlasts the delay; the compiled SQP can finish within it
    slow = tmp_path / "ipopt.toml"
    slow.write_text('[nmpc]\nsolver = "ipopt"\n')
    res = _interrupt_when(["nmpc", "--date", "2001-07-15", "--uncertainty", "0.1", "--config", str(slow)],
                          "closed loop of", cache, 1.0)
    assert res.returncode == 130, res.stderr
    assert "interrupted" in res.stderr and "Traceback" not in res.stderr and "RuntimeError" not in res.stderr
    assert not (cache / "nmpc").exists() or not any((cache / "nmpc").iterdir())
