"""``ghcli identify``'s estimator: the model's parameters fitted to a compartment's measured climate.

Multiple shooting on windows of ``identify.segment_s`` (an hour): each window starts near its measured state
(the start is estimated too, weighted by the sensor noise) and is simulated with the measured commands and
weather by the NMPC's discretisation (RK4 steps of at most 60 s) of the one model function
``ghcli.model.greenhouse.greenhouse_rhs``; the residuals are the simulated minus the measured T, C and RH at
every sample, each divided by its measurement noise (``identify.noise``).  A parameter p is estimated as a
factor f of its configured value p0 (p = f p0), bounded by its field's range, with a weak Gaussian prior
f ~ N(1, ``identify.prior_sd``) so that a parameter the data cannot see stays at p0.  IPOPT solves the
least-squares problem with the Gauss-Newton Hessian, from forward sensitivities.

From the Gauss-Newton Hessian H = J' J + I / prior_sd^2 (J: the weighted residuals' Jacobian) come the
covariance H^-1 (the window starts eliminated), scaled by the reduced chi-square where the residuals exceed
the assumed noise, the standard errors and the correlations.  A parameter whose standard error is not below
``identify.identified_ratio`` times its prior's is reported as not identified and kept at p0; the others are
fitted again without it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ghcli.config import Config, GreenhouseParams
from ghcli.errors import GhcliError
from ghcli.model.greenhouse import greenhouse_rhs
from ghcli.model.signals import ND, NU


@dataclass
class Segment:
    """Contiguous measurements every ``dt`` [s]: x (n+1, 3) [degC, ppm, %] at ``time`` (n+1), and over each step
    k the command u[k] (4,) [-] and the weather d[k] (4,) [degC, ppm, g m-3, W m-2] measured at its start."""

    source: str
    time: np.ndarray
    x: np.ndarray
    u: np.ndarray
    d: np.ndarray
    dt: float

    @property
    def duration_s(self) -> float:
        return len(self.u) * self.dt


MAX_SUBSTEP_S = 60.0  # the NMPC's RK4 step: longer sampling steps are integrated in sub-steps of at most this
THREADS = 2  # the windows are simulated on this many threads
FACTOR_RANGE = (0.05, 20.0)  # a factor outside this is not an estimate of the same greenhouse


def parameter_names(cfg: Config, text: str | None = None) -> tuple[str, ...]:
    """The fitted parameters (``identify.params`` or ``text``), each a numeric [model] field; an error names
    an unknown one."""
    names = tuple(n.strip() for n in (text if text is not None else cfg.identify.params).split(",") if n.strip())
    fields = {f.name: f for f in dataclasses.fields(GreenhouseParams)}
    for n in names:
        if n not in fields or not isinstance(getattr(cfg.model, n), float):
            raise GhcliError(f"--params {n!r}: not a numeric [model] parameter (e.g. k_U, k_C_gh, P_h_max)")
    zero = [n for n in names if getattr(cfg.model, n) == 0]
    if zero:
        raise GhcliError(f"--params {zero[0]}: is 0 in the configuration, and a fit scales the configured value; "
                         f"set a starting value first (e.g. [model] {zero[0]} = ...)")
    if not names or len(set(names)) != len(names):
        raise GhcliError(f"--params {text!r}: expected distinct [model] parameters, comma-separated")
    return names


def factor_bounds(cfg: Config, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of each factor f = p / p0 from the field's own range (and ``FACTOR_RANGE``)."""
    fields = {f.name: f for f in dataclasses.fields(GreenhouseParams)}
    lo, hi = [], []
    for n in names:
        p0, meta = getattr(cfg.model, n), fields[n].metadata
        a = meta.get("lo") if meta.get("lo") is not None else -math.inf
        b = meta.get("hi") if meta.get("hi") is not None else math.inf
        lo.append(max(FACTOR_RANGE[0], (a / p0) * (1 + 1e-9) if a > 0 else 0.0))
        hi.append(min(FACTOR_RANGE[1], b / p0 if math.isfinite(b) else math.inf))
    return np.array(lo), np.array(hi)


def step_function(cfg: Config, names: tuple[str, ...], dt_s: float) -> ca.Function:
    """x+ (3,) = F(x (3,), u (4,), d (4,), f (n,)): the climate after ``dt_s`` [s] by RK4 sub-steps of at most
    ``MAX_SUBSTEP_S``, with parameters ``names`` at f times their configured values (B, which no climate
    equation reads, held at the plan's)."""
    x, u, d, f = ca.SX.sym("x", 3), ca.SX.sym("u", NU), ca.SX.sym("d", ND), ca.SX.sym("f", len(names))
    params = dataclasses.replace(cfg.model, **{n: f[i] * getattr(cfg.model, n) for i, n in enumerate(names)})
    B = cfg.plan.x0[3]

    def rhs(z: ca.SX) -> ca.SX:
        return greenhouse_rhs(ca.vertcat(z, B), u, d, params)[:3]

    n_sub = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / n_sub
    z = x
    for _ in range(n_sub):
        k1 = rhs(z)
        k2 = rhs(z + h / 2 * k1)
        k3 = rhs(z + h / 2 * k2)
        k4 = rhs(z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u, d, f], [z], ["x", "u", "d", "f"], ["x_next"])


def sensitivity_step(cfg: Config, names: tuple[str, ...], dt_s: float) -> ca.Function:
    """z+ = G(z, u, d, f) with z = [x (3,); vec(S_f) (3 n,); vec(S_0) (9,)]: ``step_function``'s x+ and the
    chained sensitivities of the climate to the factors f (n,), S_f+ = dF/dx S_f + dF/df, and to the window's
    start state, S_0+ = dF/dx S_0."""
    F = step_function(cfg, names, dt_s)
    k = len(names)
    x, u, d, f = ca.SX.sym("x", 3), ca.SX.sym("u", NU), ca.SX.sym("d", ND), ca.SX.sym("f", k)
    S_f, S_0 = ca.SX.sym("S_f", 3, k), ca.SX.sym("S_0", 3, 3)
    x_next = F(x, u, d, f)
    A = ca.jacobian(x_next, x)
    z_next = ca.vertcat(x_next, ca.vec(A @ S_f + ca.jacobian(x_next, f)), ca.vec(A @ S_0))
    return ca.Function("G", [ca.vertcat(x, ca.vec(S_f), ca.vec(S_0)), u, d, f], [z_next],
                       ["z", "u", "d", "f"], ["z_next"])


@dataclass
class Windows:
    """Shooting windows of one step length: starts X0 (3, W), commands U and weather D (4, n W), measured
    states Y (3, n W) after each step, a mask M (n W,) of the real (not padded) steps."""

    dt: float
    n: int
    X0: np.ndarray
    U: np.ndarray
    D: np.ndarray
    Y: np.ndarray
    M: np.ndarray


def windows(segments: list[Segment], segment_s: float) -> list[Windows]:
    """The segments cut into windows of about ``segment_s``, one group per step length (the last window of a
    segment padded and masked)."""
    groups: dict[float, list] = {}
    for s in segments:
        n = max(1, round(segment_s / s.dt))
        for a in range(0, len(s.u), n):
            b = min(a + n, len(s.u))
            pad = n - (b - a)
            U = np.vstack([s.u[a:b], np.repeat(s.u[b - 1:b], pad, axis=0)])
            D = np.vstack([s.d[a:b], np.repeat(s.d[b - 1:b], pad, axis=0)])
            Y = np.vstack([s.x[a + 1:b + 1], np.repeat(s.x[b:b + 1], pad, axis=0)])
            groups.setdefault(s.dt, []).append((s.x[a], U, D, Y, np.r_[np.ones(b - a), np.zeros(pad)], n))
    out = []
    for dt_s, ws in groups.items():
        n = ws[0][5]
        out.append(Windows(dt_s, n, np.column_stack([w[0] for w in ws]), np.vstack([w[1] for w in ws]).T,
                           np.vstack([w[2] for w in ws]).T, np.vstack([w[3] for w in ws]).T,
                           np.concatenate([w[4] for w in ws])))
    return out


@dataclass
class Fit:
    """An identification: per parameter its name, configured value, estimate, standard error, prior SD (all in the
    parameter's unit) and whether the data identify it; the correlations; the solver's facts."""

    names: tuple[str, ...]
    prior: np.ndarray
    value: np.ndarray
    std: np.ndarray
    prior_sd: np.ndarray
    identified: np.ndarray
    corr: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_s: float
    chi2_red: float
    residuals: int

    def model(self, cfg: Config) -> GreenhouseParams:
        """``cfg.model`` with the identified parameters' estimates."""
        return dataclasses.replace(cfg.model, **{n: float(v) for n, v, ok in
                                                 zip(self.names, self.value, self.identified, strict=True) if ok})


def _window_blocks(S0: ca.MX, w: Windows) -> list[ca.MX]:
    """Each window's residual rows' Jacobian to its start state (3 n, 3), from the scaled sensitivities ``S0``
    (9, n W: the rows of S_0's three columns stacked)."""
    out = []
    for j in range(w.X0.shape[1]):
        cols = S0[:, j * w.n:(j + 1) * w.n]
        out.append(ca.horzcat(*[ca.vec(cols[3 * i:3 * i + 3, :]) for i in range(3)]))
    return out


class Estimator:
    """The least-squares problem of ``segments`` for the parameters ``names``, built once, solved by ``fit``.

    The unknowns are the factors f and every window's start state s_w = y_w + sigma e_w, with its own residual
    e_w ~ N(0, 1) against the measured start y_w (so scaled, every unknown is of order 1).  A start taken as
    exact would put the sensor's error into the whole window, and the fit would bend the parameters to undo it
    (the errors-in-variables bias).  One pass over every window gives the simulated climate and its forward
    sensitivities to f and e_w (the RK4 step's Jacobians, chained), so the residuals r and their Jacobian J
    come together; IPOPT gets the gradient J' r and the Gauss-Newton Hessian J' J (plus the prior's), the
    standard choice for least squares and far cheaper than the exact second derivatives of a long simulation."""

    def __init__(self, cfg: Config, names: tuple[str, ...], segments: list[Segment]) -> None:
        self.cfg, self.names = cfg, names
        ic = self.ic = cfg.identify
        self.windows = windows(segments, ic.segment_s)
        k = self.k = len(names)
        self.n_starts = n_s = sum(w.X0.shape[1] for w in self.windows)
        v = ca.MX.sym("v", k + 3 * n_s)  # [f; e_1; e_2; ...]: a start s_w = measured + noise SD x e_w
        f = v[:k]
        sigma = np.asarray(ic.noise, float)
        self.sigma = sigma
        eye3 = ca.DM(np.eye(3).ravel(order="F"))
        r_parts, jf_parts, s0_parts, o_parts, start_parts = [], [], [], [], []
        at = k
        for w in self.windows:
            n_w, n_cols = w.X0.shape[1], w.n * w.X0.shape[1]
            e = ca.reshape(v[at:at + 3 * n_w], 3, n_w)
            starts = ca.DM(w.X0) + ca.repmat(ca.DM(sigma), 1, n_w) * e
            at += 3 * n_w
            shoot = sensitivity_step(cfg, names, w.dt).mapaccum("shoot", w.n).map(n_w, "thread", THREADS)
            only_x = step_function(cfg, names, w.dt).mapaccum("simulate", w.n).map(n_w, "thread", THREADS)
            fs = ca.repmat(f, 1, n_cols)
            Z = shoot(ca.vertcat(starts, ca.MX.zeros(3 * k, n_w), ca.repmat(eye3, 1, n_w)), ca.DM(w.U), ca.DM(w.D), fs)
            X = only_x(starts, ca.DM(w.U), ca.DM(w.D), fs)
            scale = ca.DM(np.outer(1 / sigma, w.M))  # noise weights, padding out
            r_parts.append(ca.vec((Z[:3, :] - ca.DM(w.Y)) * scale))
            o_parts.append(ca.vec((X - ca.DM(w.Y)) * scale))
            jf_parts.append(ca.horzcat(*[ca.vec(Z[3 + 3 * i:6 + 3 * i, :] * scale) for i in range(k)]))
            s0_parts.append(ca.vertcat(*[Z[3 + 3 * k + 3 * i:6 + 3 * k + 3 * i, :] * scale * sigma[i]
                                         for i in range(3)]))  # to e, not to s
            start_parts.append(ca.vec(e))
        r = ca.vertcat(*r_parts, *start_parts)
        self.n_res = int(sum(3 * w.M.sum() for w in self.windows)) + 3 * n_s
        sd2 = ic.prior_sd**2
        prior = 0.5 * ca.sumsqr(f - 1) / sd2
        obj_x = 0.5 * ca.sumsqr(ca.vertcat(*o_parts, *start_parts)) + prior  # no sensitivities
        # J = dr/dv: the samples' rows depend on f and their window's start; the starts' rows on the start alone
        J_f = ca.vertcat(*jf_parts, ca.MX(3 * n_s, k))
        J_s = ca.vertcat(ca.diagcat(*[blk for w, S0 in zip(self.windows, s0_parts, strict=True)
                                      for blk in _window_blocks(S0, w)]),
                         ca.DM.eye(3 * n_s))
        J = ca.horzcat(J_f, J_s)
        prior_h = ca.diagcat(ca.DM.eye(k) / sd2, ca.DM(3 * n_s, 3 * n_s))
        self.residuals = ca.Function("r_J", [v], [r, ca.densify(J_f), ca.horzcat(*s0_parts)])
        p, lam_f, lam_g = ca.MX.sym("p", 0), ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
        grad_f = ca.Function("grad_f", [v, p], [0.5 * ca.sumsqr(r) + prior,
                                                J.T @ r + ca.vertcat((f - 1) / sd2, ca.MX(3 * n_s, 1))])
        hess = ca.Function("hess_lag", [v, p, lam_f, lam_g], [ca.triu(lam_f * (J.T @ J + prior_h))])
        opts = {"print_time": False, "grad_f": grad_f, "hess_lag": hess,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8, "mu_init": 1e-4, "max_iter": 200}}
        self.solver = ca.nlpsol("identify", "ipopt", {"x": v, "f": obj_x}, opts)
        self.lo, self.hi = factor_bounds(cfg, names)

    def _solve(self, free: np.ndarray) -> tuple[np.ndarray, dict, float]:
        lbf, ubf = np.where(free, self.lo, 1.0), np.where(free, self.hi, 1.0)
        inf = np.full(3 * self.n_starts, np.inf)
        t0 = time.perf_counter()
        x0 = np.r_[np.clip(np.ones(self.k), lbf, ubf), np.zeros(3 * self.n_starts)]
        sol = self.solver(x0=x0, lbx=np.r_[lbf, -inf], ubx=np.r_[ubf, inf])
        return np.asarray(sol["x"]).ravel(), self.solver.stats(), time.perf_counter() - t0

    def covariance(self, v: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, float]:
        """The factors' covariance at ``v`` (the free ones; fixed ones at the prior's variance), the starts
        eliminated window by window (Schur complement), and the reduced chi-square of the residuals."""
        r, J_f, S0 = (np.asarray(a) for a in self.residuals(v))
        r = r.ravel()
        k = int(free.sum())
        chi2 = float(r @ r) / max(1, self.n_res - k - 3 * self.n_starts)
        sd = self.ic.prior_sd
        cov = np.diag(np.full(self.k, sd * sd))
        if k:
            J_f = J_f[:, free]
            H = J_f.T @ J_f + np.eye(k) / sd**2
            row, col = 0, 0
            start_h = np.eye(3)
            for w in self.windows:
                for _ in range(w.X0.shape[1]):
                    A = S0[:, col:col + w.n].reshape(3, 3, w.n, order="F")  # [channel, start component, step]
                    A = A.transpose(2, 0, 1).reshape(3 * w.n, 3)  # rows as r's: step-major, channel-minor
                    B = J_f[row:row + 3 * w.n]
                    H -= (A.T @ B).T @ np.linalg.solve(A.T @ A + start_h, A.T @ B)
                    row, col = row + 3 * w.n, col + w.n
            cov[np.ix_(free, free)] = np.linalg.inv(H) * max(1.0, chi2)
        return cov, chi2

    def fit(self) -> Fit:
        """Solve with every parameter free; keep at their prior those the data do not identify and solve again."""
        ic = self.ic
        free = np.ones(len(self.names), bool)
        v, st, solve_s = self._solve(free)
        cov, chi2 = self.covariance(v, free)
        std_f = np.sqrt(np.diag(cov))
        identified = std_f < ic.identified_ratio * ic.prior_sd
        iterations = int(st.get("iter_count", 0))
        if st["success"] and not identified.all():
            v, st, extra = self._solve(identified)
            solve_s += extra
            iterations += int(st.get("iter_count", 0))
            cov_i, chi2 = self.covariance(v, identified)
            std_f = np.where(identified, np.sqrt(np.diag(cov_i)), std_f)
            cov = np.where(np.outer(identified, identified), cov_i, cov)
        f, d = v[:self.k], np.sqrt(np.diag(cov))
        prior = np.array([getattr(self.cfg.model, n) for n in self.names])
        return Fit(self.names, prior, np.where(identified, f, 1.0) * prior, std_f * prior, ic.prior_sd * prior,
                   identified, cov / np.outer(d, d), bool(st["success"]), str(st["return_status"]), iterations,
                   solve_s, chi2, self.n_res)


def simulate(cfg: Config, segments: list[Segment], params: GreenhouseParams, restart_s: float | None = None) -> list:
    """Each segment simulated open loop from its first measured state with its measured commands and weather
    (``restart_s``: restarted from the measured state that often, as the NMPC sees it): (n+1, 3) each."""
    model_cfg = dataclasses.replace(cfg, model=params)
    out = []
    steps: dict[tuple[float, int], ca.Function] = {}
    for s in segments:
        n = len(s.u)
        every = n if restart_s is None else max(1, round(restart_s / s.dt))
        xs = np.empty_like(s.x)
        xs[0] = s.x[0]
        for a in range(0, n, every):
            m = min(every, n - a)
            if (s.dt, m) not in steps:
                steps[s.dt, m] = step_function(model_cfg, (), s.dt).mapaccum("simulate", m)
            X = steps[s.dt, m](s.x[a], s.u[a:a + m].T, s.d[a:a + m].T, ca.DM.zeros(0, m))
            xs[a + 1:a + m + 1] = np.asarray(X).T
        out.append(xs)
    return out


def rmse(segments: list[Segment], sims: list) -> dict[str, float]:
    """RMSE of T [K], C [ppm], RH [%] over every simulated sample after a segment's first."""
    err = np.vstack([sim[1:] - s.x[1:] for s, sim in zip(segments, sims, strict=True)])
    return {n: float(np.sqrt(np.mean(err[:, j] ** 2))) for j, n in enumerate(("T", "C", "RH"))}
