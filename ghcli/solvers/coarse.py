"""The planner's coarse-to-fine start (``plan.start = "coarse"``; docs/model.md, Planner start): the day solved
on coarser grids first, each solution refined into a primal-dual starting point on the next finer grid."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.model.signals import NX

if TYPE_CHECKING:
    from ghcli.solvers.planner import DayPlanner

# how each block moves to a finer grid (``refine``): at nodes, collocation points, interval ends, held over an
# interval, or the single initial condition
W_KIND = {"X": "node", "XC": "col", "U": "step", "S": "node", "E": "step"}
G_KIND = {"init": "first", "coll": "col", "cont": "end", "hard_lo": "node", "hard_hi": "node", "soft_lo": "step",
          "soft_hi": "step"}
W_PRICED = ("U", "S", "E")  # blocks whose bound multipliers price per-interval terms (divided by r on refining)
G_EQUALITIES = ("init", "coll", "cont")  # constraints whose multipliers approximate the costate (kept)


def nlp_config(cfg: Config) -> Config:
    """``cfg`` with the planner's starting-point settings at their defaults: what its NLP is built from
    (so that a compiled NLP is shared by both ``plan.start`` settings)."""
    return dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, start="cold", coarse_factor=6, mid_factor=1))


def coarse_config(cfg: Config) -> Config:
    """The planner's problem on a grid ``plan.coarse_factor`` times coarser (``plan.start = "coarse"``),
    solved cold: the first grid of the coarse start."""
    f, base = cfg.plan.coarse_factor, nlp_config(cfg)
    return dataclasses.replace(base, plan=dataclasses.replace(base.plan, n_steps=base.plan.n_steps // f,
                                                              dt=base.plan.dt * f))


def mid_config(cfg: Config) -> Config:
    """The planner's problem on the intermediate grid ``plan.mid_factor`` times coarser, itself started from
    the coarse grid (whose ``coarse_config`` is the same problem as ``cfg``'s)."""
    m, pc = cfg.plan.mid_factor, cfg.plan
    return dataclasses.replace(cfg, plan=dataclasses.replace(pc, n_steps=pc.n_steps // m, dt=pc.dt * m,
                                                             coarse_factor=pc.coarse_factor // m, mid_factor=1))


def coarse_levels(cfg: Config) -> list[tuple[str, Config]]:
    """(compiled kind, configuration) of the coarser planners that start the planner of ``cfg``, coarsest
    first: none for ``plan.start = "cold"``, the coarse grid, and with ``plan.mid_factor`` > 1 the
    intermediate grid (itself started from the coarse one)."""
    if cfg.plan.start != "coarse":
        return []
    return [("plan_coarse", coarse_config(cfg)), *([("plan_mid", mid_config(cfg))] if cfg.plan.mid_factor > 1 else [])]


def _interp(t_new: np.ndarray, t_old: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Each column of ``a`` (len(t_old), m), linearly interpolated at ``t_new`` [s]: (len(t_new), m)."""
    return np.column_stack([np.interp(t_new, t_old, a[:, j]) for j in range(a.shape[1])])


def refine(fine: DayPlanner, coarse: DayPlanner, last: dict[str, np.ndarray], r: int) -> dict[str, np.ndarray]:
    """A primal-dual starting point for ``fine`` from ``last``, the solution of the same problem on the grid
    ``r`` times coarser (``coarse.last``).

    States are interpolated in time along the coarse collocation trajectory (nodes and collocation points),
    inputs and per-interval slacks held over each coarse interval.  Multipliers of the equalities (initial
    state, collocation, continuity) approximate the costate and carry over as they are; those of the bounds
    and inequalities price per-interval terms of the objective, which scale with the interval's length, so
    they are divided by ``r``.
    """
    deg = fine.deg
    tau = np.asarray(ca.collocation_points(deg, "radau"), float) if deg else np.zeros(0)
    t = {"f": fine.cfg.plan.dt, "c": coarse.cfg.plan.dt}

    def grid(kind: str, n: int, g: str) -> np.ndarray:  # the times [s] a block's columns sit at
        k = np.arange(n + (kind == "node"), dtype=float)
        return {"node": k, "end": k + 1.0, "col": k[:, None] + tau[None, :]}[kind] * t[g]

    def lift(v: np.ndarray, kind: str, rows: int) -> np.ndarray:  # one coarse block (cols, rows) -> the fine block
        if kind == "first":
            return v
        if kind == "step":
            return np.repeat(v, r, axis=0)
        if kind == "col":
            a = v.reshape(coarse.N, deg, rows // deg)  # per interval: x(tau_1), ..., x(tau_deg)
            tc, tf = grid("col", coarse.N, "c"), grid("col", fine.N, "f")
            return np.stack([_interp(tf[:, j], tc[:, j], a[:, j]) for j in range(deg)], axis=1).reshape(fine.N, rows)
        return _interp(grid(kind, fine.N, "f"), grid(kind, coarse.N, "c"), v)

    def lifted(v: np.ndarray, which: str, scale: dict[str, float]) -> np.ndarray:
        src, dst = getattr(coarse, f"{which}_layout"), getattr(fine, f"{which}_layout")
        kinds = W_KIND if which == "w" else G_KIND
        return dst.pack(**{b.name: lift(src.view(v, b.name), kinds[b.name], b.rows) * scale.get(b.name, 1.0)
                           for b in src.blocks})

    lw = coarse.w_layout
    x = lifted(last["x"], "w", {})
    if deg:  # the states along the coarse collocation trajectory (node 0, then every collocation point)
        traj_t = np.concatenate([[0.0], grid("col", coarse.N, "c").ravel()])
        traj = np.vstack([lw.view(last["x"], "X")[:1], lw.view(last["x"], "XC").reshape(-1, NX)])
        fine.w_layout.view(x, "X")[:] = _interp(grid("node", fine.N, "f"), traj_t, traj)
        fine.w_layout.view(x, "XC")[:] = np.stack([_interp(grid("col", fine.N, "f")[:, j], traj_t, traj)
                                                   for j in range(deg)], axis=1).reshape(fine.N, -1)
    # bound and inequality multipliers price per-interval terms, which scale with the interval's length
    lam_x = lifted(last["lam_x"], "w", {n: 1 / r for n in W_PRICED})
    lam_g = lifted(last["lam_g"], "g", {b.name: 1 / r for b in coarse.g_layout.blocks if b.name not in G_EQUALITIES})
    return {"x": x, "lam_x": lam_x, "lam_g": lam_g}
