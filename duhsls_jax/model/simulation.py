"""Closed-loop simulation of any policy or controller, with actuator saturation and wind, under `lax.scan`.

A policy is a function `(k, t, state) -> control` (time index, time in s,
measured state (14,)) returning the commanded control (4,). A controller
(`Controller`) has a state of its own that the simulation carries from one
sample to the next (an estimate, a plan): `init(measurement)` gives its
first state, `step(controller_state, k, t, measurement)` the control and
the next state, and `record(controller_state)` what the simulation keeps
of each sample (`SimulationResult.controller_outputs`). A policy is the
stateless special case (`PolicyController`). Make either a pytree
with `jax.tree_util.Partial(fn, *data)` so its gains are traced data, not
constants baked into the compiled code: then changing gains does not
recompile, and a batch of policies vmaps. The plant is the model integrated
with RK4 (or Euler) with `substeps` integration steps per sampling interval,
the control held over the interval (zero-order hold). A wind profile
(`wind`) is traced data like the policy: another speed of the same kind of
profile runs the compiled program again, a batch of profiles vmaps, and a
run is differentiable with respect to the profile's numbers.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import (
    check_count,
    check_finite,
    check_float_array,
    check_memory,
    check_real_number,
    check_shape,
    is_concrete,
)
from .discretisation import model_step
from .geometry import NUM_STATES
from .params import Params, control_limits
from .tension import cable_tensions
from .wind import WindProfile, check_wind, with_wind

Policy = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray], jnp.ndarray]


class Controller(Protocol):
    """A feedback law with a state of its own, flown by `simulate` (a pytree: its data are traced).

    `init(measurement)`: the controller's state before the first sample,
    from the first measured state (14,). `step(controller_state, k, t,
    measurement)`: (commanded control (4,), the next controller state) at
    sample k, time t (s). `record(controller_state)`: a small pytree kept
    for every sample (after its step), e.g. an estimate or a re-plan's
    status; () keeps nothing.
    """

    def init(self, measurement) -> Any: ...

    def step(self, controller_state, k, t, measurement) -> tuple[jnp.ndarray, Any]: ...

    def record(self, controller_state) -> Any: ...


class PolicyController(NamedTuple):
    """A stateless policy `(k, t, state) -> control` as a `Controller` (its state and record are ())."""

    policy: Policy

    def init(self, measurement):
        return ()

    def step(self, controller_state, k, t, measurement):
        return self.policy(k, t, measurement), ()

    def record(self, controller_state):
        return ()


def as_controller(law) -> Controller:
    """`law` when it is a `Controller` (it has `init`, `step`, `record`), else `PolicyController(law)`."""
    if all(callable(getattr(law, name, None)) for name in ("init", "step", "record")):
        return law
    return PolicyController(law)


class SimulationResult(NamedTuple):
    """Histories of one closed-loop run."""

    times: jnp.ndarray  # (N + 1,), s
    states: jnp.ndarray  # (N + 1, 14)
    controls: jnp.ndarray  # (N, 4), applied (saturated, lagged) controls, N and rad
    wind_speed: jnp.ndarray  # (N,), V_air at each sampling instant, m/s (0 without wind)
    controller_outputs: Any = ()  # `Controller.record` of every sample, leading axis N (() for a policy)
    tensions: Any = None  # (N, 2) cable tensions at each sample, N (`tension.cable_tensions`), if asked for


def saturate(control, params: Params):
    """Clip [P1, P2, lambda1, lambda2] to the actuator limits of `params`."""
    return jnp.clip(control, *control_limits(params, control.dtype))


def zero_order_hold_policy(controls) -> Policy:
    """An open-loop policy that replays `controls` (N, 4): u_k = controls[k]."""
    return jax.tree_util.Partial(_replay, controls)


def _replay(controls, k, t, state):
    return controls[k]


class SensorNoise(NamedTuple):
    """White Gaussian noise on the measured state: sample k adds std * N(0, I) drawn from fold_in(key, k)."""

    std: jnp.ndarray  # (14,) standard deviations, SI units
    key: jnp.ndarray  # a JAX key

    def __call__(self, k, dtype):
        """The noise (14,) of sample k."""
        draw = jax.random.normal(jax.random.fold_in(self.key, k), self.std.shape, dtype)
        return self.std.astype(dtype) * draw


def _lagged(applied, command, k, thrust_lag, dt):
    """Thrusts after a first-order lag of time constant `thrust_lag` (s; 0: none), exact over a hold of dt."""
    alpha = -jnp.expm1(-dt / jnp.where(thrust_lag > 0, thrust_lag, 1.0))
    thrusts = jnp.where((k == 0) | (thrust_lag <= 0), command[:2], applied + alpha * (command[:2] - applied))
    return command.at[:2].set(thrusts)


@functools.partial(jax.jit, static_argnames=("steps", "dt", "substeps", "method", "delay", "tensions"))
def simulate_unchecked(policy, initial_state, params, *, steps, dt, wind, substeps, method, noise=None,
                       thrust_lag=None, delay=0, tensions=False):
    controller = as_controller(policy)
    step = model_step(dt, method, substeps=substeps)
    plant = with_wind(params, wind)
    dtype = initial_state.dtype
    times = dt * jnp.arange(steps + 1, dtype=dtype)

    def measure(state, k):
        return state if noise is None else state + noise(k, dtype)

    def body(carry, k):
        state, applied, previous, memory = carry
        t = times[k]
        measured = measure(state, k)
        seen = previous if delay else measured
        command, memory = controller.step(memory, k, t, seen)
        control = saturate(command, params)
        if thrust_lag is not None:
            control = _lagged(applied, control, k, thrust_lag, dt)
        carry = (step(state, control, t, plant), control[:2], measured, memory)
        # In the scan, from the sample's own state, applied control and wind: no second pass over the
        # histories (a Monte Carlo batch's).
        speed = None if wind is None else wind(t)
        tension = cable_tensions(state, control, params, speed) if tensions else ()
        return carry, (state, control, controller.record(memory), tension)

    first = measure(initial_state, 0)
    start = (initial_state, jnp.zeros(2, dtype), first, controller.init(first))
    (final, *_), (states, controls, outputs, tension) = jax.lax.scan(body, start, jnp.arange(steps))
    wind_speed = jnp.zeros(steps, dtype) if wind is None else wind(times[:-1]).astype(dtype)
    return SimulationResult(times, jnp.concatenate([states, final[None]]), controls, wind_speed, outputs,
                            tension if tensions else None)


def simulate(
    policy: Policy | Controller,
    initial_state,
    params: Params,
    *,
    steps: int,
    dt: float = 0.01,
    wind: WindProfile | None = None,
    substeps: int = 1,
    method: str = "rk4",
    noise: SensorNoise | None = None,
    thrust_lag=None,
    delay: int = 0,
    tensions: bool = False,
    memory_limit_gb: float | None = None,
) -> SimulationResult:
    """Run `policy` in closed loop on the model for `steps` sampling intervals.

    Args:
        policy: `(k, t, state) -> control`, or a `Controller` (with a state
            of its own); a pytree (see module doc).
        initial_state: (14,).
        params: the plant's parameters (may differ from the design model's).
        steps: number of sampling intervals N.
        dt: sampling time Ts, s.
        wind: a V_air(t) profile (`wind.ConstantWind`, ..., `wind.TabulatedWind`;
            traced), or None for no aerodynamic force.
        substeps: plant integration steps per sampling interval.
        method: "rk4" (default) or "euler".
        noise: white noise on the state the policy sees (`SensorNoise`), or None.
        thrust_lag: the time constant (s, traced; 0: none) of a first-order lag
            between the commanded (saturated) and the applied thrusts, exact for
            the zero-order hold; the first sample applies its command. None: no lag.
        delay: 1: the policy sees the previous sample's measurement (the
            first sample sees its own); 0 (default): the current one.
        tensions: also the two cable tensions at each sample
            (`SimulationResult.tensions`, (N, 2), N; `tension.cable_tensions`
            of the state, the applied control and the wind), computed in the
            scan.
        memory_limit_gb: the most memory the run's arrays may take, GB; None:
            `validation.MEMORY_FRACTION` of the device's or the machine's memory.

    Returns:
        SimulationResult. A run that blows up returns non-finite states from
        then on (it never raises inside a batch); check `jnp.isfinite`.

    Raises:
        TypeError: a wind that is not a wind profile (a plain function).
        ValueError: a wrong shape, a concrete non-finite initial state, a bad
            step count or Ts, a wind that is not finite on [0, steps * dt], a
            replayed control sequence shorter than `steps`, or arrays above
            `memory_limit_gb` (`validation.check_memory`).
    """
    check_shape("initial_state", initial_state, (NUM_STATES,))
    check_float_array("initial_state", initial_state)
    check_finite("initial_state", initial_state)
    check_count("steps", steps)
    check_count("substeps", substeps)
    dt = check_real_number("dt", dt, positive=True)
    itemsize = np.dtype(jnp.asarray(initial_state).dtype).itemsize
    check_memory(f"a simulation of {steps} steps", 2 * steps * (NUM_STATES + 6) * itemsize, memory_limit_gb)
    if isinstance(policy, jax.tree_util.Partial) and policy.func is _replay:
        (controls,) = policy.args
        if is_concrete(controls) and np.shape(controls)[0] < steps:
            raise ValueError(f"the replayed controls hold {np.shape(controls)[0]} steps, fewer than "
                             f"steps = {steps}")
    check_wind(wind)
    if delay not in (0, 1):
        raise ValueError(f"delay = {delay!r} must be 0 or 1 (samples)")
    if thrust_lag is not None and is_concrete(thrust_lag):
        check_real_number("thrust_lag", thrust_lag)
        if not thrust_lag >= 0:
            raise ValueError(f"thrust_lag = {thrust_lag!r} s must be >= 0")
    if wind is not None:
        times = dt * jnp.arange(steps + 1, dtype=jnp.asarray(initial_state).dtype)
        check_finite(f"the wind speed on [0, {steps * dt:g}] s", wind(times))
    return simulate_unchecked(
        policy, jnp.asarray(initial_state), params,
        steps=int(steps), dt=dt, wind=wind, substeps=int(substeps), method=method, noise=noise,
        thrust_lag=thrust_lag, delay=int(delay), tensions=bool(tensions),
    )
