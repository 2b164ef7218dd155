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
