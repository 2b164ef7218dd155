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

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.model.economics import cost_parts, terminal_value
from ghcli.model.greenhouse import build_collocation, build_rk4
from ghcli.model.signals import IX, ND, NU, NX
from ghcli.solvers.coarse import refine
from ghcli.solvers.layout import Layout

X_SCALE = np.array([10.0, 1000.0, 100.0, 1.0])
WARM_MU_INIT = 1e-6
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
WARM_PUSH = ("warm_start_bound_push", "warm_start_bound_frac", "warm_start_slack_bound_push",
             "warm_start_slack_bound_frac", "warm_start_mult_bound_push")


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

    def __init__(self, cfg: Config, library: Path | str | None = None, solver: bool = True, shrinking: bool = False,
                 coarse: DayPlanner | None = None) -> None:
        """Build the OCP for ``cfg``; ``library`` is its compiled NLP (``generate_c``) if there is one.

        ``solver=False`` builds the symbolic problem only (for ``generate_c``), not the in-process solver.
        ``shrinking=True`` builds the re-planning variant (``solve_rest``): the same N intervals with a
        parameter ``active`` (N,) of 1s then 0s, so that one compiled NLP serves every remaining horizon;
        the inactive tail has its inputs and slacks fixed by bounds and costs nothing.
        ``coarse`` (with ``plan.start = "coarse"``) is the same problem on a coarser grid (``coarse.mid_config``,
        itself started from ``coarse.coarse_config``'s grid, or that directly when ``plan.mid_factor`` is 1):
        ``solve`` then starts from its refined primal-dual solution (``coarse.refine``).
        """
        self.cfg, self.N, self.shrinking, self.coarse = cfg, cfg.plan.n_steps, shrinking, coarse
        self._slack_soft = cfg.plan.soft_penalty == "slack"  # the soft-band penalty as epigraph slacks E
        self.deg = cfg.plan.collocation_degree if cfg.plan.discretisation == "collocation" else 0
        sym = self._symbols()
        g = {"init": (sym["X"][:, 0] - sym["x0"]) / ca.DM(X_SCALE), **self._dynamics(sym)}
        J = self._cost(sym, g)
        self._layouts()
        w = self.w_layout.vertcat(X=sym["Xs"], **{k: sym[k] for k in ("XC", "U", "S", "E") if k in sym})
        pvec = self.p_layout.vertcat(
            **{k: sym[k] for k in ("x0", "D", "prices", "gamma", "active", "dist") if k in sym}
        )
        self._nlp_mx = {"x": w, "p": pvec, "f": J / 100.0, "g": self.g_layout.vertcat(**g)}
        self._opts = {"print_time": False, "ipopt": self._ipopt_options()}
        self._library = library
        self.compiled = library is not None
        self.solver = self._solver(library) if solver else None
        self._warm: ca.Function | None = None
        self._from_coarse: ca.Function | None = None
        self.last: dict[str, np.ndarray] | None = None  # primal and dual solution of the latest solve
        self._bounds()

    # ---- the problem, step by step
    def _symbols(self) -> dict[str, ca.MX]:
        """Decision variables (scaled states Xs, inputs U, hard slacks S) and parameters (initial state x0,
        forecast D, prices p_E, p_C, p_y, the penalty smoothing gamma; re-planning: the mask ``active`` of the
        remaining day and an additive disturbance ``dist`` on dx/dt [unit s-1], the offset-free NMPC's estimate)."""
        N, sym = self.N, ca.MX.sym
        out = {"Xs": sym("Xs", NX, self.N + 1), "U": sym("U", NU, N), "S": sym("S", 3, N + 1), "x0": sym("x0", NX),
               "D": sym("D", ND, N), "prices": sym("prices", 3), "gamma": sym("gamma")}
        if self.shrinking:  # 1: interval in the remaining day, 0: the tail
            out["active"], out["dist"] = sym("active", 1, N), sym("dist", NX)
        out["X"] = out["Xs"] * ca.repmat(ca.DM(X_SCALE), 1, N + 1)
        return out

    def _dynamics(self, sym: dict[str, ca.MX]) -> dict[str, ca.MX]:
        """Collocation residuals and continuity (or RK4 steps), scaled, with the re-plan's disturbance."""
        pc, N, dt = self.cfg.plan, self.N, self.cfg.plan.dt
        sc = ca.DM(X_SCALE)
        X, U, D = sym["X"], sym["U"], sym["D"]
        g = {}
        if self.deg:
            G, deg = build_collocation(self.cfg.model, dt, pc.collocation_degree)
            sym["XC"] = ca.MX.sym("XCs", NX * deg, N)
            sc_c = ca.repmat(sc, deg, 1)
            res, x_end = G.map(N, "serial")(X[:, :N], sym["XC"] * ca.repmat(sc_c, 1, N), U, D)
            if self.shrinking:  # the disturbance estimate on dx/dt (offset-free NMPC) is part of the model
                res = res - ca.repmat(sym["dist"], deg, N)
            g["coll"] = res * dt / ca.repmat(sc_c, 1, N)
        else:
            x_end = build_rk4(self.cfg.model, dt, pc.n_substeps).map(N, "serial")(X[:, :N], U, D)
            if self.shrinking:
                x_end = x_end + dt * ca.repmat(sym["dist"], 1, N)
        g["cont"] = (x_end - X[:, 1:]) / ca.repmat(sc, 1, N)
        return g

    def _masked(self, sym: dict[str, ca.MX], v: ca.MX) -> ca.MX:
        """(1, N) per-interval terms, the tail's dropped when re-planning."""
        return sym["active"] * v if self.shrinking else v

    def _cost(self, sym: dict[str, ca.MX], g: dict[str, ca.MX]) -> ca.MX:
        """sum L - V + the hard bounds' exact penalty + input-move regularisation; adds the bound rows to ``g``."""
        cfg, N, dt = self.cfg, self.N, self.cfg.plan.dt
        pc, b, e = cfg.plan, cfg.bounds, cfg.economics
        X, U, S = sym["X"], sym["U"], sym["S"]
        xk, uk, pk, gk = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 3), ca.SX.sym("g")
        parts = cost_parts(xk, uk, dt, cfg, prices=pk, gamma=gk)
        if self._slack_soft:  # the soft-band penalty enters through the epigraph slacks E below
            parts.pop("L_penalty")
        L = ca.Function("L", [xk, uk, pk, gk], [sum(parts.values())])
        J = ca.sum2(
            self._masked(sym,
                         L.map(N, "serial")(X[:, 1:], U, ca.repmat(sym["prices"], 1, N), ca.repmat(sym["gamma"], 1, N)))
        )
        w_band = np.array(b.x_soft_max) - np.array(b.x_soft_min)
        band = ca.repmat(ca.DM(w_band), 1, N + 1)
        lo_h, hi_h = ca.repmat(ca.DM(b.x_hard_min[:3]), 1, N + 1), ca.repmat(ca.DM(b.x_hard_max[:3]), 1, N + 1)
        g["hard_lo"], g["hard_hi"] = X[:3, :] - lo_h + S * band, hi_h - X[:3, :] + S * band  # both >= 0
        if self._slack_soft:
            # exact soft-band penalty c_j * dist(x_j, [lo_j, hi_j]) as an epigraph: E_j >= 0 with
            # lo_j - E_j w_j <= x_j <= hi_j + E_j w_j, priced c_j w_j E_j; the gamma -> 0 limit of eq. 8
            E = sym["E"] = ca.MX.sym("E", 3, N)
            band_n = ca.repmat(ca.DM(w_band), 1, N)
            lo_s, hi_s = ca.repmat(ca.DM(b.x_soft_min), 1, N), ca.repmat(ca.DM(b.x_soft_max), 1, N)
            g["soft_lo"], g["soft_hi"] = X[:3, 1:] - lo_s + E * band_n, hi_s - X[:3, 1:] + E * band_n
            c_w = ca.DM(np.array([e.c_T, e.c_C, e.c_RH]) * w_band).T
            J = J + cfg.model.k_A_gh * dt / 3600 * ca.sum2(self._masked(sym, c_w @ E))
        iB = IX["B"]
        if self.shrinking:
            act = sym["active"]
            J = J + e.c_hard * cfg.model.k_A_gh * dt / 3600 * ca.sum2(ca.horzcat(1, act) * ca.sum1(S))
            # input-move regularisation (below) within the remaining day; V on the biomass it gains
            J = J + pc.du_weight * ca.sum2(act[:, 1:] * ca.sum1((U[:, 1:] - U[:, :-1]) ** 2))
            B_end = X[iB, 0] + ca.sum2(act * (X[iB, 1:] - X[iB, :-1]))
        else:
            J = J + e.c_hard * cfg.model.k_A_gh * dt / 3600 * ca.sum1(ca.sum2(S))
            # input-move regularisation: removes the degenerate chattering between heating, cooling and
            # venting of near-equal cost, which otherwise costs IPOPT hundreds of iterations
            J = J + pc.du_weight * ca.sumsqr(U[:, 1:] - U[:, :-1])
            B_end = X[iB, N]
        return J - terminal_value(B_end, X[iB, 0], cfg, p_y=sym["prices"][2])

    def _layouts(self) -> None:
        """The named layouts of the decision vector, the parameters and the constraints (``ghcli.solvers.layout``)."""
        N, deg, n_soft, r = self.N, self.deg, self.N if self._slack_soft else 0, self.shrinking
        self.w_layout = Layout(("X", NX, N + 1), ("XC", NX * deg, N), ("U", NU, N), ("S", 3, N + 1), ("E", 3, n_soft))
        self.p_layout = Layout(("x0", NX, 1), ("D", ND, N), ("prices", 3, 1), ("gamma", 1, 1),
                               ("active", 1, N if r else 0), ("dist", NX, 1 if r else 0))
        self.g_layout = Layout(("init", NX, 1), ("coll", NX * deg, N), ("cont", NX, N), ("hard_lo", 3, N + 1),
                               ("hard_hi", 3, N + 1), ("soft_lo", 3, n_soft), ("soft_hi", 3, n_soft))

    def _ipopt_options(self) -> dict[str, Any]:
        pc = self.cfg.plan
        return {"print_level": 0, "max_iter": pc.max_iter, "tol": pc.tol, "sb": "yes", "linear_solver": "mumps",
                "acceptable_tol": pc.acceptable_tol, "acceptable_iter": pc.acceptable_iter, "mu_init": pc.mu_init,
                "max_soc": pc.max_soc, "mumps_mem_percent": MUMPS_MEM_PERCENT,
                "mumps_pivot_order": MUMPS_ORDERING[pc.ordering]}

    def _solver(self, library: Path | str | None) -> ca.Function:
        """IPOPT on the compiled NLP (``ghcli.solvers.compiled``: loads in milliseconds), else on the MX graph
        expanded to SX (about 7 s), evaluated by CasADi's virtual machine."""
        if library is not None:
            return ca.nlpsol("plan", "ipopt", str(library), self._opts)
        nlp = self._nlp_mx
        nlp_fun = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).expand()
        ws, ps = ca.SX.sym("w", nlp["x"].numel()), ca.SX.sym("p", nlp["p"].numel())
        fs, gs = nlp_fun(ws, ps)
        self._nlp_sx = {"x": ws, "p": ps, "f": fs, "g": gs}
        return ca.nlpsol("plan", "ipopt", self._nlp_sx, self._opts)

    def _bounds(self) -> None:
        b, lw, lg = self.cfg.bounds, self.w_layout, self.g_layout
        self._lbx = lw.pack(**self._by_block(X=-np.inf, XC=-np.inf, U=0.0, S=0.0, E=0.0))
        self._ubx = lw.pack(**self._by_block(X=np.inf, XC=np.inf, U=1.0, S=np.inf, E=np.inf))
        iB = IX["B"]
        lw.view(self._lbx, "X")[:, iB] = b.x_hard_min[iB] / X_SCALE[iB]  # B's hard bounds on the nodes
        lw.view(self._ubx, "X")[:, iB] = b.x_hard_max[iB] / X_SCALE[iB]
        self._lbg = np.zeros(lg.size)
        self._ubg = lg.pack(**{n: 0.0 if n in ("init", "coll", "cont") else np.inf for n in lg.names})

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
                ws = refine(self, self.coarse, self.coarse.last, r)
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

    def coarse_start_solver(self) -> ca.Function:
        """IPOPT started at the refined coarse solution: mu_init ``COARSE_MU_INIT``, bound pushes near zero."""
        if self._from_coarse is None:
            self._from_coarse = self._warm_started("plan_from_coarse", COARSE_MU_INIT)
        return self._from_coarse

    def _warm_started(self, name: str, mu_init: float) -> ca.Function:
        """This NLP's IPOPT for a given primal-dual starting point: barrier ``mu_init``, bound pushes near zero."""
        opts = {"print_time": False,
                "ipopt": {**self._opts["ipopt"], "warm_start_init_point": "yes", "mu_init": mu_init,
                          **{k: 1e-9 for k in WARM_PUSH}}}
        nlp = str(self._library) if self._library is not None else self._nlp_sx
        return ca.nlpsol(name, "ipopt", nlp, opts)

    def _cold_guess(self, x0: np.ndarray) -> np.ndarray:
        """The cold starting point: x0 tiled over the nodes (measured better than a simulated guess),
        small inputs, zero slacks."""
        xs = np.asarray(x0) / X_SCALE
        return self.w_layout.pack(**self._by_block(X=xs, XC=np.tile(xs, self.deg), U=0.05, S=0.0, E=0.0))

    def shifted(self, warm: dict[str, np.ndarray], steps: int) -> dict[str, np.ndarray]:
        """A primal-dual point ``warm`` (a ``last``) moved ``steps`` intervals earlier, its tail repeated:
        the starting point of a re-plan made ``steps`` plan steps after it."""

        def move(v: np.ndarray, layout: Layout) -> np.ndarray:
            moved = {}
            for b in layout.blocks:
                a, k = layout.view(v, b.name), min(steps, b.cols - 1)
                moved[b.name] = np.vstack([a[k:], np.repeat(a[-1:], k, axis=0)])
            return layout.pack(**moved)

        lw, lg = self.w_layout, self.g_layout
        return {"x": move(warm["x"], lw), "lam_x": move(warm["lam_x"], lw), "lam_g": move(warm["lam_g"], lg)}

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
            lw.view(bound, "S")[m + 1 :] = TAIL_SLACK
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
        full.x, full.u, full.slack = full.x[: m + 1], full.u[:m], full.slack[: m + 1]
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
