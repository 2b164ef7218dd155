"""Upper level: the day-ahead economic OCP (paper Sec. III-A, eq. 9), built once.

min  sum_k L(x_k+1, u_k) - V(x_N) + hard-bound exact penalty + input-move regularisation
s.t. x_k+1 = Phi(x_k, u_k, d_k)   (Radau collocation of degree ``plan.collocation_degree`` over each
     300 s step, the paper's choice; ``plan.discretisation = "rk4"`` uses RK4 sub-steps instead, flag F7)
     x_0 = x0,  0 <= u <= 1,  x in X relaxed by slacks s >= 0 (exact L1 penalty)

The NLP is an ``nlpsol`` (IPOPT, expanded SX graph) whose parameters are the initial
state, the day's forecast and the three prices, so one solver serves every day.
Decision variables are scaled by typical magnitudes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.economics import cost_parts, terminal_value
from ghcli.model import ND, NU, NX, build_collocation, build_rk4

X_SCALE = np.array([10.0, 1000.0, 100.0, 1.0])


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


class DayPlanner:
    """The economic OCP for one day, built once and solved for any forecast and x0."""

    def __init__(self, cfg: Config) -> None:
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
        sc = ca.DM(X_SCALE)
        X = Xs * ca.repmat(sc, 1, N + 1)
        g = [(X[:, 0] - x0) / sc]
        if pc.discretisation == "collocation":
            G, deg = build_collocation(cfg.model, dt, pc.collocation_degree)
            XCs = sym("XCs", NX * deg, N)
            sc_c = ca.repmat(sc, deg, 1)
            res, x_end = G.map(N, "serial")(X[:, :N], XCs * ca.repmat(sc_c, 1, N), U, D)
            g.append(ca.vec(res * dt / ca.repmat(sc_c, 1, N)))
            extra = [ca.vec(XCs)]
            self._n_extra = NX * deg * N
        else:
            F = build_rk4(cfg.model, dt, pc.n_substeps)
            x_end = F.map(N, "serial")(X[:, :N], U, D)
            extra, self._n_extra, deg = [], 0, 0
        g.append(ca.vec((x_end - X[:, 1:]) / ca.repmat(sc, 1, N)))
        self._deg = deg
        xk, uk, pk, gk = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 3), ca.SX.sym("g")
        L = ca.Function("L", [xk, uk, pk, gk], [sum(cost_parts(xk, uk, dt, cfg, prices=pk, gamma=gk).values())])
        J = ca.sum2(L.map(N, "serial")(X[:, 1:], U, ca.repmat(prices, 1, N), ca.repmat(gam, 1, N)))
        band = ca.repmat(ca.DM(np.array(b.x_soft_max) - np.array(b.x_soft_min)), 1, N + 1)
        lo_h = ca.repmat(ca.DM(b.x_hard_min[:3]), 1, N + 1)
        hi_h = ca.repmat(ca.DM(b.x_hard_max[:3]), 1, N + 1)
        hard = [ca.vec(X[:3, :] - lo_h + S * band), ca.vec(hi_h - X[:3, :] + S * band)]  # both >= 0
        J = J + e.c_hard * cfg.model.k_A_gh * dt / 3600 * ca.sum1(ca.sum2(S))
        # input-move regularisation: removes the degenerate chattering between heating, cooling and
        # venting of near-equal cost, which otherwise costs IPOPT hundreds of iterations
        J = J + pc.du_weight * ca.sumsqr(U[:, 1:] - U[:, :-1])
        J = J - terminal_value(X[3, N], X[3, 0], cfg, p_y=prices[2])
        w = ca.vertcat(ca.vec(Xs), *extra, ca.vec(U), ca.vec(S))
        n_eq = sum(int(gi.numel()) for gi in g)
        n_hard = 2 * 3 * (N + 1)
        ipopt = {"print_level": 0, "max_iter": pc.max_iter, "tol": pc.tol, "sb": "yes", "linear_solver": "mumps",
                 "acceptable_tol": pc.acceptable_tol, "acceptable_iter": 3,
                 "mu_init": pc.mu_init, "max_soc": pc.max_soc}
        pvec = ca.vertcat(x0, ca.vec(D), prices, gam)
        nlp_fun = ca.Function("nlp", [w, pvec], [J / 100.0, ca.vertcat(*g, *hard)]).expand()
        ws, ps = ca.SX.sym("w", w.numel()), ca.SX.sym("p", pvec.numel())
        fs, gs = nlp_fun(ws, ps)
        nlp = {"x": ws, "p": ps, "f": fs, "g": gs}
        self.solver = ca.nlpsol("plan", "ipopt", nlp, {"print_time": False, "ipopt": ipopt})
        lbx_x = np.full(NX * (N + 1), -np.inf)
        ubx_x = np.full(NX * (N + 1), np.inf)
        lbx_x[3::4] = b.x_hard_min[3] / X_SCALE[3]
        ubx_x[3::4] = b.x_hard_max[3] / X_SCALE[3]
        inf_c = np.full(self._n_extra, np.inf)
        self._lbx = np.concatenate([lbx_x, -inf_c, np.zeros(NU * N), np.zeros(3 * (N + 1))])
        self._ubx = np.concatenate([ubx_x, inf_c, np.ones(NU * N), np.full(3 * (N + 1), np.inf)])
        self._lbg = np.zeros(n_eq + n_hard)
        self._ubg = np.concatenate([np.zeros(n_eq), np.full(n_hard, np.inf)])

    def solve(self, x0: np.ndarray, d: np.ndarray, prices: tuple[float, float, float] | None = None) -> PlanSolution:
        """Plan from state ``x0`` under forecast ``d`` (N, 4) [T_out, C_out, H_out, Q_rad]."""
        N, e = self.N, self.cfg.economics
        if prices is None:
            prices = (e.p_E, e.p_C, e.p_y)
        x_guess = np.tile(np.asarray(x0) / X_SCALE, N + 1)  # x0 tiled: measured better than a simulated guess
        xc_guess = np.tile(np.asarray(x0) / X_SCALE, self._deg * N)
        w0 = np.concatenate([x_guess, xc_guess, np.full(NU * N, 0.05), np.zeros(3 * (N + 1))])
        p = np.concatenate([x0, np.asarray(d, float).ravel(), prices])  # vec(D) stacks d_0, d_1, ...
        bounds = {"lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg, "ubg": self._ubg}
        t0 = time.perf_counter()
        sol = self.solver(x0=w0, p=np.append(p, self.cfg.model.gamma), **bounds)
        return self._solution(sol, self.solver.stats(), time.perf_counter() - t0)

    def _solution(self, sol: dict, st: dict, solve_s: float) -> PlanSolution:
        N = self.N
        wopt = np.asarray(sol["x"]).ravel()
        nx = NX * (N + 1)
        x = wopt[:nx].reshape(N + 1, NX) * X_SCALE
        nu0 = nx + self._n_extra
        u = np.clip(wopt[nu0:nu0 + NU * N].reshape(N, NU), 0.0, 1.0)
        s = wopt[nu0 + NU * N:].reshape(N + 1, 3)
        return PlanSolution(x=x, u=u, slack=s, status=st["return_status"], success=bool(st["success"]),
                            iterations=int(st.get("iter_count", -1)), solve_s=solve_s,
                            objective=float(sol["f"]) * 100.0)
