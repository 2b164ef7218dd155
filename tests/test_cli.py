"""The command line as a user meets it."""

from __future__ import annotations

from stages.cli import app


def test_help_lists_every_stage(runner):
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("weather", "plan", "nmpc", "generate", "train", "export", "evaluate", "bench", "cache", "config"):
        assert cmd in res.stdout
    res = runner.invoke(app, ["plan", "--help"])
    assert "EUR" in res.stdout and "YYYY-MM-DD" in res.stdout


def test_bad_uncertainty_and_x0(runner, tmp_path):
    res = runner.invoke(app, ["evaluate", "--uncertainty", "0.1,abc", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "--uncertainty" in res.stderr
    res = runner.invoke(app, ["evaluate", "--uncertainty", "10", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "fraction" in res.stderr
    res = runner.invoke(app, ["plan", "--date", "2001-05-01", "--x0", "20,600", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "--x0" in res.stderr
    assert not any(tmp_path.rglob("*.parquet"))
