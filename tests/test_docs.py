"""The documentation cannot drift silently: every ``ghcli ...`` command line in the README and in
``docs/`` parses against the real command line with values that pass validation, every linked file,
figure and heading exists, and the README stays a front page (at most 250 lines)."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer

from ghcli.config import load_config
from ghcli.errors import GhcliError
from stages.cli import app
from stages.cli.common import settings_of

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINKED = [*PAGES, ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "README.md"]

# Placeholders the pages use for values a reader fills in, and a valid stand-in for each.
PLACEHOLDERS = {"KEY": "0123456789ab", "KEY2": "0123456789ab", "D": "2001-06-15", "W": "greensboro",
                "N": "5", "K": "2", "U": "0.05", "DIR": "out", "FILE": "{config}", "FILE.toml": "{config}",
                "f.png": "f.png", "gl.toml": "{gl}",
                "identified.toml": "{config}", "soft.toml": "benchmarks/results/greenlight_soft.toml",
                "zone.toml": "benchmarks/results/greenlight_zone.toml",
                "tcp://host:port": "tcp://127.0.0.1:8786", "tcp://h:p": "tcp://127.0.0.1:8786"}



def command_lines(text: str) -> list[str]:
    """``ghcli ...`` lines of code blocks and inline code spans (a trailing ``# comment`` dropped)."""
    found = []
    in_block = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_block = not in_block
            continue
        if in_block and line.strip().startswith("ghcli "):
            found.append(line.split(" #", 1)[0].strip())
    found += [m.group(1) for m in re.finditer(r"`(ghcli [^`]+)`", text)]
    return found


def check_command(line: str, config: Path) -> None:
    """Parse ``line`` as the real CLI would (options exist, types convert) and validate its values;
    raise AssertionError naming the problem."""
    from ghcli.weather.records import parse_date
    from stages.cli.common import parse_levels
    from stages.plan import parse_x0

    gl = config.with_name("gl.toml")  # the GreenLight plant's configuration of docs/greenlight.md
    words = [PLACEHOLDERS.get(w, w).replace("{config}", str(config)).replace("{gl}", str(gl))
             .replace("benchmarks/results/", str(ROOT / "benchmarks" / "results") + "/")
             for w in shlex.split(line)][1:]
    if words and words[0].startswith("-"):  # options of ghcli itself (--version) run and exit at once
        from typer.testing import CliRunner

        res = CliRunner().invoke(app, words)
        assert res.exit_code == 0, f"{line!r}: {res.output}"
        return
    group = typer.main.get_command(app)
    ctx = group.make_context("ghcli", list(words), resilient_parsing=False)
    name, cmd, rest = group.resolve_command(ctx, [*getattr(ctx, "protected_args", ctx._protected_args), *ctx.args])
    while hasattr(cmd, "resolve_command") and rest and not rest[0].startswith("-"):  # cache ls, config show
        sub = cmd.make_context(name, list(rest), parent=ctx)
        name, cmd, rest = cmd.resolve_command(sub, [*getattr(sub, "protected_args", sub._protected_args), *sub.args])
    if not rest:  # a command named in prose (`ghcli plan`): it exists; its required options are not given
        return
    try:
        params = cmd.make_context(name, list(rest), parent=ctx).params
    except Exception as exc:  # click's usage errors
        raise AssertionError(f"{line!r}: {exc}") from None
    try:
        settings = settings_of(cmd.callback.__wrapped__)
        load_config(params.get("config"), {s.key: (s.flag, v) for k, v in params.items()
                                           if (s := settings.get(k)) is not None and k != "x0" and v is not None})
        if params.get("date"):
            parse_date(params["date"])
        if isinstance(params.get("uncertainty"), str):
            parse_levels(params["uncertainty"])
        if params.get("x0"):
            parse_x0(params["x0"])
    except GhcliError as exc:
        raise AssertionError(f"{line!r}: {exc}") from None


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("docs") / "override.toml"
    p.write_text("[replan]\nmin_error = 0\n")
    p.with_name("gl.toml").write_text('[plant]\nmodel = "greenlight"\ngreenlight_python = "~/glenv/bin/python"\n')
    return p


def _all_commands() -> list[tuple[str, str]]:
    return [(page.name, line) for page in PAGES for line in command_lines(page.read_text(encoding="utf-8"))]


def test_pages_hold_command_lines() -> None:
    names = {page for page, _ in _all_commands()}
    assert {"README.md", "results.md", "performance.md"} <= names
    assert len(_all_commands()) >= 30


@pytest.mark.parametrize("page,line", _all_commands())
def test_documented_command_parses(page: str, line: str, config: Path) -> None:
    check_command(line, config)


@pytest.mark.parametrize("line,words", [
    ("ghcli evaluate --uncertainty 0.1 --dayz 5", "--dayz"),            # no such option
    ("ghcli evaluate --days ten", "ten"),                                 # not an integer
    ("ghcli evaluate --days 0", "evaluate.days"),                         # outside the field's range
    ("ghcli plan --date 2001-13-01", "2001-13-01"),                       # not a date
    ("ghcli generate --start 02-30", "02-30"),                            # not a day of the year
    ("ghcli nmpc --date 2001-06-15 --uncertainty 2", "uncertainty"),      # not a fraction
    ("ghcli shout", "shout"),                                             # no such command
])
def test_a_broken_command_line_is_caught(line: str, words: str, config: Path) -> None:
    with pytest.raises(Exception) as info:
        check_command(line, config)
    assert words in str(info.value)


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]", "", heading.strip().lstrip("#").strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(line) for line in path.read_text(encoding="utf-8").splitlines() if line.startswith("#")}


@pytest.mark.parametrize("page", LINKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_and_figure_exists(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    for link in links:
        if re.match(r"^[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.exists(), f"{page.name}: {link} does not exist"
        if anchor and path.suffix == ".md":
            assert anchor in _anchors(path), f"{page.name}: {link}: no heading #{anchor}"


def test_readme_is_a_front_page() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, len(lines)
    prose = [ln for ln in lines if not ln.startswith("|")]
    assert max(len(ln) for ln in prose) <= 100


def test_no_page_labels_a_figure_by_a_relative_release() -> None:
    words = re.compile(r"previous release|releases? ago|the one before|this release|next release|newest release", re.I)
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        hits = [ln for ln in page.read_text(encoding="utf-8").splitlines() if words.search(ln)]
        assert not hits, (page.name, hits[:3])


def _prose_and_literals(source: str) -> tuple[str, set[str]]:
    """The comments and docstrings of a module, and its other string literals (names the code itself uses)."""
    import ast
    import io
    import tokenize

    comments = [t.string for t in tokenize.generate_tokens(io.StringIO(source).readline) if t.type == tokenize.COMMENT]
    tree = ast.parse(source)
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    strings = [n for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]
    prose = "\n".join(comments + [n.value for n in strings if id(n) in docs])
    return prose, {n.value for n in strings if id(n) not in docs}


def test_code_cites_only_files_in_the_repository() -> None:
    """Comments, docstrings and configuration sources name documents and files that exist here
    (docs/model.md, not a model reference outside the repository); names the code writes are not citations."""
    from ghcli.config import Config, describe

    cited = re.compile(r"(?<![\w/.])((?:[\w.-]+/)*[\w-]+\.(?:md|py|toml|json))\b")
    sources = [(path, *_prose_and_literals(path.read_text(encoding="utf-8")))
               for path in [*ROOT.glob("ghcli/*.py"), *ROOT.glob("stages/*.py"), *ROOT.glob("benchmarks/*.py")]]
    sources.append((ROOT / "ghcli" / "config.py", " ".join(r[3] for r in describe(Config())), set()))
    for path, prose, literals in sources:
        for name in cited.findall(prose):
            if "/" not in name and not name.endswith(".md"):
                continue  # a module or a file of another package (GreenLight's JSON), not a document
            written = any(lit.endswith(name) for lit in literals)
            here = any(c.exists() for c in (ROOT / name, ROOT / "docs" / name, path.parent / name))
            assert here or written or name.startswith(("greenlight/", "pvlib/")), \
                f"{path.relative_to(ROOT)} cites {name}, which is not in the repository"


def test_configuration_sources_are_short() -> None:
    from ghcli.config import Config, describe

    for key, _value, _unit, source in describe(Config()):
        text = source.rsplit(" [", 1)[0] if source.endswith("]") else source
        assert len(text) <= 160, (key, len(text))


def test_version_is_the_one_in_pyproject(runner) -> None:
    import tomllib

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"ghcli {version}", res.output
    assert f"## [{version}]" in (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")


# ---------------------------------------------------------------- figures rendered from result files
HEADLINE_RUNS = ROOT / "benchmarks" / "results" / "evaluate_headline_runs.parquet"


def tables_module():
    spec = importlib.util.spec_from_file_location("ghcli_doc_tables", ROOT / "scripts" / "tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def stale_figures(readme: str, results_md: str, runs: pd.DataFrame) -> list[str]:
    """What in the README and docs/results.md differs from the figures rendered from the headline
    evaluation's result file (``python scripts/tables.py --headline FILE``)."""
    tables = tables_module()
    problems = []
    if tables.readme_table(runs) not in readme:
        problems.append("README: the results table differs from scripts/tables.py's readme_table")
    if tables.main_table(runs) not in results_md:
        problems.append("docs/results.md: the main table differs from scripts/tables.py's main_table")
    for name, text in tables.headline(runs).items():
        if text not in readme:
            problems.append(f"README: headline figure {name} {text!r} not found")
    return problems


def test_headline_figures_are_those_of_their_result_file() -> None:
    runs = pd.read_parquet(HEADLINE_RUNS)
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    results_md = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert stale_figures(readme, results_md, runs) == []
    # the check bites: one cent changed in either page, or a figure restated, is found
    s_nmpc = f"{runs[(runs['controller'] == 'nmpc') & np.isclose(runs['uncertainty'], 0.01)]['S_eur'].mean():.2f}"
    assert s_nmpc in readme and s_nmpc in results_md
    bumped = f"{float(s_nmpc) + 0.01:.2f}"
    assert stale_figures(readme.replace(s_nmpc, bumped), results_md, runs)
    assert stale_figures(readme, results_md.replace(s_nmpc, bumped), runs)
    cash = tables_module().headline(runs)["cash"]  # e.g. "+49 EUR"
    assert cash in readme
    assert stale_figures(readme.replace(cash, f"{int(cash.split()[0]) + 1:+d} EUR"), results_md, runs)
    meta = json.loads((HEADLINE_RUNS.parent / "evaluate_headline.json").read_text())
    assert meta["command"] in readme and meta["machine"] and meta["version"]


@pytest.mark.parametrize("name", ["greenlight_tuned_greensboro", "greenlight_tuned_bleiswijk",
                                  "greenlight_identified_greensboro", "greenlight_soft_network_greensboro",
                                  "greenlight_soft_identified_greensboro", "greenlight_soft_identified_bleiswijk",
                                  "soft_home", "greenlight_zone_greensboro",
                                  "greenlight_zone_bleiswijk", "zone_home"])
def test_greenlight_tables_are_those_of_their_result_files(name: str) -> None:
    runs = pd.read_parquet(HEADLINE_RUNS.parent / f"{name}_runs.parquet")
    page = (ROOT / "docs" / "greenlight.md").read_text(encoding="utf-8")
    table = tables_module().main_table(runs)
    assert table in page
    s_nmpc = f"{runs[(runs['controller'] == 'nmpc') & np.isclose(runs['uncertainty'], 0.01)]['S_eur'].mean():.2f}"
    assert table not in page.replace(s_nmpc, f"{float(s_nmpc) + 0.01:.2f}")  # one cent off is found


def test_pages_name_only_the_current_version() -> None:
    import tomllib

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    for m in re.finditer(r"\bversion (\d+\.\d+\.\d+)", (ROOT / "README.md").read_text(encoding="utf-8")):
        assert m.group(1) == version, f"README names version {m.group(1)}, pyproject.toml {version}"
