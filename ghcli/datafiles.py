"""The files ghcli ships under ``ghcli/data/``: every file the code opens there is named through ``data_file``.

pyproject.toml declares the whole folder as package data (``data/**/*``), so an installed wheel carries every
file named here (``tests/test_packaging.py`` builds one and checks each ``data_file`` name in the code).
"""

from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).parent / "data"


def data_file(name: str) -> Path:
    """The shipped file ``name`` (a path relative to ``ghcli/data/``)."""
    return DATA / name
