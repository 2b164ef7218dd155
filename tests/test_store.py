"""The content-hash store: keys, hits, misses, atomicity and corruption recovery."""

from __future__ import annotations

import dataclasses
import json

from ghcli.config import Config
from ghcli.context import RunContext
from ghcli.store import Store, make_key
from stages import weather as weather_stage
from tests.conftest import invoke_json


def test_pinned_key_for_fixed_config():
    """Changing how keys are formed must be deliberate: this pins the default weather key."""
    ctx = RunContext(config=Config(), store=Store("unused"), quiet=True)
    rec = weather_stage.record(ctx)
    assert rec.digest == "9754905cb1eebe3be187fe640680fc297629625f117f64f60dc3b9ecd9d6467a"
    assert weather_stage.key(ctx, rec, 300.0) == "45c230d85ece1b8dfed96f2a8ca127ed749f108c5524c99aade70ba4360b91f1"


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


def test_hit_miss_and_corruption(store):
    ctx = RunContext(config=Config(), store=store, quiet=True)
    first = weather_stage.run(ctx, "bleiswijk", 3600)
    again = weather_stage.run(ctx, "bleiswijk", 3600)
    assert not first.cached and again.cached and first.key == again.key
    changed = dataclasses.replace(ctx, config=dataclasses.replace(
        ctx.config, weather=dataclasses.replace(ctx.config.weather, co2_out_ppm=420.0)))
    assert weather_stage.run(changed, "bleiswijk", 3600).key != first.key
    path = store.path("weather", first.key) / "data.parquet"
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])  # truncated
    rerun = weather_stage.run(ctx, "bleiswijk", 3600)
    assert not rerun.cached and rerun.key == first.key
    assert path.read_bytes() == blob  # recomputed to the identical file


def test_atomic_put_leaves_nothing_on_failure(store):
    try:
        store.put("x", "k" * 64, {"v": 1}, tables={"a.parquet": "not a table"})  # type: ignore[dict-item]
    except Exception:
        pass
    assert store.get("x", "k" * 64) is None
    assert not (store.root / "x" / ("k" * 64)).exists()
    leftovers = [p for p in (store.root / "x").iterdir()] if (store.root / "x").exists() else []
    assert leftovers == []


def test_cache_ls_verify_gc(runner, tmp_path):
    from ghcli.cli import app

    cache = tmp_path / "c"
    out = invoke_json(runner, ["weather", "--weather", "bleiswijk", "--step", "3600", "--cache-dir", str(cache)])
    rows = invoke_json(runner, ["cache", "ls", "--cache-dir", str(cache)])
    assert [(r["stage"], r["key"], r["ok"]) for r in rows] == [("weather", out["key"], True)]
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 0
    (cache / "weather" / out["key"] / "data.parquet").write_bytes(b"garbage")
    (cache / "weather" / ".tmp-leftover").mkdir()
    assert runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)]).exit_code == 1
    removed = invoke_json(runner, ["cache", "gc", "--cache-dir", str(cache)])["removed"]
    assert len(removed) == 2
    assert invoke_json(runner, ["cache", "ls", "--cache-dir", str(cache)]) == []
