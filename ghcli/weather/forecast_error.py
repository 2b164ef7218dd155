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

from ghcli.model.greenhouse import h_sat_exact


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


def error_scale(d: np.ndarray, T_floor: float) -> np.ndarray:
    """The error model's scale s (n, 4): |d| per channel, max(|T_out|, T_floor) for T_out."""
    s = np.abs(np.atleast_2d(d)).astype(float)
    s[:, 0] = np.maximum(s[:, 0], T_floor)
    return s


def clip_physical(d: np.ndarray) -> np.ndarray:
    """Weather (n, 4) clipped in place to its physical ranges: C_out >= 0, Q_rad >= 0, 0 <= H_out <= H_sat(T_out)."""
    d[:, 1] = np.maximum(d[:, 1], 0.0)
    d[:, 3] = np.maximum(d[:, 3], 0.0)
    d[:, 2] = np.clip(d[:, 2], 0.0, h_sat_exact(d[:, 0]))
    return d


def actual_weather(forecast: np.ndarray, level: float, e: np.ndarray, T_floor: float = 5.0) -> np.ndarray:
    """The weather the plant sees (n, 4), given the forecast (n, 4) and noise ``e`` (n, 4)."""
    return clip_physical(forecast + level * error_scale(forecast, T_floor) * e)


def measured_error(d_now: np.ndarray, f_now: np.ndarray, T_floor: float) -> np.ndarray:
    """The normalised forecast error e = (d - f) / s (4,) measured now, 0 where the scale vanishes, within [-1, 1]."""
    s_now = error_scale(f_now, T_floor)[0]
    e = np.divide(np.asarray(d_now, float) - f_now, s_now, out=np.zeros(4), where=s_now > 1e-9)
    return np.clip(e, -1.0, 1.0)  # a 100 % error bound: the scale is near zero at dusk and dawn


def corrected_forecast(f: np.ndarray, d_now: np.ndarray, f_now: np.ndarray, lead_s: np.ndarray, T_floor: float,
                       model: str, tau_s: float) -> np.ndarray:
    """The forecast f (m, 4) at lead times ``lead_s`` (m,) [s] after now, corrected by the error measured now
    (actual ``d_now`` against forecast ``f_now``, both (4,)), expected to decay as the error ``model`` says:
    E[e(t + tau)] = rho(tau) e_now, rho = exp(-tau / tau_s) for the correlated model, 0 after now for
    independent noise."""
    f = np.asarray(f, float)
    e_now = measured_error(d_now, f_now, T_floor)
    lead = np.asarray(lead_s, float)
    rho = np.exp(-lead / tau_s) if model == "correlated" else (lead <= 0).astype(float)
    return clip_physical(f + rho[:, None] * e_now[None, :] * error_scale(f, T_floor))
