"""Training the network that imitates the NMPC (paper Sec. IV): the torch module, the split by day, the loss
of the applied input, the fit with its schedule, and the random search of architectures under the budget.

Deterministic on CPU: one thread (``stages.train``), seeded generators, deterministic algorithms.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

from ghcli.config import TrainConfig
from ghcli.errors import GhcliError
from ghcli.learning.policy import N_IN, N_OUT, PolicyWeights, param_count

TORCH_ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "gelu": torch.nn.GELU}


class PolicyNet(torch.nn.Module):
    """MLP 16 -> hidden -> 4 with normalisation buffers; forward returns the unclipped output."""

    def __init__(self, hidden: tuple[int, ...], activation: str = "relu") -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        prev = N_IN
        for h in hidden:
            layers += [torch.nn.Linear(prev, h), TORCH_ACTIVATIONS[activation]()]
            prev = h
        layers.append(torch.nn.Linear(prev, N_OUT))
        self.body = torch.nn.Sequential(*layers)
        self.register_buffer("mean", torch.zeros(N_IN))
        self.register_buffer("std", torch.ones(N_IN))
        self.hidden, self.activation = tuple(hidden), activation

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.body((w - self.mean) / self.std)

    def linears(self) -> list[torch.nn.Linear]:
        return [m for m in self.body if isinstance(m, torch.nn.Linear)]


def weights_of(net: PolicyNet) -> PolicyWeights:
    """The network's weights and normalisation as float32 arrays."""
    layers = [(m.weight.detach().numpy().astype(np.float32), m.bias.detach().numpy().astype(np.float32))
              for m in net.linears()]
    return PolicyWeights(layers, net.mean.numpy().astype(np.float32), net.std.numpy().astype(np.float32),
                         net.activation)


def net_of(weights: PolicyWeights) -> PolicyNet:
    """The torch module of stored weights (evaluation mode)."""
    net = PolicyNet(weights.hidden, weights.activation)
    with torch.no_grad():
        for m, (W, b) in zip(net.linears(), weights.layers, strict=True):
            m.weight.copy_(torch.from_numpy(W))
            m.bias.copy_(torch.from_numpy(b))
        net.mean.copy_(torch.from_numpy(weights.mean))
        net.std.copy_(torch.from_numpy(weights.std))
    return net.eval()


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


def _initial_net(x_tr: np.ndarray, hidden: tuple[int, ...], activation: str, init: PolicyNet | None) -> PolicyNet:
    """``init``'s weights and normalisation, or a fresh network (from torch's seeded generator) normalised on
    the training rows."""
    net = PolicyNet(hidden, activation)
    if init is not None:
        net.load_state_dict(init.state_dict())
    else:
        mean = x_tr.mean(0)
        std = np.maximum(x_tr.std(0), 1e-6)
        net.mean.copy_(torch.from_numpy(mean.astype(np.float32)))
        net.std.copy_(torch.from_numpy(std.astype(np.float32)))
    return net


def _scheduler(opt: torch.optim.Optimizer, tc: TrainConfig, n_rows: int) -> Any:
    """One-cycle (stepped every batch: warm-up over the first 15 %, then cosine annealing to lr / 1e5) or the
    learning rate cut on a plateau of the validation error (stepped every epoch)."""
    if tc.schedule == "onecycle":
        steps = tc.max_epochs * -(-n_rows // tc.batch_size)
        return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=steps + 1, pct_start=0.15)
    return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=tc.lr_factor, patience=tc.lr_patience)


def _epoch(net: PolicyNet, opt: torch.optim.Optimizer, sched: Any, X: torch.Tensor, Y: torch.Tensor,
           perm: torch.Tensor, tc: TrainConfig, loss_fn: Any) -> float:
    """One pass over the rows in the order ``perm``; the mean training loss per row."""
    net.train()
    total = 0.0
    for i in range(0, len(X), tc.batch_size):
        idx = perm[i:i + tc.batch_size]
        opt.zero_grad()
        loss = loss_fn(net(X[idx]), Y[idx])
        loss.backward()
        opt.step()
        if tc.schedule == "onecycle":
            sched.step()
        total += float(loss.detach()) * len(idx)
    return total / len(X)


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
    net = _initial_net(x_tr, hidden, activation, init)
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr)
    sched = _scheduler(opt, tc, len(x_tr))
    X, Y = torch.from_numpy(x_tr.astype(np.float32)), torch.from_numpy(y_tr.astype(np.float32))
    Xv, Yv = torch.from_numpy(x_va.astype(np.float32)), torch.from_numpy(y_va.astype(np.float32))
    gen = torch.Generator().manual_seed(seed)
    power = tc.loss_power if tc.loss == "applied" else 2.0
    loss_fn = functools.partial(applied_loss, power=power) if tc.loss == "applied" else torch.nn.functional.mse_loss
    best, best_state, bad, history = np.inf, None, 0, []
    for epoch in range(tc.max_epochs):
        train_loss = _epoch(net, opt, sched, X, Y, torch.randperm(len(X), generator=gen), tc, loss_fn)
        val, val_mse = validation_errors(net, Xv, Yv, power)  # the criterion, and the MSE it is reported as
        if tc.schedule != "onecycle":
            sched.step(val)
        history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val, "val_mse": val_mse,
                        "lr": opt.param_groups[0]["lr"]})
        if progress is not None:
            progress(epoch + 1, val)
        if val < best - 1e-9:
            best, bad = val, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= tc.patience and tc.schedule != "onecycle":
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


def search_space(tc: TrainConfig, rng: np.random.Generator) -> tuple[tuple[int, ...], str]:
    while True:
        depth = int(rng.integers(2, 7))
        width = int(rng.integers(8, 49))
        act = str(rng.choice(["relu", "tanh", "gelu"]))
        hidden = (width,) * depth
        if param_count(hidden) * 4 <= tc.max_bytes:
            return hidden, act
