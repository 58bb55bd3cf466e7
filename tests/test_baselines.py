"""The benchmark baselines: NumPy model against the JAX model, NumPy iLQR, CasADi + Ipopt."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import duhsls_jax as dj  # noqa: E402
from benchmarks.baselines import numpy_ilqr  # noqa: E402
from benchmarks.baselines.problem import cost, hover_problem  # noqa: E402

HORIZON = 50  # steps of Ts = 0.01 s: small enough for a fast test


def _random_points(count, seed=0):
    rng = np.random.default_rng(seed)
    scale = np.r_[10.0, 10.0, 0.6 * np.ones(5), 2.0, 2.0, np.ones(5)]
    states = rng.normal(size=(count, 14)) * scale
    controls = np.r_[5390.0, 5390.0, 0.0, 0.0] + rng.normal(size=(count, 4)) * np.r_[800.0, 800.0, 0.3, 0.3]
    return states, controls


@pytest.fixture(scope="module")
def problem():
    return hover_problem(HORIZON)


@pytest.fixture(scope="module")
def lqr_guess(problem):
    return numpy_ilqr.lqr_rollout(problem)


@pytest.fixture(scope="module")
def ilqr_result(problem, lqr_guess):
    return numpy_ilqr.ilqr(problem, lqr_guess[1])


def test_hover_problem_data(problem):
    np.testing.assert_allclose(problem.reference_control, [5390.0, 5390.0, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(problem.control_upper, [6500.0, 6500.0, np.radians(25), np.radians(25)])
    np.testing.assert_allclose(problem.control_lower, -problem.control_upper * np.r_[0, 0, 1, 1])
    np.testing.assert_allclose(problem.initial_state[:2], [5.0, 10.0])
    np.testing.assert_allclose(np.degrees(problem.initial_state[2:7]), [10, 10, -10, 5, -5])
    np.testing.assert_array_equal(problem.initial_state[7:], 0.0)
    np.testing.assert_array_equal(problem.F, problem.Q)
    # At the target with the hover control J = 0; one metre off in x_s costs 102 / 2 per state.
    at_target = np.tile(problem.target_state, (HORIZON + 1, 1))
    assert cost(at_target, np.tile(problem.reference_control, (HORIZON, 1)), problem) == 0.0
    one_metre = at_target.copy()
    one_metre[:, 0] += 1.0
    assert cost(one_metre, np.tile(problem.reference_control, (HORIZON, 1)), problem) == pytest.approx(
        0.5 * 102.0 * (HORIZON + 1)
    )


def test_numpy_model_matches_jax_model():
    params = dj.Params()
    states, controls = _random_points(6)
    for state, control in zip(states, controls):
        expected = np.asarray(dj.state_derivative(state, control, params))
        np.testing.assert_allclose(
            numpy_ilqr.numpy_state_derivative(state, control, params.to_dict()),
            expected,
            rtol=1e-10,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            numpy_ilqr.state_derivative_point(state, control, params.to_dict()),
            expected,
            rtol=1e-10,
            atol=1e-10,
        )
    batched = numpy_ilqr.numpy_state_derivative(states, controls, params.to_dict())
    np.testing.assert_allclose(
        batched,
        np.asarray(jax.vmap(dj.state_derivative, (0, 0, None))(states, controls, params)),
        rtol=1e-10,
        atol=1e-10,
    )


def _rk4_jacobians_from_jax(state, control, ts, params):
    """The exact Jacobians of one RK4 step by the chain rule through JAX Jacobians of the vector field."""
    jac = jax.jacfwd(dj.state_derivative, argnums=(0, 1))
    stage_state, d_state, d_control = state, np.eye(14, 18), np.eye(4, 18, 14)
    total_slope, d_total = 0.0, 0.0
    for weight, advance in ((1.0, 0.5), (2.0, 0.5), (2.0, 1.0), (1.0, None)):
        slope = np.asarray(dj.state_derivative(stage_state, control, params))
        f_x, f_u = (np.asarray(j) for j in jac(stage_state, control, params))
        d_slope = f_x @ d_state + f_u @ d_control  # (14, 18)
        total_slope, d_total = total_slope + weight * slope, d_total + weight * d_slope
        if advance is not None:
            stage_state = state + advance * ts * slope
            d_state = np.eye(14, 18) + advance * ts * d_slope
    d_next = np.eye(14, 18) + ts / 6.0 * d_total
    return state + ts / 6.0 * total_slope, d_next[:, :14], d_next[:, 14:]


def test_numpy_rk4_step_and_jacobians_match_jax(problem, lqr_guess):
    params = dj.Params()
    step = dj.model_step(problem.ts, "rk4")
    states, controls = lqr_guess
    for k in (0, HORIZON // 2):
        x, u = states[k], controls[k]
        np.testing.assert_allclose(
            numpy_ilqr.rk4_step(x, u, problem.ts, problem.params),
            np.asarray(step(x, u, 0.0, params)),
            rtol=1e-12,
            atol=1e-12,
        )
        x_next, A_exact, B_exact = _rk4_jacobians_from_jax(x, u, problem.ts, params)
        np.testing.assert_allclose(x_next, states[k + 1], rtol=1e-12, atol=1e-12)
        A, B = numpy_ilqr.step_jacobians(x, u, problem)
        np.testing.assert_allclose(A, A_exact, rtol=0, atol=1e-8 * np.max(np.abs(A_exact)))
        np.testing.assert_allclose(B, B_exact, rtol=0, atol=1e-8 * np.max(np.abs(B_exact)))


def test_lqr_gain_stabilises_the_hover(problem):
    K, P = numpy_ilqr.lqr_gain(problem)
    A, B = numpy_ilqr.step_jacobians(problem.target_state, problem.reference_control, problem)
    assert np.max(np.abs(np.linalg.eigvals(A))) > 1.0  # the open-loop hover is unstable
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0
    np.testing.assert_allclose(P, P.T, rtol=1e-12)


def test_ilqr_decreases_cost_monotonically(problem, lqr_guess, ilqr_result):
    r = ilqr_result
    assert r.converged and r.status == "converged"
    assert r.cost_history[0] == pytest.approx(cost(*lqr_guess, problem), rel=1e-12)
    assert np.all(np.diff(r.cost_history) < 0)
    assert r.cost < 0.9 * r.cost_history[0]
    assert r.cost == r.cost_history[-1] == pytest.approx(cost(r.states, r.controls, problem), rel=1e-12)
    assert np.all(r.controls >= problem.control_lower) and np.all(r.controls <= problem.control_upper)
    np.testing.assert_allclose(r.states, numpy_ilqr.rollout(problem.initial_state, r.controls, problem))
    assert r.jacobian_time.shape == r.backward_time.shape == r.forward_time.shape == (r.iterations,)


def test_casadi_model_matches_numpy_model(problem):
    pytest.importorskip("casadi")
    from benchmarks.baselines.casadi_ipopt import casadi_state_derivative

    f, step = casadi_state_derivative(problem.params, problem.ts)
    states, controls = _random_points(4, seed=1)
    for state, control in zip(states, controls):
        np.testing.assert_allclose(
            np.asarray(f(state, control)).ravel(),
            numpy_ilqr.numpy_state_derivative(state, control, problem.params),
            rtol=1e-10,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            np.asarray(step(state, control)).ravel(),
            numpy_ilqr.rk4_step(state, control, problem.ts, problem.params),
            rtol=1e-10,
            atol=1e-10,
        )


def test_casadi_ipopt_agrees_with_numpy_ilqr(problem, lqr_guess, ilqr_result):
    pytest.importorskip("casadi")
    from benchmarks.baselines.casadi_ipopt import solve_casadi_ipopt

    r = solve_casadi_ipopt(problem, lqr_guess[1])
    assert r.success and r.return_status == "Solve_Succeeded"
    assert r.max_defect < 1e-8
    assert r.nlp_objective == pytest.approx(r.cost, rel=1e-9)
    assert np.all(r.controls >= problem.control_lower - 1e-8) and np.all(
        r.controls <= problem.control_upper + 1e-8
    )
    # Measured at N = 50: Ipopt 464267.1, the clipping iLQR 464417.6 (0.03 % above).
    # Ipopt treats the limits exactly, so it should not be worse; the tolerance is 0.1 %.
    assert r.cost <= ilqr_result.cost * (1 + 1e-9)
    assert (ilqr_result.cost - r.cost) / r.cost < 1e-3
