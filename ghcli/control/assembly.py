"""The controllers a run uses, assembled in one place for ``evaluate`` and ``ghcli control`` alike: the NMPC, the
network with its guard, safety layer and fallback NMPC, the rules, each wrapped by the actuators' minimum."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ghcli.config import Config
from ghcli.control.network import NetworkController
from ghcli.control.rules import RulesController, RuleSettings
from ghcli.control.session import Controller
from ghcli.learning.export import ExtensionPolicy, compile_extension
from ghcli.learning.policy import NumpyPolicy, PolicyWeights
from ghcli.solvers.factories import nmpc_library, tracking_nmpc
from ghcli.solvers.nmpc import TrackingNmpc
from ghcli.store.artifacts import Store
from ghcli.toolchain import c_compiler


class MinimumInput:
    """``inner`` with every command below ``u_min`` (a fraction of full scale, per input) applied as 0:
    the actuator's minimum part load (``evaluate.min_input``), the same for whichever controller it wraps.
    The step's other facts (timing, success, fallbacks) are the inner controller's."""

    def __init__(self, inner: Controller, u_min: float) -> None:
        self.inner, self.u_min = inner, float(u_min)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, x: np.ndarray, xref: np.ndarray, uref: np.ndarray, d: np.ndarray) -> Any:
        res = self.inner.step(x, xref, uref, d)
        res.u = np.where(np.asarray(res.u, float) < self.u_min, 0.0, res.u)
        return res


def with_minimum(cfg: Config, controller: Any) -> Any:
    """``controller`` wrapped in ``MinimumInput`` when ``evaluate.min_input`` > 0."""
    return (controller
            if controller is None or cfg.evaluate.min_input <= 0
            else MinimumInput(controller, cfg.evaluate.min_input))


def offset_free_config(cfg: Config) -> Config:
    """``cfg`` with the offset-free NMPC (``nmpc.disturbance = "estimated"``)."""
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, disturbance="estimated"))


def band_fallback_config(cfg: Config) -> Config:
    """The fallback NMPC's configuration: with the band check on, ``nmpc.c_soft = evaluate.band_c_soft`` (the
    NMPC also weighs leaving the soft band); else ``cfg``."""
    if not cfg.evaluate.band or cfg.evaluate.band_c_soft == cfg.nmpc.c_soft:
        return cfg
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, c_soft=cfg.evaluate.band_c_soft))


def policy_extension(store: Store, weights: PolicyWeights, train_key: str) -> tuple[str | None, str]:
    """The compiled policy extension of ``weights`` (built once per store), or None without a compiler;
    and the path's name ("c" or "numpy")."""
    if c_compiler() is None:
        return None, "numpy"
    store.ensure_store()
    return str(compile_extension(weights, store.root / ".build" / train_key[:16])), "c"


class Controllers(NamedTuple):
    """The evaluated controllers of a run: the NMPC and the network (None without weights)."""

    nmpc: Any
    network: Any


def evaluated_controllers(cfg: Config, store: Store, weights: PolicyWeights | None, ext: str | None,
                          policy_override: Any = None) -> Controllers:
    """The NMPC and the network (with its guard, safety layer and fallback NMPC, which keeps its own warm
    start), as ``evaluate`` and ``ghcli control`` run them; ``ext``: the compiled policy extension (numpy
    without one); ``evaluate.min_input`` wraps both alike."""
    ev = cfg.evaluate
    net = None
    if weights is not None:
        guard = weights.guard if ev.guard else None
        fb_cfg = band_fallback_config(cfg)
        fallback = (TrackingNmpc(fb_cfg, library=nmpc_library(fb_cfg, store))
                    if ev.safety or guard is not None or ev.band
                    else None)
        if policy_override is not None:
            policy = policy_override
        else:
            policy = ExtensionPolicy(Path(ext)) if ext is not None else NumpyPolicy(weights)
        net = NetworkController(cfg, policy, NumpyPolicy(weights), ev.safety, fallback, guard, ev.band)
    return Controllers(with_minimum(cfg, tracking_nmpc(cfg, store)), with_minimum(cfg, net))


def rules_controller(cfg: Config, settings: RuleSettings | None = None) -> Any:
    """The grower's rules (``ghcli.control.rules``; default: the set-points inside the soft band), with the
    actuators' minimum."""
    return with_minimum(cfg, RulesController(cfg, settings))
