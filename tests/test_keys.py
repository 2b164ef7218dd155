"""Keys by declaration: changing any configuration field changes the key of exactly the stages that read it.

Each stage module declares READS (configuration it reads) and UPSTREAM (artifacts whose keys
enter its key).  This test changes every field of the configuration in turn, recomputes the key
of every stage the way the pipeline does, and checks that a key changes if and only if the
field is in the stage's declared reads or in those of a stage upstream of it.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
from pathlib import Path
from typing import Any

import pytest

from ghcli.config import Config, apply_overrides
from ghcli.errors import GhcliError
from ghcli.solvers import compiled
from ghcli.store.artifacts import Store
from ghcli.store.context import RunContext
from ghcli.weather.records import load_weather
from stages import evaluate, generate, nmpc, plan, train, tune, weather

DAY = dt.date(2001, 5, 1)  # inside the labelled days of every variation below
MODULES = {"weather": weather, "plan": plan, "nmpc": nmpc, "generate": generate, "train": train, "evaluate": evaluate,
           "tune": tune}
READS = {name: m.READS for name, m in MODULES.items()} | {"shard": generate.SHARD_READS, "solver": compiled.READS}
UPSTREAM = {name: m.UPSTREAM for name, m in MODULES.items()} | {"shard": generate.SHARD_UPSTREAM, "solver": ()}


def closure(stage: str) -> set[str]:
    out = set(READS[stage])
    for up in UPSTREAM[stage]:
        out |= closure(up)
    return out


def reads_field(stage: str, field: str) -> bool:
    return any(field == r or field.startswith(r + ".") for r in closure(stage))


@functools.lru_cache(maxsize=8)
def _record(source: str, co2: float, gap: float):
    return load_weather(source, co2, gap)


def all_keys(cfg: Config) -> dict[str, str]:
    """Every stage's key for ``cfg``, formed as the stages form them (no solve, no store); the weather
    artifact at its own default step (downstream stages use it at plan.dt, which they read anyway)."""
    ctx = RunContext(config=cfg, store=Store("unused"), quiet=True)
    rec = _record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
    wk = weather.key(ctx, rec, cfg.plan.dt)
    pk = plan.key(ctx, wk, DAY, tuple(cfg.plan.x0))
    days = generate.days(rec, cfg.dataset.start, cfg.dataset.months)
    dk = generate.dataset_key(ctx, [generate.shard_key(ctx, wk, d) for d in days])
    tk = train.key(ctx, dk, 0)
    return {"weather": weather.key(ctx, rec, 300), "plan": pk, "nmpc": nmpc.key(ctx, pk, DAY, 0.1),
            "shard": generate.shard_key(ctx, wk, DAY), "generate": dk, "train": tk,
            "evaluate": evaluate.key(ctx, tk, wk, [0.1], [DAY]), "solver": compiled.key(cfg, "cc (test) 1.0"),
            "tune": tune.key(ctx, weather.key(ctx, rec, 300), {DAY.month: [DAY]})}


def leaf_fields(cfg: Config) -> list[str]:
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(value)]
        else:
            out.append(f.name)
    return out


CHOICES = {"plan.discretisation": "rk4", "nmpc.solver": "ipopt", "train.activation": "tanh", "train.loss": "mse",
           "train.schedule": "plateau", "dataset.start": "03-02", "weather.error_model": "independent",
           "model.heater": "gas", "plan.soft_penalty": "slack", "replan.forecast": "none", "replan.every_s": 3600.0,
           "evaluate.min_input": 0.05, "plan.start": "cold", "plan.n_steps": 282, "plan.coarse_factor": 4,
           "plan.ordering": "amd", "plant.model": "greenlight", "plant.greenlight_python": "/usr/bin/python3",
           "plant.overrides": {"k_U": 7.0}, "nmpc.disturbance": "estimated", "plant.error": 0.1,
           "train.dagger_replan_share": 0.5, "train.dagger_plant_error": 0.1, "nmpc.disturbance_target": "none",
           "identify.params": "k_U,k_leak", "evaluate.controllers": "rules,nmpc"}
# fields that act only together with another setting: varied, and compared, with it in place
ACTIVE_WITH = {"nmpc.disturbance_tau_s": {"nmpc": {"disturbance": "estimated"}},
               "nmpc.disturbance_target": {"nmpc": {"disturbance": "estimated"}},
               "evaluate.band_eur_h": {"evaluate": {"band": True}},
               "evaluate.band_c_soft": {"evaluate": {"band": True}}}


def _candidates(field: str, value: Any, other_weather: str) -> list[Any]:
    if field == "weather.source":
        return [other_weather]
    if field in CHOICES:
        return [CHOICES[field]]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, (int, float)):
        nums = ([value + 1, value - 1]
                if isinstance(value, int)
                else [value * 1.01, value * 0.99, value * 2, value / 2, value + 0.01])
        return [n for n in nums if n != value]  # a float at 0 has only its additive variation
    if isinstance(value, tuple):
        return [[c, *value[1:]] for c in _candidates(field, value[0], other_weather)]
    raise AssertionError(f"no variation for {field}")


def changed(cfg: Config, field: str, other_weather: str) -> Config:
    """``cfg`` with ``field`` changed to the first variation the configuration accepts."""
    section, _, name = field.rpartition(".")
    current = getattr(getattr(cfg, section), name) if section else getattr(cfg, name)
    for value in _candidates(field, current, other_weather):
        try:
            return apply_overrides(cfg, {section: {name: value}} if section else {name: value})
        except GhcliError:
            continue
    raise AssertionError(f"no valid variation of {field}")


@pytest.fixture(scope="module")
def other_weather(tmp_path_factory) -> str:
    """The default record's content, slightly warmer, as a user's schema CSV (a different record)."""
    df = load_weather("greensboro").data[["time", "T_out", "C_out", "H_out", "Q_rad"]].copy()
    df["T_out"] += 0.1
    path = Path(tmp_path_factory.mktemp("w")) / "warmer.csv"
    df.to_csv(path, index=False)
    return str(path)


@pytest.mark.slow
def test_every_field_changes_exactly_the_keys_of_the_stages_that_read_it(other_weather):
    base_cfg = Config()
    base = all_keys(base_cfg)
    problems = []
    fields = leaf_fields(base_cfg)
    assert len(fields) > 80
    for field in fields:
        ref_cfg = apply_overrides(base_cfg, ACTIVE_WITH[field]) if field in ACTIVE_WITH else base_cfg
        ref = all_keys(ref_cfg) if field in ACTIVE_WITH else base
        got = all_keys(changed(ref_cfg, field, other_weather))
        for stage, k in got.items():
            expect = reads_field(stage, field)
            if (k != ref[stage]) != expect:
                problems.append(f"{field}: {stage} key {'unchanged' if expect else 'changed'}")
    assert not problems, "\n".join(problems)


def test_declarations_name_real_fields():
    cfg = Config()
    names = set(leaf_fields(cfg)) | {f.name for f in dataclasses.fields(cfg)}
    for stage, reads in READS.items():
        for r in reads:
            assert r in names, (stage, r)
    for stage, ups in UPSTREAM.items():
        assert set(ups) <= set(READS), (stage, ups)


@pytest.mark.slow
def test_a_field_at_its_legacy_value_stays_out_of_keys():
    """Fields added after artifacts were keyed (``par(legacy=...)``) enter a key only away from the value
    that reproduces the code before them (plan.start = "cold", plan.mid_factor = 1, plan.acceptable_iter = 3,
    plan.ordering = "auto"),
    whatever the default is now, so artifacts made before the field keep their keys; any other value enters."""
    cfg = Config()
    assert cfg.plan.start == "coarse" and cfg.key_dict()["plan"]["start"] == "coarse"
    assert cfg.key_dict()["plan"]["mid_factor"] == 2 and cfg.key_dict()["plan"]["acceptable_iter"] == 15
    assert "coarse_factor" not in cfg.key_dict()["plan"] and "coarse_factor" in cfg.to_dict()["plan"]
    cold = apply_overrides(cfg, {"plan": {"start": "cold", "mid_factor": 1, "acceptable_iter": 3, "ordering": "auto"}})
    assert not {"start", "coarse_factor", "mid_factor", "acceptable_iter", "ordering"} & set(cold.key_dict()["plan"])
    assert all_keys(cold)["plan"] != all_keys(cfg)["plan"]
    assert all_keys(apply_overrides(cfg, {"plan": {"coarse_factor": 4}}))["plan"] != all_keys(cfg)["plan"]
    assert all_keys(apply_overrides(cfg, {"plan": {"mid_factor": 1}}))["plan"] != all_keys(cfg)["plan"]
    assert all_keys(apply_overrides(cfg, {"plan": {"ordering": "amd"}}))["plan"] != all_keys(cfg)["plan"]


def test_the_estimators_settings_stay_out_of_keys_without_the_estimator():
    """``nmpc.disturbance_tau_s`` and ``disturbance_target`` do nothing while ``nmpc.disturbance = "none"`` and
    no evaluation runs the offset-free NMPC beside: they are left out of the keys then (the dataset's shards
    keep theirs) and enter them with the estimator."""
    cfg = Config()
    moved = apply_overrides(cfg, {"nmpc": {"disturbance_tau_s": 120.0, "disturbance_target": "input"}})
    assert moved.key_dict() == cfg.key_dict()
    est = apply_overrides(cfg, {"nmpc": {"disturbance": "estimated"}})
    est_moved = apply_overrides(est, {"nmpc": {"disturbance_tau_s": 120.0, "disturbance_target": "input"}})
    assert est_moved.key_dict()["nmpc"]["disturbance_tau_s"] == 120.0 and est_moved.key_dict() != est.key_dict()
    beside = apply_overrides(cfg,
                             {"evaluate": {"offset_free": True}})  # evaluate --offset-free runs it beside the plain one
    beside_moved = apply_overrides(beside, {"nmpc": {"disturbance_tau_s": 120.0}})
    assert all_keys(beside_moved)["evaluate"] != all_keys(beside)["evaluate"]


def test_the_band_checks_settings_stay_out_of_keys_without_the_check():
    """``evaluate.band_eur_h`` and ``band_c_soft`` act only with ``evaluate.band``: out of the keys without it."""
    cfg = Config()
    moved = apply_overrides(cfg, {"evaluate": {"band_eur_h": 5.0, "band_c_soft": [1.0, 2.0, 3.0]}})
    assert all_keys(moved) == all_keys(cfg)
    on = apply_overrides(cfg, {"evaluate": {"band": True}})
    on_moved = apply_overrides(on, {"evaluate": {"band_c_soft": [1.0, 2.0, 3.0]}})
    assert all_keys(on_moved)["evaluate"] != all_keys(on)["evaluate"]
    assert all_keys(on_moved)["train"] == all_keys(cfg)["train"]


def test_the_coarser_planners_share_compiled_nlps():
    """The intermediate planner (plan.mid_factor) starts from the same coarse NLP as the full planner, so one
    compiled coarse library serves both; the kinds compiled follow plan.start and plan.mid_factor; the
    compiled NLPs ignore the starting-point settings but not the grid."""
    from ghcli.solvers.coarse import coarse_config, coarse_levels, mid_config, nlp_config

    cfg = Config()
    mid = mid_config(cfg)
    assert (mid.plan.n_steps, mid.plan.dt, mid.plan.start) == (144, 600.0, "coarse")
    assert coarse_config(mid) == coarse_config(cfg) and coarse_config(cfg).plan.n_steps == 48
    cc = "cc (test) 1.0"
    assert compiled.key(coarse_config(mid), cc, "plan_coarse") == compiled.key(coarse_config(cfg), cc, "plan_coarse")
    assert compiled.key(nlp_config(mid), cc, "plan_mid") != compiled.key(nlp_config(cfg), cc, "plan_mid")
    one = apply_overrides(cfg, {"plan": {"mid_factor": 1}})
    assert compiled.key(nlp_config(one), cc) == compiled.key(nlp_config(cfg), cc)
    kinds = lambda c: [k for k, _ in coarse_levels(c)]  # noqa: E731
    assert kinds(cfg) == ["plan_coarse", "plan_mid"] and kinds(one) == ["plan_coarse"]
    assert kinds(apply_overrides(cfg, {"plan": {"start": "cold"}})) == []


def test_the_greenlight_plants_identity_is_pinned():
    """GreenLight's exported model is keyed by its version, ghcli's actuators on it and the exporter's bytes
    (``ghcli.plants.greenlight.model_key``): every evaluation on GreenLight's greenhouse and the store's exports
    carry it, so it changes only on purpose (a reformatted exporter changed it once)."""
    from ghcli.plants import greenlight
    from ghcli.plants.factory import greenlight_params

    cfg = Config()
    key = greenlight.model_key(greenlight.plant_mods(greenlight_params(cfg), cfg.economics))
    assert key == "08a9b6db0d4b9f99257209e510a98cacdfede8abde9d30d5832eb01ea7276fd7"
