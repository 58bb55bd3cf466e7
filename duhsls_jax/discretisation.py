"""Discrete-time dynamics: explicit Euler (paper Eq. 13) and RK4 steps, rollouts, linearisation.

A vector field is a function `(state, control, t, params) -> d state/dt`.
`euler` and `rk4` wrap one into a `Discretisation`: a hashable callable
`(state, control, t, params) -> next state` that knows its time step, so it
can be a static argument of `jit`. The control is held constant over a step
(zero-order hold).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from .dynamics import _state_derivative
from .params import Params
from .wind import WindProfile

VectorField = Callable[..., jnp.ndarray]
INTEGRATORS = ("rk4", "euler")


@dataclasses.dataclass(frozen=True)
class ModelVectorField:
    """The DUH-SLS vector field, optionally in a wind profile V_air(t).

    `wind=None` is Eq. (10) with no aerodynamic force at all.
    """

    wind: WindProfile | None = None

    def __call__(self, state, control, t, params: Params):
        wind_speed = None if self.wind is None else self.wind(t)
        return _state_derivative(state, control, params, wind_speed)


@dataclasses.dataclass(frozen=True)
class Discretisation:
    """One step of a vector field: `step(state, control, t, params) -> next state`.

    Attributes:
        vector_field: `(state, control, t, params) -> d state/dt`.
        dt: the sampling time Ts, s.
        method: "rk4" or "euler".
        substeps: integration steps per sampling interval (control held).
    """

    vector_field: VectorField
    dt: float
    method: str = "rk4"
    substeps: int = 1

    def __post_init__(self):
        if self.method not in INTEGRATORS:
            raise ValueError(f"integrator {self.method!r} is unknown: use one of {INTEGRATORS}")
        if not self.dt > 0:
            raise ValueError(f"time step dt = {self.dt!r} must be > 0")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps = {self.substeps!r} must be a whole number >= 1")

    def __call__(self, state, control, t, params: Params):
        h = self.dt / self.substeps
        f = self.vector_field
        for i in range(self.substeps):
            s = t + i * h
            if self.method == "euler":
                state = state + h * f(state, control, s, params)
            else:
                k1 = f(state, control, s, params)
                k2 = f(state + 0.5 * h * k1, control, s + 0.5 * h, params)
                k3 = f(state + 0.5 * h * k2, control, s + 0.5 * h, params)
                k4 = f(state + h * k3, control, s + h, params)
                state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state


def euler(vector_field: VectorField, dt: float, substeps: int = 1) -> Discretisation:
    """Explicit Euler, X_{k+1} = X_k + Ts F(X_k, u_k) (paper Eq. 13)."""
    return Discretisation(vector_field, dt, "euler", substeps)


def rk4(vector_field: VectorField, dt: float, substeps: int = 1) -> Discretisation:
    """Classical fourth-order Runge-Kutta with the control held over the step."""
    return Discretisation(vector_field, dt, "rk4", substeps)


def model_step(dt: float, method: str = "rk4", *, wind: WindProfile | None = None, substeps: int = 1):
    """The DUH-SLS discretised with `method` at sampling time `dt` (s)."""
    return Discretisation(ModelVectorField(wind), dt, method, substeps)


def rollout(step: Discretisation, initial_state, controls, params: Params, t0=0.0):
    """Open-loop rollout under `lax.scan`.

    Args:
        step: a discretisation.
        initial_state: (14,).
        controls: (N, 4), held over each step.
        params: model parameters.
        t0: time of the first step, s.

    Returns:
        states (N + 1, 14), starting with `initial_state`.
    """
    times = t0 + step.dt * jnp.arange(controls.shape[0], dtype=controls.dtype)

    def body(state, inputs):
        control, t = inputs
        next_state = step(state, control, t, params)
        return next_state, next_state

    _, states = jax.lax.scan(body, initial_state, (controls, times))
    return jnp.concatenate([initial_state[None], states])


def linearize(step: Discretisation, states, controls, params: Params, t0=0.0):
    """A_k = dF_d/dX and B_k = dF_d/du along a trajectory, all k at once (vmapped jacfwd).

    Args:
        states: (N, 14) or (N + 1, 14) (the last state is not used).
        controls: (N, 4).

    Returns:
        A (N, 14, 14) and B (N, 14, 4).
    """
    n = controls.shape[0]
    times = t0 + step.dt * jnp.arange(n, dtype=controls.dtype)
    jac = jax.jacfwd(step, argnums=(0, 1))
    return jax.vmap(jac, in_axes=(0, 0, 0, None))(states[:n], controls, times, params)
