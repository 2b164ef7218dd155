"""Lower level: the tracking NMPC (paper Sec. III-B, eq. 10), built once per process.

min  sum_{j<N} ||(x_j - xref_j)/s||^2_Q + ||u_j - uref_j||^2_R + ||(x_N - xref_N)/s||^2_P + c ||slack||_1
     (Q = P = q diag(nmpc.q_states), R = r diag(nmpc.r_inputs))
     [+ sum_j c_soft . soft slack_j]
s.t. x_0 = x,  x_{j+1} = F(x_j, u_j, d_j) (one RK4 step of 60 s, stable there, flag F7),
     0 <= u <= 1,  x_j in X relaxed by slacks (exact penalty) for j >= 1
     [and, with nmpc.c_soft > 0, x_j in the soft band relaxed by slacks weighted c_soft per T, C, RH].

The soft-band term is off in the paper's NMPC (c_soft = 0: no such variables are built); the band
check's fallback NMPC switches it on (docs/model.md, The band check), so that a state handed over
outside the band is driven back into it rather than only towards the plan.

States are scaled by ``nmpc.x_scale`` (soft-band widths) before Q = q I applies, since with C
in ppm the CO2 term would swamp the rest.  Solvers: casadi ``sqpmethod`` with ``qrqp``
(default, fastest measured) or IPOPT; both on expanded SX graphs and warm-started from the
previous solution (primal and dual).  With a C compiler the sqpmethod solver is generated as C
and compiled once (``ghcli.solvers.compiled``); its iterates are the same.  A failed solve returns the shifted
previous input
sequence, clipped, and is flagged; it never raises.
"""

from __future__ import annotations

import os
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.model.fastcall import BufferedCall
from ghcli.model.greenhouse import build_rk4
from ghcli.model.signals import ND, NU, NX
from ghcli.solvers.compiled import SMALL_STEP_FEASIBLE
from ghcli.solvers.layout import Layout
from ghcli.solvers.offset_free import DisturbanceEstimator, InputTarget

# sqpmethod's status when the QP step vanished before the dual test passed.  With nmpc.accept_small_step and a
# primal-feasible iterate this is taken as solved: the QP found no step, so the iterate is stationary for the QP
# model (the dual test had looked at the previous multipliers; docs/model.md, Zone tracking).
SMALL_STEP_STATUS = "Search_Direction_Becomes_Too_Small"
SQP_TOL_PR = 1e-6  # sqpmethod's default primal tolerance, the compiled solver's too

_IN_USE: dict[str, int] = {}  # live instances per compiled library in this process


def _claim(library: str) -> bool:
    """Take one of the library's solver memories (``compiled.MAX_INSTANCES``); False if none is left."""
    from ghcli.solvers.compiled import MAX_INSTANCES

    if _IN_USE.get(library, 0) >= MAX_INSTANCES:
        return False
    _IN_USE[library] = _IN_USE.get(library, 0) + 1
    return True


def _release(library: str) -> None:
    _IN_USE[library] -= 1


@dataclass
class NmpcStep:
    """One NMPC call: the applied input and the solver facts."""

    u: np.ndarray
    success: bool
    status: str
    iterations: int
    solver_ms: float
    wall_ms: float
    fallback: bool
    estimator_us: float = 0.0  # the disturbance estimator's update and target calculation (offset-free NMPC) [us]


class TrackingNmpc:
    """The NMPC of eq. (10) as one parametric NLP, solved every ``nmpc.dt`` seconds."""

    def __init__(self, cfg: Config, library: Path | str | None = None) -> None:
        """Build the NMPC for ``cfg``; ``library`` is its compiled sqpmethod (``generate_c``) if there is one."""
        self.cfg = cfg
        c = cfg.nmpc
        self.N = c.n_horizon
        self.offset_free = c.disturbance == "estimated"
        self.n_soft = self.N if any(v > 0 for v in c.c_soft) else 0  # soft-band slacks only where weighted
        self._sc = np.array(c.x_scale)
        # per-state multipliers of Q (None: the paper's Q = q I, the same expression graph as before they existed)
        self._q_states = None if tuple(c.q_states) == (1.0, 1.0, 1.0, 1.0) else np.array(c.q_states)
        self._r_inputs = None if tuple(c.r_inputs) == (1.0, 1.0, 1.0, 1.0) else np.array(c.r_inputs)
        self._accept_small_step = c.accept_small_step
        self.F = build_rk4(cfg.model, c.dt, 1)
        self._layouts()
        sym = self._symbols()
        self.nlp = {"x": self.w_layout.vertcat(X=sym["Xs"], U=sym["U"], S=sym["S"], Ss=sym["Ss"]),
                    "p": self.p_layout.vertcat(
                        **{k: sym[k] for k in ("x0", "Xref", "Uref", "D", "dist") if k in self.p_layout}
                    ), "f": self._cost(sym), "g": self.g_layout.vertcat(**self._constraints(sym))}
        self.solver, self._interpreted, self.compiled = self._solver(library)
        self._bounds()
        self._call = BufferedCall(self.solver)
        for n, v in (("lbx", self._lbx), ("ubx", self._ubx), ("lbg", self._lbg), ("ubg", self._ubg)):
            self._call.arg[n][:] = v
        self._p = {n: self.p_layout.view(self._call.arg["p"], n) for n in self.p_layout.names}  # views, bound once
        self._guess_x = self.w_layout.view(self._call.arg["x0"], "X")
        self._shift, self._slacks = self._shift_map()
        self._w: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self.estimator = DisturbanceEstimator(self.F, c.dt, c.disturbance_tau_s) if self.offset_free else None
        self.target = InputTarget(cfg) if self.offset_free and c.disturbance_target == "input" else None

    # ---- the problem, step by step
    def _layouts(self) -> None:
        """The named layouts of the decision vector, the parameters and the constraints (``ghcli.solvers.layout``)."""
        N, ns = self.N, self.n_soft
        self.w_layout = Layout(("X", NX, N + 1), ("U", NU, N), ("S", 3, N), ("Ss", 3, ns))
        self.p_layout = Layout(("x0", NX, 1), ("Xref", NX, N + 1), ("Uref", NU, N), ("D", ND, N),
                               ("dist", NX, 1 if self.offset_free else 0))
        # hard: [above the lower bound (T, C, RH); below the upper bound] per node; soft: the same for the band
        self.g_layout = Layout(("init", NX, 1), ("dyn", NX, N), ("hard", 6, N), ("soft", 6, ns))

    def _symbols(self) -> dict[str, ca.SX]:
        """Decision variables (scaled states Xs, inputs U, hard and soft slacks S, Ss) and parameters."""
        N = self.N
        sym = {"Xs": ca.SX.sym("Xs", NX, N + 1), "U": ca.SX.sym("U", NU, N), "S": ca.SX.sym("S", 3, N),
               "Ss": ca.SX.sym("Ss", 3, self.n_soft), "x0": ca.SX.sym("x0", NX), "Xref": ca.SX.sym("Xref", NX, N + 1),
               "Uref": ca.SX.sym("Uref", NU, N), "D": ca.SX.sym("D", ND, N),
               "dist": ca.SX.sym("dist", NX) if self.offset_free else ca.SX.zeros(NX)}  # additive on dx/dt [unit s-1]
        sym["X"] = sym["Xs"] * ca.repmat(ca.DM(self._sc), 1, N + 1)
        return sym

    def _cost(self, sym: dict[str, ca.SX]) -> ca.SX:
        """Tracking in scaled states and inputs, exact penalties on the slacks."""
        c = self.cfg.nmpc
        E = sym["Xs"] - sym["Xref"] / ca.repmat(ca.DM(self._sc), 1, self.N + 1)
        Jx = ca.sumsqr(E) if self._q_states is None else ca.sum2(ca.DM(self._q_states).T @ (E * E))
        dU = sym["U"] - sym["Uref"]
        Ju = ca.sumsqr(dU) if self._r_inputs is None else ca.sum2(ca.DM(self._r_inputs).T @ (dU * dU))
        J = c.q * Jx + c.r * Ju + c.c_hard * ca.sum1(ca.sum2(sym["S"]))
        if self.n_soft:
            J = J + ca.sum2(ca.DM(c.c_soft).T @ sym["Ss"])
        return J

    def _constraints(self, sym: dict[str, ca.SX]) -> dict[str, ca.SX]:
        """The initial state, one RK4 step per interval, and the bounds relaxed by slacks in band widths."""
        c, b, N = self.cfg.nmpc, self.cfg.bounds, self.N
        X, U, D, scm = sym["X"], sym["U"], sym["D"], ca.DM(self._sc)
        step = [self.F(X[:, j], U[:, j], D[:, j]) for j in range(N)]
        if self.offset_free:
            step = [x + c.dt * sym["dist"] for x in step]
        band = ca.repmat(ca.DM(np.array(b.x_soft_max) - np.array(b.x_soft_min)), 1, N)

        def relaxed(lo: tuple[float, ...], hi: tuple[float, ...], slack: ca.SX, n: int) -> ca.SX:
            """(x - lo) / band + slack and (hi - x) / band + slack (both >= 0) of the nodes 1..n, stacked per node."""
            Xn = X[:3, 1 : n + 1]
            return ca.vertcat((Xn - ca.repmat(ca.DM(lo[:3]), 1, n)) / band[:, :n] + slack,
                              (ca.repmat(ca.DM(hi[:3]), 1, n) - Xn) / band[:, :n] + slack)

        return {"init": sym["Xs"][:, 0] - sym["x0"] / scm,
                "dyn": ca.horzcat(*[step[j] / scm - sym["Xs"][:, j + 1] for j in range(N)]),
                "hard": relaxed(b.x_hard_min, b.x_hard_max, sym["S"], N),
                "soft": relaxed(tuple(np.add(b.x_soft_min[:3], c.soft_margin)),
                                tuple(np.subtract(b.x_soft_max[:3], c.soft_margin)), sym["Ss"], self.n_soft)}

    def _solver(self, library: Path | str | None) -> tuple[ca.Function, ca.Function, bool]:
        """(the solver used, the in-process solver, whether the used one is the compiled library)."""
        c = self.cfg.nmpc
        if c.solver == "ipopt":
            opts = {"print_time": False, "error_on_fail": False,
                    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": c.max_iter, "tol": 1e-8,
                              "warm_start_init_point": "yes", "mu_init": 1e-3}}
            solver = ca.nlpsol("nmpc", "ipopt", self.nlp, opts)
            return solver, solver, False
        # Gauss-Newton Hessian of the tracking cost (constant, positive definite): the QPs stay convex without
        # regularisation and the SQP converges like a tracking problem should.
        nw, ng, npar = self.nlp["x"].numel(), self.nlp["g"].numel(), self.nlp["p"].numel()
        qx = 2 * c.q if self._q_states is None else 2 * c.q * np.maximum(self._q_states, 1e-6)  # per state, every node
        ru = 2 * c.r if self._r_inputs is None else 2 * c.r * self._r_inputs
        diag = self.w_layout.pack(X=qx, U=ru, S=1e-6, Ss=1e-6)
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", ng)
        wsym, psym = ca.SX.sym("x", nw), ca.SX.sym("p", npar)
        hess = ca.Function("nlp_hess_l", [wsym, psym, lam_f, lam_g], [ca.triu(lam_f * ca.diag(ca.DM(diag)))],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        opts = {"hess_lag": hess, "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
                "max_iter": c.max_iter, "show_eval_warnings": False, "error_on_fail": False}
        interpreted = ca.nlpsol("nmpc", "sqpmethod", self.nlp, opts)
        if library is not None and _claim(str(library)):  # the same solver as C (ghcli.solvers.compiled): 2-3x faster
            weakref.finalize(self, _release, str(library))
            return ca.external("nmpc", str(library)), interpreted, True
        return interpreted, interpreted, False

    def _bounds(self) -> None:
        self._lbg = np.zeros(self.g_layout.size)
        self._ubg = self.g_layout.pack(init=0.0, dyn=0.0, hard=np.inf, soft=np.inf)
        self._lbx = self.w_layout.pack(X=-np.inf, U=0.0, S=0.0, Ss=0.0)
        self._ubx = self.w_layout.pack(X=np.inf, U=1.0, S=np.inf, Ss=np.inf)

    def generate_c(self, path: Path) -> None:
        """Write the sqpmethod solver as C to ``path``, its entry point ``nmpc`` returning 0 only on convergence."""
        from ghcli.solvers.compiled import sqp_source_with_status

        path = Path(path)
        cg = ca.CodeGenerator(path.name, {"with_header": False})
        cg.add(self._interpreted)
        cwd = os.getcwd()
        try:  # CasADi writes into the working directory
            os.chdir(path.parent)
            cg.generate()
        finally:
            os.chdir(cwd)
        path.write_text(sqp_source_with_status(path.read_text(), "nmpc"))

    def reset(self) -> None:
        """Forget the warm start and the disturbance estimate (start of a new closed loop)."""
        self._w = self._lam_x = self._lam_g = None
        if self.estimator is not None:
            self.estimator.reset()

    def _shift_map(self) -> tuple[np.ndarray, np.ndarray]:
        """Where each entry of the warm start comes from in the previous solution (states and inputs one step
        on, the last repeated), and the entries that start at 0 (the slacks)."""
        lw = self.w_layout
        src, zero = np.arange(lw.size), np.zeros(lw.size, bool)
        for b in lw.blocks:
            v = lw.view(src, b.name)
            if b.name in ("X", "U"):
                v[:] = np.vstack([v[1:], v[-1:]])
            else:
                lw.view(zero, b.name)[:] = True
        return src, zero

    def _start(self, x: np.ndarray, uref: np.ndarray) -> None:
        """The solver's initial guess, in its argument buffer: the previous solution shifted one step, or x tiled
        and u_ref when cold; the measured state at the first node, slacks at 0."""
        guess = self._call.arg["x0"]
        if self._w is None:
            guess[:] = self.w_layout.pack(X=x / self._sc, U=uref, S=0.0, Ss=0.0)
            return
        np.take(self._w, self._shift, out=guess)
        guess[self._slacks] = 0.0
        self._guess_x[0] = x / self._sc

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> NmpcStep:
        """Solve for state x (4,), references xref (N+1, 4), uref (N, 4), weather d (N, 4)."""
        a, pv = self._call.arg, self._p
        est_us = 0.0
        if self.estimator is not None:  # the measured one-step prediction error updates the estimate
            t_est = time.perf_counter()
            dist = self.estimator.update(x)
            pv["dist"][:] = dist
            if self.target is not None:  # the reference input that cancels it (target calculation)
                uref = np.clip(uref + self.target.du(xref[0], uref[0], d[0], dist), 0.0, 1.0)
            est_us = (time.perf_counter() - t_est) * 1e6
        self._start(x, uref)
        pv["x0"][:] = x
        pv["Xref"][:] = xref
        pv["Uref"][:] = uref
        pv["D"][:] = d
        if self._lam_x is not None:
            a["lam_x0"][:], a["lam_g0"][:] = self._lam_x, self._lam_g
        else:
            a["lam_x0"][:], a["lam_g0"][:] = 0.0, 0.0
        t0 = time.perf_counter()
        self._call.eval()
        wall_ms = (time.perf_counter() - t0) * 1e3
        wopt = self._call.res["x"].copy()
        if self.compiled:  # the generated code reports convergence in its return value (ghcli.solvers.compiled)
            ret = self._call.ret()
            st = {"success": ret == 0, "return_status": "Solve_Succeeded" if ret == 0 else "Not_Converged"}
            if ret == SMALL_STEP_FEASIBLE:
                st["return_status"] = SMALL_STEP_STATUS
        else:
            st = self._call.stats()
            if st.get("return_status") == SMALL_STEP_STATUS and self._infeasibility(wopt) >= SQP_TOL_PR:
                st["return_status"] = "Not_Converged"  # a vanishing step away from feasibility
        if self._accept_small_step and st.get("return_status") == SMALL_STEP_STATUS:
            st["success"] = True
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(wopt)))
        if ok:
            self._w, self._lam_x, self._lam_g = wopt, self._call.res["lam_x"].copy(), self._call.res["lam_g"].copy()
            u = np.clip(self.w_layout.view(wopt, "U")[0], 0.0, 1.0)
        else:
            u = np.clip(self._fallback(uref), 0.0, 1.0)
        if self.compiled:
            solver_ms = wall_ms
        elif "t_wall_total" in st:
            solver_ms = 1e3 * float(st["t_wall_total"])
        else:  # sqpmethod reports its parts
            solver_ms = 1e3 * sum(float(v) for k, v in st.items() if k.startswith("t_wall_"))
        if self.estimator is not None:
            self.estimator.applied(x, u, d[0])
        return NmpcStep(u=u, success=ok, status=str(st.get("return_status", "unknown")),
                        iterations=int(st.get("iter_count", -1)), solver_ms=solver_ms, wall_ms=wall_ms, fallback=not ok,
                        estimator_us=est_us)

    def _infeasibility(self, w: np.ndarray) -> float:
        """The largest bound or constraint violation of ``w`` (sqpmethod's pr_inf) at the latest call."""
        g = self._call.res["g"]
        return float(max(np.max(self._lbg - g, initial=0.0), np.max(g - self._ubg, initial=0.0),
                         np.max(self._lbx - w, initial=0.0), np.max(w - self._ubx, initial=0.0)))

    def _fallback(self, uref: np.ndarray) -> np.ndarray:
        """The previous solution's second input (shifted), or u_ref without one; warm start dropped."""
        if self._w is None:
            return uref[0]
        u = self.w_layout.view(self._w, "U")[1].copy()
        self.reset()
        return u
