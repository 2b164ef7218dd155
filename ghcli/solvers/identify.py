"""``ghcli identify``'s estimator: the model's parameters fitted to a compartment's measured climate.

Multiple shooting on windows of ``identify.segment_s`` (an hour): each window starts from its measured state
and is simulated with the measured commands and weather by the NMPC's discretisation (RK4 steps of at most
60 s) of the one model function ``ghcli.model.greenhouse.greenhouse_rhs``; the residuals are the simulated
minus the measured T, C and RH at every sample, each divided by its measurement noise (``identify.noise``).
A parameter p is estimated as a factor f of its configured value p0 (p = f p0), bounded by its field's range,
with a weak Gaussian prior f ~ N(1, ``identify.prior_sd``) so that a parameter the data cannot see stays at
p0.  IPOPT solves the least-squares problem on CasADi's expression graph (exact Hessian).

From the Gauss-Newton Hessian H = J' J + I / prior_sd^2 (J: the weighted residuals' Jacobian) come the
covariance H^-1, scaled by the reduced chi-square where the residuals exceed the assumed noise, the standard
errors and the correlations.  A parameter whose standard error is not below ``identify.identified_ratio``
times its prior's is reported as not identified and kept at p0; the others are fitted again without it.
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
FACTOR_RANGE = (0.05, 20.0)  # a factor outside this is not an estimate of the same greenhouse


def parameter_names(cfg: Config, text: str | None = None) -> tuple[str, ...]:
    """The fitted parameters (``identify.params`` or ``text``), each a numeric [model] field; an error names
    an unknown one."""
    names = tuple(n.strip() for n in (text if text is not None else cfg.identify.params).split(",") if n.strip())
    fields = {f.name: f for f in dataclasses.fields(GreenhouseParams)}
    for n in names:
        if n not in fields or not isinstance(getattr(cfg.model, n), float):
            raise GhcliError(f"--params {n!r}: not a numeric [model] parameter (e.g. k_U, k_C_gh, P_h_max)")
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


class Estimator:
    """The least-squares problem of ``segments`` for the parameters ``names``, built once, solved by ``fit``."""

    def __init__(self, cfg: Config, names: tuple[str, ...], segments: list[Segment]) -> None:
        self.cfg, self.names = cfg, names
        ic = cfg.identify
        self.windows = windows(segments, ic.segment_s)
        f = ca.MX.sym("f", len(names))
        parts = []
        for w in self.windows:
            F = step_function(cfg, names, w.dt)
            shoot = F.mapaccum("shoot", w.n).map(w.X0.shape[1])  # every window from its measured start
            Xs = shoot(ca.DM(w.X0), ca.DM(w.U), ca.DM(w.D), ca.repmat(f, 1, w.n * w.X0.shape[1]))
            sigma = ca.DM(np.asarray(ic.noise, float))
            parts.append(ca.vec((Xs - ca.DM(w.Y)) / ca.repmat(sigma, 1, Xs.shape[1]) * ca.repmat(ca.DM(w.M).T, 3, 1)))
        self.r = ca.vertcat(*parts)
        self.n_res = int(sum(3 * w.M.sum() for w in self.windows))
        prior = (f - 1) / ic.prior_sd
        self.f = f
        self.res = ca.Function("r", [f], [self.r])
        self.jac = ca.Function("J", [f], [ca.jacobian(self.r, f)])
        nlp = {"x": f, "f": 0.5 * ca.sumsqr(self.r) + 0.5 * ca.sumsqr(prior)}
        opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8, "max_iter": 200}}
        self.solver = ca.nlpsol("identify", "ipopt", nlp, opts)
        self.lo, self.hi = factor_bounds(cfg, names)

    def _solve(self, free: np.ndarray) -> tuple[np.ndarray, dict, float]:
        lbx, ubx = np.where(free, self.lo, 1.0), np.where(free, self.hi, 1.0)
        t0 = time.perf_counter()
        sol = self.solver(x0=np.clip(np.ones(len(self.names)), lbx, ubx), lbx=lbx, ubx=ubx)
        return np.asarray(sol["x"]).ravel(), self.solver.stats(), time.perf_counter() - t0

    def covariance(self, f: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, float]:
        """The factors' covariance at ``f`` (the free ones; fixed ones at the prior's variance) and the reduced
        chi-square of the residuals."""
        r = np.asarray(self.res(f)).ravel()
        J = np.asarray(self.jac(f))[:, free]
        k = int(free.sum())
        chi2 = float(r @ r) / max(1, self.n_res - k)
        sd = self.cfg.identify.prior_sd
        cov = np.diag(np.full(len(f), sd * sd))
        if k:
            H = J.T @ J + np.eye(k) / sd**2
            cov[np.ix_(free, free)] = np.linalg.inv(H) * max(1.0, chi2)
        return cov, chi2

    def fit(self) -> Fit:
        """Solve with every parameter free; keep at their prior those the data do not identify and solve again."""
        ic = self.cfg.identify
        free = np.ones(len(self.names), bool)
        f, st, solve_s = self._solve(free)
        cov, chi2 = self.covariance(f, free)
        std_f = np.sqrt(np.diag(cov))
        identified = std_f < ic.identified_ratio * ic.prior_sd
        iterations = int(st.get("iter_count", 0))
        if st["success"] and not identified.all():
            f, st, extra = self._solve(identified)
            solve_s += extra
            iterations += int(st.get("iter_count", 0))
            cov_i, chi2 = self.covariance(f, identified)
            std_f = np.where(identified, np.sqrt(np.diag(cov_i)), std_f)
            cov = np.where(np.outer(identified, identified), cov_i, cov)
        d = np.sqrt(np.diag(cov))
        prior = np.array([getattr(self.cfg.model, n) for n in self.names])
        return Fit(self.names, prior, np.where(identified, f, 1.0) * prior, std_f * prior, ic.prior_sd * prior,
                   identified, cov / np.outer(d, d), bool(st["success"]), str(st["return_status"]), iterations,
                   solve_s, chi2, self.n_res)


def simulate(cfg: Config, segments: list[Segment], params: GreenhouseParams, restart_s: float | None = None) -> list:
    """Each segment simulated open loop from its first measured state with its measured commands and weather
    (``restart_s``: restarted from the measured state that often, as the NMPC sees it): (n+1, 3) each."""
    model_cfg = dataclasses.replace(cfg, model=params)
    out = []
    for s in segments:
        F = step_function(model_cfg, (), s.dt)
        every = None if restart_s is None else max(1, round(restart_s / s.dt))
        xs = np.empty_like(s.x)
        xs[0] = s.x[0]
        for k in range(len(s.u)):
            start = s.x[k] if every is not None and k % every == 0 else xs[k]
            xs[k + 1] = np.asarray(F(start, s.u[k], s.d[k], ca.DM.zeros(0))).ravel()
        out.append(xs)
    return out


def rmse(segments: list[Segment], sims: list) -> dict[str, float]:
    """RMSE of T [K], C [ppm], RH [%] over every simulated sample after a segment's first."""
    err = np.vstack([sim[1:] - s.x[1:] for s, sim in zip(segments, sims, strict=True)])
    return {n: float(np.sqrt(np.mean(err[:, j] ** 2))) for j, n in enumerate(("T", "C", "RH"))}
