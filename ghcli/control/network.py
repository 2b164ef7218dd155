"""The network as a closed-loop controller, with its guard and the safety layer of the evaluation.

Guard (on by default, ``evaluate.guard``; ``ghcli.guard``): a step whose input w lies outside
the region the network was trained on (Mahalanobis distance above the threshold chosen on the
validation days, or a feature outside the training box) goes to the NMPC, counted as a guard
fallback.  Safety layer (on by default): before u is applied, one RK4 step of the model predicts the
next state; if that prediction leaves the hard box X while the current state is inside it,
the step falls back to the NMPC (counted as a fallback).  Band check (off by default,
``evaluate.band``): the same prediction leaving the soft band of T, CO2 or RH by a penalty above
``evaluate.band_eur_h`` (where penalties act and a small imitation error costs the most) also hands
the step to the NMPC, counted as a band fallback apart from both.  The time per step reported for
the network is the policy call alone (the compiled C policy as a CPython extension when a
compiler exists, else numpy); the safety check's time is reported separately.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ghcli.config import Config
from ghcli.learning.guard import Guard
from ghcli.learning.policy import NumpyPolicy
from ghcli.model.economics import soft_penalty
from ghcli.model.greenhouse import build_rk4
from ghcli.model.signals import W
from ghcli.solvers.nmpc import TrackingNmpc


@dataclass
class NetworkStep:
    """One network step: applied u, timing [ms], whether the raw output was clipped, fallback."""

    u: np.ndarray
    wall_ms: float
    safety_ms: float
    clipped: bool
    fallback: bool
    success: bool = True
    guarded: bool = False  # w outside the trained region: the NMPC's u (not counted in ``fallback``)
    d2: float = 0.0  # the guard's score of w: squared Mahalanobis distance, +inf outside the training box [-]
    banded: bool = False  # the predicted next state leaves the soft band: the NMPC's u (not in ``fallback``)


class NetworkController:
    """pi_NN(w) with output clipping and an optional one-step safety check."""

    def __init__(self, cfg: Config, policy: Callable[[np.ndarray], np.ndarray], reference: NumpyPolicy,
                 safety: bool, fallback: TrackingNmpc | None, guard: Guard | None = None, band: bool = False) -> None:
        self.policy, self.reference = policy, reference
        self.safety, self.fallback, self.guard, self.band = safety, fallback, guard, band
        self.d2_out = getattr(policy, "d2", None)  # the compiled policy computes d2 in the same call
        self.d2_max = np.inf if guard is None else guard.d2_max
        self._fb_prev = False  # whether the fallback NMPC ran the previous step (its warm start is current)
        self.F = build_rk4(cfg.model, cfg.nmpc.dt, 1)
        self.lo = np.array(cfg.bounds.x_hard_min[:3])
        self.hi = np.array(cfg.bounds.x_hard_max[:3])
        self.band_eur_h = cfg.evaluate.band_eur_h
        e, b, area = cfg.economics, cfg.bounds, cfg.model.k_A_gh
        self._band = [(j, b.x_soft_min[j], b.x_soft_max[j], area * c) for j, c in enumerate((e.c_T, e.c_C, e.c_RH))]

    def penalty_rate(self, x: np.ndarray) -> float:
        """Soft-band penalty rate [EUR h-1] of state x (T, C, RH), as L charges it (``economics.soft_penalty``)."""
        return float(sum(soft_penalty(x[j], lo, hi, c, None) for j, lo, hi, c in self._band))

    def reset(self) -> None:
        self._fb_prev = False
        if self.fallback is not None:
            self.fallback.reset()

    def _handover(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> object:
        """One step of the fallback NMPC.  Its warm start is its own last solution, which is stale unless it
        also ran the step before: then it starts cold from the plan's u_ref instead (a stale start that
        fails would apply that old solution's next input, from minutes or hours ago)."""
        if not self._fb_prev:
            self.fallback.reset()
        self._fb_prev = True
        return self.fallback.step(x, xref, uref, d)

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> NetworkStep:
        buf = getattr(self.policy, "input", None)
        if buf is not None:  # compiled policy: fill its input buffer, time the call alone
            W.pack(out=buf, x=x, x_ref=xref[0], u_ref=uref[0], d=d[0])
            w = buf
            run = self.policy.run
            t0 = time.perf_counter()
            run()
            wall_ms = (time.perf_counter() - t0) * 1e3
            u = self.policy.output.copy()
            d2 = float(self.d2_out[0]) if self.d2_out is not None and self.guard is not None else 0.0
        else:
            w = W.pack(x=x, x_ref=xref[0], u_ref=uref[0], d=d[0])
            t0 = time.perf_counter()
            u = self.policy(w)
            d2 = float(self.guard.score(w)) if self.guard is not None else 0.0
            wall_ms = (time.perf_counter() - t0) * 1e3
        raw = self.reference.raw(w)
        clipped = bool(np.any((raw < 0) | (raw > 1)))
        safety_ms, fallback = 0.0, False
        if not d2 <= self.d2_max and self.fallback is not None:  # not seen in training (or not finite)
            fb = self._handover(x, xref, uref, d)
            return NetworkStep(u=np.asarray(fb.u, float), wall_ms=wall_ms + fb.wall_ms, safety_ms=0.0, clipped=clipped,
                               fallback=False, success=fb.success, guarded=True, d2=d2)
        if self.safety or self.band:
            t1 = time.perf_counter()
            x_next = np.asarray(self.F(x, u, d[0])).ravel()[:3]
            finite = bool(np.all(np.isfinite(x_next)))
            inside_now = np.all((x[:3] >= self.lo) & (x[:3] <= self.hi))
            leaves = bool(np.any((x_next < self.lo) | (x_next > self.hi)) or not finite)
            safety_ms = (time.perf_counter() - t1) * 1e3
            if self.safety and leaves and inside_now and self.fallback is not None:
                fb = self._handover(x, xref, uref, d)
                u, fallback = fb.u, True
                wall_ms += fb.wall_ms  # the step then costs an NMPC solve, and is reported so
            elif (
                self.band and self.fallback is not None and (not finite or self.penalty_rate(x_next) > self.band_eur_h)
            ):
                fb = self._handover(x, xref, uref, d)  # where penalties act (docs/model.md, The band check)
                return NetworkStep(u=np.asarray(fb.u, float), wall_ms=wall_ms + fb.wall_ms, safety_ms=safety_ms,
                                   clipped=clipped, fallback=False, success=fb.success, d2=d2, banded=True)
        self._fb_prev = fallback
        return NetworkStep(u=np.asarray(u, float), wall_ms=wall_ms, safety_ms=safety_ms, clipped=clipped,
                           fallback=fallback, d2=d2)
