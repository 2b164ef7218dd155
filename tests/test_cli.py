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


def test_tables_are_readable_at_80_columns(runner, tmp_path):
    """Nothing the CLI prints is cut off ("…") or wider than an 80-column terminal."""
    for args in (["config", "show"],
                 ["weather", "--weather", "bleiswijk", "--step", "3600", "--cache-dir", str(tmp_path)],
                 ["cache", "ls", "--cache-dir", str(tmp_path)]):
        res = runner.invoke(app, args, env={"COLUMNS": "80"})
        assert res.exit_code == 0, res.output
        assert "…" not in res.stdout, res.stdout
        assert max(len(line) for line in res.stdout.splitlines() if not line.startswith("artifact:")) <= 80
