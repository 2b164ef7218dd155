"""What a user installs: a wheel built from the tree carries every module and every data file the code opens,
and the packages import one way only (ghcli never imports stages; no package imports one above it)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# ghcli's packages, lowest first: a package may import the base modules and the packages before it
LAYERS = ("store", "model", "weather", "solvers", "plants", "learning", "control", "evaluation")
BASE = ("config", "errors", "kernels", "toolchain", "datafiles")
TOP = ("bench", "plots")  # tools on top of the library: may import any package


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


def _package(module: str) -> str | None:
    """The ghcli package (or base or top module) a dotted name belongs to."""
    parts = module.split(".")
    return parts[1] if parts[0] == "ghcli" and len(parts) > 1 else None


def test_packages_import_one_way():
    problems = []
    for path in sorted((ROOT / "ghcli").rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[1] == "data":
            continue  # GreenLight's exporter runs in GreenLight's own interpreter
        own = rel.parts[1].removesuffix(".py")
        for mod in _imports(path):
            if mod.split(".")[0] == "stages":
                problems.append(f"{rel} imports {mod}: the library never imports the stages")
            dep = _package(mod)
            if dep is None or dep == own or own in TOP or dep in BASE:
                continue
            if dep in TOP or own in BASE or (dep in LAYERS and own in LAYERS and LAYERS.index(dep) > LAYERS.index(own)):
                problems.append(f"{rel} imports {mod}, a package above it")
    assert not problems, "\n".join(problems)


def test_every_package_says_what_it_owns():
    for pkg in (*(ROOT / "ghcli" / name for name in LAYERS), ROOT / "stages", ROOT / "stages" / "cli",
                ROOT / "stages" / "control"):
        doc = ast.get_docstring(ast.parse((pkg / "__init__.py").read_text(encoding="utf-8")))
        assert doc and len(doc) > 60, f"{pkg.relative_to(ROOT)}/__init__.py has no docstring saying what it owns"


def _data_names() -> set[str]:
    """Every literal ``data_file("...")`` name in the code (f-strings of bundled weather expanded)."""
    names = set()
    for path in (ROOT / "ghcli").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        names |= set(re.findall(r'data_file\("([^"{}]+)"\)', text))
    from ghcli.weather.records import BUNDLED

    return names | {f"weather/{f}" for f in BUNDLED.values()}


@pytest.mark.slow
def test_a_built_wheel_carries_every_module_and_data_file(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
         str(ROOT)],
        check=True,
        capture_output=True,
    )
    wheel = next(tmp_path.glob("ghcli-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {str(p.relative_to(ROOT)) for d in ("ghcli", "stages") for p in (ROOT / d).rglob("*.py")}
    assert not modules - names, f"the wheel lacks {sorted(modules - names)}"
    data = {f"ghcli/data/{n}" for n in _data_names()}
    assert data and not data - names, f"the wheel lacks {sorted(data - names)}"
    on_disk = {str(p.relative_to(ROOT)) for p in (ROOT / "ghcli" / "data").rglob("*") if p.is_file()}
    assert not on_disk - names, f"files under ghcli/data/ missing from the wheel: {sorted(on_disk - names)}"


def test_every_data_file_the_code_names_exists():
    from ghcli.datafiles import data_file

    missing = [n for n in sorted(_data_names()) if not data_file(n).is_file()]
    assert not missing, missing
