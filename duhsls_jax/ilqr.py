"""The iLQR solver of the paper's Section 3.2: offline iterations, then the online feedback law.

Each iteration (paper Steps 2-5): linearise the discrete model along the
nominal trajectory (A_k, B_k by `jax.jacfwd`, all k at once), run the backward
Riccati recursion (`lqr.riccati_backward`, under `lax.scan`), update, and
check the relative cost decrease. Two update rules:

- "robust" (default): nonlinear rollout with the feedback law
  u = u* + alpha k + K (x - x*), backtracking over alpha with an Armijo test
  against the expected decrease, Levenberg-Marquardt regularisation of
  Q_uu that adapts (down on success, up on failure), the dynamics'
  curvature along the controls in Q_uu (`ILQRConfig.control_curvature`)
  and a stationarity test in the stop (`ILQRConfig.stationarity_check`);
  both off is the paper's Gauss-Newton iLQR with its Step 5 stop;
- "paper": the paper's Step 4 as printed: dX propagated through the linear
  model, full step (alpha = 1), no line search; the new "trajectory"
  X* + dX is not a rollout of u* + du (see `ILQRSolution.defect`).

Control limits are enforced in the backward pass (box QP, see `lqr`). The
whole loop is a `lax.while_loop`, so `solve` jits and vmaps: a batch of
problems solves in one call. With `ILQRConfig(differentiable=True)` every loop
has a fixed trip count (iterations under `lax.scan`, all line-search step sizes
tried at once, fixed box-QP steps), so `jax.grad` can differentiate through the
unrolled solve; it costs more per iteration.

The problem, the settings, the result and the initial guess (`ILQRProblem`,
`ILQRConfig`, `ILQRSolution`, `InitialGuess`) are defined in `ilqr_types`
and importable from here.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_finite, check_shape
from .cost import total_cost, validate_weights
from .discretisation import linearize
from .dynamics import hover_control, hover_state
from .geometry import NUM_CONTROLS
from .ilqr_types import VARIANTS as VARIANTS  # re-exported: the solver's data live in ilqr_types
from .ilqr_types import ILQRConfig, ILQRProblem, ILQRSolution, InitialGuess, open_loop_guess
from .lqr import design_lqr, lqr_policy, riccati_backward
from .simulation import simulate

CONVERGED, MAX_ITERATIONS, DIVERGED, STALLED = 0, 1, 2, 3
STATUS_NAMES = ("converged", "iteration_limit", "diverged", "stalled")


def status_name(status) -> str:
    """Human-readable name of a solver status code."""
    return STATUS_NAMES[int(status)]


def _as_guess(problem: ILQRProblem, initial) -> InitialGuess:
    return initial if isinstance(initial, InitialGuess) else open_loop_guess(problem, initial)


class _Loop(NamedTuple):
    states: jnp.ndarray
    controls: jnp.ndarray
    gains: jnp.ndarray
    feedforward: jnp.ndarray
    cost: jnp.ndarray
    history: jnp.ndarray
    attempt: jnp.ndarray
    accepted: jnp.ndarray
    rollouts: jnp.ndarray
    alpha0: jnp.ndarray  # the next line search's first step size
    status: jnp.ndarray
    done: jnp.ndarray
    mu: jnp.ndarray
    value_gradient: jnp.ndarray  # V_x at steps 1..N of the last successful backward pass (zero before)
    curvature_on: jnp.ndarray  # an accepted iteration has decreased J by less than `curvature_after`


def _cost(problem: ILQRProblem, states, controls):
    return total_cost(states, controls, problem.reference, problem.control_ref, problem.weights)


def _feedback_rollout(step, problem, states, controls, K, k, alpha, low, high):
    """Nonlinear rollout of u = clip(u* + alpha k + K (x - x*))."""
    times = step.dt * jnp.arange(controls.shape[0], dtype=controls.dtype)

    def body(x, inputs):
        x_nom, u_nom, K_k, k_k, t = inputs
        u = jnp.clip(u_nom + alpha * k_k + K_k @ (x - x_nom), low, high)
        x_next = step(x, u, t, problem.params)
        return x_next, (x_next, u)

    _, (xs, us) = jax.lax.scan(body, problem.initial_state, (states[:-1], controls, K, k, times))
    return jnp.concatenate([problem.initial_state[None], xs]), us


def _linear_update(problem, states, controls, A, B, K, k, low, high):
    """The paper's Step 4: dX_{k+1} = A dX + B du, du = k + K dX, X_new = X* + dX."""
    def body(dx, inputs):
        A_k, B_k, K_k, k_k, u_nom = inputs
        du = jnp.clip(u_nom + k_k + K_k @ dx, low, high) - u_nom
        return A_k @ dx + B_k @ du, (dx, du)

    dx_last, (dxs, dus) = jax.lax.scan(body, jnp.zeros_like(problem.initial_state), (A, B, K, k, controls))
    return states + jnp.concatenate([dxs, dx_last[None]]), controls + dus


def _iteration(config: ILQRConfig, problem: ILQRProblem, loop: _Loop) -> _Loop:
    step = config.step
    Q, R, F = problem.weights
    dtype = loop.states.dtype
    low, high = problem.control_lower.astype(dtype), problem.control_upper.astype(dtype)
    curvature = None
    if config.control_curvature and config.variant == "robust" and not config.differentiable:
        A, B, curvature = linearize(step, loop.states, loop.controls, problem.params,
                                    costates=loop.value_gradient, chunk=config.linearize_chunk)
        curvature = jnp.where(loop.curvature_on, curvature, 0.0)
    else:
        A, B = linearize(step, loop.states, loop.controls, problem.params, chunk=config.linearize_chunk)
    lx = (loop.states[:-1] - problem.reference[:-1]) @ Q
    lu = (loop.controls - problem.control_ref) @ R
    terminal_gradient = F @ (loop.states[-1] - problem.reference[-1])
    bounds = (low - loop.controls, high - loop.controls) if config.enforce_limits else (None, None)
    back = riccati_backward(A, B, lx, lu, problem.weights, terminal_gradient, loop.mu, *bounds,
                            k_init=loop.feedforward, control_curvature=curvature,
                            differentiable=config.differentiable)

    alpha0 = loop.alpha0  # changed only by the warm-started line search below
    if config.variant == "paper":
        new_states, new_controls = _linear_update(problem, loop.states, loop.controls, A, B,
                                                  back.K, back.k, low, high)
        new_cost = _cost(problem, new_states, new_controls)
        accept = back.success & (new_cost < loop.cost)
        trials = jnp.zeros_like(loop.rollouts)
    elif config.differentiable:
        alphas = jnp.asarray(0.5, dtype) ** jnp.arange(config.line_search_steps, dtype=dtype)

        def trial(alpha):
            xs, us = _feedback_rollout(step, problem, loop.states, loop.controls, back.K, back.k,
                                       alpha, low, high)
            cost = _cost(problem, xs, us)
            expected = -(alpha * back.expected_linear + alpha**2 * back.expected_quadratic)
            return xs, us, cost, (cost < loop.cost) & ((loop.cost - cost) >= config.armijo * expected)

        xs, us, costs, oks = jax.vmap(trial)(alphas)
        first = jnp.argmax(oks)
        accept = back.success & jnp.any(oks)
        new_states, new_controls, new_cost = xs[first], us[first], costs[first]
        trials = jnp.full_like(loop.rollouts, config.line_search_steps)
    else:
        def try_alpha(carry):
            i, _, _, _, _ = carry
            alpha = loop.alpha0 * jnp.asarray(0.5, dtype) ** i
            xs, us = _feedback_rollout(step, problem, loop.states, loop.controls, back.K, back.k,
                                       alpha, low, high)
            cost = _cost(problem, xs, us)
            expected = -(alpha * back.expected_linear + alpha**2 * back.expected_quadratic)
            ok = (cost < loop.cost) & ((loop.cost - cost) >= config.armijo * expected)
            return i + 1, ok, xs, us, cost

        init = (jnp.array(0), jnp.array(False), loop.states, loop.controls, loop.cost)
        trials, accept, new_states, new_controls, new_cost = jax.lax.while_loop(
            lambda c: back.success & ~c[1] & (c[0] < config.line_search_steps), try_alpha, init
        )
        accept = accept & back.success
        if config.line_search_warm_start:
            accepted_alpha = loop.alpha0 * jnp.asarray(0.5, dtype) ** (trials - 1)
            grown = jnp.where(trials == 1, jnp.minimum(2.0 * accepted_alpha, 1.0), accepted_alpha)
            alpha0 = jnp.where(accept, grown, jnp.ones_like(loop.alpha0))

    scale = jnp.maximum(jnp.abs(loop.cost), jnp.finfo(dtype).tiny)
    relative_decrease = (loop.cost - new_cost) / scale
    # At a stationary point the model predicts no decrease: nothing is left to gain.
    predicted = -(back.expected_linear + back.expected_quadratic) / scale
    small_prediction = predicted < config.tolerance
    small_decrease = relative_decrease < config.tolerance
    if config.stationarity_check and config.variant == "robust":
        small_decrease = small_decrease & small_prediction
    converged = (accept & small_decrease) | (back.success & ~accept & small_prediction)
    mu_up = jnp.maximum(loop.mu * config.regularization_factor, config.regularization_min)
    mu_down = jnp.maximum(loop.mu / config.regularization_factor, config.regularization_min)
    mu = jnp.where(accept, mu_down, mu_up)
    if config.variant == "paper":
        # No regularisation schedule in the paper: a cost increase ends the iteration.
        mu = loop.mu
        stalled = ~accept
    else:
        stalled = ~accept & (mu > config.regularization_max)
    attempt = loop.attempt + 1
    status = jnp.where(converged, CONVERGED, jnp.where(stalled, STALLED, MAX_ITERATIONS))
    keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
    cost = keep(new_cost, loop.cost)
    return _Loop(
        states=keep(new_states, loop.states),
        controls=keep(new_controls, loop.controls),
        gains=jnp.where(back.success, back.K, loop.gains),
        feedforward=jnp.where(back.success, back.k, loop.feedforward),
        cost=cost,
        history=loop.history.at[attempt].set(cost),
        attempt=attempt,
        accepted=loop.accepted + accept.astype(loop.accepted.dtype),
        rollouts=loop.rollouts + trials.astype(loop.rollouts.dtype),
        alpha0=alpha0,
        status=status,
        done=converged | stalled | (attempt >= config.max_iterations),
        mu=mu,
        value_gradient=(loop.value_gradient if back.value_gradient is None
                        else jnp.where(back.success, back.value_gradient, loop.value_gradient)),
        curvature_on=loop.curvature_on | (accept & (relative_decrease < config.curvature_after)),
    )


def _defect(step, problem, states, controls):
    times = step.dt * jnp.arange(controls.shape[0], dtype=controls.dtype)
    predicted = jax.vmap(step, in_axes=(0, 0, 0, None))(states[:-1], controls, times, problem.params)
    return jnp.max(jnp.abs(predicted - states[1:]))


def initial_loop(problem: ILQRProblem, initial, config: ILQRConfig) -> _Loop:
    """The solver's state before its first iteration: the rollout of the initial guess's law.

    `initial` is an `InitialGuess` or a bare (N, 4) control sequence (replayed open-loop).
    """
    dtype = problem.initial_state.dtype
    low, high = problem.control_lower.astype(dtype), problem.control_upper.astype(dtype)
    guess = jax.tree.map(lambda a: a.astype(dtype), _as_guess(problem, initial))
    controls = jnp.clip(guess.controls, low, high)
    states, controls = _feedback_rollout(config.step, problem, guess.states, controls, guess.gains,
                                         jnp.zeros_like(controls), jnp.zeros((), dtype), low, high)
    cost = _cost(problem, states, controls)
    return _Loop(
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
        status=jnp.array(MAX_ITERATIONS),
        done=~jnp.isfinite(cost),
        mu=jnp.asarray(config.regularization_init, dtype),
        value_gradient=jnp.zeros_like(states[1:]),
        curvature_on=jnp.array(config.curvature_after >= 1.0),
    )


@functools.partial(jax.jit, static_argnames=("config",))
def _solve(problem: ILQRProblem, initial, config: ILQRConfig) -> ILQRSolution:
    loop = initial_loop(problem, initial, config)
    iterate = functools.partial(_iteration, config, problem)
    if config.differentiable:
        def body(state, _):
            return jax.lax.cond(state.done, lambda s: s, iterate, state), None

        loop, _ = jax.lax.scan(body, loop, None, length=config.max_iterations)
    else:
        loop = jax.lax.while_loop(lambda s: ~s.done, iterate, loop)
    history = jnp.where(jnp.arange(config.max_iterations + 1) > loop.attempt, loop.cost, loop.history)
    finite = jnp.isfinite(loop.cost) & jnp.all(jnp.isfinite(loop.states)) & jnp.all(jnp.isfinite(loop.gains))
    status = jnp.where(finite, loop.status, DIVERGED)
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


def validate_problem(problem: ILQRProblem, initial) -> None:
    """Raise ValueError for wrong shapes, non-finite values or non-PSD weights (concrete values).

    `initial`: an `InitialGuess` or a bare (N, 4) control sequence.
    """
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
    validate_weights(problem.weights, n_states, n_controls)


def solve(problem: ILQRProblem, initial, config: ILQRConfig = ILQRConfig()) -> ILQRSolution:
    """Solve the problem by iLQR from an initial guess.

    Args:
        problem: initial state, reference, control reference, weights, params.
        initial: an `InitialGuess` (see `initial_guess`; its law is rolled
            out) or a bare (N, 4) control sequence (replayed open-loop: on
            long horizons of this unstable model prefer a closed-loop guess).
        config: static settings.

    Returns:
        ILQRSolution; a numerically diverging run ends with status DIVERGED,
        never with an exception.

    Raises:
        ValueError: a wrong shape, a NaN input or a non-PSD weight (concrete inputs).
    """
    validate_problem(problem, initial)
    return _solve(problem, initial if isinstance(initial, InitialGuess) else jnp.asarray(initial), config)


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
