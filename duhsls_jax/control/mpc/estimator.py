"""The receding horizon's offset-free estimate: payload mass and wind speed, and an optional position bias.

- parameters theta = (m3, V_air): a Kalman filter on the one-step
  prediction error of the measured velocities. The design model, with the
  payload m3 and a constant wind V_air (`wind.ConstantWind`), predicts
  this sample's velocities from the last measured state and the last
  commanded control; the error r (7,) and its sensitivity
  H = d(prediction)/d theta (7, 2; forward-mode derivatives of the model
  step) update theta <- theta + P H' S^-1 r, S = H P H' + sigma^2 I,
  P <- P - P H' S^-1 H P. P grows by `drift` every sample (a random walk:
  a payload or a wind that changes is followed). The re-plans predict with
  theta and hold the hover thrust of m3 as the control reference. A
  parameter with zero variance and drift stays at its prior (the design
  payload, no wind). With the wind estimated (`MPCConfig.estimate_wind`)
  the prediction model has drag, the plant's drag whatever wind blows; a
  wrong drag model shows up as a wrong wind.
- integral action on the load position (`integral_gain` > 0; off by
  default): the command the re-plans aim for is the reference shifted by a
  bias b (2,), b <- b - `integral_gain` Ts e, e the measured load position
  minus the reference, integrated only while |e| < `integral_window` per
  axis, held within +-`bias_limit`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...model.geometry import NUM_STATES, POSITION
from ...model.wind import ConstantWind, WindyParams

VELOCITIES = slice(NUM_STATES // 2, NUM_STATES)


class EstimatorSettings(NamedTuple):
    """The estimator's numbers (traced: new values do not recompile). Build with `estimator_settings`."""

    variance: jnp.ndarray  # (2,) initial variances of (m3, V_air), kg^2 and (m/s)^2
    drift: jnp.ndarray  # (2,) variances added every sample
    velocity_noise: jnp.ndarray  # std of the one-step velocity prediction error, m/s and rad/s
    lower: jnp.ndarray  # (2,) the estimate is kept within [lower, upper]: kg, m/s
    upper: jnp.ndarray  # (2,)
    integral_gain: jnp.ndarray  # bias rate per metre of load position error, 1/s (0: no integral action)
    integral_window: jnp.ndarray  # integrate an axis only while its |error| is below this, m
    bias_limit: jnp.ndarray  # |bias| at most this, m


def _check(name, value, positive=False):
    if not (isinstance(value, (int, float)) and 0 <= value < float("inf")) or (positive and value == 0):
        raise ValueError(f"estimator setting {name} = {value!r} must be a finite number "
                         f"{'> 0' if positive else '>= 0'}")


def estimator_settings(*, mass_variance=2500.0, mass_drift=1e-4, wind_variance=25.0, wind_drift=1e-4,
                       velocity_noise=1e-3, mass_bounds=(50.0, 520.0), wind_bounds=(-30.0, 30.0),
                       integral_gain=0.0, integral_window=1.0, bias_limit=5.0,
                       dtype=None) -> EstimatorSettings:
    """`EstimatorSettings` as arrays of `dtype`; ValueError naming a setting out of its range.

    Defaults: the payload known to +-50 kg and the wind to +-5 m/s (one std)
    at the start, random walks of 0.01 kg and 0.01 m/s per sample (std), a
    noise floor of 1 mm/s per sample, no integral action.
    """
    for name, value in dict(mass_variance=mass_variance, mass_drift=mass_drift, wind_variance=wind_variance,
                            wind_drift=wind_drift, integral_gain=integral_gain,
                            integral_window=integral_window, bias_limit=bias_limit).items():
        _check(name, value)
    _check("velocity_noise", velocity_noise, positive=True)
    for name, (low, high) in (("mass_bounds", mass_bounds), ("wind_bounds", wind_bounds)):
        if not low < high or (name == "mass_bounds" and not low > 0):
            raise ValueError(f"estimator setting {name} = {(low, high)!r} must be (low, high) with low < high"
                             + (" and low > 0, kg" if name == "mass_bounds" else ", m/s"))
    dtype = dtype or jnp.result_type(float)
    a = lambda *v: jnp.asarray(v if len(v) > 1 else v[0], dtype)  # noqa: E731
    return EstimatorSettings(a(mass_variance, wind_variance), a(mass_drift, wind_drift), a(velocity_noise),
                             a(mass_bounds[0], wind_bounds[0]), a(mass_bounds[1], wind_bounds[1]),
                             a(integral_gain), a(integral_window), a(bias_limit))


class Estimate(NamedTuple):
    """The estimator's state."""

    parameters: jnp.ndarray  # (2,) estimated (m3 kg, V_air m/s)
    covariance: jnp.ndarray  # (2, 2) their covariance
    position_bias: jnp.ndarray  # (2,) shift of the commanded load position, m
    measurement: jnp.ndarray  # (14,) the last measured state
    control: jnp.ndarray  # (4,) the last commanded control


def prediction_model(params, parameters, estimate_wind: bool):
    """The design model's parameters with the estimated payload (and wind: `WindyParams`)."""
    params = params.replace(m3=parameters[0])
    return WindyParams(params, ConstantWind(parameters[1])) if estimate_wind else params


def initial_estimate(settings: EstimatorSettings, params, measurement, control) -> Estimate:
    """The estimate before the first sample: the design payload, no wind, no bias."""
    dtype = measurement.dtype
    parameters = jnp.stack([jnp.asarray(params.m3, dtype), jnp.zeros((), dtype)])
    return Estimate(parameters, jnp.diag(settings.variance).astype(dtype), jnp.zeros(2, dtype), measurement,
                    control)


def update_parameters(settings: EstimatorSettings, step, params, estimate: Estimate, measurement,
                      estimate_wind: bool):
    """(theta, P) after this sample's velocities: one Kalman update (module doc)."""
    def predicted(theta):
        model = prediction_model(params, theta, estimate_wind)
        return step(estimate.measurement, estimate.control, jnp.zeros((), theta.dtype), model)[VELOCITIES]

    theta = estimate.parameters
    prediction = predicted(theta)
    H = jax.jacfwd(predicted)(theta)  # (7, 2)
    P = estimate.covariance + jnp.diag(settings.drift)
    S = H @ P @ H.T + settings.velocity_noise**2 * jnp.eye(H.shape[0], dtype=H.dtype)
    gain = jnp.linalg.solve(S, H @ P).T  # P H' S^-1 (2, 7)
    theta = jnp.clip(theta + gain @ (measurement[VELOCITIES] - prediction), settings.lower, settings.upper)
    P = P - gain @ H @ P
    return theta, 0.5 * (P + P.T)


def update_bias(settings: EstimatorSettings, estimate: Estimate, measurement, command, dt):
    """b after this sample's load position error (integral action, module doc)."""
    error = measurement[POSITION] - command[POSITION]
    active = jnp.abs(error) < settings.integral_window
    bias = estimate.position_bias - jnp.where(active, settings.integral_gain * dt * error, 0.0)
    return jnp.clip(bias, -settings.bias_limit, settings.bias_limit)


def update_estimate(settings: EstimatorSettings, step, params, estimate: Estimate, measurement, command,
                    first, estimate_wind: bool) -> Estimate:
    """The estimate after a sample's measurement; `first` (the first sample, none before it): theta kept."""
    theta, P = update_parameters(settings, step, params, estimate, measurement, estimate_wind)
    theta = jnp.where(first, estimate.parameters, theta)
    P = jnp.where(first, estimate.covariance, P)
    bias = update_bias(settings, estimate, measurement, command, step.dt)
    return estimate._replace(parameters=theta, covariance=P, position_bias=bias, measurement=measurement)
