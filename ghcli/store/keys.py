"""Cache keys by declaration: each stage names the configuration it reads; one function builds its key.

A stage module declares ``READS``: configuration sections (``"model"``) or single fields
(``"weather.error_tau_s"``, ``"seed"``).  ``stage_key`` hashes exactly those values, the
stage's run-time inputs (date, level, ...) and the keys of its upstream artifacts, so a change
to a field changes the key of exactly the stages that read it, directly or through an upstream
artifact (``tests/test_keys.py`` checks this for every field).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ghcli.config import Config
from ghcli.store.artifacts import make_key


def declared(cfg: Config, reads: tuple[str, ...]) -> dict[str, Any]:
    """The values named by ``reads``, as a nested dict {section: {field: value}} (top-level fields flat)."""
    data = cfg.key_dict()
    out: dict[str, Any] = {}
    for item in reads:
        section, _, name = item.partition(".")
        if section not in data:
            raise KeyError(f"unknown configuration section {section!r}")
        if not name:
            out[section] = data[section]
        else:
            if name not in data[section] and not any(f.name == name for f in dataclasses.fields(getattr(cfg, section))):
                raise KeyError(f"unknown configuration field {item!r}")
            if name in data[section]:  # absent: a field at its legacy value
                out.setdefault(section, {})[name] = data[section][name]
    return out


def stage_key(stage: str, version: int, cfg: Config, reads: tuple[str, ...], extra: dict[str, Any] | None = None,
              upstream: dict[str, str] | None = None) -> str:
    """SHA-256 key of a stage's artifact: its declared configuration, run-time inputs and upstream keys."""
    conf = declared(cfg, reads)
    clash = set(conf) & set(extra or {})
    if clash:
        raise KeyError(f"run-time inputs {sorted(clash)} shadow configuration sections")
    return make_key(stage, version, conf | (extra or {}), upstream or {})
