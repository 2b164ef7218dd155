"""Stage ``train``: the network that imitates the NMPC, trained on the dataset's rows (``ghcli.learning.fit``).

Split by day (never by row, which would leak neighbouring minutes): 20 % of days are the test set, 10 % of
the remaining days the validation set for early stopping.  Rows whose NMPC solve failed (fallback inputs) are
excluded and counted.  Then DAgger rounds: the network drives, the NMPC labels (``stages.dagger``), and the
network is refitted.  Deterministic on CPU: one thread, seeded generators, deterministic algorithms.  PyTorch is
imported when a network is trained, not by the commands that only use one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import pyarrow as pa

from ghcli.config import Config
from ghcli.errors import GhcliError
from ghcli.kernels import kernel_settings
from ghcli.learning.guard import GUARD_FILE, Guard
from ghcli.learning.policy import PolicyWeights, param_count
from ghcli.model.signals import INPUT_NAMES, W_NAMES
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.keys import stage_key
from ghcli.store.progress import stage_progress
from stages import STAGE_VERSIONS

if TYPE_CHECKING:
    from ghcli.learning.fit import PolicyNet

STAGE = "train"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("train", "seed")  # DAgger's plans and NMPC labels read what the dataset's shards read
UPSTREAM = ("generate",)
POLICY_FILE = "policy.safetensors"
Split = dict[str, tuple[np.ndarray, np.ndarray]]  # part (train, val, test) -> (w rows, u labels)


def key(ctx: RunContext, dataset_key: str, search: int) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {"search": search}, {"dataset": dataset_key})


def check_search(search: int) -> None:
    if not 0 <= search <= 100:
        raise GhcliError(f"--search {search}: expected 0 to 100 candidates")


def fit_seed(cfg: Config) -> int:
    """The fit's seed: the root seed alone by default (as before train.init_seed existed), else both."""
    tc = cfg.train
    return cfg.seed if tc.init_seed == 0 else int(np.random.SeedSequence([cfg.seed, tc.init_seed]).generate_state(1)[0])


def train(ctx: RunContext, rows: pd.DataFrame, dataset: Artifact, search: int, k: str, plan_of: Callable) -> Artifact:
    """Fit, DAgger and refit on the dataset's ``rows``; the train artifact ``k`` (``plan_of``: the plans DAgger's
    days track, ``stages.pipeline.plan``)."""
    import torch

    from ghcli.learning.fit import best_val_mse, split_days, weights_of

    cfg = ctx.config
    tc = cfg.train
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    ok = rows["success"].astype(bool).to_numpy()
    rows = rows[ok]
    days = split_days(rows["day"].to_numpy(), cfg.seed, tc.val_fraction)
    xy: Split = {n: (p[list(W_NAMES)].to_numpy(), p[list(INPUT_NAMES)].to_numpy())
                 for n,
                 p in ((n, rows[rows["day"].isin(s)]) for n, s in zip(("train", "val", "test"), days, strict=True))}
    with stage_progress(ctx.console, "train", disable=ctx.quiet) as prog:
        net, hist, arch, results = _first_fit(cfg, xy, search, prog)
        phase_s = {"fit_s": time.perf_counter() - t0, "dagger_s": 0.0, "refit_s": 0.0}
        counts = {"rows_dagger": 0, "rows_dagger_replan": 0}
        for r in range(tc.dagger_rounds):
            t1 = time.perf_counter()
            extra = _dagger(ctx, weights_of(net), dagger_days(sorted(days[0]), tc.dagger_fraction, cfg.seed, r), r,
                            prog, dataset, plan_of)
            t2 = time.perf_counter()
            phase_s["dagger_s"] += t2 - t1
            counts["rows_dagger"] += len(extra)
            counts["rows_dagger_replan"] += int(extra["origin"].str.endswith("_replan").sum())
            xy["train"] = (np.vstack([xy["train"][0], extra[list(W_NAMES)].to_numpy()]),
                           np.vstack([xy["train"][1], extra[list(INPUT_NAMES)].to_numpy()]))
            net, hist = _refit(cfg, xy, net, arch, r, prog)
            phase_s["refit_s"] += time.perf_counter() - t2
            results.append(_candidate(arch, best_val_mse(hist), len(hist)))
    weights = weights_of(net)
    guard = Guard.fit(xy["train"][0], xy["val"][0], tc.guard_quantile, tc.guard_box_budget)  # incl. DAgger's rows
    metrics = (
        _metrics(net, weights, guard, xy, hist, days, ok) | phase_s | counts | {"wall_s": time.perf_counter() - t0}
    )
    tables = {"history.parquet": pa.Table.from_pandas(pd.DataFrame(hist), preserve_index=False),
              "search.parquet": pa.Table.from_pandas(pd.DataFrame(results), preserve_index=False)}
    payload = {"version": VERSION, "dataset": dataset.key, "seed": cfg.seed,
               "weather": dataset.meta["payload"].get("weather"),
               "weather_key": dataset.meta["payload"].get("weather_key")}
    return ctx.store.put(STAGE, k, payload, tables=tables, metrics=metrics,
                         files={POLICY_FILE: weights.to_bytes(), GUARD_FILE: guard.to_bytes()})


def _candidate(arch: tuple[tuple[int, ...], str], val: float, epochs: int) -> dict[str, Any]:
    hidden, act = arch
    return {"hidden": str(list(hidden)), "activation": act, "params": param_count(hidden),
            "bytes": param_count(hidden) * 4, "val_mse": val, "epochs": epochs}


def _first_fit(cfg: Config, xy: Split, search: int, prog: Any) -> tuple[PolicyNet, list, tuple, list[dict]]:
    """The configured architecture and ``search`` random candidates under the budget; the best by validation
    MSE: (network, history, architecture, every candidate's row)."""
    from ghcli.learning.fit import best_val_mse, fit, search_space

    tc = cfg.train
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5EA]))
    candidates = [(tuple(tc.hidden), tc.activation)] + [search_space(tc, rng) for _ in range(search)]
    results, best = [], None
    for i, (hidden, act) in enumerate(candidates):
        name = f"fit {i + 1}/{len(candidates)} {list(hidden)} {act}"
        task = prog.add_task(name, total=tc.max_epochs, unit="epochs")
        net, hist = fit(*xy["train"], *xy["val"], tc, fit_seed(cfg), hidden, act, lambda e, v, t=task,
                        n=name: prog.update(t, completed=e, description=f"{n}, val {v:.2e}"))
        prog.update(task, completed=tc.max_epochs)
        val = best_val_mse(hist)
        results.append(_candidate((hidden, act), val, len(hist)))
        if best is None or val < best[0]:
            best = (val, net, hist, (hidden, act))
    return best[1], best[2], best[3], results


def _refit(cfg: Config, xy: Split, net: PolicyNet, arch: tuple, round_: int, prog: Any) -> tuple[PolicyNet, list]:
    """The refit after DAgger round ``round_``: continued from the network that drove on a shorter, gentler
    cycle (``train.refit_epochs`` > 0), else from scratch."""
    from ghcli.learning.fit import fit

    tc = cfg.train
    name = f"refit after DAgger round {round_ + 1}"
    task = prog.add_task(name, total=tc.refit_epochs or tc.max_epochs, unit="epochs")
    tc_r, init = tc, None
    if tc.refit_epochs > 0:
        tc_r, init = dataclasses.replace(tc, max_epochs=tc.refit_epochs, lr=tc.refit_lr), net
    return fit(*xy["train"], *xy["val"], tc_r, fit_seed(cfg), arch[0], arch[1], lambda e, v, t=task,
               n=name: prog.update(t, completed=e, description=f"{n}, val {v:.2e}"), init=init)


def _metrics(net: PolicyNet, weights: PolicyWeights, guard: Guard, xy: Split, hist: list, days: tuple,
             ok: np.ndarray) -> dict[str, Any]:
    import torch

    from ghcli.learning.fit import best_val_mse, evaluate_mse

    Xt, Yt = (torch.from_numpy(a.astype(np.float32)) for a in xy["test"])
    per = evaluate_mse(net, Xt, Yt, per_output=True)
    train_d, val_d, test_d = days
    return {"params": param_count(weights.hidden), "bytes": weights.nbytes(), "hidden": list(weights.hidden),
            "activation": weights.activation, "val_mse": best_val_mse(hist), "test_mse": float(np.mean(per)),
            **{f"test_mse_{n}": v for n, v in zip(INPUT_NAMES, per, strict=True)}, "epochs": len(hist),
            "rows_train": len(xy["train"][0]), "rows_val": len(xy["val"][0]), "rows_test": len(xy["test"][0]),
            "rows_excluded_failed": int((~ok).sum()), "days_train": len(train_d), "days_val": len(val_d),
            "days_test": len(test_d), "test_days": sorted(test_d), "guard_d2_max": guard.d2_max,
            "guard_quantile": guard.quantile, "guard_box_level": guard.box_level, "guard_bytes": guard.nbytes(),
            **{f"guard_outside_{n}": float(np.mean(~guard.known(xy[n][0]))) for n in ("train", "val", "test")},
            "kernels": {**kernel_settings(), "torch": torch.backends.cpu.get_cpu_capability()}}


def dagger_days(days: list[str], fraction: float, seed: int, round_: int) -> list[str]:
    """The seeded share of training days the network drives in DAgger round ``round_``."""
    if fraction >= 1.0:
        return list(days)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xDA6, round_]))
    n = max(1, round(fraction * len(days)))
    return sorted(rng.choice(days, size=n, replace=False).tolist())


def dataset_weather(ctx: RunContext, dataset: Artifact) -> Config:
    """The configuration with the weather the dataset was labelled on (DAgger must drive the same climate)."""
    from ghcli.weather.records import load_weather

    cfg = ctx.config
    payload = dataset.meta["payload"]
    source = payload.get("weather_source")
    if source is None:
        return cfg
    w = cfg.weather
    if load_weather(source, w.co2_out_ppm, w.max_gap_s).digest != payload.get("weather_digest"):
        raise GhcliError(f"dataset {dataset.key[:12]} was labelled on weather {source}, which has changed since; "
                         "generate the dataset again")
    return dataclasses.replace(cfg, weather=dataclasses.replace(w, source=source))


def _dagger(ctx: RunContext, weights: PolicyWeights, days: list[str], round_: int, prog: Any, dataset: Artifact,
            plan_of: Callable) -> pd.DataFrame:
    """NMPC labels of the states the network visits on the training days (parallel over days); a seeded share
    ``train.dagger_replan_share`` of them re-plans every ``train.dagger_replan_every_s``, as ``evaluate
    --replan-every`` does, so the rows include the re-planned references the network will meet; with
    ``train.dagger_plant_error`` every day runs on a random plant of that error."""
    import os

    from joblib import Parallel, delayed

    from ghcli.solvers.factories import compile_solvers
    from stages.dagger import relabel_day

    cfg = dataset_weather(ctx, dataset)
    tc = cfg.train
    replanned = (
        set(dagger_days(days, tc.dagger_replan_share, cfg.seed, 0x7E + round_)) if tc.dagger_replan_share > 0 else set()
    )
    kinds = ("plan", "nmpc", "replan") if replanned else ("plan", "nmpc")
    compile_solvers(cfg, ctx.store, kinds, ctx.store.notice)  # once here, loaded by the workers
    task = prog.add_task(
        f"DAgger round {round_ + 1}: network drives, NMPC labels ({len(replanned)} of {len(days)} days re-planning)",
        total=len(days),
        unit="days",
    )
    frames = []
    par = Parallel(n_jobs=min(len(days), os.cpu_count() or 1), return_as="generator")
    for df in par(delayed(relabel_day)(cfg, str(ctx.store.root.resolve()), d, weights, round_, plan_of,
                                       tc.dagger_replan_every_s if d in replanned else 0.0, tc.dagger_plant_error)
                  for d in days):
        frames.append(df)
        prog.advance(task)
    out = pd.concat(frames, ignore_index=True)
    return out[out["success"].astype(bool)]


def load_weights(art: Artifact) -> PolicyWeights:
    """The policy of a train artifact: SHA-256, shapes, dtypes, finiteness and architecture checked
    against meta.json before anything uses or exports it."""
    files = art.meta.get("files", {})
    if POLICY_FILE not in files:
        raise GhcliError(f"train/{art.key[:12]}: no {POLICY_FILE} recorded")
    m = art.meta.get("metrics", {})
    weights = PolicyWeights.load(art.file(POLICY_FILE), sha256=files[POLICY_FILE]["sha256"],
                                 hidden=tuple(m.get("hidden", ())), activation=m.get("activation"))
    if GUARD_FILE not in files:
        raise GhcliError(f"train/{art.key[:12]}: no {GUARD_FILE} recorded")
    weights.guard = Guard.load(art.file(GUARD_FILE), sha256=files[GUARD_FILE]["sha256"])
    return weights
