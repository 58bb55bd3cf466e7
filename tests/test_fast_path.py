"""The fast path (closed-form M and h, Cholesky solve, chain-rule Jacobians) against the autodiff reference.

Tolerances, stated once: the vector field agrees to 1e-12 of its scale, the
Jacobians of the vector field and of the RK4/Euler step to 1e-11 of theirs
(both are round-off: measured about 1e-15); a solved short hover problem
agrees in cost to 1e-9 relative and in controls to 1e-6 of their scale (the
solvers take the same steps; the difference is round-off carried through
about 20 iterations).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import duhsls_jax as dj
from duhsls_jax.control import ilqr
from duhsls_jax.model.discretisation import LINEARIZE_CHUNK, Discretisation, ModelVectorField, linearize
from duhsls_jax.model.dynamics import closed_form_jacobians, closed_form_state_derivative, spd_solve
from duhsls_jax.studies import scenarios


def _scaled_error(actual, expected):
    actual, expected = np.asarray(actual), np.asarray(expected)
    return np.max(np.abs(actual - expected)) / max(np.max(np.abs(expected)), 1.0)


def _batched(function):
    """`function` vmapped and jitted: one compile (evaluated op by op, the model's ops compile one by one)."""
    return jax.jit(jax.vmap(function))


@pytest.mark.parametrize("wind_speed", [None, 0.0, 7.5])
def test_closed_form_derivative_matches_autodiff_model(random_batch, params, wind_speed):
    states, controls = jnp.asarray(random_batch.states), jnp.asarray(random_batch.controls)
    fast = _batched(lambda x, u: closed_form_state_derivative(x, u, params, wind_speed))(states, controls)
    reference = _batched(lambda x, u: dj.state_derivative(x, u, params, wind_speed))(states, controls)
    assert _scaled_error(fast, reference) < 1e-12


@pytest.mark.parametrize("wind", [None, dj.constant_wind(7.5)])
def test_closed_form_control_curvature_matches_the_autodiff_model(random_batch, params, wind):
    # The closed form uses only the thrust terms (M and the drag do not depend on u).
    states, controls = jnp.asarray(random_batch.states[:20]), jnp.asarray(random_batch.controls[:20])
    costates = jnp.asarray(np.random.default_rng(6).uniform(-1e4, 1e4, (20, 14)))

    def curvature(form):
        field, model = ModelVectorField(form), dj.with_wind(params, wind)
        one = lambda x, u, c: field.control_curvature(x, u, 0.0, model, c)  # noqa: E731
        return _batched(one)(states, controls, costates)

    fast, reference = curvature("closed"), curvature("autodiff")
    assert np.max(np.abs(np.asarray(reference)[:, 2:])) > 1.0  # the thrust angles' curvature is not small
    assert _scaled_error(fast, reference) < 1e-11


@pytest.mark.parametrize("wind_speed", [None, 7.5])
def test_closed_form_jacobians_match_jacfwd_of_autodiff_model(random_batch, params, wind_speed):
    states, controls = jnp.asarray(random_batch.states[:50]), jnp.asarray(random_batch.controls[:50])
    f, A, B = _batched(lambda x, u: closed_form_jacobians(x, u, params, wind_speed))(states, controls)

    @jax.jit
    def reference(states, controls):
        field = lambda x, u: dj.state_derivative(x, u, params, wind_speed)  # noqa: E731
        return jax.vmap(field)(states, controls), jax.vmap(jax.jacfwd(field, (0, 1)))(states, controls)

    f_ref, (A_ref, B_ref) = reference(states, controls)
    assert _scaled_error(f, f_ref) < 1e-12
    assert _scaled_error(A, A_ref) < 1e-11
    assert _scaled_error(B, B_ref) < 1e-11


@pytest.mark.parametrize("method, substeps, wind", [
    ("rk4", 1, None), ("euler", 3, dj.constant_wind(5.0)),
    pytest.param("euler", 1, None, marks=pytest.mark.extended),
    pytest.param("rk4", 2, dj.sinusoidal_wind(), marks=pytest.mark.extended),
])
def test_step_jacobians_match_jacfwd_of_the_reference_step(random_batch, params, method, substeps, wind):
    states, controls = jnp.asarray(random_batch.states[:30]), jnp.asarray(random_batch.controls[:30])
    fast = Discretisation(ModelVectorField(), 0.05, method, substeps)
    reference = Discretisation(ModelVectorField(form="autodiff"), 0.05, method, substeps)
    times = 0.05 * jnp.arange(30.0)

    @jax.jit
    def both(states, controls, times, params):
        A, B = linearize(fast, states, controls, params)
        reference_jacobians = jax.vmap(jax.jacfwd(reference, argnums=(0, 1)), in_axes=(0, 0, 0, None))
        next_fast = jax.vmap(fast, in_axes=(0, 0, 0, None))(states, controls, times, params)
        next_ref = jax.vmap(reference, in_axes=(0, 0, 0, None))(states, controls, times, params)
        return (A, B), reference_jacobians(states, controls, times, params), next_fast, next_ref

    (A, B), (A_ref, B_ref), next_fast, next_ref = both(states, controls, times, dj.with_wind(params, wind))
    assert _scaled_error(A, A_ref) < 1e-11
    assert _scaled_error(B, B_ref) < 1e-11
    assert _scaled_error(next_fast, next_ref) < 1e-12


@pytest.mark.parametrize("chunk", [256, LINEARIZE_CHUNK])
def test_chunked_linearize_equals_one_vmap(params, chunk):
    # 600 steps: in chunks of 256, not a whole number of chunks (exercises the padding);
    # by default (1024) one chunk, no map.
    rng = np.random.default_rng(3)
    n = 600
    noise = 0.01 * jnp.asarray(rng.standard_normal((n + 1, 14)))
    states = jnp.asarray(scenarios.table4_state())[None] + noise
    controls = jnp.tile(dj.hover_control(params), (n, 1))
    step = dj.model_step(0.01)
    A, B = linearize(step, states, controls, params, chunk=chunk)
    times = 0.01 * jnp.arange(n, dtype=controls.dtype)
    A_ref, B_ref = jax.vmap(step.jacobians, in_axes=(0, 0, 0, None))(states[:n], controls, times, params)
    assert A.shape == (n, 14, 14) and B.shape == (n, 14, 4)
    # Equal up to the round-off of differently fused code.
    assert _scaled_error(A, A_ref) < 1e-14
    assert _scaled_error(B, B_ref) < 1e-14


def test_spd_solve_matches_linalg_solve_and_finite_differences():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((7, 7))
    M = jnp.asarray(X @ X.T + 7.0 * np.eye(7))
    b = jnp.asarray(rng.standard_normal(7))
    np.testing.assert_allclose(spd_solve(M, b), jnp.linalg.solve(M, b), rtol=1e-12)
    # Symmetric perturbations only: the solve reads the lower triangle.
    check_grads(lambda S, v: spd_solve(S + S.T, v), (0.5 * M, b), order=2, modes=["fwd", "rev"])


def test_unknown_form_is_refused():
    with pytest.raises(ValueError, match="form"):
        ModelVectorField(form="symbolic")


def test_closed_form_runs_in_float32(random_batch, params):
    states, controls = random_batch.states[:20], random_batch.controls[:20]
    f32 = jax.vmap(lambda x, u: closed_form_state_derivative(x, u, params))(
        jnp.asarray(states, jnp.float32), jnp.asarray(controls, jnp.float32)
    )
    f64 = jax.vmap(lambda x, u: closed_form_state_derivative(x, u, params))(
        jnp.asarray(states), jnp.asarray(controls)
    )
    assert f32.dtype == jnp.float32
    assert _scaled_error(f32, f64) < 1e-4


@pytest.mark.extended  # the solver on the reference model; the default run checks the Jacobians it uses
def test_solved_hover_matches_the_autodiff_reference_solver():
    problem = scenarios.scenario_problem("hover", duration=3.0, ts=0.05)
    fast = ilqr.ILQRConfig(ts=0.05, tolerance=1e-9, max_iterations=60)
    reference = ilqr.ILQRConfig(ts=0.05, tolerance=1e-9, max_iterations=60,
                                dynamics=Discretisation(ModelVectorField(form="autodiff"), 0.05, "rk4"))
    initial = ilqr.initial_guess(problem, "lqr", fast)
    a, b = ilqr.solve(problem, initial, fast), ilqr.solve(problem, initial, reference)
    assert ilqr.status_name(a.status) == ilqr.status_name(b.status) == "converged"
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-9)
    assert _scaled_error(a.controls, b.controls) < 1e-6
    assert _scaled_error(a.states, b.states) < 1e-6
    assert _scaled_error(a.gains, b.gains) < 1e-6
