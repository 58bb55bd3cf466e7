"""iLQR: exactness on LQ problems, optimality, monotone cost, limits, batching, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.control import ilqr
from duhsls_jax.control.cost import CostWeights, total_cost
from duhsls_jax.model.discretisation import rollout
from duhsls_jax.model.simulation import simulate
from duhsls_jax.studies import scenarios

# A short hover problem keeps compilation fast: 5 s at Ts = 0.05 s (100 steps).
SHORT = dict(duration=5.0, ts=0.05)


@dataclasses.dataclass(frozen=True)
class LinearStep:
    """x_{k+1} = A x + B u, with (A, B) passed as the problem's params."""

    dt: float = 1.0

    def __call__(self, state, control, t, params):
        A, B = params
        return A @ state + B @ control


def _lq_problem(seed=0, n=4, m=2, steps=8):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, m))
    Qh = rng.standard_normal((n, n))
    Q = Qh @ Qh.T + 0.1 * np.eye(n)
    Rh = rng.standard_normal((m, m))
    R = Rh @ Rh.T + 0.5 * np.eye(m)
    F = 2.0 * Q
    x0 = rng.standard_normal(n)
    reference = rng.standard_normal((steps + 1, n))
    control_ref = rng.standard_normal((steps, m))
    big = np.full(m, np.inf)
    problem = ilqr.ILQRProblem(
        jnp.asarray(x0),
        jnp.asarray(reference),
        jnp.asarray(control_ref),
        CostWeights(jnp.asarray(Q), jnp.asarray(R), jnp.asarray(F)),
        (jnp.asarray(A), jnp.asarray(B)),
        jnp.asarray(-big),
        jnp.asarray(big),
    )
    return problem, (A, B, Q, R, F, x0, reference, control_ref)


def _kkt_solution(A, B, Q, R, F, x0, reference, control_ref):
    """Dense KKT solve in NumPy.

    Variables [x_1..x_N, u_0..u_{N-1}], multipliers for x_{k+1} = A x_k + B u_k.
    """
    steps, m = control_ref.shape
    n = x0.size
    nx, nu = steps * n, steps * m
    H = np.zeros((nx + nu, nx + nu))
    g = np.zeros(nx + nu)
    for k in range(1, steps + 1):
        W = F if k == steps else Q
        sl = slice((k - 1) * n, k * n)
        H[sl, sl] = W
        g[sl] = -W @ reference[k]
    for k in range(steps):
        sl = slice(nx + k * m, nx + (k + 1) * m)
        H[sl, sl] = R
        g[sl] = -R @ control_ref[k]
    C = np.zeros((nx, nx + nu))
    d = np.zeros(nx)
    for k in range(steps):
        rows = slice(k * n, (k + 1) * n)
        C[rows, k * n : (k + 1) * n] = np.eye(n)  # x_{k+1}
        if k > 0:
            C[rows, (k - 1) * n : k * n] = -A
        C[rows, nx + k * m : nx + (k + 1) * m] = -B
        d[rows] = A @ x0 if k == 0 else 0.0
    kkt = np.block([[H, C.T], [C, np.zeros((nx, nx))]])
    z = np.linalg.solve(kkt, np.concatenate([-g, d]))
    states = np.vstack([x0, z[:nx].reshape(steps, n)])
    return states, z[nx : nx + nu].reshape(steps, m)


@pytest.mark.parametrize("seed", [0, 1])
def test_one_iteration_solves_lq_problem_exactly(seed):
    problem, data = _lq_problem(seed)
    expected_states, expected_controls = _kkt_solution(*data)
    config = ilqr.ILQRConfig(dynamics=LinearStep(), max_iterations=1)
    solution = ilqr.solve(problem, jnp.zeros_like(problem.control_ref), config)
    np.testing.assert_allclose(solution.states, expected_states, atol=1e-8)
    np.testing.assert_allclose(solution.controls, expected_controls, atol=1e-8)
    assert int(solution.iterations) == 1


def test_lq_problem_reports_converged_at_the_optimum():
    problem, _ = _lq_problem(2)
    solution = ilqr.solve(
        problem, jnp.zeros_like(problem.control_ref), ilqr.ILQRConfig(dynamics=LinearStep())
    )
    assert ilqr.status_name(solution.status) == "converged"
    # The first step reaches the optimum; a second one may only shave round-off.
    assert int(solution.iterations) <= 2
    np.testing.assert_allclose(solution.cost_history[1], solution.cost, rtol=1e-12)


@pytest.fixture(scope="module")
def hover_solution():
    problem = scenarios.scenario_problem("hover", **SHORT)
    config = ilqr.ILQRConfig(ts=SHORT["ts"], tolerance=1e-9, max_iterations=100)
    initial = ilqr.initial_guess(problem, "lqr", config)
    return problem, config, initial, ilqr.solve(problem, initial, config)


@pytest.mark.slow
def test_cost_never_increases_and_solution_is_first_order_optimal(hover_solution):
    problem, config, initial, solution = hover_solution
    history = np.asarray(solution.cost_history)
    assert np.all(np.diff(history) <= 1e-9 * history[0])
    assert float(solution.cost) < float(history[0])
    assert ilqr.status_name(solution.status) == "converged", ilqr.status_name(solution.status)

    def cost_of(controls):
        states = dj.rollout(config.step, problem.initial_state, controls, problem.params)
        return total_cost(states, controls, problem.reference, problem.control_ref, problem.weights)

    low, high = problem.control_lower[None], problem.control_upper[None]  # (1, 4) against (N, 4)
    at_limit = (solution.controls <= low + 1e-9) | (solution.controls >= high - 1e-9)

    def free_gradient_norm(controls):
        grad = np.asarray(jax.grad(cost_of)(controls))
        free = ~np.asarray((controls <= low + 1e-9) | (controls >= high - 1e-9))
        # Scale each channel by its typical size so thrust and angle gradients compare.
        scale = np.array([[1000.0, 1000.0, 0.1, 0.1]])
        return np.linalg.norm(np.where(free, grad * scale, 0.0))

    initial_norm = free_gradient_norm(jnp.clip(initial.controls, low, high))
    final_norm = free_gradient_norm(solution.controls)
    # Tolerance: the free-channel gradient drops by at least 1e4 from the LQR guess.
    assert final_norm < 1e-4 * initial_norm, (final_norm, initial_norm)
    # Channels at a limit push outwards (KKT sign condition).
    grad = np.asarray(jax.grad(cost_of)(solution.controls))
    lower_active = np.asarray(solution.controls <= low + 1e-9)
    upper_active = np.asarray(solution.controls >= high - 1e-9)
    assert np.all(grad[lower_active] >= -1e-6 * np.abs(grad).max())
    assert np.all(grad[upper_active] <= 1e-6 * np.abs(grad).max())
    assert np.any(at_limit), "the test is meant to exercise active limits"


@pytest.mark.slow
def test_limits_hold_and_saturated_channels_have_no_feedback(hover_solution):
    problem, _, _, solution = hover_solution
    controls, gains = np.asarray(solution.controls), np.asarray(solution.gains)
    low, high = np.asarray(problem.control_lower), np.asarray(problem.control_upper)
    assert np.all(controls >= low - 1e-12) and np.all(controls <= high + 1e-12)
    saturated = (controls <= low + 1e-9) | (controls >= high - 1e-9)
    assert saturated.any()
    np.testing.assert_array_equal(gains[saturated], 0.0)
    # A robust solution is a rollout of its controls (its reported defect is 0 by construction).
    _, config, _, _ = hover_solution
    replay = rollout(config.step, problem.initial_state, solution.controls, problem.params)
    np.testing.assert_allclose(replay, solution.states, rtol=0, atol=1e-9)
    assert float(solution.defect) == 0.0


@pytest.fixture(scope="module")
def settled_hover():
    """20 s at Ts = 0.05 s (RK4): long enough for the load to settle at (15, 5) m.

    Solved with the warm-started line search (default) and the classical one.
    """
    problem = scenarios.scenario_problem("hover", duration=20.0, ts=0.05)
    config = ilqr.ILQRConfig(ts=0.05, tolerance=1e-7, max_iterations=80)
    initial = ilqr.initial_guess(problem, "lqr", config)
    classical = dataclasses.replace(config, line_search_warm_start=False)
    return problem, ilqr.solve(problem, initial, config), ilqr.solve(problem, initial, classical)


@pytest.mark.slow
def test_hover_problem_converges_near_the_command(settled_hover):
    _, solution, _ = settled_hover
    assert ilqr.status_name(solution.status) == "converged"
    terminal = np.asarray(solution.states[-1])
    error = np.hypot(terminal[0] - 15.0, terminal[1] - 5.0)
    assert error < 0.05, error  # measured: see README (about 1e-3 m)


@pytest.mark.slow
def test_warm_started_line_search_reaches_the_same_optimum(settled_hover):
    # Here alpha = 1 is accepted throughout, so both spend one rollout per iteration; at
    # N = 5000, Ts = 0.01 s the classical schedule needs 4 (benchmarks: solve section).
    _, warm, classical = settled_hover
    assert ilqr.status_name(classical.status) == "converged"
    # Both stop on a relative decrease below 1e-7 per iteration of a linearly converging solve.
    np.testing.assert_allclose(warm.cost, classical.cost, rtol=1e-5)
    np.testing.assert_allclose(warm.states[-1, :2], classical.states[-1, :2], atol=1e-2)
    assert int(warm.iterations) <= int(warm.rollouts) <= int(classical.rollouts)


@pytest.fixture(scope="module")
def overshooting_hover():
    """8 s of hover at Ts = 0.01 s (800 steps), where the full Gauss-Newton step overshoots.

    Solved by the paper's Gauss-Newton iLQR with its Step 5 stop, the same with the
    stationarity check, and the default (curvature and check).
    """
    problem = scenarios.scenario_problem("hover", duration=8.0, ts=0.01)
    default = ilqr.ILQRConfig(ts=0.01, max_iterations=100)
    checked = dataclasses.replace(default, control_curvature=False)
    configs = {"gauss_newton": dataclasses.replace(checked, stationarity_check=False),
               "checked": checked, "default": default}
    initial = ilqr.initial_guess(problem, "lqr", default)
    return problem, initial, {name: ilqr.solve(problem, initial, c) for name, c in configs.items()}


@pytest.mark.extended  # ten solves at N = 800; the default run checks the default's optimality
def test_control_curvature_converges_in_fewer_iterations_to_a_stationary_point(overshooting_hover):
    # Round-off picks between nearby local optima here (the open loop is unstable): moving the
    # start by 1e-9 m, 8 times, gave Gauss-Newton 33-50 iterations, 47-75 rollouts and a free
    # gradient of 1.2e-2 to 7.0e-2 of the guess's; the default 21-29, 25-36 and 2.9e-4 to 4.8e-3
    # (any change in the order of the sums moves a single solve around inside those ranges).
    # Costs (8 starts, each method, with the linearisation chunked and not): 3.0216e6 to 3.0239e6
    # (a spread of 7.7e-4), the median of the first five 1e-5 and 3.4e-5 apart between the two
    # methods, in either direction. So the properties are held over five such starts:
    # medians, every solve converged, and the default's cost not above Gauss-Newton's by more
    # than 1e-4 (a stop short of the optimum is larger: Gauss-Newton's Step-5 stop alone ended
    # 1.4e-3 above the default at N = 1000).
    problem, initial, _ = overshooting_hover
    default = ilqr.ILQRConfig(ts=0.01, max_iterations=100)
    gauss_newton = dataclasses.replace(default, control_curvature=False, stationarity_check=False)
    configs = {"default": default, "gauss_newton": gauss_newton}
    step, low, high = dj.model_step(0.01), problem.control_lower[None], problem.control_upper[None]

    @jax.jit
    def free_gradient_norm(controls, problem):
        def cost_of(c):
            states = dj.rollout(step, problem.initial_state, c, problem.params)
            return total_cost(states, c, problem.reference, problem.control_ref, problem.weights)

        free = (controls > low + 1e-9) & (controls < high - 1e-9)
        scale = jnp.array([[1000.0, 1000.0, 0.1, 0.1]])  # thrust and angle gradients on one footing
        return jnp.linalg.norm(jnp.where(free, jax.grad(cost_of)(controls) * scale, 0.0))

    start = free_gradient_norm(jnp.clip(initial.controls, low, high), problem)
    runs = {name: [] for name in configs}
    for i in range(5):
        moved = problem._replace(initial_state=problem.initial_state.at[0].add(i * 1e-9))
        for name, config in configs.items():
            solution = ilqr.solve(moved, initial, config)
            assert ilqr.status_name(solution.status) == "converged"
            runs[name].append((int(solution.iterations), int(solution.rollouts), float(solution.cost),
                               float(free_gradient_norm(solution.controls, moved) / start)))
            if name == "default" and i == 0:  # the limits hold, and the trajectory is a rollout
                assert np.all(solution.controls >= low - 1e-12) and np.all(solution.controls <= high + 1e-12)
                replay = rollout(step, moved.initial_state, solution.controls, moved.params)
                np.testing.assert_allclose(replay, solution.states, rtol=0, atol=1e-9)
    default_runs, gauss_newton_runs = (np.median(np.array(runs[name]), axis=0) for name in configs)
    assert default_runs[0] <= 0.7 * gauss_newton_runs[0]  # iterations
    assert default_runs[1] <= 0.7 * gauss_newton_runs[1]  # rollouts
    assert default_runs[2] <= gauss_newton_runs[2] * (1 + 1e-4), (default_runs[2], gauss_newton_runs[2])
    assert default_runs[3] < 3e-3  # first-order optimality: the free gradient fell 300x at least
    assert gauss_newton_runs[3] > 5 * default_runs[3]


@pytest.mark.extended
def test_stationarity_check_does_not_stop_on_a_short_step(overshooting_hover):
    # Gauss-Newton's accepted alpha settles at 1/8 here: its decrease per iteration falls below
    # the tolerance while the model still predicts more (at N = 5000, 60x). Measured: 48 -> 63
    # iterations.
    _, _, solutions = overshooting_hover
    gauss_newton, checked = solutions["gauss_newton"], solutions["checked"]
    assert int(checked.iterations) >= int(gauss_newton.iterations) + 5
    assert float(checked.cost) < float(gauss_newton.cost)


@pytest.mark.slow
def test_vmapped_batch_equals_one_by_one():
    config = ilqr.ILQRConfig(ts=SHORT["ts"], max_iterations=5)
    masses = [240.0, 300.0, 380.0]
    problems = [scenarios.scenario_problem("hover", params=dj.Params(m3=m), **SHORT) for m in masses]
    initial = [ilqr.initial_guess(p, "hover", config) for p in problems]
    singles = [ilqr.solve(p, u, config) for p, u in zip(problems, initial)]
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731
    batch = jax.vmap(lambda p, u: ilqr.solve(p, u, config))(stack(problems), stack(initial))
    for i, single in enumerate(singles):
        np.testing.assert_allclose(batch.controls[i], single.controls, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(batch.cost[i], single.cost, rtol=1e-10)
        assert int(batch.status[i]) == int(single.status)
        assert int(batch.iterations[i]) == int(single.iterations)


def test_bad_problems_are_refused():
    problem = scenarios.scenario_problem("hover", **SHORT)
    guess = jnp.tile(dj.hover_control(dj.Params()), (problem.control_ref.shape[0], 1))
    with pytest.raises(ValueError, match=r"initial_state\[3\]"):
        ilqr.solve(problem._replace(initial_state=problem.initial_state.at[3].set(jnp.nan)), guess)
    bad_q = problem.weights.Q.at[0, 0].set(-1.0)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        ilqr.solve(problem._replace(weights=problem.weights._replace(Q=bad_q)), guess)
    with pytest.raises(ValueError, match="R must be positive definite"):
        ilqr.solve(problem._replace(weights=problem.weights._replace(R=jnp.zeros((4, 4)))), guess)
    with pytest.raises(ValueError, match=r"must have shape \(100, 14\), got \(101, 14\)"):
        ilqr.solve(problem, guess[:-1])
    closed = ilqr.initial_guess(problem, "lqr", ilqr.ILQRConfig(ts=SHORT["ts"]))
    with pytest.raises(ValueError, match=r"guess states must have shape \(101, 14\), got \(100, 14\)"):
        ilqr.solve(problem, closed._replace(states=closed.states[:-1]))
    with pytest.raises(ValueError, match=r"initial guess gains\[7, 2, 5\]"):
        ilqr.solve(problem, closed._replace(gains=closed.gains.at[7, 2, 5].set(jnp.nan)))
    with pytest.raises(ValueError, match="variant"):
        ilqr.ILQRConfig(variant="fast")
    with pytest.raises(ValueError, match=r"curvature_after = 0.0 must be > 0"):
        ilqr.ILQRConfig(curvature_after=0.0)
    with pytest.raises(ValueError, match=r"linearize_chunk = 0 must be a whole number >= 1"):
        ilqr.ILQRConfig(linearize_chunk=0)
    with pytest.raises(ValueError, match=r"ts = 0.0 s must be > 0"):
        scenarios.scenario_problem("hover", duration=1.0, ts=0.0)


def test_lqr_guess_start_stays_on_the_closed_loop_under_round_off():
    """The open-loop model is unstable: replaying the LQR closed loop's controls open-loop departs from it.

    50 s at Ts = 0.05 s: a relative 1e-12 change of the controls takes the
    open-loop replay's cost from 6.6e5 to about 1.6e10 (the load tumbles);
    the `InitialGuess` keeps the LQR gains, so its rollout stays on the closed
    loop it came from.
    """
    config = ilqr.ILQRConfig(ts=0.05)
    problem = scenarios.scenario_problem("hover", duration=50.0, ts=0.05)
    guess = ilqr.initial_guess(problem, "lqr", config)
    run = simulate(dj.lqr.lqr_policy(dj.lqr.design_lqr(config.step, problem.reference, problem.control_ref,
                                                       problem.weights, problem.params, dj.hover_state(),
                                                       dj.hover_control(problem.params))),
                   problem.initial_state, problem.params, steps=1000, dt=0.05)
    np.testing.assert_array_equal(guess.states, run.states)
    np.testing.assert_array_equal(guess.controls, run.controls)
    closed_loop_cost = float(total_cost(run.states, run.controls, problem.reference, problem.control_ref,
                                        problem.weights))
    start = jax.jit(lambda g: ilqr.initial_loop(problem, g, config).cost)
    moved = guess._replace(controls=guess.controls * (1.0 + 1e-12))
    assert float(start(guess)) == pytest.approx(closed_loop_cost, rel=1e-9)
    assert float(start(moved)) == pytest.approx(closed_loop_cost, rel=1e-6)
    assert float(start(moved.controls)) > 10.0 * closed_loop_cost  # the bare controls, replayed open-loop


def test_numerical_divergence_ends_with_status_not_exception():
    problem = scenarios.scenario_problem("hover", **SHORT)
    exploding = problem.initial_state.at[10].set(1e200)  # an absurd cable rate overflows the rollout
    guess = jnp.tile(dj.hover_control(dj.Params()), (problem.control_ref.shape[0], 1))
    solution = ilqr.solve(problem._replace(initial_state=exploding), guess, ilqr.ILQRConfig(ts=SHORT["ts"]))
    assert ilqr.status_name(solution.status) == "diverged"


@pytest.mark.slow
def test_paper_variant_runs_and_reports_its_defect():
    problem = scenarios.scenario_problem("hover", **SHORT)
    config = ilqr.ILQRConfig(ts=SHORT["ts"], variant="paper", max_iterations=3)
    initial = ilqr.initial_guess(problem, "lqr", config)
    solution = ilqr.solve(problem, initial, config)
    assert solution.solver_status in set(ilqr.SolverStatus)
    assert int(solution.iterations) >= 1
    # The linearly propagated states are not a rollout of the controls.
    assert float(solution.defect) > 0.0


def test_online_policy_reproduces_the_optimal_trajectory_on_the_nominal_plant(hover_solution):
    problem, config, _, solution = hover_solution
    steps = problem.control_ref.shape[0]
    run = simulate(
        ilqr.ilqr_policy(solution), problem.initial_state, problem.params, steps=steps, dt=config.ts
    )
    np.testing.assert_allclose(run.states, solution.states, atol=1e-8)


def test_warm_start_from_a_solution_starts_on_it_and_stays(hover_solution):
    """InitialGuess.from_solution rolls the online law out: the start is the optimum, already converged."""
    problem, config, _, solution = hover_solution
    warm = ilqr.solve(problem, ilqr.InitialGuess.from_solution(solution), config)
    assert float(warm.cost_history[0]) == pytest.approx(float(solution.cost), rel=1e-12)
    assert ilqr.status_name(warm.status) == "converged"
    assert int(warm.iterations) <= 1
    assert float(warm.cost) <= float(solution.cost) * (1 + 1e-12)
