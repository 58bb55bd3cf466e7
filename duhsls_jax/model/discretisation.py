"""Discrete-time dynamics: explicit Euler (paper Eq. 13) and RK4 steps, rollouts, linearisation.

A vector field is a function `(state, control, t, params) -> d state/dt`.
`euler` and `rk4` wrap one into a `Discretisation`: a hashable callable
`(state, control, t, params) -> next state` that knows its time step, so it
can be a static argument of `jit`. The control is held constant over a step
(zero-order hold).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..validation import check_count, check_shape
from .dynamics import (
    autodiff_state_derivative,
    closed_form_jacobians,
    closed_form_state_derivative,
    second_derivatives_along_axes,
    thrust_angle_curvature,
)
from .params import Params
from .wind import WindyParams

VectorField = Callable[..., jnp.ndarray]
INTEGRATORS = ("rk4", "euler")
FORMS = ("closed", "autodiff")
LINEARIZE_CHUNK = 1024  # default time steps linearised together (vmapped) in one chunk (`over_steps`)


@dataclasses.dataclass(frozen=True)
class ModelVectorField:
    """The DUH-SLS vector field; its params are `Params`, or `WindyParams` to fly in a wind profile.

    With plain `Params` it is Eq. (10) with no aerodynamic force at all; with
    `wind.with_wind(params, profile)` the drag of V_air(t) acts (the profile is
    traced data: one compiled program serves every profile of its kind).
    `form` picks the implementation: "closed" (default, the fast path of the
    solver and the simulator: hand-expanded M and h, Cholesky solve) or
    "autodiff" (the reference model built from the geometry, as
    `state_derivative`). The two agree to round-off (tests/test_fast_path.py).
    """

    form: str = "closed"

    def __post_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"model form {self.form!r} is unknown: use one of {FORMS}")

    @staticmethod
    def wind_and_params(t, params):
        """(V_air at t or None, the model's `Params`) from the call's `Params` or `WindyParams`."""
        if isinstance(params, WindyParams):
            return params.wind(t), params.params
        return None, params

    def __call__(self, state, control, t, params: Params):
        wind_speed, params = self.wind_and_params(t, params)
        if self.form == "closed":
            return closed_form_state_derivative(state, control, params, wind_speed)
        return autodiff_state_derivative(state, control, params, wind_speed)

    def jacobians(self, state, control, t, params: Params):
        """(f, df/dstate (14, 14), df/dcontrol (14, 4)) at one point."""
        if self.form == "closed":
            wind_speed, params = self.wind_and_params(t, params)
            return closed_form_jacobians(state, control, params, wind_speed)
        return _jacfwd_jacobians(self, state, control, t, params)

    def control_curvature(self, state, control, t, params: Params, costate, control_jacobian=None):
        """d^2/du_j^2 [costate' f] for each control j, (4,).

        The closed form is `dynamics.thrust_angle_curvature` of df/du
        (`control_jacobian`, computed when not given); the autodiff form takes
        two nested jvps per control (the reference).
        """
        if self.form == "autodiff":
            return second_derivatives_along_axes(lambda u: costate @ self(state, u, t, params), control)
        if control_jacobian is None:
            control_jacobian = self.jacobians(state, control, t, params)[2]
        return thrust_angle_curvature(control, control_jacobian, costate)


def _jacfwd_jacobians(vector_field, state, control, t, params):
    A, B = jax.jacfwd(vector_field, argnums=(0, 1))(state, control, t, params)
    return vector_field(state, control, t, params), A, B


def _vector_field_jacobians(vector_field, state, control, t, params):
    if hasattr(vector_field, "jacobians"):
        return vector_field.jacobians(state, control, t, params)
    return _jacfwd_jacobians(vector_field, state, control, t, params)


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
        check_count("substeps", self.substeps)

    def _tableau(self, dtype):
        """Per stage of a substep: its time offset, where the next stage point lies, its weight (in steps)."""
        if self.method == "euler":
            return tuple(jnp.asarray([v], dtype) for v in (0.0, 0.0, 1.0))
        return (jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype), jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype),
                jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype) / 6.0)

    def _integrate(self, state, control, t, params, linearise: bool):
        """One sampling interval: the next state and, with `linearise`, [A B] = d next / d [state, control].

        Returns (next state (n,), [A B] (n, n + m) or None, the vector
        field's df/du (n, m) at (state, control), the first stage, or None).
        A batch of steps, state (C, n), control (C, m) and t (C,), gives
        each result with a leading C: the field is vmapped inside each stage,
        so the stage scan is traced once, not batched afterwards (a vmap of a
        scan re-traces its body; measured: the linearisation's lowering 1.5x).

        The stages of every substep run under a `lax.scan` (one copy of the
        vector field to compile instead of four at every call site). With
        `linearise` each stage evaluates the vector field's Jacobians instead
        of the field (they come with its value) and carries the chain rule
        through the stages: d k_i = J_i d point_i, an (n, n + m) block, one
        small product per stage instead of forward-mode autodiff through the
        whole step. The DUH-SLS field is second order (d q / dt = qdot): the
        top half of its Jacobian is [0 I], so only the bottom half multiplies.
        """
        h = self.dt / self.substeps
        field = self.vector_field
        dtype = state.dtype
        n, m = state.shape[-1], control.shape[-1]
        second_order = isinstance(field, ModelVectorField)
        evaluate = functools.partial(_vector_field_jacobians, field) if linearise else field
        if state.ndim == 2:
            evaluate = jax.vmap(evaluate, in_axes=(0, 0, 0, None))

        def stage(carry, coefficients):
            start, point, increment, s, start_d, point_d, increment_d = carry
            offset, next_offset, weight = coefficients
            if not linearise:
                k = evaluate(point, control, s + offset * h, params)
                next_point = start + (next_offset * h) * k
                return (start, next_point, increment + weight * k, s, None, None, None), None
            k, Jx, Ju = evaluate(point, control, s + offset * h, params)
            if second_order:
                dk = jnp.concatenate([point_d[..., n // 2:, :], Jx[..., n // 2:, :] @ point_d], axis=-2)
            else:
                dk = Jx @ point_d
            dk = dk.at[..., n:].add(Ju)
            return (start, start + (next_offset * h) * k, increment + weight * k, s,
                    start_d, start_d + (next_offset * h) * dk, increment_d + weight * dk), Ju

        AB = None
        seed = _dependence(state, control, params)
        if linearise:
            AB = jnp.broadcast_to(jnp.eye(n, n + m, dtype=dtype), state.shape[:-1] + (n, n + m))
            AB = AB + seed[..., None, None]
        first_control_jacobian = None
        for i in range(self.substeps):
            s = jnp.asarray(t + i * h, dtype)
            zero_d = None if AB is None else jnp.zeros_like(AB) + seed[..., None, None]
            carry = (state, state, jnp.zeros_like(state) + seed[..., None], s, AB, AB, zero_d)
            (_, _, increment, _, _, _, increment_d), Ju = jax.lax.scan(stage, carry, self._tableau(dtype))
            state = state + h * increment
            if linearise:
                AB = AB + h * increment_d
                if i == 0:
                    first_control_jacobian = Ju[0]
        return state, AB, first_control_jacobian

    def value_and_jacobians(self, state, control, t, params: Params):
        """(next state (14,), [A B] (14, 18)) at one point, from one evaluation of the stages.

        [A B] = d step / d [state, control], the chain rule through the
        integrator's stages (`_integrate`): equal to
        `jax.jacfwd(step, argnums=(0, 1))` to round-off.
        """
        value, AB, _ = self._integrate(state, control, t, params, linearise=True)
        return value, AB

    def jacobians(self, state, control, t, params: Params):
        """A = d step / d state (14, 14) and B = d step / d control (14, 4) at one point."""
        _, AB = self.value_and_jacobians(state, control, t, params)
        n = state.shape[0]
        return AB[:, :n], AB[:, n:]

    def __call__(self, state, control, t, params: Params):
        return self._integrate(state, control, t, params, linearise=False)[0]


def _dependence(state, control, params):
    """Zero, shaped like the batch axes of `state` (n,) or (C, n), that depends on every input.

    Added to the stage scan's initial carries (the zero increments, the
    identity [A B]) so that they carry the inputs' tangents and batch axes
    from the start: transforming the scan (jvp, vmap) then finds which carries
    have tangents in one pass instead of re-tracing its body (measured:
    `jax.jacfwd` of the step's Jacobians traces in 1.8 s instead of 3.2 s).
    Each params leaf enters by its first entry (a leaf may be a long table)
    through `jnp.where`, not a product: a parameter the field does not use
    may be infinite, and 0 x inf is NaN.
    """
    leaves = [0.0 * jnp.sum(state, -1), 0.0 * jnp.sum(control, -1)]
    leaves += [jnp.where(True, 0.0, jnp.sum(jnp.ravel(v)[:1])) for v in jax.tree.leaves(params)]
    return sum(leaf.astype(state.dtype) for leaf in leaves)


def euler(vector_field: VectorField, dt: float, substeps: int = 1) -> Discretisation:
    """Explicit Euler, X_{k+1} = X_k + Ts F(X_k, u_k) (paper Eq. 13)."""
    return Discretisation(vector_field, dt, "euler", substeps)


def rk4(vector_field: VectorField, dt: float, substeps: int = 1) -> Discretisation:
    """Classical fourth-order Runge-Kutta with the control held over the step."""
    return Discretisation(vector_field, dt, "rk4", substeps)


def model_step(dt: float, method: str = "rk4", *, substeps: int = 1):
    """The DUH-SLS discretised with `method` at sampling time `dt` (s); a wind comes with its params."""
    return Discretisation(ModelVectorField(), dt, method, substeps)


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


def linearize(step: Discretisation, states, controls, params: Params, t0=0.0, costates=None, *,
              chunk: int = LINEARIZE_CHUNK):
    """A_k = dF_d/dX and B_k = dF_d/du along a trajectory, all k at once (in vmapped chunks).

    Args:
        states: (N, 14) or (N + 1, 14) (the last state is not used).
        controls: (N, 4).
        costates: (N, 14) or None: with costates lambda_{k+1}, also the
            control curvature (`control_curvature`), from the same
            evaluation of the vector field's Jacobians where the field has a
            closed form for it (the DUH-SLS model: `dynamics.thrust_angle_curvature`).
        chunk: time steps vmapped together (`over_steps`; a static size).

    Returns:
        A (N, 14, 14) and B (N, 14, 4); with `costates`, (A, B, curvature (N, 4)).

    Raises:
        ValueError: costates of another shape than (N, 14); a chunk that is not a whole number >= 1.
    """
    check_count("chunk", chunk)
    n = controls.shape[0]
    if costates is not None:
        check_shape("costates", costates, (n, states.shape[-1]))
    times = t0 + step.dt * jnp.arange(n, dtype=controls.dtype)

    def at_steps(x, u, t, costate):  # a chunk of steps, (C, ...)
        # A Discretisation applies the chain rule through its stages; any other
        # step (a custom `ILQRConfig.dynamics`) is differentiated as a whole.
        if not isinstance(step, Discretisation):
            A, B = jax.vmap(jax.jacfwd(step, argnums=(0, 1)), in_axes=(0, 0, 0, None))(x, u, t, params)
            control_jacobian = None
        else:
            _, AB, control_jacobian = step._integrate(x, u, t, params, linearise=True)
            A, B = AB[..., :x.shape[-1]], AB[..., x.shape[-1]:]
        if costate is None:
            return A, B
        at_each_step = jax.vmap(functools.partial(_curvature_at, step, params))
        return A, B, at_each_step(x, u, t, costate, control_jacobian)

    return over_steps(at_steps, states[:n], controls, times, costates, batched=True, chunk=chunk)


def over_steps(fn, *per_step, batched=False, chunk=LINEARIZE_CHUNK):
    """fn vmapped over the leading (time) axis of its arguments, in chunks of `chunk` steps.

    Chunks keep the intermediates in cache; every kernel of the body is
    launched once per chunk, so short chunks pay in dispatch. Which wins
    depends on the cores the computation gets: on the 2-core test machine
    about 1024 steps with both cores, 256 on one core (what each device of
    a sharded CPU sweep gets); docs/performance.md, "What was tried", has
    the timings. Padding to whole chunks
    compiles the body once. `batched`:
    fn takes a whole chunk (leading axis C) itself, no vmap.
    """
    n = per_step[0].shape[0]  # None arguments pass through (an empty pytree)
    apply = fn if batched else jax.vmap(fn)
    if n <= chunk:
        return apply(*per_step)
    chunks = -(-n // chunk)
    pad = chunks * chunk - n

    def padded(a):
        a = jnp.concatenate([a, jnp.broadcast_to(a[-1:], (pad,) + a.shape[1:])])
        return a.reshape((chunks, chunk) + a.shape[1:])

    result = jax.lax.map(lambda a: apply(*a), jax.tree.map(padded, per_step))
    return jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:])[:n], result)


def control_curvature(step, states, controls, costates, params: Params, t0=0.0):
    """The positive part of the second derivatives of costate' F_d along each control, all k at once.

    c_kj = max(0, d^2/de^2 [lambda_{k+1}' F_d(X_k, u_k + e e_j)]) at e = 0:
    the diagonal of the control block of the dynamics' second-order term in
    the Hessian of the Lagrangian, which Gauss-Newton (iLQR) drops. For a
    `Discretisation` it is taken as h d^2/de^2 [lambda' f] of the vector
    field at (X_k, u_k): exact for one Euler step, O(h) from RK4's (7 % and
    4 % for a random costate at Ts = 0.01 s, measured; the solver uses it to shape its
    steps, never in its optimality conditions, and RK4's own second
    derivatives cost 18x as much; the DUH-SLS field's closed form takes them
    from its control Jacobian, `dynamics.thrust_angle_curvature`, which
    `linearize(..., costates=...)` has at hand).
    Any other step or field is differentiated by two nested `jax.jvp` per
    control.

    Args:
        states: (N, 14) or (N + 1, 14) (the last state is not used).
        controls: (N, 4).
        costates: (N, 14), lambda_{k+1} (e.g. the backward pass's V_x at k + 1).

    Returns:
        (N, 4), >= 0.
    """
    n = controls.shape[0]
    times = t0 + step.dt * jnp.arange(n, dtype=controls.dtype)
    return over_steps(functools.partial(_curvature_at, step, params), states[:n], controls, times, costates)


def _curvature_at(step, params, state, control, t, costate, control_jacobian=None):
    """One step's positive control curvature (`control_curvature`); df/du at (state, control) if known."""
    if not isinstance(step, Discretisation):
        second = second_derivatives_along_axes(lambda u: costate @ step(state, u, t, params), control)
        return jnp.maximum(second, 0.0)
    field = step.vector_field
    if isinstance(field, ModelVectorField):
        second = field.control_curvature(state, control, t, params, costate, control_jacobian)
    else:
        second = second_derivatives_along_axes(lambda u: costate @ field(state, u, t, params), control)
    return jnp.maximum((step.dt / step.substeps) * second, 0.0)
