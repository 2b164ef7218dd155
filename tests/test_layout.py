"""Named layouts of the optimisers' vectors: the layouts agree with the symbolic problems, and every
packing equals the hand-computed offsets the planner and the NMPC used before (so results are unchanged)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ghcli.config import Config
from ghcli.model.signals import ND, NU, NX
from ghcli.solvers.coarse import coarse_config
from ghcli.solvers.layout import Layout
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.solvers.planner import X_SCALE, DayPlanner

CFG = Config()


def test_blocks_views_and_packing():
    lay = Layout(("X", 2, 3), ("empty", 4, 0), ("U", 1, 2))
    assert lay.names == ("X", "U") and lay.size == 8 and lay["U"].offset == 6
    v = lay.pack(X=[[1, 2], [3, 4], [5, 6]], U=7.0)
    assert v.tolist() == [1, 2, 3, 4, 5, 6, 7, 7]
    lay.view(v, "X")[1] = [9, 9]  # a view writes into the vector
    assert v[2:4].tolist() == [9, 9]
    with pytest.raises(ValueError, match="missing"):
        lay.pack(X=0.0)
    with pytest.raises(ValueError, match="expected"):
        lay.vertcat(X=ca.SX.sym("X", 3, 2), U=ca.SX.sym("U", 1, 2))
    sym = lay.vertcat(X=ca.SX.sym("X", 2, 3), U=ca.SX.sym("U", 1, 2))
    assert sym.shape == (8, 1)
    # a block of zero size is not in the layout; what is given for it is ignored, an unknown name is refused
    assert "empty" not in lay
    assert lay.pack(X=0.0, U=1.0, empty=5.0).tolist() == [0.0] * 6 + [1.0, 1.0]
    assert lay.vertcat(X=ca.SX.sym("X", 2, 3), U=ca.SX.sym("U", 1, 2), empty=ca.SX.sym("E", 4, 0)).shape == (8, 1)
    with pytest.raises(ValueError, match="unknown"):
        lay.pack(X=0.0, U=1.0, other=1.0)


def test_the_planners_layouts_are_its_vectors_and_its_former_offsets():
    cfg = coarse_config(CFG)
    pl = DayPlanner(cfg, solver=False)
    N, deg = pl.N, cfg.plan.collocation_degree
    nlp = pl._nlp_mx
    assert (nlp["x"].numel(), nlp["p"].numel(), nlp["g"].numel()) == (pl.w_layout.size, pl.p_layout.size,
                                                                        pl.g_layout.size)
    # the constraints evaluated at a packed point, read through the layouts
    rng = np.random.default_rng(0)
    x0 = np.array([19.0, 650.0, 80.0, 1.0])
    w = pl._cold_guess(x0) + rng.uniform(-0.01, 0.01, pl.w_layout.size)
    p = pl.p_layout.pack(x0=x0, D=np.tile([10.0, 415.0, 6.0, 200.0], (N, 1)), prices=(0.2, 0.15, 0.9), gamma=1e-4)
    g = np.asarray(ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])(w, p)).ravel()
    X = pl.w_layout.view(w, "X") * X_SCALE
    assert np.allclose(pl.g_layout.view(g, "init")[0], (X[0] - x0) / X_SCALE)
    b = cfg.bounds
    band = np.array(b.x_soft_max) - np.array(b.x_soft_min)
    lo_expect = X[:, :3] - np.array(b.x_hard_min[:3]) + pl.w_layout.view(w, "S") * band
    assert np.allclose(pl.g_layout.view(g, "hard_lo"), lo_expect)
    # the hand-computed offsets the planner used before the layouts, as an independent oracle
    xs = x0 / X_SCALE
    old_guess = np.concatenate([np.tile(xs, N + 1), np.tile(xs, deg * N), np.full(NU * N, 0.05),
                                np.zeros(3 * (N + 1))])
    assert np.array_equal(pl._cold_guess(x0), old_guess)
    lbx_x = np.full(NX * (N + 1), -np.inf)
    lbx_x[3::4] = b.x_hard_min[3] / X_SCALE[3]
    old_lbx = np.concatenate([lbx_x, np.full(NX * deg * N, -np.inf), np.zeros(NU * N), np.zeros(3 * (N + 1))])
    assert np.array_equal(pl._lbx, old_lbx)
    d = rng.uniform(0, 1, (N, ND))
    old_p = np.concatenate([x0, d.ravel(), [0.2, 0.15, 0.9], [1e-4]])
    assert np.array_equal(pl.p_layout.pack(x0=x0, D=d, prices=(0.2, 0.15, 0.9), gamma=1e-4), old_p)
    n_eq = NX + NX * deg * N + NX * N
    assert np.array_equal(pl._ubg, np.concatenate([np.zeros(n_eq), np.full(2 * 3 * (N + 1), np.inf)]))


def test_the_nmpcs_layouts_are_its_vectors_and_its_former_offsets():
    nm = TrackingNmpc(CFG)
    N = nm.N
    assert (nm.nlp["x"].numel(), nm.nlp["p"].numel(), nm.nlp["g"].numel()) == (nm.w_layout.size, nm.p_layout.size,
                                                                              nm.g_layout.size)
    rng = np.random.default_rng(1)
    x, xref, uref, d = (rng.uniform(0, 1, 4), rng.uniform(0, 1, (N + 1, 4)), rng.uniform(0, 1, (N, 4)),
                        rng.uniform(0, 1, (N, 4)))
    p = nm.p_layout.pack(x0=x, Xref=xref, Uref=uref, D=d)
    assert np.array_equal(p, np.concatenate([x, xref.ravel(), uref.ravel(), d.ravel()]))
    nm._start(x, uref)
    cold = nm._call.arg["x0"].copy()
    assert np.array_equal(cold, np.concatenate([np.tile(x / nm._sc, N + 1), uref.ravel(), np.zeros(3 * N)]))
    prev = rng.uniform(0, 1, nm.w_layout.size)  # a previous solution: the warm start is it one step on
    nm._w = prev
    nm._start(x, uref)
    warm = nm.w_layout
    X, U = warm.view(prev, "X"), warm.view(prev, "U")
    want = warm.pack(X=np.vstack([x / nm._sc, X[2:], X[-1:]]), U=np.vstack([U[1:], U[-1:]]), S=0.0)
    assert np.array_equal(nm._call.arg["x0"], want)
    nm.reset()
    g = np.asarray(ca.Function("g", [nm.nlp["x"], nm.nlp["p"]], [nm.nlp["g"]])(cold, p)).ravel()
    assert np.allclose(nm.g_layout.view(g, "init"), 0.0)
    assert np.array_equal(nm._ubg, np.concatenate([np.zeros(NX * (N + 1)), np.full(6 * N, np.inf)]))
