"""Stage ``train``: the network that imitates the NMPC, trained on the dataset from the store.

Split by day (never by row, which would leak neighbouring minutes): 20 % of days are the
test set, 10 % of the remaining days the validation set for early stopping.  Rows whose
NMPC solve failed (fallback inputs) are excluded and counted.  Deterministic on CPU: one
thread, seeded generators, deterministic algorithms.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import torch

from ghcli.closed_loop import W_NAMES
from ghcli.config import Config, TrainConfig
from ghcli.context import RunContext, StageResult
from ghcli.errors import GhcliError
from ghcli.guard import GUARD_FILE, Guard
from ghcli.kernels import kernel_settings
from ghcli.keys import stage_key
from ghcli.model import INPUT_NAMES
from ghcli.policy import PolicyNet, PolicyWeights, param_count
from ghcli.store import Artifact
from stages import STAGE_VERSIONS
from stages import generate as generate_stage

STAGE = "train"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("train", "seed")  # DAgger's plans and NMPC labels read what the dataset's shards read
UPSTREAM = ("generate",)
POLICY_FILE = "policy.safetensors"


def split_days(days: np.ndarray, seed: int, test_fraction: float) -> tuple[set[str], set[str], set[str]]:
    """(train, validation, test) day sets; validation is 10 % of the non-test days (at least one)."""
    uniq = np.array(sorted(set(days)))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7472]))
    perm = rng.permutation(len(uniq))
    n_test = max(1, round(test_fraction * len(uniq))) if len(uniq) >= 3 else 0
    n_val = max(1, round(0.1 * (len(uniq) - n_test)))
    test = set(uniq[perm[:n_test]])
    val = set(uniq[perm[n_test:n_test + n_val]])
    train = set(uniq[perm[n_test + n_val:]])
    if not train:
        raise GhcliError(f"dataset has {len(uniq)} day(s): too few to split into train/validation/test")
    return train, val, test or val


BOUND_TOL = 1e-3  # a label within this of 0 or 1 sits on the input bound


def applied_loss(pred: torch.Tensor, y: torch.Tensor, power: float = 2.0) -> torch.Tensor:
    """|error| ** power (squared at 2) of the input the plant receives, clip(pred, 0, 1), with gradients kept.

    Where the label sits on a bound (the NMPC switched heating, cooling, CO2 or vents off or
    fully on), a prediction beyond that bound is applied as the bound itself and costs
    nothing; elsewhere the error is plain.  Plain MSE instead spreads predictions for the
    many "off" labels evenly around 0, and the half above 0 heat and cool at once (about
    a quarter of all steps in closed loop), which costs euros the NMPC does not spend.
    """
    err = pred - y
    free = ((y <= BOUND_TOL) & (err < 0)) | ((y >= 1 - BOUND_TOL) & (err > 0))
    kept = torch.where(free, torch.zeros_like(err), err)
    return kept.square().mean() if power == 2.0 else kept.abs().pow(power).mean()


def applied_error(pred: torch.Tensor, y: torch.Tensor, power: float = 2.0) -> torch.Tensor:
    """|clip(pred, 0, 1) - y| ** power per sample and output (squared at 2): the validation criterion."""
    err = pred.clamp(0, 1) - y
    return err.square() if power == 2.0 else err.abs().pow(power)


def fit(x_tr: np.ndarray, y_tr: np.ndarray, x_va: np.ndarray, y_va: np.ndarray, tc: TrainConfig, seed: int,
        hidden: tuple[int, ...], activation: str, progress: Any = None,
        init: PolicyNet | None = None) -> tuple[PolicyNet, list[dict[str, float]]]:
    """Adam on ``tc.loss`` under ``tc.schedule``, keeping the epoch with the best validation error of the
    applied (clipped) input, |error| ** ``tc.loss_power`` (the MSE at 2; plateau: with early stopping);
    returns that network and the history.

    ``init``: continue from this network (its weights and normalisation), else a fresh one normalised
    on ``x_tr``."""
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    net = PolicyNet(hidden, activation)
    if init is not None:
        net.load_state_dict(init.state_dict())
    else:
        mean = x_tr.mean(0)
        std = np.maximum(x_tr.std(0), 1e-6)
        net.mean.copy_(torch.from_numpy(mean.astype(np.float32)))
        net.std.copy_(torch.from_numpy(std.astype(np.float32)))
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
    one_cycle = tc.schedule == "onecycle"
    if one_cycle:  # stepped every batch: warm-up over the first 15 %, then cosine annealing to lr / 1e5
        steps = tc.max_epochs * -(-len(x_tr) // tc.batch_size)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=steps + 1, pct_start=0.15)
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=tc.lr_factor, patience=tc.lr_patience)
    X, Y = torch.from_numpy(x_tr.astype(np.float32)), torch.from_numpy(y_tr.astype(np.float32))
    Xv, Yv = torch.from_numpy(x_va.astype(np.float32)), torch.from_numpy(y_va.astype(np.float32))
    gen = torch.Generator().manual_seed(seed)
    power = tc.loss_power if tc.loss == "applied" else 2.0
    loss_fn = functools.partial(applied_loss, power=power) if tc.loss == "applied" else torch.nn.functional.mse_loss
    best, best_state, bad, history = np.inf, None, 0, []
    for epoch in range(tc.max_epochs):
        net.train()
        perm = torch.randperm(len(X), generator=gen)
        total = 0.0
        for i in range(0, len(X), tc.batch_size):
            idx = perm[i:i + tc.batch_size]
            opt.zero_grad()
            loss = loss_fn(net(X[idx]), Y[idx])
            loss.backward()
            opt.step()
            if one_cycle:
                sched.step()
            total += float(loss.detach()) * len(idx)
        val, val_mse = validation_errors(net, Xv, Yv, power)  # the criterion, and the MSE it is reported as
        if not one_cycle:
            sched.step(val)
        history.append({"epoch": epoch + 1, "train_loss": total / len(X), "val_loss": val, "val_mse": val_mse,
                        "lr": opt.param_groups[0]["lr"]})
        if progress is not None:
            progress(epoch + 1, val)
        if val < best - 1e-9:
            best, bad = val, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= tc.patience and not one_cycle:
                break
    net.load_state_dict(best_state)
    return net.eval(), history


def best_val_mse(history: list[dict[str, float]]) -> float:
    """Validation MSE of the epoch the criterion (``val_loss``) chose."""
    return min(history, key=lambda h: h["val_loss"])["val_mse"]


@torch.no_grad()
def validation_errors(net: PolicyNet, X: torch.Tensor, Y: torch.Tensor, power: float) -> tuple[float, float]:
    """(mean |clip(net, 0, 1) - Y| ** power, MSE) of the clipped output, from one forward pass."""
    net.eval()
    out = net(X)
    net.train()
    mse = float(applied_error(out, Y).mean())
    return (mse if power == 2.0 else float(applied_error(out, Y, power).mean())), mse


@torch.no_grad()
def evaluate_mse(net: PolicyNet, X: torch.Tensor, Y: torch.Tensor, per_output: bool = False) -> Any:
    """MSE of the clipped output (the one applied), averaged per sample (per output with ``per_output``)."""
    net.eval()
    err = applied_error(net(X), Y)
    net.train()
    return err.mean(0).tolist() if per_output else float(err.mean())


def _search_space(tc: TrainConfig, rng: np.random.Generator) -> tuple[tuple[int, ...], str]:
    while True:
        depth = int(rng.integers(2, 7))
        width = int(rng.integers(8, 49))
        act = str(rng.choice(["relu", "tanh", "gelu"]))
        hidden = (width,) * depth
        if param_count(hidden) * 4 <= tc.max_bytes:
            return hidden, act


def key(ctx: RunContext, dataset_key: str, search: int) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {"search": search}, {"dataset": dataset_key})


def get(ctx: RunContext, dataset_key: str, search: int = 0) -> tuple[Artifact, bool]:
    """The trained policy for ``dataset_key`` from the store, trained if missing.

    A stored policy whose weights fail their checks is quarantined (the store reports it) and
    trained again, visibly: the result then says ``cached: false``.
    """
    k = key(ctx, dataset_key, search)
    art = ctx.store.get(STAGE, k)
    if art is not None:
        try:
            load_weights(art)
            return art, True
        except GhcliError as exc:
            ctx.store.quarantine(art.path, str(exc))
    return _train(ctx, dataset_key, search, k), False


def _train(ctx: RunContext, dataset_key: str, search: int, k: str) -> Artifact:
    from ghcli.progress import stage_progress

    cfg: Config = ctx.config
    tc = cfg.train
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    rows = generate_stage.load_rows(ctx.store, dataset_key)
    ok = rows["success"].astype(bool).to_numpy()
    rows = rows[ok]
    train_d, val_d, test_d = split_days(rows["day"].to_numpy(), cfg.seed, tc.val_fraction)
    part = {n: rows[rows["day"].isin(s)] for n, s in (("train", train_d), ("val", val_d), ("test", test_d))}
    xy = {n: (p[list(W_NAMES)].to_numpy(), p[list(INPUT_NAMES)].to_numpy()) for n, p in part.items()}
    candidates = [(tuple(tc.hidden), tc.activation)]
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5EA]))
    # the fit's seed: the root seed alone by default (as before train.init_seed existed), else both
    fit_seed = cfg.seed if tc.init_seed == 0 else int(np.random.SeedSequence([cfg.seed, tc.init_seed]).generate_state(1)[0])
    candidates += [_search_space(tc, rng) for _ in range(search)]
    results = []
    best = None
    dagger_rows = dagger_replan_rows = 0
    with stage_progress(ctx.console, "train", disable=ctx.quiet) as prog:
        for i, (hidden, act) in enumerate(candidates):
            name = f"fit {i + 1}/{len(candidates)} {list(hidden)} {act}"
            task = prog.add_task(name, total=tc.max_epochs, unit="epochs")
            net, hist = fit(*xy["train"], *xy["val"], tc, fit_seed, hidden, act,
                            lambda e, v, t=task, n=name: prog.update(t, completed=e, description=f"{n}, val {v:.2e}"))
            prog.update(task, completed=tc.max_epochs)
            val = best_val_mse(hist)
            results.append({"hidden": str(list(hidden)), "activation": act, "params": param_count(hidden),
                            "bytes": param_count(hidden) * 4, "val_mse": val, "epochs": len(hist)})
            if best is None or val < best[0]:
                best = (val, net, hist)
                best_arch = (hidden, act)
        val, net, hist = best
        phase_s = {"fit_s": time.perf_counter() - t0, "dagger_s": 0.0, "refit_s": 0.0}
        for r in range(tc.dagger_rounds):
            t1 = time.perf_counter()
            extra = _dagger(ctx, PolicyWeights.from_net(net), dagger_days(sorted(train_d), tc.dagger_fraction, cfg.seed, r),
                            r, prog, dataset_key)
            t2 = time.perf_counter()
            phase_s["dagger_s"] += t2 - t1
            dagger_rows += len(extra)
            dagger_replan_rows += int(extra["origin"].str.endswith("_replan").sum())
            x_tr = np.vstack([xy["train"][0], extra[list(W_NAMES)].to_numpy()])
            y_tr = np.vstack([xy["train"][1], extra[list(INPUT_NAMES)].to_numpy()])
            xy["train"] = (x_tr, y_tr)
            name = f"refit after DAgger round {r + 1}"
            task = prog.add_task(name, total=tc.refit_epochs or tc.max_epochs, unit="epochs")
            tc_r, init = tc, None
            if tc.refit_epochs > 0:  # continue from the network that drove, on a shorter, gentler cycle
                tc_r, init = dataclasses.replace(tc, max_epochs=tc.refit_epochs, lr=tc.refit_lr), net
            net, hist = fit(*xy["train"], *xy["val"], tc_r, fit_seed, best_arch[0], best_arch[1],
                            lambda e, v, t=task, n=name: prog.update(t, completed=e, description=f"{n}, val {v:.2e}"),
                            init=init)
            val = best_val_mse(hist)
            phase_s["refit_s"] += time.perf_counter() - t2
            results.append({"hidden": str(list(best_arch[0])), "activation": best_arch[1],
                            "params": param_count(best_arch[0]), "bytes": param_count(best_arch[0]) * 4,
                            "val_mse": val, "epochs": len(hist)})
    Xt, Yt = (torch.from_numpy(a.astype(np.float32)) for a in xy["test"])
    per = evaluate_mse(net, Xt, Yt, per_output=True)
    weights = PolicyWeights.from_net(net)
    blob = weights.to_bytes()
    guard = Guard.fit(xy["train"][0], xy["val"][0], tc.guard_quantile, tc.guard_box_budget)  # incl. DAgger's rows
    guard_share = {f"guard_outside_{n}": float(np.mean(~guard.known(xy[n][0]))) for n in ("train", "val", "test")}
    metrics = {"params": param_count(weights.hidden), "bytes": weights.nbytes(), "hidden": list(weights.hidden),
               "activation": weights.activation, "val_mse": val, "test_mse": float(np.mean(per)),
               **{f"test_mse_{n}": v for n, v in zip(INPUT_NAMES, per, strict=True)},
               "epochs": len(hist), "wall_s": time.perf_counter() - t0, **phase_s, "rows_dagger": dagger_rows, "rows_dagger_replan": dagger_replan_rows, "rows_train": len(xy["train"][0]),
               "rows_val": len(xy["val"][0]), "rows_test": len(xy["test"][0]), "rows_excluded_failed": int((~ok).sum()),
               "days_train": len(train_d), "days_val": len(val_d), "days_test": len(test_d),
               "test_days": sorted(test_d), "guard_d2_max": guard.d2_max, "guard_quantile": guard.quantile, "guard_box_level": guard.box_level,
               "guard_bytes": guard.nbytes(), **guard_share, "kernels": {**kernel_settings(),
                                                                   "torch": torch.backends.cpu.get_cpu_capability()}}
    tables = {"history.parquet": pa.Table.from_pandas(pd.DataFrame(hist), preserve_index=False),
              "search.parquet": pa.Table.from_pandas(pd.DataFrame(results), preserve_index=False)}
    ds = ctx.store.get(generate_stage.STAGE, dataset_key)
    ds_payload = ds.meta["payload"] if ds is not None else {}
    payload = {"version": VERSION, "dataset": dataset_key, "seed": cfg.seed, "weather": ds_payload.get("weather"),
               "weather_key": ds_payload.get("weather_key")}
    return ctx.store.put(STAGE, k, payload, tables=tables, files={POLICY_FILE: blob, GUARD_FILE: guard.to_bytes()}, metrics=metrics)


def dagger_days(days: list[str], fraction: float, seed: int, round_: int) -> list[str]:
    """The seeded share of training days the network drives in DAgger round ``round_``."""
    if fraction >= 1.0:
        return list(days)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xDA6, round_]))
    n = max(1, round(fraction * len(days)))
    return sorted(rng.choice(days, size=n, replace=False).tolist())


def dataset_weather(ctx: RunContext, dataset_key: str) -> Config:
    """The configuration with the weather the dataset was labelled on (DAgger must drive the same climate)."""
    import dataclasses

    from ghcli.weather import load_weather

    art = ctx.store.get(generate_stage.STAGE, dataset_key)
    cfg = ctx.config
    payload = art.meta["payload"] if art is not None else {}
    source = payload.get("weather_source")
    if source is None:
        return cfg
    w = cfg.weather
    if load_weather(source, w.co2_out_ppm, w.max_gap_s).digest != payload.get("weather_digest"):
        raise GhcliError(f"dataset {dataset_key[:12]} was labelled on weather {source}, which has changed since; "
                         "generate the dataset again")
    return dataclasses.replace(cfg, weather=dataclasses.replace(w, source=source))


def _dagger(ctx: RunContext, weights: PolicyWeights, days: list[str], round_: int, prog: Any,
            dataset_key: str) -> pd.DataFrame:
    """NMPC labels of the states the network visits on the training days (parallel over days); a seeded share
    ``train.dagger_replan_share`` of them re-plans every ``train.dagger_replan_every_s``, as ``evaluate
    --replan-every`` does, so the rows include the re-planned references the network will meet; with
    ``train.dagger_plant_error`` every day runs on a random plant of that error."""
    import os

    from joblib import Parallel, delayed

    from ghcli.simulate import compile_solvers
    from stages.dagger import relabel_day

    cfg = dataset_weather(ctx, dataset_key)
    tc = cfg.train
    replanned = set(dagger_days(days, tc.dagger_replan_share, cfg.seed, 0x7E + round_)) if tc.dagger_replan_share > 0 else set()
    kinds = ("plan", "nmpc", "replan") if replanned else ("plan", "nmpc")
    compile_solvers(cfg, ctx.store, kinds, ctx.store.notice)  # once here, loaded by the workers
    task = prog.add_task(f"DAgger round {round_ + 1}: network drives, NMPC labels ({len(replanned)} of {len(days)} days "
                         "re-planning)", total=len(days), unit="days")
    frames = []
    par = Parallel(n_jobs=min(len(days), os.cpu_count() or 1), return_as="generator")
    for df in par(delayed(relabel_day)(cfg, str(ctx.store.root.resolve()), d, weights, round_,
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


def default_dataset(ctx: RunContext, jobs: int = 1) -> str:
    """Key of the configured dataset, generated (resumably) if missing."""
    return generate_stage.run(ctx, jobs=jobs).key


def check_args(search: int, jobs: int) -> None:
    if not 0 <= search <= 100:
        raise GhcliError(f"--search {search}: expected 0 to 100 candidates")
    generate_stage.check_args(jobs)


def run(ctx: RunContext, dataset_key: str | None = None, search: int = 0, jobs: int = 1) -> StageResult:
    check_args(search, jobs)
    if dataset_key is None:
        generate_stage.plan_days(ctx)  # the configured days exist in the record, before any work
        dataset_key = default_dataset(ctx, jobs)
    else:
        dataset_key = ctx.store.resolve(generate_stage.STAGE, dataset_key, "--dataset")
        if ctx.store.get(generate_stage.STAGE, dataset_key) is None:
            raise GhcliError(f"--dataset {dataset_key[:12]}: the dataset artifact is damaged (quarantined); "
                             "run ghcli generate again")
    art, cached = get(ctx, dataset_key, search)
    m = {k: v for k, v in art.meta["metrics"].items() if k != "test_days"}
    tables = {"search": art.table("search.parquet").to_pandas()} if search else {}
    return StageResult(STAGE, art.key, cached, [str(art.file(POLICY_FILE))], m, tables)

