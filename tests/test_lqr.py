"""The Riccati recursion (NumPy reference, bounds, failure flag, one CPU kernel), matmul, design_lqr."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import count_traces

import duhsls_jax as dj
from duhsls_jax.control import ilqr
from duhsls_jax.control.cost import CostWeights
from duhsls_jax.control.lqr import design_lqr, riccati_backward
from duhsls_jax.linalg import matmul
from duhsls_jax.studies import scenarios

N_STEPS, N_STATES, N_CONTROLS = 6, 5, 3


def _random_lq(seed):
    rng = np.random.default_rng(seed)
    A = np.eye(N_STATES) + 0.2 * rng.standard_normal((N_STEPS, N_STATES, N_STATES))
    B = rng.standard_normal((N_STEPS, N_STATES, N_CONTROLS))
    Qh, Rh = rng.standard_normal((2, N_STATES, N_STATES))
    weights = CostWeights(jnp.asarray(Qh @ Qh.T + 0.1 * np.eye(N_STATES)),
                          jnp.asarray(Rh[:N_CONTROLS, :N_CONTROLS] @ Rh[:N_CONTROLS, :N_CONTROLS].T
                                      + 0.5 * np.eye(N_CONTROLS)),
                          jnp.asarray(2.0 * (Qh @ Qh.T) + np.eye(N_STATES)))
    lx = rng.standard_normal((N_STEPS, N_STATES))
    lu = rng.standard_normal((N_STEPS, N_CONTROLS))
    terminal = rng.standard_normal(N_STATES)
    return A, B, lx, lu, weights, terminal


def _numpy_recursion(A, B, lx, lu, weights, terminal, mu, curvature=None):
    """The textbook unconstrained recursion, one step at a time (lqr module doc).

    `curvature` (N, m) is added to R at each step. Returns K, k, the expected
    decrease's two sums and V_x at steps 1..N.
    """
    Q, R, _ = (np.asarray(w) for w in weights)
    curvature = np.zeros((N_STEPS, N_CONTROLS)) if curvature is None else curvature
    Vx, Vxx = terminal, np.asarray(weights.F)
    K, k, linear, quadratic, value_gradient = [], [], 0.0, 0.0, []
    for t in reversed(range(N_STEPS)):
        value_gradient.insert(0, Vx)
        R_t = R + np.diag(curvature[t])
        Qx, Qu = lx[t] + A[t].T @ Vx, lu[t] + B[t].T @ Vx
        Qxx, Quu, Qux = Q + A[t].T @ Vxx @ A[t], R_t + B[t].T @ Vxx @ B[t], B[t].T @ Vxx @ A[t]
        Quu_reg = Quu + mu * np.eye(N_CONTROLS)
        K_t, k_t = -np.linalg.solve(Quu_reg, Qux), -np.linalg.solve(Quu_reg, Qu)
        Vx = Qx + K_t.T @ Quu @ k_t + K_t.T @ Qu + Qux.T @ k_t
        Vxx = Qxx + K_t.T @ Quu @ K_t + K_t.T @ Qux + Qux.T @ K_t
        K.insert(0, K_t), k.insert(0, k_t)
        linear += k_t @ Qu
        quadratic += 0.5 * k_t @ Quu @ k_t
    return np.array(K), np.array(k), linear, quadratic, np.array(value_gradient)


@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_backward_pass_matches_numpy_recursion(mu):
    A, B, lx, lu, weights, terminal = _random_lq(0)
    K, k, linear, quadratic, _ = _numpy_recursion(A, B, lx, lu, weights, terminal, mu)
    back = riccati_backward(*map(jnp.asarray, (A, B, lx, lu)), weights, jnp.asarray(terminal),
                            jnp.asarray(mu))
    np.testing.assert_allclose(back.K, K, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(back.k, k, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose([back.expected_linear, back.expected_quadratic], [linear, quadratic],
                               rtol=1e-9)
    assert bool(back.success) and back.value_gradient is None
    # Bounds that no k reaches leave every step on the unconstrained path.
    wide = jnp.full((N_STEPS, N_CONTROLS), 1e6)
    bounded = riccati_backward(*map(jnp.asarray, (A, B, lx, lu)), weights, jnp.asarray(terminal),
                               jnp.asarray(mu), -wide, wide)
    np.testing.assert_allclose(bounded.K, K, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(bounded.k, k, rtol=1e-9, atol=1e-12)


def test_control_curvature_is_a_per_step_control_weight_and_value_gradients_are_returned():
    A, B, lx, lu, weights, terminal = _random_lq(3)
    curvature = np.random.default_rng(4).uniform(0.0, 3.0, (N_STEPS, N_CONTROLS))
    K, k, linear, quadratic, value_gradient = _numpy_recursion(A, B, lx, lu, weights, terminal, 0.1,
                                                               curvature)
    plain = _numpy_recursion(A, B, lx, lu, weights, terminal, 0.1)
    assert np.max(np.abs(plain[0] - K)) > 1e-3  # the curvature matters at this size
    wide = jnp.full((N_STEPS, N_CONTROLS), 1e6)
    for bounds in ((None, None), (-wide, wide)):
        back = riccati_backward(*map(jnp.asarray, (A, B, lx, lu)), weights, jnp.asarray(terminal),
                                jnp.asarray(0.1), *bounds, control_curvature=jnp.asarray(curvature))
        np.testing.assert_allclose(back.K, K, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(back.k, k, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose([back.expected_linear, back.expected_quadratic], [linear, quadratic],
                                   rtol=1e-9)
        np.testing.assert_allclose(back.value_gradient, value_gradient, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(back.value_gradient[-1], terminal)


def test_active_bounds_clamp_k_and_zero_the_rows_of_K():
    A, B, lx, lu, weights, terminal = _random_lq(1)
    args = (*map(jnp.asarray, (A, B, 50.0 * lx, 50.0 * lu)), weights, jnp.asarray(terminal), jnp.asarray(0.0))
    free = riccati_backward(*args)
    limit = 0.5 * float(np.max(np.abs(free.k)))
    bound = jnp.full((N_STEPS, N_CONTROLS), limit)
    back = riccati_backward(*args, -bound, bound)
    assert bool(back.success)
    assert np.all(np.abs(back.k) <= limit * (1 + 1e-12))
    clamped = np.isclose(np.abs(back.k), limit, rtol=1e-9)
    assert clamped.any()
    np.testing.assert_array_equal(np.asarray(back.K)[clamped], 0.0)


def test_indefinite_control_hessian_is_reported_and_regularisation_recovers():
    A, B, lx, lu, weights, terminal = _random_lq(2)
    indefinite = weights._replace(R=-weights.R)  # with B = 0, Q_uu = -R
    args = (*map(jnp.asarray, (A, 0.0 * B, lx, lu)), indefinite, jnp.asarray(terminal))
    wide = jnp.full((N_STEPS, N_CONTROLS), 1e6)
    shift = 2.0 * float(np.max(np.linalg.eigvalsh(np.asarray(weights.R))))
    for bounds in ((), (-wide, wide)):
        assert not bool(riccati_backward(*args, jnp.asarray(0.0), *bounds).success)
        recovered = riccati_backward(*args, jnp.asarray(shift), *bounds)
        assert bool(recovered.success) and np.all(np.isfinite(recovered.K))


def test_matmul_equals_the_library_product_batched_and_differentiated():
    rng = np.random.default_rng(5)
    a, b = jnp.asarray(rng.standard_normal((3, 7, 14))), jnp.asarray(rng.standard_normal((3, 14, 18)))
    np.testing.assert_allclose(matmul(a, b), a @ b, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(jax.vmap(matmul)(a, b), a @ b, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(jax.grad(lambda x: jnp.sum(jnp.sin(matmul(x, b))))(a),
                               jax.grad(lambda x: jnp.sum(jnp.sin(x @ b)))(a), rtol=1e-12, atol=1e-13)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA's CPU loop hoisting")
def test_backward_scan_compiles_into_one_cpu_kernel():
    # Any library call in the step (a dot of two matrices, a YNNPACK fusion) makes XLA run the
    # scan as ~40 kernels per step, dispatch-bound (measured 2.5x slower at N = 5000, README).
    # XLA marks a loop it compiles as one kernel with the `xla_cpu_small_call` attribute.
    A, B, lx, lu, weights, terminal = _random_lq(1)
    bound = jnp.full((N_STEPS, N_CONTROLS), 0.1)
    args = (*map(jnp.asarray, (A, B, lx, lu)), weights, jnp.asarray(terminal), jnp.asarray(0.0),
            -bound, bound)
    text = jax.jit(riccati_backward).lower(*args).compile().as_text()
    hoisted = [line for line in text.splitlines() if 'xla_cpu_small_call="true"' in line]
    gains = f"[{N_STEPS},{N_CONTROLS},{N_STATES + 1}]"  # the scan's [k | K] output: the outer loop
    assert any(gains in line for line in hoisted), hoisted


def test_design_lqr_is_compiled_once_per_model_and_equals_its_eager_evaluation():
    problem = scenarios.scenario_problem("hover", duration=0.3, ts=0.1)
    args = (problem.reference, problem.control_ref, problem.weights, problem.params, dj.hover_state(),
            dj.hover_control(problem.params))
    first = design_lqr(ilqr.ILQRConfig(ts=0.1).step, *args)
    with count_traces() as traces:
        again = design_lqr(ilqr.ILQRConfig(ts=0.1).step, *args)  # an equal step, another object: no retrace
    assert traces() == 0
    np.testing.assert_array_equal(again.K, first.K)
    with jax.disable_jit():
        eager = design_lqr(ilqr.ILQRConfig(ts=0.1).step, *args)
    np.testing.assert_allclose(first.K, eager.K, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(first.k, eager.k, rtol=1e-10, atol=1e-12)
