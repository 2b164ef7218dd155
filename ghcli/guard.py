"""The guard: is the network's input w inside the region it was trained on?

The network imitates the NMPC only where its training data went.  The guard measures the
Mahalanobis distance of w from the training rows,

    d2(w) = || P (w - mu) ||^2,   P = L^-1 diag(1/s),   L L^T = cov((w - mu) / s) + eps I,

with mu and s the training rows' mean and SD (at least 0.1 % of 1 + |mu|) and L lower triangular (so P is lower
triangular: 136 multiply-adds for the 16 inputs).  A step whose d2 exceeds ``d2_max`` is
handed to the NMPC.  ``d2_max`` is a quantile of d2 over the validation days' rows (not the
training rows, which the covariance was fitted on): at quantile q, a share 1 - q of steps
like the training data's goes to the NMPC.

Why Mahalanobis and not per-feature ranges: the inputs that matter move together (the
state x and its reference x_ref, the plan's u_ref and the weather d), and a network fails
where that relation breaks (a re-planned reference that jumps away from the state, a state
far from its reference on another greenhouse) while every feature alone stays in range.  A
density estimate (k nearest neighbours, a mixture) would see more but costs microseconds and
kilobytes per step; d2 costs a fraction of the policy's own multiply-adds.

The statistics are stored beside the weights (``guard.safetensors``) and are not part of the
network's 14 kB budget: 612 bytes of float32 in the C export (mu, P's lower triangle, d2_max).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load, save

from ghcli.errors import GhcliError
from ghcli.policy import N_IN, canonical_header
from ghcli.store import file_sha256

GUARD_FILE = "guard.safetensors"
RIDGE = 1e-6  # on the standardised covariance: features that move together stay invertible
SD_FLOOR = 1e-3  # s >= 0.1 % of (1 + |mu|): a feature that never varied in training (outdoor CO2, night-time
# radiation) flags a change beyond that, not every rounding difference


@dataclass
class Guard:
    """mu (16,), P (16, 16) lower triangular, d2_max, and the quantile it was chosen at."""

    mean: np.ndarray
    P: np.ndarray
    d2_max: float
    quantile: float

    @classmethod
    def fit(cls, x_train: np.ndarray, x_val: np.ndarray, quantile: float) -> Guard:
        """Statistics from the training rows ``x_train`` (n, 16); threshold at ``quantile`` of the
        validation rows' d2."""
        x_train = np.asarray(x_train, float)
        mu = x_train.mean(0)
        s = np.maximum(x_train.std(0), SD_FLOOR * (1.0 + np.abs(mu)))
        z = (x_train - mu) / s
        cov = np.cov(z, rowvar=False) + RIDGE * np.eye(N_IN)
        L = np.linalg.cholesky(cov)
        P = np.linalg.solve(L, np.eye(N_IN)) / s  # L^-1 diag(1/s): still lower triangular
        P = np.tril(P)
        g = cls(mu.astype(np.float32), P.astype(np.float32), np.inf, float(quantile))
        d2 = g.d2(x_val if len(x_val) else x_train)
        g.d2_max = float(np.float32(np.quantile(d2, quantile)))  # as stored: Python and C compare alike
        return g

    def d2(self, w: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of w (16,) or (n, 16) [dimensionless]."""
        z = (np.asarray(w, float) - self.mean.astype(float)) @ self.P.astype(float).T
        return np.sum(z * z, axis=-1)

    def known(self, w: np.ndarray) -> np.ndarray | bool:
        """True where w is inside the trained region (d2 <= d2_max)."""
        return self.d2(w) <= self.d2_max

    def nbytes(self) -> int:
        """float32 bytes of the statistics: mu, the lower triangle of P, d2_max."""
        return 4 * (N_IN + N_IN * (N_IN + 1) // 2 + 1)

    def to_bytes(self) -> bytes:
        blob = save({"mean": self.mean.astype(np.float32), "P": self.P.astype(np.float32),
                     "d2_max": np.array([self.d2_max], np.float32)}, metadata={"quantile": repr(self.quantile)})
        return canonical_header(blob)

    @classmethod
    def load(cls, path: Path, sha256: str | None = None) -> Guard:
        """Read and check a guard file (shapes, finiteness, lower-triangular P, positive threshold)."""
        path = Path(path)
        if sha256 is not None and file_sha256(path) != sha256:
            raise GhcliError(f"guard {path}: does not match its recorded SHA-256 (tampered or corrupt)")
        try:
            blob = path.read_bytes()
            t = load(blob)
            n = int.from_bytes(blob[:8], "little")
            import json

            quantile = float(json.loads(blob[8:8 + n])["__metadata__"]["quantile"])
        except Exception as exc:
            raise GhcliError(f"guard {path}: not a readable guard file ({type(exc).__name__})") from None
        shapes = {"mean": (N_IN,), "P": (N_IN, N_IN), "d2_max": (1,)}
        for name, shape in shapes.items():
            if name not in t or t[name].shape != shape or t[name].dtype != np.float32 or not np.all(np.isfinite(t[name])):
                raise GhcliError(f"guard {path}: {name} missing, of the wrong shape or not finite")
        if np.any(np.triu(t["P"], 1) != 0) or not float(t["d2_max"][0]) > 0:
            raise GhcliError(f"guard {path}: P is not lower triangular or the threshold is not positive")
        return cls(t["mean"], t["P"], float(t["d2_max"][0]), quantile)
