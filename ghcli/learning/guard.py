"""The guard: is the network's input w inside the region it was trained on?

The network imitates the NMPC only where its training data went.  The guard asks two questions
of every input, and hands the step to the NMPC if either fails:

* **Is every feature inside the range the training rows covered?**  The box [lo, hi] holds the
  training rows' per-feature quantiles 1 - q_box and q_box, each moved out by 2 % of their distance.  A climate
  the network never saw
  (a Dutch December for a network trained on a North Carolina season: outdoor air colder, humidity
  references higher than in 99.9 % of its rows) leaves it while each relation between features
  may look ordinary.
* **Do the features relate as they did in training?**  The squared Mahalanobis distance

      d2(w) = || P (w - mu) ||^2,   P = L^-1 diag(1/s),   L L^T = cov((w - mu) / s) + eps I,

  with mu and s the training rows' mean and SD (at least 0.1 % of 1 + |mu|) and L lower
  triangular (so P is: 136 multiply-adds for the 16 inputs), above ``d2_max``.  It sees a
  broken relation (a reference far from the state) that no single feature shows.

Both thresholds are chosen on the **validation days' rows**, which the statistics were not fitted
on: ``d2_max`` is their ``quantile`` (0.999), and the box is the narrowest of ``BOX_LEVELS`` that
leaves at most ``box_budget`` (1 %) of them outside; a step like the training data's goes to the
NMPC with about that probability.  A density estimate (nearest neighbours, a mixture) would see
more but costs microseconds and kilobytes per step; box and d2 together cost 32 comparisons and 136
multiply-adds, less than the policy's own 3,358.

The statistics are stored beside the weights (``guard.safetensors``) and are not part of the
network's 14 kB budget: 740 bytes of float32 in the C export (lo, hi, mu, P's lower triangle, d2_max).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ghcli.errors import GhcliError
from ghcli.learning import tensors
from ghcli.model.signals import N_W
from ghcli.store.artifacts import file_sha256

GUARD_FILE = "guard.safetensors"
BOX_LEVELS = (0.99, 0.995, 0.999, 0.9995, 0.9999, 1.0)  # candidate q_box, narrowest box first
BOX_MARGIN = 0.02  # each edge moved out by 2 % of the feature's quantile range: values at a bound (a plan's
# u_ref at 0, a reference on the soft band's edge) sit just beyond the rows' 0.1 % quantile on ordinary days
RIDGE = 1e-6  # on the standardised covariance: features that move together stay invertible
SD_FLOOR = 1e-3  # s >= 0.1 % of (1 + |mu|): a feature that never varied in training (outdoor CO2, night-time
# radiation) flags a change beyond that, not every rounding difference


def _f32_outward(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lo and hi in float32, rounded outward, so that every row inside in float64 stays inside."""
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32 > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32 < hi, np.nextafter(hi32, np.float32(np.inf)), hi32)
    return lo32.astype(np.float32), hi32.astype(np.float32)


@dataclass
class Guard:
    """The box lo, hi (16,), mu (16,), P (16, 16) lower triangular, d2_max; the levels they were chosen at."""

    mean: np.ndarray
    P: np.ndarray
    d2_max: float
    quantile: float
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    box_level: float = 1.0

    @classmethod
    def fit(cls, x_train: np.ndarray, x_val: np.ndarray, quantile: float, box_budget: float = 0.01) -> Guard:
        """Statistics from the training rows ``x_train`` (n, 16); d2_max at ``quantile`` of the validation
        rows' d2, and the narrowest box of ``BOX_LEVELS`` that leaves at most ``box_budget`` of them out."""
        x_train = np.asarray(x_train, float)
        x_val = np.asarray(x_val, float) if len(x_val) else x_train
        mu = x_train.mean(0)
        s = np.maximum(x_train.std(0), SD_FLOOR * (1.0 + np.abs(mu)))
        z = (x_train - mu) / s
        cov = np.cov(z, rowvar=False) + RIDGE * np.eye(N_W)
        L = np.linalg.cholesky(cov)
        P = np.tril(np.linalg.solve(L, np.eye(N_W)) / s)  # L^-1 diag(1/s): still lower triangular
        g = cls(mu.astype(np.float32), P.astype(np.float32), np.inf, float(quantile))
        g.d2_max = float(np.float32(np.quantile(g.d2(x_val), quantile)))  # as stored: Python and C compare alike
        for level in BOX_LEVELS:
            q_lo, q_hi = np.quantile(x_train, 1.0 - level, axis=0), np.quantile(x_train, level, axis=0)
            pad = BOX_MARGIN * (q_hi - q_lo)
            lo, hi = _f32_outward(q_lo - pad, q_hi + pad)
            if np.mean(np.any((x_val < lo) | (x_val > hi), axis=1)) <= box_budget or level == BOX_LEVELS[-1]:
                g.lo, g.hi, g.box_level = lo, hi, float(level)
                break
        return g

    def d2(self, w: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of w (16,) or (n, 16) [dimensionless]."""
        z = (np.asarray(w, float) - self.mean.astype(float)) @ self.P.astype(float).T
        return np.sum(z * z, axis=-1)

    def in_box(self, w: np.ndarray) -> np.ndarray | bool:
        """True where every feature of w lies inside the training box (False for NaN)."""
        w = np.asarray(w, float)
        if self.lo is None:
            return np.ones(w.shape[:-1], bool) if w.ndim > 1 else True
        return np.all((w >= self.lo) & (w <= self.hi), axis=-1)

    def score(self, w: np.ndarray) -> np.ndarray | float:
        """d2(w) inside the box, +inf outside it: the step is the network's where score <= d2_max."""
        return np.where(self.in_box(w), self.d2(w), np.inf)

    def known(self, w: np.ndarray) -> np.ndarray | bool:
        """True where w is inside the trained region: in the box and d2 <= d2_max."""
        return self.in_box(w) & (self.d2(w) <= self.d2_max)

    def nbytes(self) -> int:
        """float32 bytes of the statistics in the C export: lo, hi, mu, the lower triangle of P, d2_max."""
        return 4 * (3 * N_W + N_W * (N_W + 1) // 2 + 1)

    def to_bytes(self) -> bytes:
        return tensors.dump({"mean": self.mean.astype(np.float32), "P": self.P.astype(np.float32),
                             "d2_max": np.array([self.d2_max], np.float32), "lo": np.asarray(self.lo, np.float32),
                             "hi": np.asarray(self.hi, np.float32)},
                            {"quantile": repr(self.quantile), "box_level": repr(self.box_level)})

    @classmethod
    def load(cls, path: Path, sha256: str | None = None) -> Guard:
        """Read and check a guard file (shapes, finiteness, lower-triangular P, positive threshold, lo <= hi)."""
        path = Path(path)
        if sha256 is not None and file_sha256(path) != sha256:
            raise GhcliError(f"guard {path}: does not match its recorded SHA-256 (tampered or corrupt)")
        try:
            t, meta = tensors.read(path.read_bytes())
            quantile, box_level = float(meta["quantile"]), float(meta["box_level"])
        except Exception as exc:
            raise GhcliError(f"guard {path}: not a readable guard file ({type(exc).__name__})") from None
        shapes = {"mean": (N_W,), "P": (N_W, N_W), "d2_max": (1,), "lo": (N_W,), "hi": (N_W,)}
        for name, shape in shapes.items():
            if (name not in t
                or t[name].shape != shape
                or t[name].dtype != np.float32
                or not np.all(np.isfinite(t[name]))):
                raise GhcliError(f"guard {path}: {name} missing, of the wrong shape or not finite")
        if np.any(np.triu(t["P"], 1) != 0) or not float(t["d2_max"][0]) > 0 or np.any(t["lo"] > t["hi"]):
            raise GhcliError(f"guard {path}: P is not lower triangular, the threshold not positive or lo > hi")
        return cls(t["mean"], t["P"], float(t["d2_max"][0]), quantile, t["lo"], t["hi"], box_level)
