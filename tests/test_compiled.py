"""Solvers compiled side by side (``ghcli.solvers.compiled.libraries``) with the system compiler.

The machinery is exercised with two small C sources under kinds of their own, so that the real
compiler runs twice at once in a few hundred milliseconds (the planner and NMPC themselves are
compiled by the planner and NMPC tests)."""

from __future__ import annotations

import ctypes
from pathlib import Path

import pytest

from ghcli.config import Config
from ghcli.solvers import compiled
from ghcli.store.artifacts import Store
from ghcli.toolchain import c_compiler

SOURCES = {"ta": "double ghcli_f(double x) { return 2.0 * x + 1.0; }\n",
           "tb": "double ghcli_f(double x) { return x * x - 3.0; }\n"}


@pytest.fixture
def kinds(monkeypatch):
    for kind in SOURCES:
        monkeypatch.setitem(compiled.CFLAGS, kind, ("-O1", "-fPIC", "-shared"))
        monkeypatch.setitem(compiled.LIBRARY, kind, f"{kind}.so")
        monkeypatch.setitem(compiled._FALLBACK, kind, f"{kind} in-process")
    return [(kind, Config(), lambda path, src=src: Path(path).write_text(src)) for kind, src in SOURCES.items()]


def _call(lib: Path, x: float) -> float:
    f = ctypes.CDLL(str(lib)).ghcli_f
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
    return f(x)


@pytest.fixture(autouse=True)
def own_stores(monkeypatch):
    """These tests compile into stores of their own: no shared cache of compiled solvers."""
    monkeypatch.delenv("GHCLI_SOLVER_CACHE", raising=False)


def test_a_new_store_takes_a_solver_from_the_shared_cache(kinds, tmp_path, monkeypatch):
    """With GHCLI_SOLVER_CACHE a solver compiled for one store is kept there and a new store takes it, the same
    bytes, without generating or compiling; a damaged copy in the cache is quarantined and compiled again."""
    monkeypatch.setenv("GHCLI_SOLVER_CACHE", str(tmp_path / "shared"))
    first = compiled.libraries(kinds, Store(tmp_path / "a"))
    built: list[str] = []
    second = compiled.libraries([(k, c, lambda p, k=k, g=g: (built.append(k), g(p))) for k, c, g in kinds],
                                Store(tmp_path / "b"))
    assert built == [] and all(second[k].read_bytes() == first[k].read_bytes() for k in first)
    assert str(second["ta"]).startswith(str(tmp_path / "b"))  # a copy of the store's own, checked like any artifact
    shared = Store(tmp_path / "shared")
    victim = shared.get(compiled.STAGE, compiled.key(kinds[0][1], c_compiler().version, "ta"))
    victim.file(compiled.LIBRARY["ta"]).write_bytes(b"not a library")
    third = compiled.libraries([(k, c, lambda p, k=k, g=g: (built.append(k), g(p))) for k, c, g in kinds],
                               Store(tmp_path / "c"))
    assert built == ["ta"] and third["ta"].read_bytes() == first["ta"].read_bytes()
    trash = list((tmp_path / "shared" / ".trash").iterdir())  # the damaged copy is kept as evidence
    assert len(trash) == 1 and "does not match" in (trash[0] / "QUARANTINED.txt").read_text()


def test_side_by_side_equals_one_at_a_time_and_is_stored(kinds, tmp_path):
    together = compiled.libraries(kinds, Store(tmp_path / "a"))
    alone = {kind: compiled.libraries([req], Store(tmp_path / "b"))[kind] for req in kinds for kind in [req[0]]}
    assert set(together) == set(SOURCES)
    for kind in SOURCES:
        assert together[kind] is not None and together[kind].read_bytes() == alone[kind].read_bytes()
    assert _call(together["ta"], 3.0) == 7.0 and _call(together["tb"], 3.0) == 6.0
    built: list[str] = []
    again = compiled.libraries([(k, c, lambda p, k=k: built.append(k)) for k, c, _ in kinds], Store(tmp_path / "a"))
    assert again == together and built == []  # found in the store: nothing generated or compiled again


def test_a_failing_compiler_is_a_notice_per_solver_and_stores_nothing(kinds, monkeypatch, tmp_path):
    from ghcli.toolchain import CCompiler

    monkeypatch.setattr(compiled, "c_compiler", lambda: CCompiler("/bin/false", "false 1.0"))
    notes: list[str] = []
    store = Store(tmp_path / "s")
    out = compiled.libraries(kinds, store, notes.append)
    assert out == {"ta": None, "tb": None}
    assert len(notes) == 2 and all("compiling the t" in n and "in-process" in n for n in notes)
    assert store.entries() == []
