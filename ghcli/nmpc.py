"""Lower level: the tracking NMPC (paper Sec. III-B, eq. 10), built once per process.

min  sum_{j<N} ||(x_j - xref_j)/s||^2_Q + ||u_j - uref_j||^2_R + ||(x_N - xref_N)/s||^2_P + c ||slack||_1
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
and compiled once (``ghcli.compiled``); its iterates are the same.  A failed solve returns the shifted previous input
sequence, clipped, and is flagged; it never raises.
"""

from __future__ import annotations

import os
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ghcli.config import Config
from ghcli.layout import Layout
from ghcli.model import ND, NU, NX, build_rhs, build_rk4

_IN_USE: dict[str, int] = {}  # live instances per compiled library in this process


def _claim(library: str) -> bool:
    """Take one of the library's solver memories (ghcli.compiled.MAX_INSTANCES); False if none is left."""
    from ghcli.compiled import MAX_INSTANCES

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


class DisturbanceEstimator:
    """The offset-free NMPC's estimate of an additive disturbance on dT/dt, dC/dt and dRH/dt.

    Each step it compares the measured state with the model's one-step prediction from the previous
    measurement, command and weather (including the current estimate) and moves the estimate towards the
    error per second by the gain 1 - exp(-dt / tau): a first-order filter, the steady-state Kalman filter of
    a random-walk disturbance, with time constant tau [s] (``nmpc.disturbance_tau_s``).  A constant
    disturbance is matched to 5 % within 3 tau.  B's entry stays 0: the crop is not tracked.
    """

    def __init__(self, F: ca.Function, dt: float, tau_s: float) -> None:
        self.dt = float(dt)
        self.gain = 1.0 - float(np.exp(-dt / tau_s))
        # F called through preallocated buffers (the dict call costs ten times the evaluation)
        self._x, self._u, self._d, self._xn = np.zeros(NX), np.zeros(NU), np.zeros(ND), np.zeros(NX)
        self._buf, self._eval = F.buffer()
        for i, a in enumerate((self._x, self._u, self._d)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._xn))
        self.reset()

    def reset(self) -> None:
        self.value = np.zeros(NX)
        self._have_prev = False

    def update(self, x: np.ndarray) -> np.ndarray:
        """The estimate [unit s-1] after measuring ``x``; zero before the first applied command."""
        if self._have_prev:
            self._eval()  # F(x_(k-1), u_(k-1), d_(k-1)) from the buffers filled by ``applied``
            pred = self._xn + self.dt * self.value
            self.value[:3] += self.gain * (np.asarray(x, float)[:3] - pred[:3]) / self.dt
        return self.value

    def applied(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> None:
        """The measurement, command and current weather of the step just taken."""
        self._x[:], self._u[:], self._d[:] = x, u, d
        self._have_prev = True


class InputTarget:
    """The offset-free NMPC's target calculation: the reference input moved so that, at the reference
    state, the model with the estimated disturbance has the nominal model's derivative.

    With B = df/du (3 x 4, rows T, C, RH) at (x_ref, u_ref, d), the correction du solves
    min ||(B du + delta) / s||^2 + lam ||du||^2 (s: ``nmpc.x_scale`` per hour, lam = ``LAMBDA``: damped
    least squares, as B is rank-deficient where an input does nothing, e.g. venting at T = T_out), and
    u_ref + du is clipped to [0, 1].  Without it the tracking cost's R term holds the input at the plan's
    and leaves the part of the offset that needs another input (Pannocchia and Rawlings 2003, target
    calculation of offset-free MPC).
    """

    LAMBDA = 1e-2  # [scaled derivative^2 per unit input^2]: du of full scale costs as an error of 0.1 x_scale/h

    def __init__(self, cfg: Config) -> None:
        x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
        dist, lam = ca.SX.sym("dist", NX), ca.SX.sym("lam")
        w = ca.DM(3600.0 / np.asarray(cfg.nmpc.x_scale[:3], float))  # per hour, in band widths
        B = ca.diag(w) @ ca.jacobian(build_rhs(cfg.model)(x, u, d)[:3], u)  # (3, NU), scaled
        r = -w * dist[:3]
        # one SX function (Jacobian, normal equations and the 4 x 4 solve): a single buffer call a step
        du = ca.solve(B.T @ B + lam * ca.DM.eye(NU), B.T @ r)
        self._f = ca.Function("input_target", [x, u, d, dist, lam], [ca.densify(du)])
        self._args = [np.zeros(NX), np.zeros(NU), np.zeros(ND), np.zeros(NX), np.zeros(1)]
        self._out = np.zeros(NU)
        self._buf, self._eval = self._f.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._out))

    def du(self, xref: np.ndarray, uref: np.ndarray, d: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """The input correction (4,) for the disturbance ``dist`` (4,) [unit s-1] at the reference."""
        a = self._args
        a[0][:], a[1][:], a[2][:], a[3][:], a[4][0] = xref, uref, d, dist, self.LAMBDA
        self._eval()
        return self._out.copy()


def tracking_nmpc(controller: object) -> TrackingNmpc | None:
    """The ``TrackingNmpc`` that ``controller`` is or wraps (through ``inner``, as ``MinimumInput`` does), or None."""
    while controller is not None and not isinstance(controller, TrackingNmpc):
        controller = getattr(controller, "inner", None)
    return controller


def disturbance_source(controller: object) -> Callable[[], np.ndarray] | None:
    """The current disturbance estimate [unit s-1] of ``controller``'s offset-free NMPC (``tracking_nmpc``) as a
    callable, or None if it estimates none."""
    nmpc = tracking_nmpc(controller)
    if nmpc is None or nmpc.estimator is None:
        return None
    est = nmpc.estimator
    return lambda: est.value.copy()


class TrackingNmpc:
    """The NMPC of eq. (10) as one parametric NLP, solved every ``nmpc.dt`` seconds."""

    def __init__(self, cfg: Config, library: Path | str | None = None) -> None:
        """Build the NMPC for ``cfg``; ``library`` is its compiled sqpmethod (``generate_c``) if there is one."""
        self.cfg = cfg
        c, b = cfg.nmpc, cfg.bounds
        N = c.n_horizon
        self.N = N
        F = build_rk4(cfg.model, c.dt, 1)
        sc = np.array(c.x_scale)
        Xs = ca.SX.sym("Xs", NX, N + 1)
        U = ca.SX.sym("U", NU, N)
        S = ca.SX.sym("S", 3, N)
        n_soft = N if any(v > 0 for v in c.c_soft) else 0  # the soft band's slacks, only where they are weighted
        Ss = ca.SX.sym("Ss", 3, n_soft)
        x0 = ca.SX.sym("x0", NX)
        Xref = ca.SX.sym("Xref", NX, N + 1)
        Uref = ca.SX.sym("Uref", NU, N)
        D = ca.SX.sym("D", ND, N)
        self.offset_free = c.disturbance == "estimated"
        dist = ca.SX.sym("dist", NX) if self.offset_free else ca.SX.zeros(NX)  # additive on dx/dt [unit s-1]
        scm = ca.DM(sc)
        X = Xs * ca.repmat(scm, 1, N + 1)
        E = Xs - Xref / ca.repmat(scm, 1, N + 1)
        J = c.q * ca.sumsqr(E) + c.r * ca.sumsqr(U - Uref) + c.c_hard * ca.sum1(ca.sum2(S))
        if n_soft:
            J = J + ca.sum2(ca.DM(c.c_soft).T @ Ss)
        band = ca.DM(np.array(b.x_soft_max) - np.array(b.x_soft_min))
        lo = ca.DM(b.x_hard_min[:3])
        hi = ca.DM(b.x_hard_max[:3])
        slo, shi = ca.DM(b.x_soft_min[:3]), ca.DM(b.x_soft_max[:3])
        # the named layouts of the decision vector, the parameters and the constraints (ghcli.layout)
        self.w_layout = Layout(("X", NX, N + 1), ("U", NU, N), ("S", 3, N), ("Ss", 3, n_soft))
        self.p_layout = Layout(("x0", NX, 1), ("Xref", NX, N + 1), ("Uref", NU, N), ("D", ND, N),
                               ("dist", NX, 1 if self.offset_free else 0))
        self.g_layout = Layout(("init", NX, 1), ("dyn", NX, N), ("hard", 6, N),  # hard: [above lo; below hi]
                               ("soft", 6, n_soft))  # soft: the same for the soft band
        g = {"init": Xs[:, 0] - x0 / scm,
             "dyn": ca.horzcat(*[(F(X[:, j], U[:, j], D[:, j]) + c.dt * dist) / scm - Xs[:, j + 1] if self.offset_free
                                 else F(X[:, j], U[:, j], D[:, j]) / scm - Xs[:, j + 1] for j in range(N)]),
             "hard": ca.horzcat(*[ca.vertcat((X[:3, j + 1] - lo) / band + S[:, j], (hi - X[:3, j + 1]) / band + S[:, j])
                                  for j in range(N)]),
             "soft": ca.horzcat(*[ca.vertcat((X[:3, j + 1] - slo) / band + Ss[:, j], (shi - X[:3, j + 1]) / band + Ss[:, j])
                                  for j in range(n_soft)])}
        w = self.w_layout.vertcat(X=Xs, U=U, S=S, Ss=Ss)  # without soft slacks their blocks are empty, ignored
        p = self.p_layout.vertcat(x0=x0, Xref=Xref, Uref=Uref, D=D, **({"dist": dist} if self.offset_free else {}))
        nlp = {"x": w, "p": p, "f": J, "g": self.g_layout.vertcat(**g)}
        self.nlp = nlp  # the symbolic problem (its vectors follow the layouts)
        if c.solver == "sqp":
            # Gauss-Newton Hessian of the tracking cost (constant, positive definite): the QPs stay
            # convex without regularisation and the SQP converges like a tracking problem should.
            nw = w.numel()
            diag = self.w_layout.pack(X=2 * c.q, U=2 * c.r, S=1e-6, Ss=1e-6)
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", nlp["g"].numel())
            wsym, psym = ca.SX.sym("x", nw), ca.SX.sym("p", p.numel())
            hess = ca.Function("nlp_hess_l", [wsym, psym, lam_f, lam_g],
                               [ca.triu(lam_f * ca.diag(ca.DM(diag)))], ["x", "p", "lam_f", "lam_g"],
                               ["hess_gamma_x_x"])
            opts = {"hess_lag": hess,"qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False,
                                                      "error_on_fail": False},
                    "print_header": False, "print_iteration": False, "print_status": False,
                    "print_time": False, "max_iter": c.max_iter, "show_eval_warnings": False,
                    "error_on_fail": False}
            self.solver = ca.nlpsol("nmpc", "sqpmethod", nlp, opts)
            self._interpreted = self.solver
            if library is not None and _claim(str(library)):  # the same solver as C (ghcli.compiled): 2-3x faster
                self.solver = ca.external("nmpc", str(library))
                weakref.finalize(self, _release, str(library))
            else:
                library = None
        else:
            opts = {"print_time": False, "error_on_fail": False,
                    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": c.max_iter, "tol": 1e-8,
                              "warm_start_init_point": "yes", "mu_init": 1e-3}}
            self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
            self._interpreted = self.solver
        self.compiled = library is not None and c.solver == "sqp"
        self._lbg = np.zeros(self.g_layout.size)
        self._ubg = self.g_layout.pack(init=0.0, dyn=0.0, hard=np.inf, soft=np.inf)
        self._lbx = self.w_layout.pack(X=-np.inf, U=0.0, S=0.0, Ss=0.0)
        self._ubx = self.w_layout.pack(X=np.inf, U=1.0, S=np.inf, Ss=np.inf)
        self._sc = sc
        # one set of preallocated argument and result arrays, bound to the solver once: the dict call
        # (x0=..., p=...) and its result conversion cost about a quarter of a solve
        f = self.solver
        self._args = {n: np.zeros(f.nnz_in(i)) for i, n in enumerate(f.name_in())}
        self._res = {n: np.zeros(f.nnz_out(i)) for i, n in enumerate(f.name_out())}
        self._buf, self._eval = f.buffer()
        for i, n in enumerate(f.name_in()):
            self._buf.set_arg(i, memoryview(self._args[n]))
        for i, n in enumerate(f.name_out()):
            self._buf.set_res(i, memoryview(self._res[n]))
        for n, v in (("lbx", self._lbx), ("ubx", self._ubx), ("lbg", self._lbg), ("ubg", self._ubg)):
            self._args[n][:] = v
        self._w: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self.estimator = DisturbanceEstimator(F, c.dt, c.disturbance_tau_s) if self.offset_free else None
        self.target = InputTarget(cfg) if self.offset_free and c.disturbance_target == "input" else None

    def generate_c(self, path: Path) -> None:
        """Write the sqpmethod solver as C to ``path``, its entry point ``nmpc`` returning 0 only on convergence."""
        from ghcli.compiled import sqp_source_with_status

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

    def _shifted(self, x: np.ndarray, uref: np.ndarray) -> np.ndarray:
        """Initial guess: previous solution shifted one step, or x tiled and u_ref when cold."""
        lw = self.w_layout
        if self._w is None:
            return lw.pack(X=x / self._sc, U=uref, S=0.0, Ss=0.0)
        xs, us = lw.view(self._w, "X"), lw.view(self._w, "U")
        xs = np.vstack([xs[1:], xs[-1:]])
        xs[0] = x / self._sc
        return lw.pack(X=xs, U=np.vstack([us[1:], us[-1:]]), S=0.0, Ss=0.0)

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> NmpcStep:
        """Solve for state x (4,), references xref (N+1, 4), uref (N, 4), weather d (N, 4)."""
        a, lp = self._args, self.p_layout
        p = a["p"]
        est_us = 0.0
        if self.estimator is not None:  # the measured one-step prediction error updates the estimate
            t_est = time.perf_counter()
            dist = self.estimator.update(x)
            lp.view(p, "dist")[:] = dist
            if self.target is not None:  # the reference input that cancels it (target calculation)
                uref = np.clip(uref + self.target.du(xref[0], uref[0], d[0], dist), 0.0, 1.0)
            est_us = (time.perf_counter() - t_est) * 1e6
        a["x0"][:] = self._shifted(x, uref)
        lp.view(p, "x0")[:] = x
        lp.view(p, "Xref")[:] = xref
        lp.view(p, "Uref")[:] = uref
        lp.view(p, "D")[:] = d
        if self._lam_x is not None:
            a["lam_x0"][:], a["lam_g0"][:] = self._lam_x, self._lam_g
        else:
            a["lam_x0"][:], a["lam_g0"][:] = 0.0, 0.0
        t0 = time.perf_counter()
        self._eval()
        wall_ms = (time.perf_counter() - t0) * 1e3
        wopt = self._res["x"].copy()
        if self.compiled:  # the generated code reports convergence in its return value (compiled.py)
            st = {"success": self._buf.ret() == 0}
            st["return_status"] = "Solve_Succeeded" if st["success"] else "Not_Converged"
        else:
            st = self._buf.stats()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(wopt)))
        if ok:
            self._w, self._lam_x, self._lam_g = wopt, self._res["lam_x"].copy(), self._res["lam_g"].copy()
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
                        iterations=int(st.get("iter_count", -1)), solver_ms=solver_ms, wall_ms=wall_ms,
                        fallback=not ok, estimator_us=est_us)

    def _fallback(self, uref: np.ndarray) -> np.ndarray:
        """The previous solution's second input (shifted), or u_ref without one; warm start dropped."""
        if self._w is None:
            return uref[0]
        u = self.w_layout.view(self._w, "U")[1].copy()
        self.reset()
        return u
