"""The receding-horizon iLQR: stateful controllers in `simulate`, re-plans, the estimator, fallbacks."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.control import ilqr, mpc
from duhsls_jax.model.geometry import POSITION
from duhsls_jax.model.simulation import simulate
from duhsls_jax.model.wind import constant_wind, with_wind
from duhsls_jax.studies import scenarios

TS = 0.05
HORIZON = 8
# Solved to convergence at every re-plan: the receding horizon is then a full solve from each state.
EXACT = mpc.MPCConfig(horizon=HORIZON, replan_interval=1, iterations=100, warmup_iterations=100,
                      estimate_wind=False, solver=ilqr.ILQRConfig(ts=TS, tolerance=1e-10))
FULL = dataclasses.replace(EXACT.solver, max_iterations=200)  # the full solves compared with it
# The real-time iteration of the studies, small.
RTI = mpc.MPCConfig(horizon=HORIZON, replan_interval=2, iterations=1, warmup_iterations=20,
                    estimate_wind=False, solver=ilqr.ILQRConfig(ts=TS))
OFF = dict(mass_variance=0.0, mass_drift=0.0, wind_variance=0.0, wind_drift=0.0)


def _problem(duration, initial_state=None):
    return scenarios.scenario_problem("hover", duration=duration, ts=TS, initial_state=initial_state)


class _Counter(NamedTuple):
    """A stateful controller that counts its samples and commands the hover control."""

    hover: jnp.ndarray

    def init(self, measurement):
        return jnp.zeros((), jnp.int32)

    def step(self, count, k, t, measurement):
        return self.hover, count + 1

    def record(self, count):
        return count


def test_a_stateful_controller_carries_its_state_and_records_every_sample():
    params = dj.Params()
    start = dj.hover_state(15.0, 5.0)
    run = simulate(_Counter(dj.hover_control(params)), start, params, steps=5, dt=TS)
    np.testing.assert_array_equal(run.controller_outputs, np.arange(1, 6))
    np.testing.assert_allclose(run.states[-1], start, atol=1e-9)
    policy = simulate(jax.tree_util.Partial(lambda u, k, t, x: u, dj.hover_control(params)), start, params,
                      steps=5, dt=TS)
    assert policy.controller_outputs == ()
    np.testing.assert_array_equal(policy.states, run.states)


def _near_command():
    return dj.hover_state(14.0, 6.0).at[dj.State.EPS].set(0.05).at[dj.State.THETA1].set(0.05)


def _window(problem, k, state, terminal, horizon=HORIZON):
    """The problem of a plan made at sample k from `state`: the flight's reference from k, F = terminal."""
    return problem._replace(initial_state=state, reference=problem.reference[k:k + horizon + 1],
                            control_ref=problem.control_ref[k:k + horizon],
                            weights=problem.weights._replace(F=terminal))


def _full_solve(problem, guess="lqr"):
    guess = ilqr.initial_guess(problem, guess, FULL) if isinstance(guess, str) else guess
    solution = ilqr.solve(problem, guess, FULL)
    assert solution.solver_status == ilqr.SolverStatus.CONVERGED
    return solution


def test_receding_horizon_with_full_replans_equals_a_full_solve_from_each_state():
    problem = _problem(1.0, _near_command())
    controller = mpc.receding_horizon(problem, EXACT, mpc.estimator_settings(**OFF))
    run = simulate(controller, problem.initial_state, dj.Params(), steps=4, dt=TS)
    assert not np.any(run.controller_outputs.fallback)
    assert np.all(run.controller_outputs.status == ilqr.SolverStatus.CONVERGED)
    P = mpc.hover_lqr(EXACT.solver.step, problem.weights, problem.params).P
    for k in (0, 3):
        solution = _full_solve(_window(problem, k, run.states[k], P))
        np.testing.assert_allclose(run.controls[k], solution.controls[0], rtol=1e-6, atol=1e-6)


def test_the_closed_loop_shift_warm_start_needs_fewer_iterations_than_a_cold_start():
    # A 2 s horizon from the Table 4 start; the next plan two samples later, from where the first plan's
    # law goes: warm, the first plan shifted (the LQR law beyond its end); cold, the LQR guess of `solve`.
    horizon = 40
    problem = _problem(3.0)
    P = mpc.hover_lqr(EXACT.solver.step, problem.weights, problem.params).P
    first = _full_solve(_window(problem, 0, problem.initial_state, P, horizon))
    later = _window(problem, 2, first.states[2], P, horizon)
    config = dataclasses.replace(EXACT, horizon=horizon)
    shifted = mpc.shift_plan(mpc.Plan(first.states, first.controls, first.gains), 2,
                             mpc.receding_horizon(problem, config).lqr_plan(later))
    warm = _full_solve(later, ilqr.InitialGuess(shifted.controls, shifted.states, shifted.gains))
    cold = _full_solve(later)
    np.testing.assert_allclose(warm.cost, cold.cost, rtol=1e-9)
    assert 2 * int(warm.iterations) < int(cold.iterations)


def test_the_estimate_finds_a_wrong_payload_and_the_offset_disappears():
    # Hover at the command on a 380 kg plant, 4 s: the offline 300 kg law sags and stays low; the
    # receding horizon's mass estimate reaches the plant's mass within 1 s and the load returns.
    steps = int(4.0 / TS)
    problem = _problem(4.0, dj.hover_state(*scenarios.HOVER_COMMAND))
    plant = dj.Params(m3=380.0)
    run = simulate(mpc.receding_horizon(problem, RTI), problem.initial_state, plant, steps=steps, dt=TS)
    config = ilqr.ILQRConfig(ts=TS)
    offline = ilqr.solve(problem, ilqr.initial_guess(problem, "hover", config), config)
    flown = simulate(ilqr.ilqr_policy(offline), problem.initial_state, plant, steps=steps, dt=TS)
    mass = np.asarray(run.controller_outputs.payload_mass)
    assert abs(mass[int(1.0 / TS)] - 380.0) < 1.0
    command = np.asarray(scenarios.HOVER_COMMAND)
    offline_error = np.hypot(*(np.asarray(flown.states[-1, POSITION]) - command))
    mpc_error = np.hypot(*(np.asarray(run.states[-1, POSITION]) - command))
    assert offline_error > 0.2
    assert mpc_error < 0.1 * offline_error


def test_a_failed_replan_falls_back_to_the_previous_plan_and_is_counted():
    problem = _problem(1.0)
    controller = mpc.receding_horizon(problem, RTI)
    state = controller.init(problem.initial_state)
    nan = jnp.asarray([jnp.nan, 0.0])
    poisoned = state._replace(estimate=state.estimate._replace(parameters=nan))
    step = jax.jit(controller.step)
    # Sample 2 re-plans with a NaN payload: the re-plan diverges, the previous plan's law flies on.
    control, after = step(poisoned, 2, 2 * TS, problem.initial_state)
    assert bool(after.record.replanned) and bool(after.record.fallback)
    assert int(after.record.status) == ilqr.SolverStatus.DIVERGED
    assert np.all(np.isfinite(control))
    # Traced: a concrete NaN payload would be refused by `Params`.
    tail = jax.jit(lambda e: controller.lqr_plan(controller.problem(2, problem.initial_state, e)))(
        poisoned.estimate)
    shifted = mpc.shift_plan(state.plan, 2, tail)
    np.testing.assert_array_equal(after.plan.controls, shifted.controls)
    # A sample between re-plans keeps the plan and records no fallback.
    _, between = step(state, 3, 3 * TS, problem.initial_state)
    assert not bool(between.record.replanned) and not bool(between.record.fallback)


@pytest.mark.parametrize("settings, message", [
    (dict(horizon=0), "MPCConfig.horizon = 0 must be an integer >= 1"),
    (dict(horizon=5, replan_interval=6), "replan_interval = 6 must be at most horizon = 5"),
    (dict(iterations=1.5), "MPCConfig.iterations = 1.5 must be an integer >= 1"),
    (dict(terminal="zero"), "MPCConfig.terminal = 'zero' is unknown"),
])
def test_bad_configs_are_refused(settings, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        mpc.MPCConfig(**settings)


@pytest.mark.parametrize("settings, message", [
    (dict(velocity_noise=0.0), "velocity_noise = 0.0 must be a finite number > 0"),
    (dict(integral_gain=-1.0), "integral_gain = -1.0 must be a finite number >= 0"),
    (dict(wind_drift=float("inf")), "wind_drift = inf must be a finite number >= 0"),
    (dict(mass_bounds=(300.0, 200.0)), r"mass_bounds = \(300.0, 200.0\) must be \(low, high\) with low <"),
])
def test_bad_estimator_settings_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        mpc.estimator_settings(**settings)


def test_a_problem_the_controller_cannot_fly_is_refused():
    problem = _problem(1.0)
    with pytest.raises(ValueError, match="the problem was built for ts = 0.05 s"):
        mpc.receding_horizon(problem, mpc.MPCConfig(horizon=4, replan_interval=1))
    windy = problem._replace(params=with_wind(problem.params, constant_wind(5.0)))
    with pytest.raises(ValueError, match="must have no wind"):
        mpc.receding_horizon(windy, RTI)


def test_the_terminal_cost_solves_the_riccati_equation():
    problem = _problem(1.0)
    lqr = mpc.hover_lqr(RTI.solver.step, problem.weights, problem.params)
    A, B = jax.jacfwd(RTI.solver.step, argnums=(0, 1))(dj.hover_state(), dj.hover_control(problem.params),
                                                        0.0, problem.params)
    Q, R, P = problem.weights.Q, problem.weights.R, lqr.P
    residual = A.T @ P @ A - A.T @ P @ B @ jnp.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) + Q - P
    assert float(jnp.max(jnp.abs(residual))) < 1e-7 * float(jnp.max(jnp.abs(P)))
    assert float(jnp.max(jnp.abs(jnp.linalg.eigvals(A + B @ lqr.K)))) < 1.0


@pytest.mark.extended
def test_the_closed_loops_gradient_wrt_a_weight_matches_central_differences():
    # Four samples on a 340 kg plant, a re-plan every two, one unrolled iteration each (the differentiable
    # solver): the mean squared load-position error against the log of a scale on Q, P and the terminal
    # targets built from the scaled Q inside the function. Compiling the reverse pass takes minutes.
    config = mpc.MPCConfig(horizon=4, replan_interval=2, iterations=1, warmup_iterations=1,
                           estimate_wind=False, solver=ilqr.ILQRConfig(ts=TS, differentiable=True))
    problem = _problem(1.0)
    command = jnp.asarray(scenarios.HOVER_COMMAND)

    def objective(log_scale):
        weights = problem.weights._replace(Q=problem.weights.Q * jnp.exp(log_scale))
        controller = mpc.receding_horizon(problem._replace(weights=weights), config)
        run = simulate(controller, problem.initial_state, dj.Params(m3=340.0), steps=4, dt=TS)
        return jnp.mean(jnp.sum((run.states[:, POSITION] - command[None]) ** 2, axis=1))

    value, gradient = jax.jit(jax.value_and_grad(objective))(jnp.zeros(()))
    assert np.isfinite(float(value)) and abs(float(gradient)) > 1e-3
    step = 1e-3
    central = (jax.jit(objective)(step) - jax.jit(objective)(-step)) / (2 * step)
    np.testing.assert_allclose(gradient, central, rtol=1e-3)


def test_the_terminal_target_is_the_lqr_value_of_the_rest_of_the_command():
    # The tail of a tracking command, 40 samples at 0.05 s, against a dense solve of the same linear-quadratic
    # problem (hover linearisation, stage cost Q, R, terminal P): the value's gradient at e = 0 is
    # -P (x_t - x_eq).
    samples = 40
    problem = scenarios.scenario_problem("tracking2", duration=samples * TS, ts=TS)
    step, weights, params = RTI.solver.step, problem.weights, problem.params
    lqr = mpc.hover_lqr(step, weights, params)
    targets = mpc.tail_targets(step, weights, params, lqr, problem.reference)
    x_eq = dj.hover_state()
    A, B = jax.jacfwd(step, argnums=(0, 1))(x_eq, dj.hover_control(params), 0.0, params)
    n, m = B.shape
    offsets = (problem.reference - x_eq[None])[1:].reshape(-1)
    powers = [jnp.linalg.matrix_power(A, k) for k in range(samples + 1)]
    Phi = jnp.concatenate(powers[1:])
    Gamma = jnp.block([[powers[i - 1 - j] @ B if j < i else jnp.zeros((n, m)) for j in range(samples)]
                       for i in range(1, samples + 1)])
    W = jax.scipy.linalg.block_diag(*([weights.Q] * (samples - 1) + [lqr.P]))
    Rbar = jnp.kron(jnp.eye(samples), weights.R)

    def value(e0):
        free = Phi @ e0 - offsets
        v = -jnp.linalg.solve(Gamma.T @ W @ Gamma + Rbar, Gamma.T @ W @ free)
        e = free + Gamma @ v
        first = e0 - (problem.reference[0] - x_eq)
        return 0.5 * (e @ W @ e + v @ Rbar @ v + first @ weights.Q @ first)

    gradient = jax.grad(value)(jnp.zeros(n))
    # To the Riccati solution's own accuracy (its residual is ~1e-8 of P, over 40 samples).
    np.testing.assert_allclose(-lqr.P @ (targets[0] - x_eq), gradient, rtol=1e-5,
                               atol=1e-9 * float(jnp.max(jnp.abs(gradient))))
    # A constant command (a load position at hover) is its own target, everywhere (to the Riccati
    # solution's accuracy: 3e-7 m and m/s here).
    hover = _problem(1.0)
    np.testing.assert_allclose(mpc.tail_targets(step, weights, params, lqr, hover.reference), hover.reference,
                               atol=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["--horizon", "5", "--replan-interval", "10"], "replan_interval = 10 must be at most horizon = 5"),
    (["--payload", "600"], "payload m3 = 600.0 kg is infeasible"),
    (["--weights", "WEIGHTS"], "holds no 'weights' diagonals"),
])
def test_the_cli_refuses_bad_settings_before_flying(argv, message, tmp_path, capsys):
    from duhsls_jax.cli.main import build_parser, main

    (tmp_path / "tuning.json").write_text('{"history": []}')  # no weights: not a tuning's result
    argv = [str(tmp_path / "tuning.json") if a == "WEIGHTS" else a for a in argv]
    assert main(["mpc", *argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["mpc", "--help"])
    assert "usage: duhsls mpc" in capsys.readouterr().out
