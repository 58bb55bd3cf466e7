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
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_count, check_finite, check_shape
from .cost import CostWeights, total_cost, validate_weights
from .discretisation import LINEARIZE_CHUNK, Discretisation, linearize, model_step
from .dynamics import hover_control, hover_state
from .geometry import NUM_CONTROLS
from .lqr import design_lqr, lqr_policy, riccati_backward
from .params import Params
from .simulation import simulate

CONVERGED, MAX_ITERATIONS, DIVERGED, STALLED = 0, 1, 2, 3
STATUS_NAMES = ("converged", "iteration_limit", "diverged", "stalled")
VARIANTS = ("robust", "paper")


def status_name(status) -> str:
    """Human-readable name of a solver status code."""
    return STATUS_NAMES[int(status)]


class ILQRProblem(NamedTuple):
    """An optimal control problem of the form of Eq. (15)."""

    initial_state: jnp.ndarray  # X_1, (14,)
    reference: jnp.ndarray  # Xc_k, (N + 1, 14)
    control_ref: jnp.ndarray  # u_ref_k, (N, 4): hover control (default) or 0 (paper-literal)
    weights: CostWeights  # Q, R, F
    params: Params  # the design model's parameters (any pytree for custom `dynamics`)
    control_lower: jnp.ndarray  # (4,) control limits, N and rad (see `params.control_limits`)
    control_upper: jnp.ndarray  # (4,)


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
    """Static solver settings (they shape the compiled code).

    Attributes:
        ts: sampling time Ts, s.
        integrator: "rk4" or "euler" (the paper's Eq. 13).
        variant: "robust" or "paper" (module doc).
        max_iterations: cap on backward/forward attempts.
        tolerance: stop when (J_old - J_new) / J_old < tolerance (Step 5).
        enforce_limits: box-constrained backward pass at the control limits.
        regularization_init, regularization_min, regularization_max: mu schedule.
        regularization_factor: mu is multiplied/divided by this on failure/success.
        line_search_steps: step sizes tried per iteration, halving: alpha0, alpha0 / 2, ...
        line_search_warm_start: alpha0 = the previous iteration's accepted
            alpha, doubled (at most 1) when it was accepted at the first
            trial; after a rejection, and when False, alpha0 = 1 (the
            classical schedule). On the hover problem the accepted alpha
            settles at 1/8, so the classical schedule spends four rollouts per
            iteration where the warm start spends one or two.
        armijo: accept when actual decrease >= armijo * expected decrease.
        dynamics: a custom discrete step `(state, control, t, params) -> next`
            with a `dt` attribute (e.g. a `Discretisation`); None means the
            DUH-SLS model at `ts` with `integrator`.
        differentiable: fixed-count loops throughout, so reverse-mode
            differentiation through `max_iterations` unrolled iterations works.
        control_curvature: add to Q_uu's diagonal the positive part of the
            dynamics' second derivatives along each control, weighted by the
            previous backward pass's V_x (`discretisation.control_curvature`,
            computed with the linearisation: `linearize(..., costates=...)`):
            the curvature that Gauss-Newton (the paper's iLQR) drops. On the
            hover problem it is the thrust angles' (about 3.8 at hover
            against R = 0.001): without it the full step overshoots and the
            accepted alpha settles at 1/8. It shapes the steps, never the
            optimality conditions. "robust" only, and not with `differentiable`
            (the unrolled solve for `jax.grad` is plain iLQR: the extra
            terms inside a reverse-mode graph would add to its long compile).
        curvature_after: the curvature is used from the iteration after the
            first accepted one that lowers J by less than this fraction (plain
            iLQR before; >= 1: from the second iteration, the first has no V_x).
            Far from the optimum V_x is large and the positive part alone
            over-damps the steps: from the hover or zero initial guess the
            solve then stalled at the iteration cap (J = 4.1e8 and 6.5e7
            against 3.04e6 at 10 s; measured in session 5).
        stationarity_check: "converged" also needs the model's predicted
            decrease of the full step, relative to J, below `tolerance`: a
            small decrease from a short step (small alpha) is not taken for
            convergence. Without it (the paper's Step 5 alone, as in the
            "paper" variant) the Gauss-Newton solve of tracking condition 2
            (N = 5000) stops at 19 iterations 0.28 % above the cost it
            reaches later.
        linearize_chunk: time steps linearised together (vmapped) in one
            chunk of the horizon (`discretisation.linearize`). Larger chunks
            launch fewer kernels, smaller ones stay in cache: on the 2-core
            test machine 1024 (the default) is fastest for a solve that has
            both cores and 256 for one that has one core (each device of a
            sharded CPU sweep, which `monte_carlo` sets); README, session 9.
            It changes only the order of operations (round-off).
    """

    ts: float = 0.01
    integrator: str = "rk4"
    variant: str = "robust"
    max_iterations: int = 100
    tolerance: float = 1e-6
    enforce_limits: bool = True
    regularization_init: float = 0.0
    regularization_min: float = 1e-9
    regularization_max: float = 1e10
    regularization_factor: float = 10.0
    line_search_steps: int = 10
    line_search_warm_start: bool = True
    armijo: float = 1e-4
    dynamics: Discretisation | None = None
    differentiable: bool = False
    control_curvature: bool = True
    curvature_after: float = 1e-2
    stationarity_check: bool = True
    linearize_chunk: int = LINEARIZE_CHUNK

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r} is unknown: use one of {VARIANTS}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations = {self.max_iterations} must be >= 1")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance = {self.tolerance} must be > 0")
        if not self.curvature_after > 0:
            raise ValueError(f"curvature_after = {self.curvature_after} must be > 0")
        check_count("linearize_chunk", self.linearize_chunk)

    @property
    def step(self) -> Discretisation:
        """The design model's discrete dynamics F_d (no wind)."""
        return self.dynamics or model_step(self.ts, self.integrator)


class ILQRSolution(NamedTuple):
    """The result of `solve`; `status` is never hidden: check it."""

    states: jnp.ndarray  # X_opt, (N + 1, 14)
    controls: jnp.ndarray  # u_opt, (N, 4)
    gains: jnp.ndarray  # K_k, (N, 4, 14): du = K (x - x_opt), online law (the guess's before a backward pass)
    feedforward: jnp.ndarray  # k_k of the last backward pass, (N, 4)
    cost: jnp.ndarray  # J at the solution
    cost_history: jnp.ndarray  # (max_iterations + 1,): J after each attempt, padded with the last value
    iterations: jnp.ndarray  # accepted updates
    rollouts: jnp.ndarray  # nonlinear line-search rollouts tried, all iterations together (0 for "paper")
    status: jnp.ndarray  # CONVERGED, MAX_ITERATIONS, DIVERGED or STALLED
    regularization: jnp.ndarray  # final mu
    defect: jnp.ndarray  # max |X_{k+1} - F_d(X_k, u_k)|: > 0 for "paper", 0 for "robust" (a rollout)


class InitialGuess(NamedTuple):
    """Where `solve` starts: the policy u_k = clip(controls_k + gains_k (x_k - states_k)), rolled out.

    The solver's first trajectory is this law flown on the design model from
    the problem's initial state. With zero gains it is the open-loop replay of
    `controls` (what `solve` does with a bare (N, 4) array). The open-loop
    DUH-SLS is unstable: replaying a closed loop's controls open-loop amplifies
    round-off (a relative 1e-15 change of the LQR controls takes the 50 s
    hover start from J = 3.27e6 to 8e8, the load tumbling), so a closed-loop
    guess keeps its gains and the replay stays on its trajectory.
    """

    controls: jnp.ndarray  # (N, 4) N and rad
    states: jnp.ndarray  # (N + 1, 14) the trajectory the gains act around
    gains: jnp.ndarray  # (N, 4, 14) du/dx of the guess's law (zero: open loop)


def open_loop_guess(problem: ILQRProblem, controls) -> InitialGuess:
    """A bare (N, 4) control sequence as an `InitialGuess`: zero gains, replayed open-loop."""
    controls = jnp.asarray(controls)
    n = controls.shape[0]
    states = jnp.broadcast_to(problem.initial_state, (n + 1,) + problem.initial_state.shape)
    return InitialGuess(controls, states.astype(controls.dtype),
                        jnp.zeros(controls.shape + problem.initial_state.shape, controls.dtype))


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
