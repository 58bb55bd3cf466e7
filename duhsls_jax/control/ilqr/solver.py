"""The iLQR solver of the paper's Section 3.2: offline iterations, then the online feedback law.

Each iteration (paper Steps 2-5, `iteration`): linearise the discrete model
along the nominal trajectory (A_k, B_k by `jax.jacfwd`, all k at once), run the
backward Riccati recursion (`lqr.riccati_backward`, under `lax.scan`), make a
forward pass (`line_search.update`), then apply the stopping test
(`stopping_test`) and the regularisation schedule. Two variants:

- "robust" (default): nonlinear rollouts with a backtracking Armijo line
  search, Levenberg-Marquardt regularisation of Q_uu that adapts (down on
  success, up on failure), the dynamics' curvature along the controls in
  Q_uu (`ILQRConfig.control_curvature`) and a stationarity test in the stop
  (`ILQRConfig.stationarity_check`); both off is the paper's Gauss-Newton
  iLQR with its Step 5 stop;
- "paper": the paper's Step 4 as printed (`line_search.paper_step`).

Control limits are enforced in the backward pass (box QP, see `lqr`). The
whole loop is a `lax.while_loop`, so `solve` jits and vmaps: a batch of
problems solves in one call. With `ILQRConfig(differentiable=True)` every loop
has a fixed trip count (iterations under `lax.scan`, all line-search step sizes
tried at once, fixed box-QP steps), so `jax.grad` can differentiate through the
unrolled solve; it costs more per iteration.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ...model.discretisation import linearize
from ...model.dynamics import hover_control, hover_state
from ...model.geometry import NUM_CONTROLS
from ...model.params import Params, require_feasible_payload
from ...model.simulation import simulate
from ...model.wind import WindyParams
from ...validation import (
    check_finite,
    check_float_array,
    check_sampling_time,
    check_shape,
    check_solve_memory,
    is_concrete,
)
from ..cost import validate_weights
from ..lqr import BackwardPass, design_lqr, lqr_policy, riccati_backward
from .defects import defect_status, input_defects, nan_where
from .line_search import Update, feedback_rollout, trajectory_cost, update
from .types import (
    ILQRConfig,
    ILQRProblem,
    ILQRSolution,
    InitialGuess,
    SolverLoop,
    SolverStatus,
    open_loop_guess,
)


def _as_guess(problem: ILQRProblem, initial) -> InitialGuess:
    return initial if isinstance(initial, InitialGuess) else open_loop_guess(problem, initial)


def _control_bounds(problem: ILQRProblem, dtype):
    return problem.control_lower.astype(dtype), problem.control_upper.astype(dtype)


def backward_pass(config: ILQRConfig, problem: ILQRProblem, loop: SolverLoop, low, high):
    """Steps 2-3: linearise along `loop`'s trajectory, then the Riccati recursion.

    Returns (A (N, 14, 14), B (N, 14, 4), the `BackwardPass`).
    """
    Q, R, F = problem.weights
    curvature = None
    if config.control_curvature and config.variant == "robust" and not config.differentiable:
        A, B, curvature = linearize(config.step, loop.states, loop.controls, problem.params,
                                    costates=loop.value_gradient, chunk=config.linearize_chunk)
        curvature = jnp.where(loop.curvature_on, curvature, 0.0)
    else:
        A, B = linearize(config.step, loop.states, loop.controls, problem.params,
                         chunk=config.linearize_chunk)
    lx = (loop.states[:-1] - problem.reference[:-1]) @ Q
    lu = (loop.controls - problem.control_ref) @ R
    terminal_gradient = F @ (loop.states[-1] - problem.reference[-1])
    bounds = (None, None)
    if config.enforce_limits:
        bounds = (low[None] - loop.controls, high[None] - loop.controls)
    back = riccati_backward(A, B, lx, lu, problem.weights, terminal_gradient, loop.mu, *bounds,
                            k_init=loop.feedforward, control_curvature=curvature,
                            differentiable=config.differentiable)
    return A, B, back


def stopping_test(config: ILQRConfig, loop: SolverLoop, back: BackwardPass, step: Update):
    """Step 5: (converged, relative decrease of J).

    Converged when an accepted step lowered J by less than `tolerance`
    (relative) and, with `stationarity_check` ("robust"), the model's
    predicted decrease of the full step is as small too; or when no step was
    accepted and the prediction is that small: at a stationary point the
    model predicts no decrease, nothing is left to gain.
    """
    scale = jnp.maximum(jnp.abs(loop.cost), jnp.finfo(loop.states.dtype).tiny)
    relative_decrease = (loop.cost - step.cost) / scale
    predicted = -(back.expected_linear + back.expected_quadratic) / scale
    small_prediction = predicted < config.tolerance
    small_decrease = relative_decrease < config.tolerance
    if config.stationarity_check and config.variant == "robust":
        small_decrease = small_decrease & small_prediction
    converged = (step.accepted & small_decrease) | (back.success & ~step.accepted & small_prediction)
    return converged, relative_decrease


def _regularisation(config: ILQRConfig, mu, accepted):
    """The next mu and whether the solve stalled (mu beyond its cap after a rejection)."""
    if config.variant == "paper":
        # No regularisation schedule in the paper: a cost increase ends the iteration.
        return mu, ~accepted
    up = jnp.maximum(mu * config.regularization_factor, config.regularization_min)
    down = jnp.maximum(mu / config.regularization_factor, config.regularization_min)
    mu = jnp.where(accepted, down, up)
    return mu, ~accepted & (mu > config.regularization_max)


def iteration(config: ILQRConfig, problem: ILQRProblem, loop: SolverLoop) -> SolverLoop:
    """One iLQR iteration (Steps 2-5): the solver's loop state after it."""
    low, high = _control_bounds(problem, loop.states.dtype)
    A, B, back = backward_pass(config, problem, loop, low, high)
    step = update(config, problem, loop, back, A, B, low, high)
    converged, relative_decrease = stopping_test(config, loop, back, step)
    mu, stalled = _regularisation(config, loop.mu, step.accepted)
    attempt = loop.attempt + 1
    status = jnp.where(converged, SolverStatus.CONVERGED,
                       jnp.where(stalled, SolverStatus.STALLED, SolverStatus.ITERATION_LIMIT))
    keep = lambda new, old: jnp.where(step.accepted, new, old)  # noqa: E731
    cost = keep(step.cost, loop.cost)
    return SolverLoop(
        states=keep(step.states, loop.states),
        controls=keep(step.controls, loop.controls),
        gains=jnp.where(back.success, back.K, loop.gains),
        feedforward=jnp.where(back.success, back.k, loop.feedforward),
        cost=cost,
        history=loop.history.at[attempt].set(cost),
        attempt=attempt,
        accepted=loop.accepted + step.accepted.astype(loop.accepted.dtype),
        rollouts=loop.rollouts + step.trials.astype(loop.rollouts.dtype),
        alpha0=step.alpha0,
        status=status,
        done=converged | stalled | (attempt >= config.max_iterations),
        mu=mu,
        value_gradient=(loop.value_gradient if back.value_gradient is None
                        else jnp.where(back.success, back.value_gradient, loop.value_gradient)),
        curvature_on=loop.curvature_on | (step.accepted & (relative_decrease < config.curvature_after)),
    )


def _defect(step, problem, states, controls):
    times = step.dt * jnp.arange(controls.shape[0], dtype=controls.dtype)
    predicted = jax.vmap(step, in_axes=(0, 0, 0, None))(states[:-1], controls, times, problem.params)
    return jnp.max(jnp.abs(predicted - states[1:]))


def initial_loop(problem: ILQRProblem, initial, config: ILQRConfig) -> SolverLoop:
    """The solver's state before its first iteration: the rollout of the initial guess's law.

    `initial` is an `InitialGuess` or a bare (N, 4) control sequence (replayed open-loop).
    """
    dtype = problem.initial_state.dtype
    low, high = _control_bounds(problem, dtype)
    guess = jax.tree.map(lambda a: a.astype(dtype), _as_guess(problem, initial))
    controls = jnp.clip(guess.controls, low[None], high[None])
    states, controls = feedback_rollout(config.step, problem, guess.states, controls, guess.gains,
                                        jnp.zeros_like(controls), jnp.zeros((), dtype), low, high)
    cost = trajectory_cost(problem, states, controls)
    return SolverLoop(
        states=states,
        controls=controls,
        gains=guess.gains,
        feedforward=jnp.zeros_like(controls),
        cost=cost,
        history=jnp.full(config.max_iterations + 1, cost),
        attempt=jnp.array(0),
        accepted=jnp.array(0),
        rollouts=jnp.array(0),
        alpha0=jnp.ones((), dtype),
        status=jnp.array(int(SolverStatus.ITERATION_LIMIT)),
        done=~jnp.isfinite(cost),
        mu=jnp.asarray(config.regularization_init, dtype),
        value_gradient=jnp.zeros_like(states[1:]),
        curvature_on=jnp.array(config.curvature_after >= 1.0),
    )


@functools.partial(jax.jit, static_argnames=("config",))
def solve_unchecked(problem: ILQRProblem, initial, config: ILQRConfig) -> ILQRSolution:
    """`solve` without its input checks: the jitted solver core (`.lower(...).compile()` works).

    For callers that trace it (vmap, grad, a sharded batch) or have checked
    the inputs already; `solve`'s docstring describes the arguments.
    """
    loop = initial_loop(problem, initial, config)
    iterate = functools.partial(iteration, config, problem)
    if config.on_iteration is not None:
        step = iterate

        def iterate(state):
            state = step(state)
            jax.debug.callback(config.on_iteration, state.attempt, state.cost, state.status)
            return state

    if config.differentiable:
        def body(state, _):
            return jax.lax.cond(state.done, lambda s: s, iterate, state), None

        loop, _ = jax.lax.scan(body, loop, None, length=config.max_iterations)
    else:
        loop = jax.lax.while_loop(lambda s: ~s.done, iterate, loop)
    history = jnp.where(jnp.arange(config.max_iterations + 1) > loop.attempt, loop.cost, loop.history)
    finite = jnp.isfinite(loop.cost) & jnp.all(jnp.isfinite(loop.states)) & jnp.all(jnp.isfinite(loop.gains))
    status = jnp.where(finite, loop.status, SolverStatus.DIVERGED)
    return ILQRSolution(
        states=loop.states,
        controls=loop.controls,
        gains=loop.gains,
        feedforward=loop.feedforward,
        cost=loop.cost,
        cost_history=history,
        iterations=loop.accepted,
        rollouts=loop.rollouts,
        status=status,
        regularization=loop.mu,
        # A "robust" trajectory is a rollout of its controls by construction
        # (tested): evaluating the defect would compile a fourth copy of the model.
        defect=(_defect(config.step, problem, loop.states, loop.controls) if config.variant == "paper"
                else jnp.zeros((), loop.cost.dtype)),
    )


def validate_problem(problem: ILQRProblem, initial, config: ILQRConfig | None = None, *,
                     memory_limit_gb: float | None = None) -> None:
    """Raise ValueError for what cannot be solved right: the message names the argument, value and rule.

    Checked (concrete values): shapes; float dtypes; finite states, references,
    params and guesses; control bounds not NaN and lower < upper (+-inf: no bound);
    PSD weights (R positive definite); a payload the design model can hover
    (m3 at most `max_payload`, `require_feasible_payload`: above it no
    trajectory holds the command, so the problem is refused rather than
    solved to a meaningless "converged"); with `config`, the problem's `ts`
    (static metadata: checked under `jit` and `grad` too) equal to the
    config's step and the horizon's memory within
    `memory_limit_gb` (GB; None: `validation.MEMORY_FRACTION` of the device's
    or the machine's memory; `validation.check_solve_memory`). `initial`: an
    `InitialGuess` or a bare (N, 4) control sequence.
    """
    for name in ("initial_state", "reference", "control_ref", "control_lower", "control_upper"):
        check_float_array(name, getattr(problem, name))
    n_states, = np.shape(problem.initial_state)
    if isinstance(initial, InitialGuess):
        n, n_controls = np.shape(initial.controls)
        check_shape("initial guess states", initial.states, (n + 1, n_states))
        check_shape("initial guess gains", initial.gains, (n, n_controls, n_states))
        check_finite("initial guess states", initial.states)
        check_finite("initial guess gains", initial.gains)
        initial = initial.controls
    n, n_controls = np.shape(initial)
    check_finite("initial_state", problem.initial_state)
    check_shape("reference", problem.reference, (n + 1, n_states))
    check_shape("control_ref", problem.control_ref, (n, n_controls))
    check_shape("control_lower", problem.control_lower, (n_controls,))
    check_shape("control_upper", problem.control_upper, (n_controls,))
    check_finite("reference", problem.reference)
    check_finite("control_ref", problem.control_ref)
    check_finite("initial_controls", initial)
    for path, leaf in jax.tree_util.tree_leaves_with_path(problem.params):
        check_finite(f"params{jax.tree_util.keystr(path)}", leaf)
    _check_bounds(problem)
    validate_weights(problem.weights, n_states, n_controls)
    if config is not None:
        check_sampling_time(problem.ts, config.step.dt, n)
        check_solve_memory(n, problem.initial_state.dtype, memory_limit_gb)
    check_payload(problem)


def check_payload(problem: ILQRProblem) -> None:
    """Refuse a DUH-SLS design model whose concrete payload m3 is above `max_payload` (ValueError, in kg).

    A custom model's params (`ILQRConfig.dynamics`) are its own and pass.
    """
    params = problem.params.params if isinstance(problem.params, WindyParams) else problem.params
    if isinstance(params, Params):
        require_feasible_payload(params)


def _check_bounds(problem: ILQRProblem) -> None:
    if not (is_concrete(problem.control_lower) and is_concrete(problem.control_upper)):
        return
    low, high = (np.asarray(b, dtype=float) for b in (problem.control_lower, problem.control_upper))
    for name, bound in (("control_lower", low), ("control_upper", high)):
        if np.any(np.isnan(bound)):
            raise ValueError(f"{name} = {bound.tolist()} holds NaN: use -inf / +inf for no bound")
    if np.any(low >= high):
        i = int(np.argmax(low >= high))
        raise ValueError(f"control_lower[{i}] = {low[i]} must be below control_upper[{i}] = {high[i]} "
                         "(swapped bounds?)")


def solve(problem: ILQRProblem, initial, config: ILQRConfig = ILQRConfig(), *,
          memory_limit_gb: float | None = None) -> ILQRSolution:
    """Solve the problem by iLQR from an initial guess.

    Args:
        problem: initial state, reference, control reference, weights, params.
        initial: an `InitialGuess` (see `initial_guess`; its law is rolled
            out) or a bare (N, 4) control sequence (replayed open-loop: on
            long horizons of this unstable model prefer a closed-loop guess).
        config: static settings.
        memory_limit_gb: the most memory the solve's arrays may take, GB
            (refused before anything compiles); None:
            `validation.MEMORY_FRACTION` of the device's or the machine's memory.

    Returns:
        ILQRSolution; check `solution.solver_status` (a `SolverStatus`): a
        numerically diverging run ends DIVERGED, never with an exception.
        Under `jit`, `vmap` or `grad` a traced input that the rules below
        refuse gives NaN states, controls and cost with the status
        INVALID_INPUT (INFEASIBLE for the payload): `defects.input_defects`.

    Raises:
        ValueError: a wrong shape, a NaN input, a non-PSD weight, a payload
            m3 above the hover limit `max_payload(params)` (concrete inputs;
            the message names m3 and the limit in kg) or a horizon above the
            memory limit.
    """
    validate_problem(problem, initial, config, memory_limit_gb=memory_limit_gb)
    initial = initial if isinstance(initial, InitialGuess) else jnp.asarray(initial)
    if is_concrete(problem):
        return solve_unchecked(problem, initial, config)
    # Traced values: the same rules as a status, the solution NaN where one fails.
    invalid, infeasible = input_defects(problem)
    defect = invalid | infeasible
    solution = nan_where(defect, solve_unchecked(nan_where(defect, problem), initial, config))
    return solution._replace(status=defect_status(invalid, infeasible, solution.status))


def _online_law(states, controls, gains, k, t, state):
    i = jnp.minimum(k, controls.shape[0] - 1)
    return controls[i] + gains[i] @ (state - states[i])


def ilqr_policy(solution: ILQRSolution):
    """The online law of Eq. (24-25): u_k = u_opt_k + K_k (X_k - X_opt_k), as a policy.

    The feedforward terms of Eq. (24) vanish at convergence (they are the last
    backward pass's k, already folded into u_opt), so the law uses the
    feedback term only. Beyond the horizon the last gain and control are
    held. The simulator saturates the result at the actuator limits.
    """
    return jax.tree_util.Partial(_online_law, solution.states, solution.controls, solution.gains)


INITIALISATIONS = ("lqr", "hover", "zero")


def initial_guess(problem: ILQRProblem, method: str = "lqr", config: ILQRConfig = ILQRConfig()):
    """An `InitialGuess` for `solve`.

    Args:
        problem: the problem to solve.
        method: "lqr" (the paper's strategy: a closed-loop simulation of the
            LQR controller on the design model, with the LQR gains, so the
            solver's first rollout stays on it), "hover" (constant hover
            thrust, zero thrust angles, open loop) or "zero" (the paper's
            Step 1 example, open loop).
        config: supplies Ts and the integrator.

    Raises:
        ValueError: an unknown method.
    """
    n = problem.control_ref.shape[0]
    dtype = problem.initial_state.dtype
    hover = hover_control(problem.params, dtype)
    if method == "zero":
        return open_loop_guess(problem, jnp.zeros((n, NUM_CONTROLS), dtype))
    if method == "hover":
        return open_loop_guess(problem, jnp.tile(hover, (n, 1)))
    if method == "lqr":
        controller = design_lqr(config.step, problem.reference, problem.control_ref, problem.weights,
                                problem.params, hover_state(dtype=dtype), hover)
        run = simulate(lqr_policy(controller), problem.initial_state, problem.params, steps=n,
                       dt=config.ts, method=config.integrator)
        return InitialGuess(run.controls, run.states, controller.K)
    raise ValueError(f"initialisation {method!r} is unknown: use one of {INITIALISATIONS}")
