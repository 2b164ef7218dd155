"""The paper's "x % uncertainty of d with respect to the forecast", as a seeded model.

actual_j(t) = forecast_j(t) + level * s_j(t) * e_j(t)

* e_j is, by default (``weather.error_model = "correlated"``), an Ornstein-Uhlenbeck process
  per channel with unit stationary variance and correlation time ``tau`` [s] (AR(1) at the
  sampling step), so errors persist for hours as forecast errors do; with ``"independent"`` it
  is white noise, a new standard-normal draw every control step (the simplest reading of the
  paper's "x % uncertainty of d", which the plant largely filters away);
* s_j = |forecast_j| for C_out, H_out and Q_rad (multiplicative), and
  max(|T_out|, T_floor) for T_out, so that 10 % near 0 degC is not zero error;
* the result is clipped to physical ranges: Q_rad >= 0, 0 <= H_out <= H_sat(T_out)
  (RH <= 100 %), C_out >= 0.

The noise e depends only on (root seed, day, draw), not on the level or the controller, so
two controllers compared on the same seed see the identical weather, and the levels of
one sweep share one noise shape.
"""

from __future__ import annotations

import numpy as np

from ghcli.model import h_sat_exact


def noise(seed: int, day_ordinal: int, draw: int, n: int, step: float, tau: float,
          model: str = "correlated") -> np.ndarray:
    """Unit-variance noise (n, 4) sampled every ``step`` [s].

    ``correlated``: an Ornstein-Uhlenbeck process with correlation time ``tau`` [s] (AR(1) at the
    step, a = exp(-step / tau)); ``independent``: white noise, a new standard-normal draw every step.
    Both use the same draws z, so the first sample is the same.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, day_ordinal, draw, 0x6C6F]))
    z = rng.standard_normal((n, 4))
    if model == "independent":
        return z
    a = np.exp(-step / tau)
    e = np.empty((n, 4))
    e[0] = z[0]
    b = np.sqrt(1 - a * a)
    for k in range(1, n):
        e[k] = a * e[k - 1] + b * z[k]
    return e


def actual_weather(forecast: np.ndarray, level: float, e: np.ndarray, T_floor: float = 5.0) -> np.ndarray:
    """The weather the plant sees (n, 4), given the forecast (n, 4) and noise ``e`` (n, 4)."""
    scale = np.abs(forecast).copy()
    scale[:, 0] = np.maximum(scale[:, 0], T_floor)
    d = forecast + level * scale * e
    d[:, 1] = np.maximum(d[:, 1], 0.0)
    d[:, 3] = np.maximum(d[:, 3], 0.0)
    d[:, 2] = np.clip(d[:, 2], 0.0, h_sat_exact(d[:, 0]))
    return d
