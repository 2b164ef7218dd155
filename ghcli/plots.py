"""Figures in the style of the paper's Figs. 1-2: states with reference, soft and hard bounds, and inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ghcli.config import Config
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES, STATE_UNITS


def plot_day(path: Path, cfg: Config, hours_x: np.ndarray, runs: dict[str, tuple[np.ndarray, np.ndarray]],
             x_ref: np.ndarray | None, hours_ref: np.ndarray | None, title: str) -> Path:
    """Write a PNG: four state panels (soft bounds red, hard green, dashed) and four input panels.

    ``runs`` maps a label to (x (n+1, 4), u (n, 4)) sampled at ``hours_x`` (n+1,) [h].
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = cfg.bounds
    fig, axes = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    for j in range(4):
        ax = axes[j, 0]
        if x_ref is not None:
            ax.plot(hours_ref, x_ref[:, j], "k--", lw=1.2, label="reference")
        for label, (x, _u) in runs.items():
            ax.plot(hours_x[: len(x)], x[:, j], lw=1.0, label=label)
        if j < 3:
            for v in (b.x_soft_min[j], b.x_soft_max[j]):
                ax.axhline(v, color="red", ls="--", lw=0.8)
            for v in (b.x_hard_min[j], b.x_hard_max[j]):
                ax.axhline(v, color="green", ls="--", lw=0.8)
        ax.set_ylabel(f"{STATE_NAMES[j]} [{STATE_UNITS[j]}]")
        ax2 = axes[j, 1]
        for label, (_x, u) in runs.items():
            ax2.step(hours_x[: len(u)], u[:, j], where="post", lw=0.9, label=label)
        ax2.set_ylim(-0.05, 1.05)
        ax2.set_ylabel(f"{INPUT_NAMES[j]} [-]")
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("time [h]")
    axes[-1, 1].set_xlabel("time [h]")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
