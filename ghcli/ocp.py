"""Upper level: the day-ahead economic OCP (paper Sec. III-A, eq. 9), built once.

min  sum_k L(x_k+1, u_k) - V(x_N) + hard-bound exact penalty + input-move regularisation
s.t. x_k+1 = Phi(x_k, u_k, d_k)   (Radau collocation of degree ``plan.collocation_degree`` over each
     300 s step, the paper's choice; ``plan.discretisation = "rk4"`` uses RK4 sub-steps instead, flag F7)
     x_0 = x0,  0 <= u <= 1,  x in X relaxed by slacks s >= 0 (exact L1 penalty)

The soft-band penalty of L is the paper's smoothed max (eq. 8, ``plan.soft_penalty = "smooth"``,
the default) or, with ``"slack"``, exact epigraph slacks E >= 0: the gamma -> 0 limit of the paper's
penalty.  Measured: the exact form is no faster (median 108 against 77 IPOPT iterations on 8 sampled
days; 120 over the 244 days of a dataset) and its plans ride the band's edge, so that tracking errors
of hundredths of a kelvin count as violation minutes (559 a day at 1 % error, 86 beyond 0.05 K).

The NLP is an ``nlpsol`` (IPOPT; compiled C from ``ghcli.compiled`` when a compiler is there,
else the expanded SX graph) whose parameters are the initial
state, the day's forecast and the three prices, so one solver serves every day.
Decision variables are scaled by typical magnitudes.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.economics import cost_parts, terminal_value
from ghcli.layout import Layout
from ghcli.model import ND, NU, NX, build_collocation, build_rk4

X_SCALE = np.array([10.0, 1000.0, 100.0, 1.0])
WARM_MU_INIT = 1e-6  # barrier parameter at a primal-dual warm start (not a default: see benchmarks/bench_plan.py --warm)
TAIL_SLACK = 1e3  # hard-bound slack fixed on the inactive tail of a re-plan [band widths]: never binding
# MUMPS workspace beyond its estimate [%] (IPOPT's default 1000).  Only the workspace size: the factors and
# iterates are the same, but a 10x workspace is fresh memory (page faults) on every factorisation, while 100 % is
# reused.  Too small a workspace is not an error: IPOPT's MUMPS interface enlarges it and factorises again.
MUMPS_MEM_PERCENT = 100
# plan.ordering -> MUMPS ICNTL(7), IPOPT's mumps_pivot_order.  The approximate-minimum-degree orders (amd, qamd)
# give cheaper factorisations of these KKT matrices than MUMPS's automatic choice (auto, which picks AMF), the
# same problem solved (docs/experiments.md, planner).  1 (a user-supplied order) has no use here.
MUMPS_ORDERING = {"amd": 0, "amf": 2, "pord": 4, "qamd": 6, "auto": 7}
# Barrier parameter when starting from the refined coarse solution (plan.start = "coarse"): low enough to keep
# the coarse solution's progress, high enough not to stop at the acceptable level (docs/experiments.md, planner).
COARSE_MU_INIT = 1e-5
# how each block moves to a finer grid (DayPlanner.refine): at nodes, collocation points, interval ends,
# held over an interval, or the single initial condition
W_KIND = {"X": "node", "XC": "col", "U": "step", "S": "node", "E": "step"}
G_KIND = {"init": "first", "coll": "col", "cont": "end", "hard_lo": "node", "hard_hi": "node", "soft_lo": "step",
          "soft_hi": "step"}
WARM_PUSH = ("warm_start_bound_push", "warm_start_bound_frac", "warm_start_slack_bound_push",
             "warm_start_slack_bound_frac", "warm_start_mult_bound_push")


def nlp_config(cfg: Config) -> Config:
    """``cfg`` with the planner's starting-point settings at their defaults: what its NLP is built from
    (so that a compiled NLP is shared by both ``plan.start`` settings)."""
    pc = cfg.plan
    return dataclasses.replace(cfg, plan=dataclasses.replace(pc, start="cold", coarse_factor=6, mid_factor=1))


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


def _interp(t_new: np.ndarray, t_old: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Each column of ``a`` (len(t_old), m), linearly interpolated at ``t_new`` [s]: (len(t_new), m)."""
    return np.column_stack([np.interp(t_new, t_old, a[:, j]) for j in range(a.shape[1])])


@dataclass
class PlanSolution:
    """A day's plan: x (N+1, 4), u (N, 4), slack (N+1, 3) and solver facts."""

    x: np.ndarray
    u: np.ndarray
    slack: np.ndarray
    status: str
    success: bool
    iterations: int
    solve_s: float
    objective: float
    start: str = "cold"  # cold, coarse, or coarse-failed (the coarse route failed and the day was solved cold)
    coarse_iterations: int = 0  # IPOPT iterations on the coarser grids that started it (start = coarse)


class DayPlanner:
    """The economic OCP for one day, built once and solved for any forecast and x0."""

    def __init__(self, cfg: Config, library: Path | str | None = None, solver: bool = True,
                 shrinking: bool = False, coarse: DayPlanner | None = None) -> None:
        """Build the OCP for ``cfg``; ``library`` is its compiled NLP (``generate_c``) if there is one.

        ``solver=False`` builds the symbolic problem only (for ``generate_c``), not the in-process solver.
        ``shrinking=True`` builds the re-planning variant (``solve_rest``): the same N intervals with a
        parameter ``active`` (N,) of 1s then 0s, so that one compiled NLP serves every remaining horizon;
        the inactive tail has its inputs and slacks fixed by bounds and costs nothing.
        ``coarse`` (with ``plan.start = "coarse"``) is the same problem on a coarser grid (``mid_config``,
        itself started from ``coarse_config``'s grid, or ``coarse_config`` directly when ``plan.mid_factor``
        is 1): ``solve`` then starts from its refined primal-dual solution (``refine``).
        """
        self.cfg = cfg
        pc, b, e = cfg.plan, cfg.bounds, cfg.economics
        N, dt = pc.n_steps, pc.dt
        self.N = N
        sym = ca.MX.sym
        Xs = sym("Xs", NX, N + 1)
        U = sym("U", NU, N)
        S = sym("S", 3, N + 1)
        x0, D, prices = sym("x0", NX), sym("D", ND, N), sym("prices", 3)  # prices: p_E, p_C, p_y
        gam = sym("gamma")  # penalty smoothing (a parameter, so tests can probe it)
        self.shrinking = shrinking
        act = sym("active", 1, N) if shrinking else None  # 1: interval in the remaining day, 0: the tail
        # re-planning: an additive disturbance on dx/dt [unit s-1], the offset-free NMPC's estimate (0 otherwise)
        dist = sym("dist", NX) if shrinking else None

        def masked(v: ca.MX) -> ca.MX:  # (1, N) per-interval terms, the tail's dropped when re-planning
            return act * v if shrinking else v
        sc = ca.DM(X_SCALE)
        X = Xs * ca.repmat(sc, 1, N + 1)
        g = {"init": (X[:, 0] - x0) / sc}  # the constraints by block of g_layout
        if pc.discretisation == "collocation":
            G, deg = build_collocation(cfg.model, dt, pc.collocation_degree)
            XCs = sym("XCs", NX * deg, N)
            sc_c = ca.repmat(sc, deg, 1)
            res, x_end = G.map(N, "serial")(X[:, :N], XCs * ca.repmat(sc_c, 1, N), U, D)
            if shrinking:  # the disturbance estimate on dx/dt (offset-free NMPC) is part of the model
                res = res - ca.repmat(dist, deg, N)
            g["coll"] = res * dt / ca.repmat(sc_c, 1, N)
            blocks = {"XC": XCs}
        else:
            F = build_rk4(cfg.model, dt, pc.n_substeps)
            x_end = F.map(N, "serial")(X[:, :N], U, D)
            if shrinking:
                x_end = x_end + dt * ca.repmat(dist, 1, N)
            blocks, deg = {}, 0
        g["cont"] = (x_end - X[:, 1:]) / ca.repmat(sc, 1, N)
        self._deg = deg
        xk, uk, pk, gk = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 3), ca.SX.sym("g")
        parts = cost_parts(xk, uk, dt, cfg, prices=pk, gamma=gk)
        self._slack_soft = pc.soft_penalty == "slack"
        if self._slack_soft:  # the soft-band penalty enters through the epigraph slacks E below
            parts.pop("L_penalty")
        L = ca.Function("L", [xk, uk, pk, gk], [sum(parts.values())])
        J = ca.sum2(masked(L.map(N, "serial")(X[:, 1:], U, ca.repmat(prices, 1, N), ca.repmat(gam, 1, N))))
        w_band = np.array(b.x_soft_max) - np.array(b.x_soft_min)
        band = ca.repmat(ca.DM(w_band), 1, N + 1)
        lo_h = ca.repmat(ca.DM(b.x_hard_min[:3]), 1, N + 1)
        hi_h = ca.repmat(ca.DM(b.x_hard_max[:3]), 1, N + 1)
        g["hard_lo"], g["hard_hi"] = X[:3, :] - lo_h + S * band, hi_h - X[:3, :] + S * band  # both >= 0
        if self._slack_soft:
            # exact soft-band penalty c_j * dist(x_j, [lo_j, hi_j]) as an epigraph: E_j >= 0 with
            # lo_j - E_j w_j <= x_j <= hi_j + E_j w_j, priced c_j w_j E_j; the gamma -> 0 limit of eq. 8
            E = sym("E", 3, N)
            band_n = ca.repmat(ca.DM(w_band), 1, N)
            lo_s, hi_s = ca.repmat(ca.DM(b.x_soft_min), 1, N), ca.repmat(ca.DM(b.x_soft_max), 1, N)
            g["soft_lo"], g["soft_hi"] = X[:3, 1:] - lo_s + E * band_n, hi_s - X[:3, 1:] + E * band_n
            c_w = ca.DM(np.array([e.c_T, e.c_C, e.c_RH]) * w_band).T
            J = J + cfg.model.k_A_gh * dt / 3600 * ca.sum2(masked(c_w @ E))
            blocks["E"] = E
        n_soft = N if self._slack_soft else 0
        # the named layouts of the decision vector, the parameters and the constraints (ghcli.layout)
        self.w_layout = Layout(("X", NX, N + 1), ("XC", NX * deg, N), ("U", NU, N), ("S", 3, N + 1), ("E", 3, n_soft))
        self.p_layout = Layout(("x0", NX, 1), ("D", ND, N), ("prices", 3, 1), ("gamma", 1, 1),
                               ("active", 1, N if shrinking else 0), ("dist", NX, 1 if shrinking else 0))
        self.g_layout = Layout(("init", NX, 1), ("coll", NX * deg, N), ("cont", NX, N), ("hard_lo", 3, N + 1),
                               ("hard_hi", 3, N + 1), ("soft_lo", 3, n_soft), ("soft_hi", 3, n_soft))
        if shrinking:
            J = J + e.c_hard * cfg.model.k_A_gh * dt / 3600 * ca.sum2(ca.horzcat(1, act) * ca.sum1(S))
            # input-move regularisation (below) within the remaining day; V on the biomass it gains
            J = J + pc.du_weight * ca.sum2(act[:, 1:] * ca.sum1((U[:, 1:] - U[:, :-1]) ** 2))
            B_end = X[3, 0] + ca.sum2(act * (X[3, 1:] - X[3, :-1]))
        else:
            J = J + e.c_hard * cfg.model.k_A_gh * dt / 3600 * ca.sum1(ca.sum2(S))
            # input-move regularisation: removes the degenerate chattering between heating, cooling and
            # venting of near-equal cost, which otherwise costs IPOPT hundreds of iterations
            J = J + pc.du_weight * ca.sumsqr(U[:, 1:] - U[:, :-1])
            B_end = X[3, N]
        J = J - terminal_value(B_end, X[3, 0], cfg, p_y=prices[2])
        w = self.w_layout.vertcat(X=Xs, U=U, S=S, **blocks)
        ipopt = {"print_level": 0, "max_iter": pc.max_iter, "tol": pc.tol, "sb": "yes", "linear_solver": "mumps",
                 "acceptable_tol": pc.acceptable_tol, "acceptable_iter": pc.acceptable_iter,
                 "mu_init": pc.mu_init, "max_soc": pc.max_soc, "mumps_mem_percent": MUMPS_MEM_PERCENT,
                 "mumps_pivot_order": MUMPS_ORDERING[pc.ordering]}
        pvec = self.p_layout.vertcat(x0=x0, D=D, prices=prices, gamma=gam,
                                     **({"active": act, "dist": dist} if shrinking else {}))
        self._nlp_mx = {"x": w, "p": pvec, "f": J / 100.0, "g": self.g_layout.vertcat(**g)}
        self._opts = {"print_time": False, "ipopt": ipopt}
        self.compiled = library is not None
        if not solver:
            self.solver = None
        elif library is not None:  # the same NLP, compiled to C once (ghcli.compiled): loads in milliseconds
            self.solver = ca.nlpsol("plan", "ipopt", str(library), self._opts)
        else:  # in-process: the MX graph expanded to SX (about 7 s), evaluated by CasADi's virtual machine
            nlp_fun = ca.Function("nlp", [w, pvec], [self._nlp_mx["f"], self._nlp_mx["g"]]).expand()
            ws, ps = ca.SX.sym("w", w.numel()), ca.SX.sym("p", pvec.numel())
            fs, gs = nlp_fun(ws, ps)
            self._nlp_sx = {"x": ws, "p": ps, "f": fs, "g": gs}
            self.solver = ca.nlpsol("plan", "ipopt", self._nlp_sx, self._opts)
        self._library = library
        self.coarse = coarse
        self._warm: ca.Function | None = None
        self._from_coarse: ca.Function | None = None
        self.last: dict[str, np.ndarray] | None = None  # primal and dual solution of the latest solve
        lw, lg = self.w_layout, self.g_layout
        self._lbx = lw.pack(**self._by_block(X=-np.inf, XC=-np.inf, U=0.0, S=0.0, E=0.0))
        self._ubx = lw.pack(**self._by_block(X=np.inf, XC=np.inf, U=1.0, S=np.inf, E=np.inf))
        lw.view(self._lbx, "X")[:, 3] = b.x_hard_min[3] / X_SCALE[3]  # B's hard bounds on the nodes
        lw.view(self._ubx, "X")[:, 3] = b.x_hard_max[3] / X_SCALE[3]
        equalities = ("init", "coll", "cont")
        self._lbg = np.zeros(lg.size)
        self._ubg = lg.pack(**{n: 0.0 if n in equalities else np.inf for n in lg.names})

    def _by_block(self, **values: float) -> dict[str, float]:
        """``values`` restricted to the blocks this planner's decision vector has (XC with collocation,
        E with exact soft penalties)."""
        return {k: v for k, v in values.items() if k in self.w_layout}

    def generate_c(self, path: Path) -> None:
        """Write the NLP's functions (objective, constraints, their derivatives) as C source to ``path``."""
        path = Path(path)
        solver = ca.nlpsol("plan", "ipopt", self._nlp_mx, self._opts)
        cwd = os.getcwd()
        try:  # CasADi writes into the working directory
            os.chdir(path.parent)
            solver.generate_dependencies(path.name)
        finally:
            os.chdir(cwd)

    def solve(self, x0: np.ndarray, d: np.ndarray, prices: tuple[float, float, float] | None = None,
              warm: dict[str, np.ndarray] | None = None) -> PlanSolution:
        """Plan from state ``x0`` under forecast ``d`` (N, 4) [T_out, C_out, H_out, Q_rad].

        ``warm`` is a primal-dual starting point {x, lam_x, lam_g} (another day's ``last``), else cold.
        """
        N, e = self.N, self.cfg.economics
        if prices is None:
            prices = (e.p_E, e.p_C, e.p_y)
        w0 = self._cold_guess(x0)
        p = self.p_layout.pack(x0=x0, D=np.asarray(d, float), prices=prices, gamma=self.cfg.model.gamma,
                               **({"active": 1.0, "dist": 0.0} if self.shrinking else {}))
        bounds = {"lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg, "ubg": self._ubg}
        t0 = time.perf_counter()
        start, coarse_it, fine_it = "cold", 0, 0
        if warm is None and self.coarse is not None:
            r = N // self.coarse.N  # the coarse forecast: each coarse interval's mean of the full grid's
            csol = self.coarse.solve(x0, np.asarray(d, float).reshape(self.coarse.N, r, ND).mean(axis=1), prices)
            coarse_it, start = csol.iterations + csol.coarse_iterations, "coarse-failed"
            if csol.success and self.coarse.last is not None:
                ws = self.refine(self.coarse.last, r)
                solver = self.coarse_start_solver()
                sol = solver(x0=ws["x"], lam_x0=ws["lam_x"], lam_g0=ws["lam_g"], p=p, **bounds)
                if solver.stats()["success"]:
                    start = "coarse"
                else:  # recorded in the plan's start; the day is solved cold as if there were no coarse route
                    fine_it = int(solver.stats().get("iter_count", 0))
        if start != "coarse":  # no coarse route, or it failed
            if warm is None:
                solver = self.solver
                sol = solver(x0=w0, p=p, **bounds)
            else:
                solver = self.warm_solver()
                sol = solver(x0=warm["x"], lam_x0=warm["lam_x"], lam_g0=warm["lam_g"], p=p, **bounds)
        solve_s = time.perf_counter() - t0
        self.last = {k: np.asarray(sol[k], float).ravel().copy() for k in ("x", "lam_x", "lam_g")}
        out = self._solution(sol, solver.stats(), solve_s)
        out.iterations += fine_it
        out.start, out.coarse_iterations = start, coarse_it
        return out

    def refine(self, last: dict[str, np.ndarray], r: int) -> dict[str, np.ndarray]:
        """A primal-dual starting point on this grid from ``last``, the solution of the same problem on a
        grid ``r`` times coarser (``self.coarse.last``).

        States are interpolated in time along the coarse collocation trajectory (nodes and collocation
        points), inputs and per-interval slacks held over each coarse interval.  Multipliers of the
        equalities (initial state, collocation, continuity) approximate the costate and carry over as
        they are; those of the bounds and inequalities price per-interval terms of the objective, which
        scale with the interval's length, so they are divided by ``r``.
        """
        c = self.coarse
        tau = np.asarray(ca.collocation_points(self._deg, "radau"), float) if self._deg else np.zeros(0)
        t = {"f": self.cfg.plan.dt, "c": c.cfg.plan.dt}

        def grid(kind: str, n: int, g: str) -> np.ndarray:  # the times [s] a block's columns sit at
            k = np.arange(n + (kind == "node"), dtype=float)
            return {"node": k, "end": k + 1.0, "col": k[:, None] + tau[None, :]}[kind] * t[g]

        def lift(v: np.ndarray, kind: str, rows: int) -> np.ndarray:  # one coarse block -> the fine block
            if kind == "first":
                return v
            if kind == "step":
                return np.repeat(v.reshape(c.N, rows), r, axis=0).ravel()
            if kind == "col":
                a = v.reshape(c.N, self._deg, rows // self._deg)  # per interval: x(tau_1), ..., x(tau_deg)
                tc, tf = grid("col", c.N, "c"), grid("col", self.N, "f")
                return np.stack([_interp(tf[:, j], tc[:, j], a[:, j]) for j in range(self._deg)], axis=1).ravel()
            return _interp(grid(kind, self.N, "f"), grid(kind, c.N, "c"), v.reshape(-1, rows)).ravel()

        def refine_vec(v: np.ndarray, blocks: list[tuple[int, int]], kinds: list[str], scales: list[float]) -> np.ndarray:
            out, i = [], 0
            for (rows, cols), kind, sc in zip(blocks, kinds, scales, strict=True):
                out.append(lift(v[i:i + rows * cols], kind, rows) * sc)
                i += rows * cols
            return np.concatenate(out)

        lw, lg = c.w_layout, c.g_layout
        xk = [W_KIND[n] for n in lw.names]
        gk = [G_KIND[n] for n in lg.names]
        x = refine_vec(last["x"], lw.shapes(), xk, [1.0] * len(xk))
        if self._deg:  # the states along the coarse collocation trajectory (node 0, then every collocation point)
            traj_t = np.concatenate([[0.0], grid("col", c.N, "c").ravel()])
            traj = np.vstack([lw.view(last["x"], "X")[:1], lw.view(last["x"], "XC").reshape(-1, NX)])
            fine_x = _interp(grid("node", self.N, "f"), traj_t, traj)
            fine_c = np.stack([_interp(grid("col", self.N, "f")[:, j], traj_t, traj) for j in range(self._deg)],
                              axis=1).reshape(self.N, -1)
            self.w_layout.view(x, "X")[:] = fine_x
            self.w_layout.view(x, "XC")[:] = fine_c
        # bound and inequality multipliers price per-interval terms, which scale with the interval's length
        lam_x = refine_vec(last["lam_x"], lw.shapes(), xk, [1.0 if n in ("X", "XC") else 1 / r for n in lw.names])
        lam_g = refine_vec(last["lam_g"], lg.shapes(), gk,
                           [1.0 if n in ("init", "coll", "cont") else 1 / r for n in lg.names])
        return {"x": x, "lam_x": lam_x, "lam_g": lam_g}

    def coarse_start_solver(self) -> ca.Function:
        """IPOPT started at the refined coarse solution: mu_init ``COARSE_MU_INIT``, bound pushes near zero."""
        if self._from_coarse is None:
            self._from_coarse = self._warm_started("plan_from_coarse", COARSE_MU_INIT)
        return self._from_coarse

    def _warm_started(self, name: str, mu_init: float) -> ca.Function:
        """This NLP's IPOPT for a given primal-dual starting point: barrier ``mu_init``, bound pushes near zero."""
        opts = {"print_time": False, "ipopt": {**self._opts["ipopt"], "warm_start_init_point": "yes",
                                               "mu_init": mu_init, **{k: 1e-9 for k in WARM_PUSH}}}
        nlp = str(self._library) if self._library is not None else self._nlp_sx
        return ca.nlpsol(name, "ipopt", nlp, opts)

    def _cold_guess(self, x0: np.ndarray) -> np.ndarray:
        """The cold starting point: x0 tiled over the nodes (measured better than a simulated guess),
        small inputs, zero slacks."""
        xs = np.asarray(x0) / X_SCALE
        return self.w_layout.pack(**self._by_block(X=xs, XC=np.tile(xs, self._deg), U=0.05, S=0.0, E=0.0))

    def blocks(self) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """(rows, columns) of the blocks of the decision vector and of the constraints, in order
        (``w_layout``, ``g_layout``)."""
        return self.w_layout.shapes(), self.g_layout.shapes()

    def shifted(self, warm: dict[str, np.ndarray], steps: int) -> dict[str, np.ndarray]:
        """A primal-dual point ``warm`` (a ``last``) moved ``steps`` intervals earlier, its tail repeated:
        the starting point of a re-plan made ``steps`` plan steps after it."""
        xb, gb = self.blocks()

        def move(v: np.ndarray, blocks: list[tuple[int, int]]) -> np.ndarray:
            out, i = [], 0
            for r, c in blocks:
                a = v[i:i + r * c].reshape(c, r)
                i += r * c
                k = min(steps, c - 1)
                out.append(np.vstack([a[k:], np.repeat(a[-1:], k, axis=0)]).ravel())
            return np.concatenate(out)

        return {"x": move(warm["x"], xb), "lam_x": move(warm["lam_x"], xb), "lam_g": move(warm["lam_g"], gb)}

    def solve_rest(self, x0: np.ndarray, d: np.ndarray, warm: dict[str, np.ndarray] | None = None,
                   prices: tuple[float, float, float] | None = None, dist: np.ndarray | None = None) -> PlanSolution:
        """Re-plan the rest of the day: ``len(d)`` = m <= N intervals from the measured state ``x0``
        under the forecast ``d`` (m, 4), warm-started from ``warm`` (``shifted`` of the previous plan's
        ``last``) or cold.  ``dist`` (4,) [unit s-1] is an additive disturbance on dx/dt held over the rest
        of the day (the offset-free NMPC's estimate; default 0).  Needs ``shrinking=True``.  Returns x (m+1,
        4), u (m, 4)."""
        if not self.shrinking:
            raise ValueError("solve_rest needs the planner built with shrinking=True")
        N, e = self.N, self.cfg.economics
        d = np.asarray(d, float)
        m = len(d)
        if not 1 <= m <= N:
            raise ValueError(f"remaining horizon {m} outside 1..{N}")
        if prices is None:
            prices = (e.p_E, e.p_C, e.p_y)
        D = np.vstack([d, np.repeat(d[-1:], N - m, axis=0)])
        p = self.p_layout.pack(x0=x0, D=D, prices=prices, gamma=self.cfg.model.gamma,
                               active=np.r_[np.ones(m), np.zeros(N - m)][:, None],
                               dist=np.zeros(NX) if dist is None else np.asarray(dist, float))
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lw = self.w_layout
        for bound in (lbx, ubx):  # the tail: inputs fixed at 0, slacks at a value that never binds
            lw.view(bound, "U")[m:] = 0.0
            lw.view(bound, "S")[m + 1:] = TAIL_SLACK
            if "E" in lw:
                lw.view(bound, "E")[m:] = TAIL_SLACK
        bounds = {"lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        t0 = time.perf_counter()
        if warm is None:
            solver = self.solver
            sol = solver(x0=np.clip(self._cold_guess(x0), lbx, ubx), p=p, **bounds)
        else:
            solver = self.warm_solver()
            sol = solver(x0=np.clip(warm["x"], lbx, ubx), lam_x0=warm["lam_x"], lam_g0=warm["lam_g"], p=p, **bounds)
        solve_s = time.perf_counter() - t0
        self.last = {k: np.asarray(sol[k], float).ravel().copy() for k in ("x", "lam_x", "lam_g")}
        full = self._solution(sol, solver.stats(), solve_s)
        full.x, full.u, full.slack = full.x[:m + 1], full.u[:m], full.slack[:m + 1]
        return full

    def warm_solver(self) -> ca.Function:
        """IPOPT started at a given primal-dual point: barrier and bound pushes near zero (built on first use)."""
        if self._warm is None:
            self._warm = self._warm_started("plan_warm", WARM_MU_INIT)
        return self._warm

    def _solution(self, sol: dict, st: dict, solve_s: float) -> PlanSolution:
        wopt = np.asarray(sol["x"]).ravel()
        lw = self.w_layout
        x = lw.view(wopt, "X") * X_SCALE
        u = np.clip(lw.view(wopt, "U"), 0.0, 1.0)
        s = lw.view(wopt, "S").copy()
        return PlanSolution(x=x, u=u, slack=s, status=st["return_status"], success=bool(st["success"]),
                            iterations=int(st.get("iter_count", -1)), solve_s=solve_s,
                            objective=float(sol["f"]) * 100.0)
