"""Offset-free NMPC: the disturbance estimator and the offset it removes on a plant that is not the model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ghcli.config import Config
from ghcli.model.greenhouse import build_rhs, build_rk4
from ghcli.model.signals import NU
from ghcli.plants.cvodes import CvodesPlant
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.solvers.offset_free import DisturbanceEstimator, InputTarget

CFG = Config()
D = np.array([5.0, 415.0, 5.0, 0.0])  # a cold, dark, constant night


def test_the_estimator_converges_to_a_constant_disturbance_within_three_time_constants():
    """The plant is the model plus a constant bias on dT/dt, dC/dt, dRH/dt; after 3 tau the estimate is
    within 5 % of it, and it stays 0 before the first command and for B."""
    dt, tau = CFG.nmpc.dt, CFG.nmpc.disturbance_tau_s
    F = build_rk4(CFG.model, dt, 1)
    bias = np.array([2e-4, -0.01, 3e-3, 0.0])  # [K s-1, ppm s-1, % s-1, -]: 0.7 K, 36 ppm, 11 % an hour
    est = DisturbanceEstimator(F, dt, tau)
    x, u = np.array([18.0, 600.0, 80.0, 1.0]), np.array([0.0, 0.0, 0.5, 0.0])
    assert np.array_equal(est.update(x), np.zeros(4))
    for _ in range(int(3 * tau / dt)):
        est.applied(x, u, D)
        x = np.asarray(F(x, u, D)).ravel() + dt * bias
        value = est.update(x)
    assert np.allclose(value[:3], bias[:3], rtol=0.05) and value[3] == 0.0


def _steady_offset(cfg: Config, plant: CvodesPlant, steps: int = 360) -> np.ndarray:
    """|x - x_ref| of T, C, RH after ``steps`` minutes of tracking the model's own steady state under a
    constant input (a consistent reference) on ``plant``."""
    nm = TrackingNmpc(cfg)
    N, F = nm.N, build_rk4(cfg.model, cfg.nmpc.dt, 1)
    u_ref = np.array([0.05, 0.2, 0.5, 0.0])
    x = np.array([18.0, 600.0, 80.0, 1.0])
    for _ in range(24 * 60):  # the model's steady state under u_ref
        x = np.asarray(F(x, u_ref, D)).ravel()
    xref, uref = np.tile(x, (N + 1, 1)), np.tile(u_ref, (N, 1))
    for _ in range(steps):
        xref[:, 3] = x[3]  # the crop is not tracked
        st = nm.step(x, xref, uref, np.tile(D, (N, 1)))
        x = plant.step(x, st.u, D)
    return np.abs(x[:3] - xref[0, :3])


@pytest.mark.slow
def test_offset_free_nmpc_removes_the_steady_offset_the_plain_nmpc_keeps():
    """A plant whose cover loses 40 % more heat and whose vents move 30 % more air than the model's: the
    plain NMPC settles away from its reference (its model says the planned inputs hold it); the offset-free
    one removes the part its prediction error causes, more than half in each of T, C and RH.  Without the
    target calculation (``disturbance_target = "none"``) what stays is the tracking cost's trade of the
    reference input against the state (R against Q), as the plant needs more heat than the reference input;
    the target calculation moves the reference input and removes more than half of that rest too."""
    p = CFG.model
    biased = CvodesPlant(dataclasses.replace(p, k_U=p.k_U * 1.4, k_u_vent=p.k_u_vent * 1.3), CFG.nmpc.dt)
    plain = _steady_offset(CFG, biased)
    of_cfg = dataclasses.replace(CFG, nmpc=dataclasses.replace(CFG.nmpc, disturbance="estimated"))
    assert of_cfg.nmpc.disturbance_target == "input"  # the default
    offset_free = _steady_offset(of_cfg, biased)
    no_target = _steady_offset(
        dataclasses.replace(of_cfg, nmpc=dataclasses.replace(of_cfg.nmpc, disturbance_target="none")), biased
    )
    assert plain[0] > 0.1 and plain[1] > 1.0 and plain[2] > 0.05, plain
    assert np.all(no_target < 0.5 * plain), (plain, no_target)
    assert np.all(offset_free < 0.5 * no_target), (no_target, offset_free)


def test_the_target_calculation_solves_the_damped_least_squares_problem():
    """du minimises ||(B du + delta) / s||^2 + lambda ||du||^2 with B = df/du at the reference, here with B
    from central differences of the model and the normal equations solved by NumPy; and at delta = 0 it is 0."""
    target = InputTarget(CFG)
    f = build_rhs(CFG.model)
    x, u, d = np.array([22.0, 700.0, 75.0, 0.3]), np.array([0.3, 0.4, 0.2, 0.1]), np.array([28.0, 410.0, 12.0, 500.0])
    dist = np.array([3e-4, 0.02, 2e-3, 0.0])
    h = 1e-6
    B = np.column_stack([(np.asarray(f(x, u + h * e, d)).ravel() - np.asarray(f(x, u - h * e, d)).ravel())[:3] / (2 * h)
                         for e in np.eye(NU)])
    w = 3600.0 / np.asarray(CFG.nmpc.x_scale[:3])
    Bs, r = B * w[:, None], -dist[:3] * w
    expect = np.linalg.solve(Bs.T @ Bs + InputTarget.LAMBDA * np.eye(NU), Bs.T @ r)
    np.testing.assert_allclose(target.du(x, u, d, dist), expect, rtol=1e-5, atol=1e-8)
    assert np.abs(expect).max() > 1e-3  # a correction that matters
    np.testing.assert_array_equal(target.du(x, u, d, np.zeros(4)), np.zeros(NU))
