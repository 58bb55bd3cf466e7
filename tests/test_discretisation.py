"""Euler and RK4 steps, rollouts under scan, and the vmapped linearisation."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.model.discretisation import control_curvature

rollout = jax.jit(dj.rollout, static_argnums=0)
# Jitted (one compile each): evaluated op by op, the model's ops compile one by one (40 s for one test).
curvature = jax.jit(control_curvature, static_argnums=0)
linearize = jax.jit(dj.linearize, static_argnums=0)
SINE_STEP = dj.model_step(0.05)


def in_sine_wind(params):
    """The model's parameters in the sinusoidal wind of Eq. (40a): a time-dependent step."""
    return dj.with_wind(params, dj.sinusoidal_wind())


@pytest.fixture(scope="module")
def start(moving_state, generic_control):
    return jnp.asarray(moving_state), jnp.asarray(generic_control)


# The time step and the step count are traced (one compilation per method): the model's field,
# scaled by h, stepped with dt = 1 is exactly the method at step h (no wind, so t is unused).
def _scaled_field(state, control, t, scaled):
    params, h = scaled
    return h * dj.model_step(1.0).vector_field(state, control, t, params)


@jax.jit
def _final_states(x0, u, params, steps_rk4, steps_euler):
    def integrate(method, steps):
        step = method(_scaled_field, 1.0)
        h = 1.0 / steps
        return jax.lax.fori_loop(0, steps.astype(jnp.int32), lambda k, x: step(x, u, 0.0, (params, h)), x0)

    return jax.vmap(lambda n: integrate(dj.rk4, n))(steps_rk4), jax.vmap(lambda n: integrate(dj.euler, n))(
        steps_euler
    )


@pytest.mark.slow
def test_convergence_orders(start, params):
    # 1 s from a moving state under a constant, asymmetric, non-hover control.
    x0, u = start
    rk4_finals, euler_finals = _final_states(
        x0, u, params, jnp.array([10.0, 20.0, 40.0, 160.0]), jnp.array([100.0, 200.0])
    )
    rk4_finals, euler_finals = np.asarray(rk4_finals), np.asarray(euler_finals)
    reference = rk4_finals[-1]
    rk4_errors = np.max(np.abs(rk4_finals[:3] - reference), axis=1)
    euler_errors = np.max(np.abs(euler_finals - reference), axis=1)
    rk4_ratios = rk4_errors[:-1] / rk4_errors[1:]
    # measured: RK4 errors 7.2e-4, 4.7e-5, 3.0e-6 (ratios 15.3, 15.9); Euler 0.108, 0.054 (ratio 2.01)
    assert np.all((14.0 < rk4_ratios) & (rk4_ratios < 18.0)), rk4_errors
    assert 1.9 < euler_errors[0] / euler_errors[1] < 2.1, euler_errors
    # the library's own rollout at dt = 0.05 s lands on the same state as the traced-step path
    direct = rollout(dj.model_step(0.05), x0, jnp.tile(u, (20, 1)), params)[-1]
    np.testing.assert_allclose(direct, rk4_finals[1], rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_rollout_equals_loop_of_steps(start, params):
    x0, u = start
    step, params = SINE_STEP, in_sine_wind(params)  # time-dependent, so the step times matter
    rng = np.random.default_rng(3)
    controls = jnp.asarray(u[None] + rng.normal(0.0, 1.0, (12, 4)) * np.array([[100.0, 100.0, 0.05, 0.05]]))
    states = rollout(step, x0, controls, params, 2.0)
    jitted = jax.jit(step)
    state, expected = x0, [x0]
    for k in range(12):
        state = jitted(state, controls[k], 2.0 + 0.05 * k, params)
        expected.append(state)
    assert states.shape == (13, 14)
    np.testing.assert_allclose(states, np.stack(expected), rtol=1e-13, atol=1e-13)
    assert np.max(np.abs(np.asarray(states[-1] - x0))) > 0.1


def _forced_pendulum(x, u, t, k):
    return jnp.stack([x[1], -k * jnp.sin(x[0]) + u[0] * jnp.cos(3.0 * t)])


@pytest.mark.parametrize("method", [dj.rk4, dj.euler])
def test_substeps_equal_smaller_steps(method):
    x0, u, t, k = jnp.array([0.4, -0.2]), jnp.array([1.5]), 3.0, 9.8
    two_substeps = method(_forced_pendulum, 0.1, substeps=2)(x0, u, t, k)
    half = method(_forced_pendulum, 0.05)
    twice = half(half(x0, u, t, k), u, t + 0.05, k)
    np.testing.assert_allclose(two_substeps, twice, rtol=1e-15, atol=1e-15)
    # and differs from one full step (the substeps are really taken)
    assert np.max(np.abs(np.asarray(method(_forced_pendulum, 0.1)(x0, u, t, k) - two_substeps))) > 1e-6


@pytest.mark.parametrize("method", [dj.rk4, dj.euler])
@pytest.mark.parametrize("substeps", [1, 2])
def test_step_jacobians_are_the_chain_rule_through_the_stages(method, substeps):
    # A field that is not the model (no second-order shortcut), time-dependent, with substeps:
    # the stage-by-stage chain rule of `linearize` against forward-mode autodiff of the whole step.
    step = method(_forced_pendulum, 0.1, substeps=substeps)
    states = jnp.array([[0.4, -0.2], [1.1, 0.7], [-0.3, 2.0]])
    controls = jnp.array([[1.5], [-0.5], [2.5]])
    A, B = dj.linearize(step, states, controls, 9.8, 3.0)
    for k in range(3):
        A_ref, B_ref = jax.jacfwd(step, argnums=(0, 1))(states[k], controls[k], 3.0 + 0.1 * k, 9.8)
        np.testing.assert_allclose(A[k], A_ref, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(B[k], B_ref, rtol=1e-13, atol=1e-15)
    assert np.max(np.abs(np.asarray(B))) > 1e-3


def test_euler_is_the_paper_update(start, params):
    x0, u = start
    step = dj.model_step(0.05, "euler")
    expected = x0 + 0.05 * dj.state_derivative(x0, u, params)
    np.testing.assert_allclose(step(x0, u, 0.0, params), expected, rtol=1e-14, atol=1e-14)


def test_generic_vector_field():
    # On x' = -k x (params = k) one step multiplies x by the method's stability polynomial:
    # 1 + z for Euler, 1 + z + z^2/2 + z^3/6 + z^4/24 for RK4 (z = -k h). This pins the RK4 weights.
    def decay(x, u, t, k):
        return -k * x + u

    x0, k, h, steps = jnp.ones(3), 2.0, 0.05, 20
    z = -k * h
    for method, factor in ((dj.euler, 1 + z), (dj.rk4, 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)):
        states = dj.rollout(method(decay, h), x0, jnp.zeros((steps, 3)), k)
        np.testing.assert_allclose(states[:, 0], factor ** np.arange(steps + 1), rtol=1e-13)


@pytest.mark.slow
def test_linearize_matches_finite_differences(start, params):
    # linearize is method-agnostic; Euler in a wind keeps the compilation short and covers the drag
    x0, u = start
    step, params = dj.model_step(0.05, "euler"), dj.with_wind(params, dj.constant_wind(5.0))
    rng = np.random.default_rng(5)
    controls = jnp.asarray(u[None] + rng.normal(0.0, 1.0, (3, 4)) * np.array([[100.0, 100.0, 0.05, 0.05]]))
    states = jnp.asarray(x0[None] + rng.normal(0.0, 0.1, (4, 14)))  # (N + 1, 14): the last is not used
    A, B = jax.jit(dj.linearize, static_argnums=0)(step, states, controls, params)
    assert A.shape == (3, 14, 14) and B.shape == (3, 14, 4)

    # central differences of the step, all states, inputs and both signs in one vmap
    x_scale = np.ones(14)
    u_scale = np.array([1e3, 1e3, 1.0, 1.0])  # thrusts in N, angles in rad
    h = 1e-5
    directions = np.eye(18) * (h * np.concatenate([x_scale, u_scale]))

    def central(x, v, t):
        def moved(d):
            return step(x + d[:14], v + d[14:], t, params)

        plus = jax.vmap(moved)(jnp.asarray(directions))
        minus = jax.vmap(moved)(-jnp.asarray(directions))
        return ((plus - minus) / (2 * np.diag(directions))[:, None]).T  # (14, 18)

    times = 0.05 * jnp.arange(3.0)
    fd = np.asarray(jax.jit(jax.vmap(central))(states[:3], controls, times))
    A_fd, B_fd = fd[:, :, :14], fd[:, :, 14:]
    # measured: relative differences 1e-10 (A) and 2e-11 (B)
    np.testing.assert_allclose(A, A_fd, rtol=0, atol=1e-6 * np.max(np.abs(A_fd)))
    np.testing.assert_allclose(B, B_fd, rtol=0, atol=1e-6 * np.max(np.abs(B_fd)))
    # a transition matrix near the identity, and a control matrix that is not zero
    assert np.max(np.abs(np.asarray(A) - np.eye(14))) < 1.0
    assert np.min(np.max(np.abs(np.asarray(B)), axis=1)) > 0


def test_linearize_uses_the_step_times():
    # Euler on x' = -k x + sin(t) u: A_k = (1 - k h) I and B_k = h sin(t0 + k h) I exactly.
    def field(x, u, t, k):
        return -k * x + jnp.sin(t) * u

    h, k, t0, n = 0.1, 2.0, 0.7, 5
    step = dj.euler(field, h)
    A, B = dj.linearize(step, jnp.ones((n + 1, 2)), jnp.ones((n, 2)), k, t0)
    times = t0 + h * np.arange(n)
    np.testing.assert_allclose(A, np.broadcast_to((1 - k * h) * np.eye(2), (n, 2, 2)), rtol=1e-15)
    np.testing.assert_allclose(B, h * np.sin(times)[:, None, None] * np.eye(2), rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "midpoint"}, "integrator 'midpoint' is unknown"),
        ({"dt": 0.0}, "dt = 0.0 must be > 0"),
        ({"dt": -0.1}, "dt = -0.1 must be > 0"),
        ({"dt": float("nan")}, "must be > 0"),
        ({"substeps": 0}, "substeps = 0"),
        ({"substeps": 1.5}, "substeps = 1.5"),
    ],
)
def test_bad_discretisation_raises(kwargs, match):
    arguments = {"dt": 0.05, "method": "rk4", **kwargs}
    with pytest.raises(ValueError, match=match):
        dj.model_step(arguments.pop("dt"), **arguments)


def test_discretisation_is_hashable():
    assert hash(dj.model_step(0.05)) == hash(dj.model_step(0.05))
    assert dj.model_step(0.05, substeps=1) == dj.model_step(0.05)


def test_float32_rollout(start, params):
    x0, u = start
    controls, params = jnp.tile(u, (12, 1)), in_sine_wind(params)
    states32 = rollout(SINE_STEP, x0.astype(jnp.float32), controls.astype(jnp.float32), params, 2.0)
    states64 = rollout(SINE_STEP, x0, controls, params, 2.0)
    assert states32.dtype == jnp.float32 and states64.dtype == jnp.float64
    # measured: 1.3e-7 of the largest entry over 0.6 s
    np.testing.assert_allclose(
        states32, states64, rtol=1e-4, atol=1e-4 * np.max(np.abs(np.asarray(states64)))
    )


def test_linearize_with_costates_adds_the_curvature_and_keeps_the_jacobians(start, params):
    # The solver's fused call: the same A and B, and the curvature `control_curvature` computes
    # apart (for the model, from the control Jacobian the linearisation has at hand).
    x0, u = start
    rng = np.random.default_rng(7)
    states = jnp.asarray(x0[None] + rng.normal(0.0, 0.1, (3, 14)))
    controls = jnp.asarray(u[None] + rng.normal(0.0, 1.0, (3, 4)) * np.array([[100.0, 100.0, 0.1, 0.1]]))
    costates = jnp.asarray(rng.uniform(-1e4, 1e4, (3, 14)))
    params = in_sine_wind(params)
    A, B, fused = _linearize_with_costates(states, controls, costates, params)
    A_plain, B_plain = linearize(SINE_STEP, states, controls, params)
    np.testing.assert_allclose(A, A_plain, rtol=1e-12, atol=1e-15)  # two programs: round-off
    np.testing.assert_allclose(B, B_plain, rtol=1e-12, atol=1e-15)
    apart = curvature(SINE_STEP, states, controls, costates, params)
    np.testing.assert_allclose(fused, apart, rtol=1e-12, atol=1e-12 * np.max(np.asarray(apart)))
    assert np.max(np.asarray(fused)) > 0.0
    with pytest.raises(ValueError, match=r"costates must have shape \(3, 14\), got \(3, 13\)"):
        dj.linearize(SINE_STEP, states, controls, params, costates=costates[:, :13])
    with pytest.raises(ValueError, match=r"chunk = 0 must be a whole number >= 1"):
        dj.linearize(SINE_STEP, states, controls, params, chunk=0)


@jax.jit
def _linearize_with_costates(states, controls, costates, params):
    return dj.linearize(SINE_STEP, states, controls, params, costates=costates)


@functools.partial(jax.jit, static_argnums=0)
def _hessian_diagonal(step, state, control, costate, params):
    hessian = jax.hessian(lambda u: costate @ step(state, u, 0.0, params))(control)
    return jnp.maximum(jnp.diag(hessian), 0.0)


def test_control_curvature_is_the_positive_diagonal_of_the_step_hessian(start, params):
    x0, u = start
    costate = jnp.asarray(np.random.default_rng(5).uniform(-1e4, 1e4, 14))
    states, controls, costates = x0[None], u[None], costate[None]
    # One Euler step is x + h f: its second derivatives are h f's, which the function takes.
    euler = dj.model_step(0.05, "euler")
    exact = np.asarray(_hessian_diagonal(euler, x0, u, costate, params))
    assert np.count_nonzero(exact) >= 1 and exact[0] == exact[1] == 0.0  # the thrusts enter linearly
    np.testing.assert_allclose(curvature(euler, states, controls, costates, params)[0], exact,
                               rtol=1e-10, atol=1e-12 * np.max(exact))
    # Any other step is differentiated as a whole: exact. (Against RK4's own second derivatives
    # the field's approximation measured 733 and 576 against 684 and 556 at Ts = 0.01 s.)
    whole = lambda x, v, t, p: euler(x, v, t, p)  # noqa: E731
    whole.dt = euler.dt
    np.testing.assert_allclose(curvature(whole, states, controls, costates, params)[0], exact,
                               rtol=1e-10, atol=1e-12 * np.max(exact))
