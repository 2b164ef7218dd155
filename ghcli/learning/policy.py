"""The policy network u = pi_NN(w; Theta) (paper Sec. IV), its safe storage and fast inference.

Architecture: 16 inputs w = [x, x_ref, u_ref, d] (``ghcli.model.signals.W``) normalised with the training
split's mean and SD, hidden layers h^l = beta(b^l + W^l h^(l-1)), a linear output layer, and clipping of
the output to [0, 1] at inference (the labels sit on the bounds often, which a sigmoid
could only approach).  Memory as the paper counts it: N_Theta = sum n_l (n_(l-1) + 1).

Weights and normalisation are stored with safetensors (no code runs on load) and their
SHA-256 is checked before use.  Nothing here needs PyTorch (the network as a torch module is
``ghcli.learning.fit.PolicyNet``), so a controller loads without it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ghcli.errors import GhcliError
from ghcli.learning import tensors
from ghcli.model.signals import N_W, NU
from ghcli.store.artifacts import file_sha256

N_IN, N_OUT = N_W, NU  # w = [x, x_ref, u_ref, d] in, u out
ACTIVATIONS = ("relu", "tanh", "gelu")


def param_count(hidden: tuple[int, ...], n_in: int = N_IN, n_out: int = N_OUT) -> int:
    """N_Theta = sum_l n_l (n_(l-1) + 1)."""
    sizes = (n_in, *hidden, n_out)
    return sum(sizes[i + 1] * (sizes[i] + 1) for i in range(len(sizes) - 1))


@dataclass
class PolicyWeights:
    """Plain arrays: per layer (W (n_l, n_(l-1)), b (n_l,)), mean, std, activation; and the guard of the
    trained region (``ghcli.learning.guard.Guard``, stored in its own file) where the artifact has one."""

    layers: list[tuple[np.ndarray, np.ndarray]]
    mean: np.ndarray
    std: np.ndarray
    activation: str
    guard: Any = None

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(W.shape[0] for W, _ in self.layers[:-1])

    def to_bytes(self) -> bytes:
        """The safetensors file (weights, normalisation, architecture in the header metadata)."""
        arrays = {"mean": self.mean, "std": self.std}
        for i, (W, b) in enumerate(self.layers):
            arrays[f"W{i}"], arrays[f"b{i}"] = W, b
        return tensors.dump(arrays, {"activation": self.activation, "hidden": json.dumps(list(self.hidden))})

    def save(self, path: Path) -> None:
        Path(path).write_bytes(self.to_bytes())

    @classmethod
    def load(cls, path: Path, sha256: str | None = None, hidden: tuple[int, ...] | None = None,
             activation: str | None = None) -> PolicyWeights:
        """Load from safetensors, then validate everything the C export and inference rely on.

        With ``sha256``, a file that does not match is rejected; with ``hidden`` / ``activation``
        (from the artifact's metadata) the architecture must agree.  Every array must be float32,
        finite and of the shape its layer implies; std must be positive.
        """
        path = Path(path)
        if sha256 is not None and file_sha256(path) != sha256:
            raise GhcliError(f"policy {path}: does not match its recorded SHA-256 (tampered or corrupt)")
        try:
            t, meta = tensors.read(path.read_bytes())
            arch = json.loads(meta["hidden"])
            act = meta["activation"]
        except Exception as exc:
            raise GhcliError(f"policy {path}: not a readable policy file ({type(exc).__name__})") from None
        weights = cls._checked(t, arch, act, path)
        if hidden is not None and len(hidden) and tuple(hidden) != weights.hidden:
            raise GhcliError(
                f"policy {path}: hidden layers {list(weights.hidden)} differ from the recorded {list(hidden)}"
            )
        if activation is not None and activation != weights.activation:
            raise GhcliError(f"policy {path}: activation {weights.activation} differs from the recorded {activation}")
        return weights

    @classmethod
    def _checked(cls, t: dict[str, np.ndarray], arch: object, act: object, path: Path) -> PolicyWeights:
        def bad(why: str) -> GhcliError:
            return GhcliError(f"policy {path}: {why}")

        if act not in ACTIVATIONS:
            raise bad(f"unknown activation {act!r}")
        if not isinstance(arch, list) or not all(isinstance(h, int) and 1 <= h <= 4096 for h in arch) or not arch:
            raise bad(f"bad hidden-layer list {arch!r}")
        sizes = (N_IN, *arch, N_OUT)
        expected = {"mean": (N_IN,), "std": (N_IN,)}
        for i in range(len(sizes) - 1):
            expected[f"W{i}"], expected[f"b{i}"] = (sizes[i + 1], sizes[i]), (sizes[i + 1],)
        if set(t) != set(expected):
            raise bad(f"tensors {sorted(t)} do not match the architecture {list(arch)}")
        for name, shape in expected.items():
            a = t[name]
            if a.dtype != np.float32 or a.shape != shape:
                raise bad(f"{name} is {a.dtype} {a.shape}, expected float32 {shape}")
            if not np.all(np.isfinite(a)):
                raise bad(f"{name} holds non-finite values")
        if np.any(t["std"] <= 0):
            raise bad("std must be positive")
        layers = [(t[f"W{i}"], t[f"b{i}"]) for i in range(len(sizes) - 1)]
        return cls(layers, t["mean"], t["std"], str(act))

    def nbytes(self, bytes_per_param: int = 4) -> int:
        return param_count(self.hidden) * bytes_per_param


class NumpyPolicy:
    """One-sample inference without torch: float64 matrix-vector products, output clipped."""

    def __init__(self, weights: PolicyWeights) -> None:
        self.layers = [(W.astype(np.float64), b.astype(np.float64)) for W, b in weights.layers]
        self.mean = weights.mean.astype(np.float64)
        self.inv_std = 1.0 / weights.std.astype(np.float64)
        act = weights.activation
        self.act = {"relu": lambda h: np.maximum(h, 0.0, out=h), "tanh": np.tanh,
                    "gelu": lambda h: 0.5 * h * (1 + np.tanh(0.7978845608 * (h + 0.044715 * h**3)))}[act]

    def raw(self, w: np.ndarray) -> np.ndarray:
        """Unclipped output for w (16,) or (n, 16).

        One sample (the closed loop's case) is computed without BLAS, whose kernels NumPy's OpenBLAS
        picks by CPU: products and NumPy's own sums, so a DAgger round gives the same trajectory on any
        machine (``ghcli.kernels``); batches use the matrix product."""
        h = (np.asarray(w, float) - self.mean) * self.inv_std
        one = h.ndim == 1
        for i, (W, b) in enumerate(self.layers):
            z = (W * h).sum(axis=1) + b if one else h @ W.T + b
            h = self.act(z) if i < len(self.layers) - 1 else z
        return h

    def __call__(self, w: np.ndarray) -> np.ndarray:
        return np.clip(self.raw(w), 0.0, 1.0)
