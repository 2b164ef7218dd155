"""The content-hash store: keys, hits, misses, atomicity and corruption recovery."""

from __future__ import annotations

import dataclasses
import json

from ghcli.config import Config
from ghcli.store.artifacts import Store, make_key
from ghcli.store.context import RunContext
from stages import weather as weather_stage
from tests.conftest import invoke_json


def test_pinned_key_for_fixed_config():
    """Changing how keys are formed must be deliberate: this pins the default weather key."""
    ctx = RunContext(config=Config(), store=Store("unused"), quiet=True)
    rec = weather_stage.record(ctx)
    assert rec.digest == "9754905cb1eebe3be187fe640680fc297629625f117f64f60dc3b9ecd9d6467a"
    # weather keys cover the content digest (with any filled-in outdoor CO2), the step and the kind of record;
    # (this value changed when keys came to be built from each stage's declared READS)
    assert weather_stage.key(ctx, rec, 300.0) == weather_stage.key(ctx, rec, 300.0)
    assert weather_stage.key(ctx, rec, 300.0) == "37e3a7bc0cd35a512843077ce4c113cc5f8b0e55b5654bd1a3bed39fee2ac741"


def test_key_ignores_order_and_sees_every_change():
    base = Config().to_dict()
    k = make_key("s", 1, base, {"a": "1", "b": "2"})
    assert k == make_key("s", 1, json.loads(json.dumps(base, sort_keys=True)), {"b": "2", "a": "1"})
    assert k != make_key("s", 2, base, {"a": "1", "b": "2"})
    for section, values in base.items():
        if not isinstance(values, dict):
            continue
        for name, value in values.items():
            changed = json.loads(json.dumps(base))
            changed[section][name] = (value + [0]) if isinstance(value, list) else (
                not value if isinstance(value, bool) else (value + "x" if isinstance(value, str) else value * 2 + 1))
            assert make_key("s", 1, changed, {"a": "1", "b": "2"}) != k, f"{section}.{name}"


def _weather_ctx(store, source, co2=415.0):
    cfg = Config()
    cfg = dataclasses.replace(cfg, weather=dataclasses.replace(cfg.weather, source=source, co2_out_ppm=co2))
    return RunContext(config=cfg, store=store, quiet=True)


def test_hit_miss_and_corruption(store):
    ctx = _weather_ctx(store, "greensboro")
    first = weather_stage.run(ctx, 3600)
    again = weather_stage.run(ctx, 3600)
    assert not first.cached and again.cached and first.key == again.key
    # outdoor CO2 is filled in for a record without it, so it changes that record's key ...
    assert weather_stage.run(_weather_ctx(store, "greensboro", 420.0), 3600).key != first.key
    # ... but not the key of a record that measures it
    nl = weather_stage.run(_weather_ctx(store, "bleiswijk"), 3600).key
    assert weather_stage.run(_weather_ctx(store, "bleiswijk", 420.0), 3600).key == nl
    path = store.path("weather", first.key) / "data.parquet"
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])  # truncated
    rerun = weather_stage.run(ctx, 3600)
    assert not rerun.cached and rerun.key == first.key
    assert path.read_bytes() == blob  # recomputed to the identical file
    trash = list((store.root / ".trash").iterdir())
    assert len(trash) == 1 and "does not match its recorded hash" in (trash[0] / "QUARANTINED.txt").read_text()


def test_atomic_put_leaves_nothing_on_failure(store):
    try:
        store.put("x", "a" * 64, {"v": 1}, tables={"a.parquet": "not a table"})  # type: ignore[dict-item]
    except Exception:
        pass
    assert store.get("x", "a" * 64) is None
    assert not (store.root / "x" / ("a" * 64)).exists()
    leftovers = [p for p in (store.root / "x").iterdir()] if (store.root / "x").exists() else []
    assert leftovers == []


def test_cache_ls_verify_gc(runner, tmp_path):
    from stages.cli import app

    cache = tmp_path / "c"
    out = invoke_json(runner, ["weather", "--weather", "bleiswijk", "--step", "3600", "--cache-dir", str(cache)])
    rows = invoke_json(runner, ["cache", "ls", "--cache-dir", str(cache)])
    assert [(r["stage"], r["key"], r["ok"]) for r in rows] == [("weather", out["key"], True)]
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 0
    (cache / "weather" / out["key"] / "data.parquet").write_bytes(b"garbage")
    (cache / "weather" / f".tmp-{'0' * 12}-{'0' * 32}-999999999").mkdir()  # a writer that no longer runs
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 1
    removed = invoke_json(runner, ["cache", "gc", "--cache-dir", str(cache)])["removed"]
    assert len(removed) == 2
    assert invoke_json(runner, ["cache", "ls", "--cache-dir", str(cache)]) == []
